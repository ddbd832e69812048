"""The run directory's format name and version, and its manifest ``run.json``.

A change that old readers would misread bumps :data:`RUN_FORMAT_VERSION`
(docs/run-directory.md); readers refuse a version they do not know.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from rundir.errors import RunDirError, RunDirNotFoundError

RUN_FORMAT = "vo-run"
RUN_FORMAT_VERSION = 1


def is_run_dir(path: str | os.PathLike) -> bool:
    """True when ``path/run.json`` says it is a run directory this toolkit wrote."""
    try:
        manifest = json.loads((Path(path) / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(manifest, dict) and manifest.get("format") == RUN_FORMAT


def read_manifest(run_dir: str | os.PathLike) -> dict:
    """Parse and check ``run.json``: a JSON object with ``"format": "vo-run"`` and a version
    this reader knows. Raises RunDirNotFoundError / RunDirError naming the file."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirNotFoundError(f"{run_dir}: run directory not found")
    path = run_dir / "run.json"
    if not path.is_file():
        raise RunDirNotFoundError(f"{path}: missing (the run manifest written by vo-run); "
                                  f"{run_dir} is not a run directory")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise RunDirError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:  # arrays or objects nested thousands deep
        raise RunDirError(f"{path}: not a run manifest (JSON nested too deeply)") from None
    if not isinstance(manifest, dict) or manifest.get("format") != RUN_FORMAT:
        raise RunDirError(f"{path}: expected a JSON object with \"format\": \"{RUN_FORMAT}\"")
    if manifest.get("version") != RUN_FORMAT_VERSION:
        raise RunDirError(f"{path}: run-directory version {manifest.get('version')!r}, this "
                          f"toolkit reads version {RUN_FORMAT_VERSION}")
    return manifest


def natural_key(path: str | os.PathLike) -> tuple:
    """Sort key of a frame file's name with its numbers by value: ``img2`` before ``img10``
    (plain sorting read ``img0, img1, img10, img11, img2``). Used wherever a folder of
    frames is listed."""
    import re

    name = os.path.basename(os.fspath(path))
    return tuple((0, int(part), part) if part.isdigit() else (1, 0, part.lower() + part)
                 for part in re.split(r"(\d+)", name) if part != "")


def describe_pose(pose, quote: str = "") -> str:
    """Which pose back-end made a run, from run.json's ``pose`` section, in words (what vo-run
    prints after a run and the recording's summary shows); ``quote`` wraps the flag (Markdown's
    backtick)."""
    if not isinstance(pose, dict) or pose.get("backend", "net") == "net":
        return f"the ego-motion network ({quote}--pose net{quote}, the paper's mode)"
    window = pose.get("window")
    how = (f"bundle-adjusted over {window.get('config', {}).get('size', '?')} keyframes"
           if isinstance(window, dict) else "pair by pair")
    sources = pose.get("sources") if isinstance(pose.get("sources"), dict) else {}
    counts = ", ".join(f"{k} {v}" for k, v in sorted(sources.items()))
    return f"geometric on the network's depth, {how}" + (f" ({counts})" if counts else "")
