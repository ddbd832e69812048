"""The README's first command: `vo-run demo` with the shipped checkpoint on a fresh data root."""

from __future__ import annotations

import json

import numpy as np

from vo.cli.run import SHIPPED_CHECKPOINT, main


def test_shipped_checkpoint_is_small_and_loads():
    assert SHIPPED_CHECKPOINT.is_file(), "the shipped checkpoint is part of the package"
    assert SHIPPED_CHECKPOINT.stat().st_size <= 30 * 1024 * 1024
    from vo.method.checkpoint import load_model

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


def test_shipped_checkpoint_beats_zero_motion_on_a_real_clip(kitti_mini, tmp_path):
    """The shipped checkpoint itself (named, not whichever model the CPU's default picks: on a
    CPU without AMX that could be the distilled student) and its own ego-motion network
    (``--pose net``, the paper's), on real KITTI 06 (gray, never trained on), 21 frames: its
    5-frame ATE is under 0.08 of the zero-motion baseline's (0.047 measured: 0.053 m against
    1.135 m; the full 51-frame figures, with mean odometry beside them, are
    bench/bench_model.py's)."""
    from eval.summary import evaluate_run
    from eval.table import build_table

    out = tmp_path / "06"
    assert main(["06", "--data-root", str(kitti_mini), "--frames", "0:21", "--out", str(out),
                 "--checkpoint", str(SHIPPED_CHECKPOINT), "--pose", "net", "--no-eval"]) == 0
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["checkpoint"]["path"] == str(SHIPPED_CHECKPOINT.resolve())
    assert manifest["pose"]["backend"] == "net"
    res = evaluate_run(out)
    zero = next(r for r in build_table([out], baselines="zero")["rows"] if r.get("baseline"))
    assert res["ate5_mean"] < 0.08 * zero["ate5_mean"], (res["ate5_mean"], zero["ate5_mean"])
    assert manifest["units"]["scale_chain"] == "ground"


def test_vo_run_demo_in_metres(tmp_path, monkeypatch, capsys):
    """--camera-height 1.65 (the synthetic camera's): run.json says metres, the table adds the
    SE(3)-aligned (metres as written) trajectory metrics, and the written depth is within a
    factor 2 of the true one (the shipped network's depth is near-metric on synthetic streets)."""
    monkeypatch.setenv("VO_DATA_ROOT", str(tmp_path / "data"))
    out = tmp_path / "run"
    assert main(["demo", "--frames", "0:8", "--out", str(out), "--camera-height", "1.65"]) == 0
    printed = capsys.readouterr().out
    assert "Full trajectory (align: sim3)" in printed and "Full trajectory (align: se3)" in printed
    units = json.loads((out / "run.json").read_text())["units"]
    assert units["metric"] is True and units["camera_height"] == 1.65
    from vo.data import open_sequence
    from vo.data.preprocess import Preprocess

    seq = open_sequence("demo", tmp_path / "data")
    gt = Preprocess((416, 128), seq.native_size).depth(seq.read_depth(4))
    pred = np.load(out / "depth" / "000004.npy").astype(np.float64)
    valid = (gt > 0) & (gt < 80)
    assert 0.5 < np.median(gt[valid] / pred[valid]) < 2.0
