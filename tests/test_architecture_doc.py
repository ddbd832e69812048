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
            "python -m vo.export": "vo.cli.export", "vo-eval": "eval.cli", "vo-viz": "viz.cli"}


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
    table = DOC[DOC.index("## Every module"):DOC.index("## Where a new piece goes")]
    missing = []
    for top in ("vo", "rundir", "eval", "viz"):
        for path in sorted((REPO / top).rglob("*.py")):
            if path.name in ("__init__.py", "__main__.py"):
                continue
            if f"`{path.name}`" not in table:
                missing.append(str(path.relative_to(REPO)))
    assert missing == []
