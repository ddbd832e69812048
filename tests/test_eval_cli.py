"""The vo-eval command line: every subcommand, JSON keys, files written, errors."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.cli import main
from eval.io import read_snippet_dir, write_poses

REPO = Path(__file__).resolve().parents[1]


def drive(n=40, seed=0):
    rng = np.random.default_rng(seed)
    s = np.arange(n, dtype=float)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(np.stack([0 * s, 0.03 * s, 0 * s], 1)).as_matrix()
    out[:, :3, 3] = np.stack([4 * np.sin(s / 9), 0.02 * rng.standard_normal(n), 1.1 * s], 1)
    return out


def noisy(gt, seed=1, scale=0.3):
    rng = np.random.default_rng(seed)
    pert = np.tile(np.eye(4), (gt.shape[0], 1, 1))
    pert[:, :3, 3] = 0.02 * rng.standard_normal((gt.shape[0], 3))
    pred = gt @ pert
    pred[:, :3, 3] *= scale
    return pred


def kitti_layout(root: Path, seqs=("00", "01", "77"), n=40) -> Path:
    for i, s in enumerate(seqs):
        write_poses(root / "poses" / f"{s}.txt", drive(n, seed=i))
        (root / "sequences" / s).mkdir(parents=True, exist_ok=True)
        (root / "sequences" / s / "times.txt").write_text("".join(f"{0.1 * k:e}\n" for k in range(n)))
    return root


def make_run(path: Path, gt_file: Path, pred: np.ndarray, seq="77", **extra) -> Path:
    path.mkdir(parents=True)
    pred = np.linalg.inv(pred[:1]) @ pred
    write_poses(path / "poses.txt", pred)
    write_poses(path / "motions.txt", np.linalg.inv(pred[:-1]) @ pred[1:])
    manifest = {"format": "vo-run", "version": 1, "sequence": seq, "first_frame": 0,
                "frame_count": pred.shape[0], "gt_poses": str(gt_file)}
    manifest.update(extra)
    (path / "run.json").write_text(json.dumps(manifest))
    return path


def run_json(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_ate5_and_traj_json(tmp_path, capsys):
    gt_dir = kitti_layout(tmp_path / "kitti")
    gt_file = gt_dir / "poses" / "77.txt"
    pred = tmp_path / "pred.txt"
    write_poses(pred, noisy(drive(40, seed=2)))
    out = run_json(capsys, ["ate5", "--gt", str(gt_file), "--pred", str(pred), "--json"])
    assert out["ate5_count"] == 36 and out["ate5_length"] == 5 and out["ate5_mean"] > 0
    out3 = run_json(capsys, ["ate5", "--gt", str(gt_file), "--pred", str(pred), "--length", "3", "--json"])
    assert out3["ate5_count"] == 38
    out = run_json(capsys, ["traj", "--gt", str(gt_file), "--pred", str(pred), "--align", "sim3", "--json"])
    for key in ("ate", "rpe_trans", "rpe_rot", "t_err", "r_err", "ate5_mean", "ate5_std", "ate5_count", "align"):
        assert key in out
    assert out["t_err"] is None and out["segment_count"] == 0        # 40 m: no 100 m segment
    assert out["align_scale"] == pytest.approx(1 / 0.3, rel=0.05)
    # Same prediction from a run directory: ground truth from the manifest.
    run = make_run(tmp_path / "runs" / "mine" / "77", gt_file, noisy(drive(40, seed=2)))
    out_run = run_json(capsys, ["traj", "--pred", str(run), "--json"])
    assert out_run["ate"] == pytest.approx(out["ate"], rel=1e-6)


def test_traj_plot_writes_png(tmp_path, capsys):
    gt = tmp_path / "gt.txt"
    write_poses(gt, drive())
    pred = tmp_path / "pred.txt"
    write_poses(pred, noisy(drive()))
    assert main(["traj", "--gt", str(gt), "--pred", str(pred), "--plot", str(tmp_path / "plots")]) == 0
    assert "ATE (m)" in capsys.readouterr().out
    png = list((tmp_path / "plots").glob("*.png"))
    assert len(png) == 1 and png[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png[0].stat().st_size > 5000


def test_snippets_command(tmp_path, capsys):
    gt_dir = kitti_layout(tmp_path / "kitti")
    out = tmp_path / "snip"
    assert main(["snippets", "--gt", str(gt_dir / "poses" / "77.txt"), "--length", "5", "--out", str(out)]) == 0
    starts, xyz, quat = read_snippet_dir(out)
    assert starts.shape == (36,) and xyz.shape == (36, 5, 3)
    first = np.loadtxt(out / "000010.txt")
    np.testing.assert_allclose(first[:, 0], [1.0, 1.1, 1.2, 1.3, 1.4], atol=1e-6)   # times.txt found
    np.testing.assert_allclose(first[0, 1:4], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=2), 1.0, atol=1e-5)
    # Predicted snippets scored with ate5 equal the trajectory's own ate5.
    pred = tmp_path / "pred.txt"
    write_poses(pred, noisy(drive(40, seed=2)))
    assert main(["snippets", "--pred", str(pred), "--length", "5", "--out", str(tmp_path / "ps")]) == 0
    capsys.readouterr()
    a = run_json(capsys, ["ate5", "--gt", str(gt_dir / "poses" / "77.txt"), "--pred", str(tmp_path / "ps"), "--json"])
    b = run_json(capsys, ["ate5", "--gt", str(gt_dir / "poses" / "77.txt"), "--pred", str(pred), "--json"])
    assert a["ate5_count"] == b["ate5_count"] == 36
    assert a["ate5_mean"] == pytest.approx(b["ate5_mean"], abs=2e-6)          # %f rounding


def test_table_all_outputs_and_baselines(tmp_path, capsys):
    gt_dir = kitti_layout(tmp_path / "kitti")
    gt_file = gt_dir / "poses" / "77.txt"
    runs = [make_run(tmp_path / "runs" / "alpha" / "77", gt_file, noisy(drive(40, seed=2), seed=4)),
            make_run(tmp_path / "runs" / "beta", gt_file, noisy(drive(40, seed=2), seed=5), method="Beta net")]
    argv = ["table", *map(str, runs), "--gt-dir", str(gt_dir), "--baselines", "--train-seqs", "00,01",
            "--csv", str(tmp_path / "t.csv"), "--json", str(tmp_path / "t.json"), "--latex", str(tmp_path / "t.tex"),
            "--plot", str(tmp_path / "plots")]
    assert main(argv) == 0
    md = capsys.readouterr().out
    for label in ("| alpha |", "| Beta net |", "| Zero motion |", "| Mean odometry |", "Seq. 77", "±"):
        assert label in md
    with open(tmp_path / "t.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows] == ["alpha", "Beta net", "Zero motion", "Mean odometry"]
    table = json.loads((tmp_path / "t.json").read_text())
    alpha = table["rows"][0]
    assert float(rows[0]["ate5_mean"]) == pytest.approx(alpha["ate5_mean"])
    assert f"{alpha['ate5_mean']:.4f} ± {alpha['ate5_std']:.4f}" in md
    tex = (tmp_path / "t.tex").read_text()
    assert r"\begin{tabular}" in tex and r"$\pm$" in tex and "Beta net" in tex
    assert len(list((tmp_path / "plots").glob("*.png"))) == 2
    zero = table["rows"][2]
    assert zero["ate5_mean"] > alpha["ate5_mean"]


@pytest.mark.parametrize("argv_tail,match", [
    (["ate5", "--pred", "{tmp}/missing.txt", "--gt", "{gt}"], "missing.txt: prediction not found"),
    (["traj", "--pred", "{short}", "--gt", "{gt}"], "39 poses but"),
    (["traj", "--pred", "{line}", "--gt", "{line}", "--align", "sim3"], "collinear"),
    (["ate5", "--pred", "{nan}", "--gt", "{gt}"], "NaN"),
])
def test_errors_exit_2_with_message(tmp_path, capsys, argv_tail, match):
    gt = tmp_path / "gt.txt"
    write_poses(gt, drive())
    write_poses(tmp_path / "short.txt", drive()[:39])
    line = np.tile(np.eye(4), (10, 1, 1))
    line[:, 2, 3] = np.arange(10)
    write_poses(tmp_path / "line.txt", line)
    (tmp_path / "nan.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 nan\n" * 40)
    subst = {"tmp": str(tmp_path), "gt": str(gt), "short": str(tmp_path / "short.txt"),
             "line": str(tmp_path / "line.txt"), "nan": str(tmp_path / "nan.txt")}
    argv = [a.format(**subst) for a in argv_tail]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("vo-eval: error:") and match in err


def _env(tmp_path):
    env = dict(os.environ)
    env["HOME"] = str(tmp_path)                   # evo writes ~/.evo
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_python_m_eval_help_and_no_torch(tmp_path):
    env = _env(tmp_path)
    res = subprocess.run([sys.executable, "-m", "eval", "--help"], capture_output=True, text=True, check=False, env=env,
                         cwd=REPO, timeout=60)
    assert res.returncode == 0 and "ate5" in res.stdout and "objects" in res.stdout
    res = subprocess.run([sys.executable, "-m", "eval", "table", "--help"], capture_output=True, text=True, check=False,
                         env=env, cwd=REPO, timeout=60)
    assert res.returncode == 0 and "--latex" in res.stdout
    code = ("import sys, eval.cli, eval.table, eval.summary, eval.depth, eval.objects, eval.plot, evo.core.metrics;"
            "import matplotlib; matplotlib.use('Agg'); import matplotlib.pyplot;"
            "assert 'torch' not in sys.modules, 'eval imported torch'")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False, env=env, cwd=REPO, timeout=60)
    assert res.returncode == 0, res.stderr


def test_subprocess_traj_json(tmp_path):
    gt = tmp_path / "gt.txt"
    write_poses(gt, drive())
    pred = tmp_path / "pred.txt"
    write_poses(pred, noisy(drive()))
    res = subprocess.run([sys.executable, "-m", "eval", "traj", "--gt", str(gt), "--pred", str(pred), "--json"],
                         capture_output=True, text=True, check=False, env=_env(tmp_path), cwd=REPO, timeout=60)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["frame_count"] == 40


def test_snippets_from_run_use_sequence_times(tmp_path, capsys):
    gt_dir = kitti_layout(tmp_path / "kitti")
    gt_file = gt_dir / "poses" / "77.txt"
    run = make_run(tmp_path / "run", gt_file, drive(40)[5:25], data_root=str(gt_dir), first_frame=5,
                   frame_count=20)
    assert main(["snippets", "--pred", str(run), "--length", "3", "--out", str(tmp_path / "s")]) == 0
    starts, _, _ = read_snippet_dir(tmp_path / "s")
    np.testing.assert_array_equal(starts, np.arange(5, 23))
    np.testing.assert_allclose(np.loadtxt(tmp_path / "s" / "000005.txt")[:, 0], [0.5, 0.6, 0.7], atol=1e-6)
