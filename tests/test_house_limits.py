"""Limits of the house, read from the source (AST and line counts):

- no function over 8 parameters outside tests/ and the synthetic world generator (vo/synth/):
  a wider call takes a dataclass of its settings or inputs instead;
- no ``.py`` file over 600 lines outside vo/synth/ (tests included);
- no argparse namespace below the command lines (vo/cli/, a ``cli.py``, a module with its own
  ``ArgumentParser``): a function there takes typed values, not ``args`` read as a namespace.

A function's parameters are its positional-only, ordinary and keyword-only ones, ``self`` and
``cls`` left out (the first one of a method or classmethod), plus one for ``*args`` and one for
``**kwargs`` where present: a ``**options`` that forwards keywords hides a wide call, so it
counts. Nested defs count like any other (a lambda is not a def).

ALLOWED_WIDE, ALLOWED_LONG and ALLOWED_NAMESPACES name the offenders still waiting in files
others are changing; an entry that no longer offends fails the test too, so each is removed
once fixed.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MAX_PARAMETERS = 8
MAX_LINES = 600
#: where code lives (tests/ counts for the file length only)
CODE = ("vo", "eval", "viz", "rundir", "bench", "scripts")
SYNTH = Path("vo") / "synth"

#: ``path:function`` still over 8 parameters, in files other people own now; remove an entry
#: when its function takes a dataclass
ALLOWED_WIDE: set[str] = set()
#: files still over 600 lines, owned by others now; remove an entry when the file is split
ALLOWED_LONG: set[str] = set()


#: ``path:function`` still taking an argparse namespace below the command lines (owned by others
#: now); remove an entry when the function takes typed values
ALLOWED_NAMESPACES: set[str] = set()


def parameter_count(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Named parameters (``self``/``cls`` first left out) plus one each for ``*args`` and
    ``**kwargs``."""
    a = node.args
    names = [x.arg for x in (*a.posonlyargs, *a.args, *a.kwonlyargs)]
    if names and names[0] in ("self", "cls"):
        names = names[1:]
    return len(names) + (a.vararg is not None) + (a.kwarg is not None)


def _python_files(root: Path, tops: tuple[str, ...]):
    for top in tops:
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root)
            if not rel.is_relative_to(SYNTH):
                yield path, rel


def wide_functions(root: Path, limit: int = MAX_PARAMETERS) -> dict[str, str]:
    """``path:name`` -> ``path:line name (N parameters)`` of every def over ``limit``."""
    found = {}
    for path, rel in _python_files(root, CODE):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = parameter_count(node)
                if n > limit:
                    found[f"{rel.as_posix()}:{node.name}"] = (
                        f"{rel.as_posix()}:{node.lineno} {node.name} ({n} parameters)")
    return found


def long_files(root: Path, limit: int = MAX_LINES) -> dict[str, int]:
    """``path`` -> lines of every ``.py`` file over ``limit`` lines (tests included)."""
    return {rel.as_posix(): n for path, rel in _python_files(root, (*CODE, "tests"))
            if (n := len(path.read_text().splitlines())) > limit}


def _is_command_line(rel: Path, tree: ast.AST) -> bool:
    """vo/cli/, a ``cli.py``, or a module that builds its own ``argparse.ArgumentParser``."""
    if rel.is_relative_to(Path("vo") / "cli") or rel.name == "cli.py":
        return True
    return any(isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
               and n.func.attr == "ArgumentParser" for n in ast.walk(tree))


def _reads_a_namespace(func: ast.FunctionDef | ast.AsyncFunctionDef, name: str) -> bool:
    """``name.X``, ``vars(name)``, ``getattr(name, ...)`` or ``hasattr(name, ...)`` in ``func``."""
    for n in ast.walk(func):
        if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == name:
            return True
        if (isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
                and n.func.id in ("vars", "getattr", "hasattr") and n.args
                and isinstance(n.args[0], ast.Name) and n.args[0].id == name):
            return True
    return False


