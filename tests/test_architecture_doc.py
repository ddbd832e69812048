"""docs/architecture.md stays complete (issue 26): every module is in its room's table, and
every flag of every command is in that command's "where is flag X handled" section."""

from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOC = (REPO / "docs" / "architecture.md").read_text()
COMMANDS = {"vo-run": "vo.cli.run", "vo-train": "vo.cli.train", "vo-depth": "vo.cli.depth_cli",
            "vo-prep": "vo.cli.prep", "vo-synth": "vo.synth.cli",
            "python -m vo.export": "vo.cli.export", "vo-eval": "eval.cli", "vo-viz": "viz.cli",
            "vo-distill": "vo.cli.distill"}
ROOMS = ("vo", "rundir", "eval", "viz")


def test_every_installed_command_is_checked():
    """Each ``[project.scripts]`` entry has its flags checked below (vo-distill was left out)."""
    import tomllib

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert sorted(set(scripts) - set(COMMANDS)) == []


def table_paths() -> set[str]:
    """The module table as repository paths: each row's room (a blank room is the row
    above's) joined to each module it names, ``vo/cli`` + ``run.py`` -> ``vo/cli/run.py``."""
    table = DOC[DOC.index("## Every module"):DOC.index("## Where a new piece goes")]
    paths, room = set(), None
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or not cells[1].startswith("`"):
            continue
        if cells[0]:
            room = cells[0].strip("`").rstrip("/")
        for name in re.findall(r"`([^`]+)`", cells[1]):
            paths.add(f"{room}/{name}")
    return paths


def _section(command: str) -> str:
    """The text under ``### COMMAND`` up to the next heading."""
    m = re.search(rf"^### {re.escape(command)}\b.*?$(.*?)(?=^#)", DOC, re.MULTILINE | re.DOTALL)
    assert m, f"docs/architecture.md has no '### {command}' section"
    return m.group(1)


def _flags(parser: argparse.ArgumentParser) -> set[str]:
    out = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out.add(name)
                out |= _flags(sub)
        elif action.option_strings:
            out.add(action.option_strings[0])
    return out


@pytest.mark.parametrize("command", COMMANDS)
def test_every_flag_says_where_it_is_handled(command):
    text = _section(command)
    words = set(re.findall(r"(?<![\w-])-{1,2}[\w-]+|\b[a-z][\w-]*\b", text))
    missing = sorted(f for f in _flags(importlib.import_module(COMMANDS[command]).build_parser())
                     if f not in words and f != "-h")
    assert missing == []


def test_every_module_is_in_the_table():
    """By path: a module is listed in its own room's rows (a ``cli.py`` in vo/cli's rows does
    not stand for eval/cli.py), and every listed module exists."""
    listed = table_paths()
    missing = []
    for top in ROOMS:
        for path in sorted((REPO / top).rglob("*.py")):
            if path.name in ("__init__.py", "__main__.py"):
                continue
            if str(path.relative_to(REPO)) not in listed:
                missing.append(str(path.relative_to(REPO)))
    assert missing == []
    stale = sorted(p for p in listed if p.split("/")[0] in ROOMS and "*" not in p
                   and not (REPO / p).exists())
    assert stale == []


def test_the_table_reads_modules_by_path():
    paths = table_paths()
    assert {"vo/cli/run.py", "eval/cli.py", "viz/cli.py", "vo/inference/engine.py",
            "rundir/atomic.py", "vo/run.py"} <= paths
    assert "vo/cli/geometry.py" not in paths and "viz/run.py" not in paths
