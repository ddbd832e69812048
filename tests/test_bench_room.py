"""bench/ is a room of the house: every script in its index (bench/README.md), no script edits
Python's import path (they are modules of the ``bench`` package, run as ``python3 -m
bench.NAME``), and nothing outside ``rundir/`` parses run.json by hand (``rundir.read_manifest``
is the format's one reader). Static checks of the source, no data, no runs."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"
MANIFEST = "run.json"
#: Folders whose Python is not the toolkit's: the format's own reader, and the tests (they
#: fabricate and inspect the raw file on purpose, to test what the writer wrote).
NOT_SCANNED = {"rundir", "tests", ".git", "build", "dist", ".venv", "runs", "out", "sequences"}


# ------------------------------------------------------------------------------------ checkers


def _names_bound(target: ast.AST) -> set[str]:
    return {n.id for n in ast.walk(target) if isinstance(n, ast.Name)}


def _mentions(node: ast.AST, tainted: set[str]) -> bool:
    """Whether ``node`` spells the manifest's name or uses a name bound to something that did."""
    for n in ast.walk(node):
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and (
                n.value == MANIFEST or n.value.endswith("/" + MANIFEST)):
            return True
        if isinstance(n, ast.Name) and n.id in tainted:
            return True
    return False


def _tainted(scope: ast.AST, inherited: set[str]) -> set[str]:
    """Names in ``scope`` bound (directly or through other such names) to an expression that
    mentions run.json: assignments, ``with ... as``, ``for ... in``, walrus; to a fixpoint."""
    tainted = set(inherited)
    while True:
        before = len(tainted)
        for n in ast.walk(scope):
            if isinstance(n, ast.Assign | ast.AnnAssign | ast.AugAssign | ast.NamedExpr):
                targets = n.targets if isinstance(n, ast.Assign) else [n.target]
                if n.value is not None and _mentions(n.value, tainted):
                    for t in targets:
                        tainted |= _names_bound(t)
            elif isinstance(n, ast.withitem) and n.optional_vars is not None:
                if _mentions(n.context_expr, tainted):
                    tainted |= _names_bound(n.optional_vars)
            elif isinstance(n, ast.For | ast.comprehension) and _mentions(n.iter, tainted):
                tainted |= _names_bound(n.target)
        if len(tainted) == before:
            return tainted


def _json_loaders(tree: ast.AST) -> tuple[set[str], set[str]]:
    """(names the json module goes by, names json.load / json.loads were imported as)."""
    modules, functions = set(), set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            modules |= {a.asname or a.name for a in n.names if a.name == "json"}
        elif isinstance(n, ast.ImportFrom) and n.module == "json":
            functions |= {a.asname or a.name for a in n.names if a.name in ("load", "loads")}
    return modules, functions


def manifest_reads(source: str) -> list[int]:
    """Line numbers where ``source`` hands run.json (its path, its text or its file object) to
    json.load / json.loads."""
    tree = ast.parse(source)
    modules, functions = _json_loaders(tree)
    module_taint = _tainted(ast.Module(body=[s for s in tree.body if not isinstance(
        s, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)], type_ignores=[]), set())
    scopes = [tree, *(n for n in ast.walk(tree)
                      if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda))]
    hits = set()
    for scope in scopes:
        tainted = _tainted(scope, module_taint)
        for n in ast.walk(scope):
            if not isinstance(n, ast.Call):
                continue
            f = n.func
            loader = ((isinstance(f, ast.Attribute) and f.attr in ("load", "loads")
                       and isinstance(f.value, ast.Name) and f.value.id in modules)
                      or (isinstance(f, ast.Name) and f.id in functions))
            if loader and any(_mentions(a, tainted) for a in [*n.args, *n.keywords]):
                hits.add(n.lineno)
    return sorted(hits)


