"""vo/'s rooms import one way (issue 26): command lines -> inference / training -> the method
-> geometry; data/, common/ and rundir import none of the rooms above them; eval, viz and rundir
never import vo. Every import is read from the source (AST), function-level ones included."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# room -> the rooms (and top-level packages) its modules may import
ALLOWED = {
    "entry": {"cli"},  # vo/run.py, vo/train.py, ...: the `python -m` shims
    "cli": {"cli", "inference", "training", "method", "data", "synth", "common",
            "rundir", "eval", "viz"},
    "inference": {"inference", "method", "data", "common", "rundir"},
    "training": {"training", "method", "data", "common", "rundir"},
    "method": {"method", "data", "common", "rundir"},
    "synth": {"synth", "data", "common", "rundir"},
    "data": {"data", "common", "rundir"},
    "common": {"common"},
    "rundir": {"rundir"},
    "eval": {"eval", "rundir"},
    "viz": {"viz", "eval", "rundir"},
}
PACKAGES = ("vo", "rundir", "eval", "viz")


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(root: Path, path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import of ours in ``path`` (relative ones resolved;
    ``from vo import x`` gives ``vo.x``)."""
    name = _module_name(root, path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.append((node.lineno, mod))
            found += [(node.lineno, f"{mod}.{a.name}") for a in node.names]
    return [(line, m) for line, m in found if m.split(".")[0] in PACKAGES]


def room_of(module: str, vo_rooms: set[str]) -> str | None:
    """The room a module (or a name imported from one) lives in; None for ``vo`` itself."""
    parts = module.split(".")
    if parts[0] != "vo":
        return parts[0]
    if len(parts) == 1:
        return None
    if parts[1] in vo_rooms:
        return parts[1]
    return "entry" if parts[1] not in {"checkpoints"} else None


def layer_violations(root: Path) -> list[str]:
    """Every import under ``root`` (vo/, rundir/, eval/, viz/) that points the wrong way."""
    vo_rooms = {p.name for p in (root / "vo").iterdir() if (p / "__init__.py").exists()}
    bad = []
    for top in PACKAGES:
        for path in sorted((root / top).rglob("*.py")):
            here = room_of(_module_name(root, path), vo_rooms)
            if here is None:  # vo/__init__.py
                here = "common"
            for line, mod in imported_modules(root, path):
                there = room_of(mod, vo_rooms)
                if there is None or there == "entry" and mod.count(".") > 1:
                    continue  # `import vo`, or a name imported from a shim's module
                if there not in ALLOWED[here]:
                    bad.append(f"{path.relative_to(root)}:{line}: {here} imports {mod} ({there})")
    return bad


def geometry_imports(root: Path) -> list[str]:
    path = root / "vo" / "method" / "geometry.py"
    return [m for _, m in imported_modules(root, path)]


def test_vo_has_the_rooms_and_no_flat_modules_but_the_shims():
    rooms = {p.name for p in (REPO / "vo").iterdir() if (p / "__init__.py").exists()}
    assert rooms == {"cli", "inference", "training", "method", "data", "synth", "common"}
    flat = {p.stem for p in (REPO / "vo").glob("*.py")}
    assert flat == {"__init__", "run", "train", "export", "prep", "depth_cli"}
    for stem in flat - {"__init__"}:  # each shim is an import of main, nothing else
        mods = [m for _, m in imported_modules(REPO, REPO / "vo" / f"{stem}.py")]
        assert len(mods) == 2 and mods[1].endswith(".main") and mods[0].startswith("vo.")


def test_imports_point_one_way():
    assert layer_violations(REPO) == []


def test_geometry_imports_nothing_of_ours():
    assert geometry_imports(REPO) == []


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel in ("vo/__init__.py", "rundir/__init__.py", "eval/__init__.py", "viz/__init__.py",
                "vo/method/__init__.py", "vo/inference/__init__.py", "vo/data/__init__.py",
                "vo/common/__init__.py", "vo/cli/__init__.py", "vo/training/__init__.py"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("")
    for rel, text in files.items():
        (tmp_path / rel).write_text(text)
    return tmp_path


def test_the_check_sees_an_import_pointing_the_wrong_way(tmp_path):
    root = _tree(tmp_path, {
        "vo/method/model.py": "def f():\n    from vo.inference.engine import run_sequence\n",
        "vo/inference/engine.py": "from ..training import trainer\nimport vo.method.model\n",
        "vo/data/kitti.py": "from vo.method import geometry\n",
        "vo/cli/run.py": "from vo.inference import engine\nimport eval.summary\n",
        "eval/cli.py": "import vo.cli.run\n",
        "rundir/reader.py": "from eval import summary\n",
    })
    assert sorted(layer_violations(root)) == [
        "eval/cli.py:1: eval imports vo.cli.run (cli)",
        "rundir/reader.py:1: rundir imports eval (eval)",
        "rundir/reader.py:1: rundir imports eval.summary (eval)",
        "vo/data/kitti.py:1: data imports vo.method (method)",
        "vo/data/kitti.py:1: data imports vo.method.geometry (method)",
        "vo/inference/engine.py:1: inference imports vo.training (training)",
        "vo/inference/engine.py:1: inference imports vo.training.trainer (training)",
        "vo/method/model.py:2: method imports vo.inference.engine (inference)",
        "vo/method/model.py:2: method imports vo.inference.engine.run_sequence (inference)",
    ]


def test_the_check_sees_geometry_importing_the_model(tmp_path):
    root = _tree(tmp_path, {"vo/method/geometry.py": "from vo.method import networks\n"})
    assert geometry_imports(root) == ["vo.method", "vo.method.networks"]
