"""Shared fixtures: where the real data lives, and a temporary HOME for evo."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``../shared/data`` beside the checkout, or ``VO_SHARED_DATA``."""
    env = os.environ.get("VO_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"real data not found at {path} (set VO_SHARED_DATA)")
    return path


@pytest.fixture(scope="session")
def kitti_mini(shared_data) -> Path:
    path = shared_data / "kitti-odometry-mini"
    if not (path / "sequences").is_dir():
        pytest.skip(f"KITTI mini clips not found at {path}")
    return path


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path_factory, monkeypatch):
    # evo writes ~/.evo on import of its CLI and plotting modules; keep that out of $HOME.
    home = tmp_path_factory.getbasetemp() / "home"
    home.mkdir(exist_ok=True)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("MPLBACKEND", "Agg")