def import_path_edits(source: str) -> list[int]:
    """Line numbers where ``source`` touches ``sys.path``, calls ``site.addsitedir`` or sets
    ``PYTHONPATH`` for a child (an import path edit by another name)."""
    tree = ast.parse(source)
    sys_names, hits = {"sys"}, set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            sys_names |= {a.asname for a in n.names if a.name == "sys" and a.asname}
        elif isinstance(n, ast.ImportFrom) and n.module == "sys":
            hits |= {n.lineno for a in n.names if a.name == "path"}
    for n in ast.walk(tree):
        sys_path = (isinstance(n, ast.Attribute) and n.attr == "path"
                    and isinstance(n.value, ast.Name) and n.value.id in sys_names)
        site_dir = isinstance(n, ast.Attribute) and n.attr == "addsitedir"
        child_path = isinstance(n, ast.Constant) and n.value == "PYTHONPATH"
        if sys_path or site_dir or child_path:
            hits.add(n.lineno)
    return sorted(hits)


def unindexed_scripts(bench: Path) -> tuple[list[str], list[str]]:
    """(scripts of ``bench`` that its README does not name, names in the README that are not
    scripts there). A script counts as named as ``bench/NAME.py`` or ``bench.NAME``."""
    readme = bench / "README.md"
    text = readme.read_text(encoding="utf-8") if readme.is_file() else ""
    scripts = {p.stem for p in bench.glob("*.py") if p.name != "__init__.py"}
    named = set(re.findall(r"\bbench/([a-z0-9_]+)\.py\b", text))  # NAME is a placeholder
    named |= set(re.findall(r"\bbench\.([a-z0-9_]+)\b", text)) - {"py"}
    return sorted(scripts - named), sorted(named - scripts)


def _python_files(root: Path):
    for p in sorted(root.rglob("*.py")):
        rel = p.relative_to(root)
        if not (set(rel.parts[:-1]) & NOT_SCANNED or any(
                part.startswith(".") or part.endswith(".egg-info") for part in rel.parts[:-1])):
            yield p


# ---------------------------------------------------------------------------------- the tree


def test_every_bench_script_is_in_the_index():
    missing, stale = unindexed_scripts(BENCH)
    assert not missing, f"bench/README.md does not index: {', '.join(missing)}"
    assert not stale, f"bench/README.md names scripts that do not exist: {', '.join(stale)}"


def test_the_index_gives_each_script_its_command():
    """Each script a benchmark runs from the command line has its ``python3 -m bench.NAME``
    in the index (the importable helpers are named, not run)."""
    text = (BENCH / "README.md").read_text(encoding="utf-8")
    runnable = [p.stem for p in BENCH.glob("*.py")
                if 'if __name__ == "__main__"' in p.read_text(encoding="utf-8")]
    assert runnable
    without = [s for s in runnable if f"python3 -m bench.{s}" not in text]
    assert not without, f"bench/README.md gives no command for: {', '.join(without)}"


def quoting_pages(repo: Path, name: str) -> set[str]:
    """The user pages (README.md, docs/ but the architecture page, which names every module)
    that name the script ``name`` (``bench/NAME.py``, ``bench.NAME`` or ``NAME.py``)."""
    pattern = re.compile(rf"\bbench(?:/{name}\.py|\.{name})\b|(?<![\w/.]){name}\.py\b")
    pages = [repo / "README.md", *sorted((repo / "docs").glob("*.md"))]
    return {str(p.relative_to(repo)) for p in pages if p.is_file()
            and p.name != "architecture.md" and pattern.search(p.read_text(encoding="utf-8"))}


def test_the_index_names_the_pages_that_quote_each_script():
    """The index's last column is the set of pages quoting the script: a page that starts (or
    stops) quoting one updates its row."""
    rows = re.findall(r"^\| `bench/([a-z0-9_]+)\.py` \|.*\| ([^|]*) \|$",
                      (BENCH / "README.md").read_text(encoding="utf-8"), re.MULTILINE)
    assert rows
    wrong = {}
    for name, quoted in rows:
        listed = set(re.findall(r"README\.md|docs/[\w-]+\.md", quoted))
        actual = quoting_pages(REPO, name)
        if listed != actual:
            wrong[name] = f"lists {sorted(listed)}, quoted in {sorted(actual)}"
    assert not wrong, f"bench/README.md's 'quoted in' column: {wrong}"


