"""evo-native files (issue 13): TUM and EuRoC trajectories read through evo wherever a pose
file is accepted, poses_tum.txt in every run directory, and vo-eval traj --save-results read
back by evo's own command-line tools."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.cli import main as eval_main
from eval.io import read_poses, write_poses


def _trajectory(n: int = 30):
    t = np.arange(n) * 0.1
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(np.stack([0 * t, 0.2 * t, 0.05 * t], 1)).as_matrix()
    poses[:, :3, 3] = np.stack([np.sin(t), 0.1 * t, 2.0 * t], 1)
    return t, poses


def _tum_rows(t, poses):
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    return np.column_stack([t, poses[:, :3, 3], q])


def _evo(tool: str, *args, home: Path) -> subprocess.CompletedProcess:
    exe = shutil.which(tool) or str(Path(sys.executable).with_name(tool))
    if not Path(exe).exists():
        pytest.skip(f"evo's {tool} command is not installed")
    env = {**os.environ, "HOME": str(home), "MPLBACKEND": "Agg"}
    return subprocess.run([exe, *args], check=False, capture_output=True, text=True, env=env,
                          timeout=120)


def test_tum_and_euroc_read_like_kitti(tmp_path):
    t, poses = _trajectory()
    np.savetxt(tmp_path / "traj.tum", _tum_rows(t, poses), fmt="%.9f")
    rows = _tum_rows(t, poses)
    euroc = np.column_stack([(t * 1e9).astype(np.int64), rows[:, 1:4], np.roll(rows[:, 4:], 1, 1)])
    np.savetxt(tmp_path / "data.csv", euroc, fmt="%.9f", delimiter=",",
               header="timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z")
    for name in ("traj.tum", "data.csv"):
        frames, read = read_poses(tmp_path / name)
        assert frames is None
        np.testing.assert_allclose(read, poses, atol=1e-7)
    (tmp_path / "bad.tum").write_text("0 1 2 3 4 5 6 x\n")
    assert eval_main(["traj", "--gt", str(tmp_path / "traj.tum"),
                      "--pred", str(tmp_path / "bad.tum")]) == 2


def test_timestamped_prediction_is_matched_by_time(tmp_path, capsys):
    """A TUM prediction at 5 Hz against 10 Hz ground truth (TUM, or KITTI with times.txt)."""
    t, gt = _trajectory()
    np.savetxt(tmp_path / "gt.tum", _tum_rows(t, gt), fmt="%.9f")
    write_poses(tmp_path / "gt_kitti.txt", gt)
    np.savetxt(tmp_path / "times.txt", t)
    pred = gt[::2].copy()
    pred[:, :3, 3] *= 0.5  # monocular: up to scale
    np.savetxt(tmp_path / "pred.tum", _tum_rows(t[::2] + 0.002, pred), fmt="%.9f")
    for ref in ("gt.tum", "gt_kitti.txt"):
        assert eval_main(["traj", "--gt", str(tmp_path / ref), "--pred", str(tmp_path / "pred.tum"),
                          "--json"]) == 0
        res = json.loads(capsys.readouterr().out)
        assert res["frame_count"] == 15 and res["ate"] < 1e-6
        assert res["align_scale"] == pytest.approx(2.0)


def test_run_directory_tum_and_evo_results_read_by_evo(tmp_path, capsys):
    from rundir import RunWriter

    t, gt = _trajectory(20)
    write_poses(tmp_path / "gt.txt", gt)
    writer = RunWriter(tmp_path / "run")
    writer.write_times(t + 100.0)
    writer.add_first_pose()
    for k in range(len(gt) - 1):
        writer.add_motion(np.linalg.inv(gt[k]) @ gt[k + 1])
    run = writer.finish({"sequence": "x", "first_frame": 0, "frame_count": len(gt),
                         "gt_poses": str(tmp_path / "gt.txt")})
    tum = np.loadtxt(run / "poses_tum.txt")
    np.testing.assert_allclose(tum[:, 0], t + 100.0, atol=1e-6)
    home = tmp_path / "home"
    home.mkdir()
    # evo reads our TUM file itself
    out = _evo("evo_traj", "tum", str(run / "poses_tum.txt"), home=home)
    assert out.returncode == 0, out.stderr
    assert "20 poses" in out.stdout
    # and evo_res compares our result files with each other's
    noisy = gt.copy()
    noisy[:, :3, 3] += np.random.default_rng(0).normal(0, 0.05, (len(gt), 3))
    write_poses(tmp_path / "other_method.txt", noisy)
    zips, results = [], []
    for name, pred in (("ours.zip", run), ("theirs.zip", tmp_path / "other_method.txt")):
        zips.append(tmp_path / name)
        assert eval_main(["traj", "--gt", str(tmp_path / "gt.txt"), "--pred", str(pred),
                          "--save-results", str(zips[-1]), "--json"]) == 0
        results.append(json.loads(capsys.readouterr().out))
        assert results[-1]["save_results"] == str(zips[-1])
    from evo.tools import file_interface

    loaded = file_interface.load_res_file(str(zips[0]), load_trajectories=True)
    assert loaded.stats["rmse"] == pytest.approx(results[0]["ate"], abs=1e-9)
    np.testing.assert_allclose(loaded.np_arrays["timestamps"], t + 100.0, atol=1e-6)
    table_csv = tmp_path / "table.csv"
    out = _evo("evo_res", *map(str, zips), "--use_filenames", "--save_table", str(table_csv),
               home=home)
    assert out.returncode == 0, out.stdout + out.stderr
    import csv

    with open(table_csv) as fh:
        rows = {Path(r[""]).name: r for r in csv.DictReader(fh)}
    assert set(rows) == {"ours.zip", "theirs.zip"}
    for name, res in zip(("ours.zip", "theirs.zip"), results):
        assert float(rows[name]["rmse"]) == pytest.approx(res["ate"], abs=1e-9)
    assert eval_main(["traj", "--gt", str(tmp_path / "gt.txt"), "--pred", str(run),
                      "--save-results", str(tmp_path / "r.txt")]) == 2
