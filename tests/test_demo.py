"""The README's first command: `vo-run demo` with the shipped checkpoint on a fresh data root."""

from __future__ import annotations

import json

import numpy as np

from vo.run import SHIPPED_CHECKPOINT, main


def test_shipped_checkpoint_is_small_and_loads():
    assert SHIPPED_CHECKPOINT.is_file(), "the shipped checkpoint is part of the package"
    assert SHIPPED_CHECKPOINT.stat().st_size <= 30 * 1024 * 1024
    from vo.checkpoint import load_model

    model, cfg, _info = load_model(SHIPPED_CHECKPOINT)
    assert cfg["model"]["mode"] == "motion" and not model.training


def test_vo_run_demo_on_a_fresh_root(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VO_DATA_ROOT", str(tmp_path / "data"))
    out = tmp_path / "run"
    assert main(["demo", "--frames", "0:12", "--out", str(out), "--mode", "motion"]) == 0
    printed = capsys.readouterr().out
    assert "5-frame ATE" in printed and "Zero motion" in printed
    assert (tmp_path / "data" / "sequences" / "demo" / "image_2").is_dir()
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["frame_count"] == 12 and manifest["has_objects"]
    poses = np.loadtxt(out / "poses.txt")
    assert poses.shape == (12, 12) and np.isfinite(poses).all()
    assert len(list((out / "depth").glob("*.npy"))) == 12