def test_no_file_under_bench_edits_the_import_path():
    found = {str(p.relative_to(REPO)): import_path_edits(p.read_text(encoding="utf-8"))
             for p in sorted(BENCH.rglob("*.py"))}
    assert not {k: v for k, v in found.items() if v}, found


def test_run_json_is_parsed_only_by_rundir():
    found = {str(p.relative_to(REPO)): manifest_reads(p.read_text(encoding="utf-8"))
             for p in _python_files(REPO)}
    found = {k: v for k, v in found.items() if v}
    assert not found, (f"run.json parsed by hand (use rundir.read_manifest) at {found}")


# ------------------------------------------------------------------------ the checks themselves


@pytest.mark.parametrize("source", [
    'import json\njson.loads((out / "run.json").read_text())\n',
    'import json\ndef f(d):\n    p = d / "run.json"\n    return json.load(open(p))\n',
    ('import json, os\ndef f(d):\n    with open(os.path.join(d, "run.json")) as fh:\n'
     '        return json.load(fh)\n'),
    ('import json as j\ndef f(d):\n    text = Path(d, "run.json").read_text()\n'
     '    return j.loads(text)\n'),
    ('from json import loads\nNAME = "run.json"\n'
     'def f(d):\n    return loads((d / NAME).read_text())\n'),
    'import json\ndef f(d):\n    return [json.loads(p.read_text()) for p in [d / "a/run.json"]]\n',
])
def test_hand_reads_of_the_manifest_are_found(source):
    assert manifest_reads(source), source


@pytest.mark.parametrize("source", [
    "from rundir import read_manifest\nm = read_manifest(out)\n",
    'import json\njson.loads((out / "metrics.jsonl").read_text())\n',
    'import json\n(run / "run.json").write_text(json.dumps({"format": "vo-run"}))\n',
    ('import json\ndef f(a):\n    """Compare two run.json files."""\n'
     '    return json.loads(a.read_text())\n'),
])
def test_other_json_and_manifest_writes_are_not_reads(source):
    assert not manifest_reads(source), source


@pytest.mark.parametrize("source, hit", [
    ("import sys\nsys.path.insert(0, 'x')\n", True),
    ("import sys as s\ns.path.append('x')\n", True),
    ("from sys import path\npath.insert(0, 'x')\n", True),
    ("import site\nsite.addsitedir('x')\n", True),
    ("import os\nenv = {**os.environ, 'PYTHONPATH': '.'}\n", True),
    ("import os.path\nos.path.join('a', 'b')\n", False),
    ("from bench.common import REPO\n", False),
])
def test_import_path_edits_are_found(source, hit):
    assert bool(import_path_edits(source)) == hit, source


def test_a_missing_or_stale_index_entry_is_found(tmp_path):
    (tmp_path / "bench_a.py").write_text("")
    (tmp_path / "bench_b.py").write_text("")
    (tmp_path / "__init__.py").write_text("")
    (tmp_path / "README.md").write_text("`python3 -m bench.bench_a` and bench/bench_gone.py; "
                                        "`python3 -m bench.NAME`\n")
    assert unindexed_scripts(tmp_path) == (["bench_b"], ["bench_gone"])


def test_the_pages_quoting_a_script_are_found(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("`python3 -m bench.bench_a --x`\n")
    (tmp_path / "docs" / "a.md").write_text("as bench/bench_a.py measures; bench_ab.py\n")
    (tmp_path / "docs" / "b.md").write_text("with `bench_a.py --y` (the same)\n")
    (tmp_path / "docs" / "c.md").write_text("bench_a_b.py, vo/bench_a.py, bench.bench_ab\n")
    (tmp_path / "docs" / "architecture.md").write_text("`bench/bench_a.py`\n")
    assert quoting_pages(tmp_path, "bench_a") == {"README.md", "docs/a.md", "docs/b.md"}
