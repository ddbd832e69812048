"""Every flag of every command has a help line; vo-viz --help imports neither open3d nor
rerun, and a missing libusb is one line saying what to install (issue 13)."""

from __future__ import annotations

import argparse
import builtins
import importlib
import subprocess
import sys

import pytest

PARSERS = ["vo.cli.run", "vo.cli.train", "vo.synth.cli", "vo.cli.prep", "vo.cli.depth_cli",
           "vo.cli.export", "vo.cli.distill",
           "eval.cli", "viz.cli"]


def _without_help(parser: argparse.ArgumentParser, prefix: str = "") -> list[str]:
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                missing += _without_help(sub, f"{prefix}{name} ")
        elif not isinstance(action, argparse._HelpAction) and not action.help:
            missing.append(prefix + (action.option_strings[0] if action.option_strings
                                     else action.dest))
    return missing


@pytest.mark.parametrize("module", PARSERS)
def test_every_flag_has_a_help_line(module):
    parser = importlib.import_module(module).build_parser()
    assert _without_help(parser) == []


def test_vo_viz_help_imports_no_heavy_library():
    code = ("import sys\nfrom viz.cli import main\ntry:\n    main(['--help'])\n"
            "except SystemExit:\n    pass\n"
            "print('HEAVY', [m for m in ('open3d', 'rerun', 'torch') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "HEAVY []" in out.stdout and "usage: vo-viz" in out.stdout


def test_missing_libusb_is_one_line(monkeypatch, capsys, tmp_path):
    from viz import cli

    real_import = builtins.__import__

    def no_libusb(name, globals=None, locals=None, fromlist=(), level=0):
        if name == "recording" and level == 1 or name in ("open3d", "viz.recording"):
            raise OSError("libusb-1.0.so.0: cannot open shared object file: No such file")
        return real_import(name, globals, locals, fromlist, level)

    monkeypatch.setattr(builtins, "__import__", no_libusb)
    monkeypatch.delitem(sys.modules, "viz.recording", raising=False)
    assert cli.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "libusb-1.0-0" in err[0] and "apt-get install" in err[0]


def test_viz_defaults_agree_with_the_recorder():
    pytest.importorskip("rerun", reason="rerun-sdk not installed")
    from viz import defaults, recording

    for name in ("DEFAULT_EVERY", "DEFAULT_VOXEL", "DEFAULT_MAX_DEPTH", "DEFAULT_JPEG_QUALITY",
                 "DEFAULT_ALIGN"):
        assert getattr(defaults, name) == getattr(recording, name), name
