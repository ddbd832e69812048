"""No function over 60 lines outside the synthetic world generator (issue 26): orchestrators
read as a short sequence of named steps. Counted strictly, ``end_lineno - lineno + 1`` of every
def (its docstring, comments and nested defs included), over vo/, eval/, viz/ and rundir/;
vo/synth/ is left out, nothing else is skipped."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LIMIT = 60
PACKAGES = ("vo", "eval", "viz", "rundir")
EXCLUDED = (Path("vo") / "synth",)


def long_functions(root: Path, limit: int = LIMIT) -> list[str]:
    """``path:line name (N lines)`` of every def under ``root``'s packages longer than
    ``limit`` lines."""
    found = []
    for top in PACKAGES:
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root)
            if any(rel.is_relative_to(x) for x in EXCLUDED):
                continue
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if n > limit:
                        found.append(f"{rel}:{node.lineno} {node.name} ({n} lines)")
    return found


def test_no_function_is_over_60_lines():
    assert long_functions(REPO) == []


def test_the_count_takes_docstrings_and_nested_defs_and_skips_only_synth(tmp_path):
    for top in PACKAGES:
        (tmp_path / top).mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(56))
    (tmp_path / "eval" / "m.py").write_text(
        'def short():\n    """doc"""\n' + body + "\n"        # 58 lines: fine
        + 'def long():\n    """one\n    two\n    three\n    """\n' + body + "\n"  # 61: over
        + "def outer():\n    def inner():\n        pass\n" + body + "\n")  # 59: fine
    (tmp_path / "vo" / "synth").mkdir()
    (tmp_path / "vo" / "synth" / "world.py").write_text(
        "def build_world():\n" + "\n".join(f"    y{i} = {i}" for i in range(100)) + "\n")
    (tmp_path / "vo" / "synthetic.py").write_text(
        "def f():\n" + "\n".join(f"    y{i} = {i}" for i in range(60)) + "\n")
    assert long_functions(tmp_path) == ["vo/synthetic.py:1 f (61 lines)",
                                        "eval/m.py:59 long (61 lines)"]