def namespace_takers(root: Path) -> dict[str, str]:
    """``path:name`` -> ``path:line name`` of every function below the command lines that takes
    a parameter ``args`` (or one annotated ``argparse.Namespace``) and reads it as a namespace."""
    found = {}
    for path, rel in _python_files(root, ("vo", "eval", "viz", "rundir")):
        tree = ast.parse(path.read_text(), filename=str(path))
        if _is_command_line(rel, tree):
            continue
        for node in ast.walk(tree):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            a = node.args
            for arg in (*a.posonlyargs, *a.args, *a.kwonlyargs):
                typed = arg.annotation is not None and "Namespace" in ast.unparse(arg.annotation)
                if typed or (arg.arg == "args" and _reads_a_namespace(node, arg.arg)):
                    found[f"{rel.as_posix()}:{node.name}"] = (
                        f"{rel.as_posix()}:{node.lineno} {node.name}({arg.arg})")
    return found


def test_no_argparse_namespace_below_the_command_lines():
    found = namespace_takers(REPO)
    assert sorted(v for k, v in found.items() if k not in ALLOWED_NAMESPACES) == []
    assert sorted(ALLOWED_NAMESPACES - set(found)) == []  # fixed: drop it from the list


def test_no_function_over_8_parameters_outside_tests():
    found = wide_functions(REPO)
    assert sorted(v for k, v in found.items() if k not in ALLOWED_WIDE) == []
    assert sorted(ALLOWED_WIDE - set(found)) == []  # fixed: drop it from the list


def test_no_file_over_600_lines_outside_synth():
    found = long_files(REPO)
    assert sorted(f"{k} ({n} lines)" for k, n in found.items() if k not in ALLOWED_LONG) == []
    assert sorted(ALLOWED_LONG - set(found)) == []  # split: drop it from the list


def test_the_counts_on_a_small_tree(tmp_path):
    for top in (*CODE, "tests"):
        (tmp_path / top).mkdir()
    (tmp_path / "eval" / "m.py").write_text(
        "def eight(a, b, c, d, e, f, g, h):\n    pass\n"
        "def nine(a, b, c, d, e, f, g, *, h, i):\n    pass\n"
        "def forwards(a, b, c, d, e, f, g, *args, **kwargs):\n    pass\n"
        "class C:\n"
        "    def method(self, a, b, c, d, e, f, g, h):\n        pass\n"
        "    @classmethod\n"
        "    def make(cls, a, b, c, d, e, f, g, h, i):\n        pass\n")
    (tmp_path / "vo" / "synth").mkdir(parents=True)
    (tmp_path / "vo" / "synth" / "world.py").write_text(
        "def build(a, b, c, d, e, f, g, h, i, j):\n    pass\n" + "x = 1\n" * 700)
    (tmp_path / "tests" / "test_m.py").write_text(
        "def helper(a, b, c, d, e, f, g, h, i):\n    pass\n" + "x = 1\n" * 599)
    assert sorted(wide_functions(tmp_path).values()) == [
        "eval/m.py:11 make (9 parameters)", "eval/m.py:3 nine (9 parameters)",
        "eval/m.py:5 forwards (9 parameters)"]
    assert long_files(tmp_path) == {"tests/test_m.py": 601}
    (tmp_path / "vo" / "engine.py").write_text(
        "import argparse\n"
        "def reads(args):\n    return args.size\n"
        "def typed(flags: argparse.Namespace):\n    return 1\n"
        "def passes(args):\n    return run(args)\n"  # torch-style positional args: fine
        "def looks(args):\n    return getattr(args, 'fov', None)\n")
    (tmp_path / "vo" / "cli").mkdir()
    (tmp_path / "vo" / "cli" / "run.py").write_text("def main(args):\n    return args.size\n")
    (tmp_path / "viz" / "tool.py").write_text(
        "import argparse\ndef main(args):\n    argparse.ArgumentParser()\n    return args.x\n")
    assert sorted(namespace_takers(tmp_path).values()) == [
        "vo/engine.py:2 reads(args)", "vo/engine.py:4 typed(flags)", "vo/engine.py:8 looks(args)"]


def test_ruff_runs_the_wider_rule_set():
    """CI's `ruff check .` runs bugbear, pyupgrade, simplify, comprehensions, pie and import
    order beside ruff's defaults (pyproject.toml)."""
    import tomllib

    lint = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["ruff"]["lint"]
    assert {"B", "UP", "SIM", "C4", "PIE", "I"} <= set(lint["extend-select"])
    assert set(lint.get("ignore", [])) <= {"B905"}
