"""Conformance with the reference tools on real KITTI data (skips without ../shared/data).

* kitti-odom-eval (Huangying-Zhan/kitti-odom-eval, commit 7ef137a): the numbers
  below are what its ``KittiEvalOdom.eval`` logic prints for its own example
  predictions (``result/example_{0,1}``), obtained by running that logic
  outside this repository; our ``--align`` names map 6dof -> se3, 7dof -> sim3,
  scale_7dof -> sim3-scale, no option -> none.
* SfMLearner's snippet generator: ``reference/snippets-3frame-gt``.
* Zhou et al. 2017 Table 3 "Mean Odometry" on sequence 09: 0.032 ± 0.026.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from eval.ate5 import ate_constant_snippet, ate_snippets, mean_snippet, write_snippets
from eval.io import read_poses, read_snippet_dir, read_times
from eval.summary import evaluate_run
from eval.trajectory import evaluate_trajectory

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("VO_SHARED_DATA", REPO.parent / "shared" / "data"))
GT = DATA / "kitti-odometry-gt"
EXAMPLES = DATA / "reference" / "kitti-odom-eval-examples"
SNIPPETS = DATA / "reference" / "snippets-3frame-gt"

pytestmark = pytest.mark.skipif(
    not (GT / "poses" / "09.txt").is_file() or not EXAMPLES.is_dir(),
    reason=f"real KITTI data not found under {DATA} (set VO_SHARED_DATA)",
)

# (example, sequence, align): (t_err %, r_err deg/100m, ATE m, RPE m, RPE deg, segment count)
KITTI_ODOM_EVAL = {
    ("example_0", "09", "none"): (72.10918, 0.2490562, 349.6404, 1.022311, 0.06338861, 950),
    ("example_0", "09", "scale"): (2.866391, 0.2490562, 10.63855, 0.3409092, 0.06338861, 950),
    ("example_0", "09", "sim3-scale"): (2.884113, 0.2490562, 10.72258, 0.3434131, 0.06338861, 950),
    ("example_0", "09", "se3"): (72.10918, 0.2490562, 215.4353, 1.022311, 0.06338861, 950),
    ("example_0", "09", "sim3"): (2.884113, 0.2490562, 8.386619, 0.3434131, 0.06338861, 950),
    ("example_0", "10", "none"): (82.06997, 0.30459, 425.3822, 0.7328703, 0.06626406, 456),
    ("example_0", "10", "scale"): (3.902146, 0.30459, 12.93453, 0.04553299, 0.06626406, 456),
    ("example_0", "10", "sim3-scale"): (3.29784, 0.30459, 18.21519, 0.04735256, 0.06626406, 456),
    ("example_0", "10", "se3"): (82.06997, 0.30459, 201.5792, 0.7328703, 0.06626406, 456),
    ("example_0", "10", "sim3"): (3.29784, 0.30459, 6.630158, 0.04735256, 0.06626406, 456),
    ("example_1", "09", "none"): (2.606843, 0.2877072, 17.91905, 0.05570204, 0.03698807, 958),
    ("example_1", "09", "scale"): (2.666442, 0.2877072, 17.88323, 0.05653096, 0.03698807, 958),
    ("example_1", "09", "sim3-scale"): (2.527535, 0.2877072, 18.34625, 0.05423469, 0.03698807, 958),
    ("example_1", "09", "se3"): (2.606843, 0.2877072, 10.88028, 0.05570204, 0.03698807, 958),
    ("example_1", "09", "sim3"): (2.527535, 0.2877072, 10.7295, 0.05423469, 0.03698807, 958),
    ("example_1", "10", "none"): (2.293174, 0.3693347, 9.035133, 0.04655481, 0.04259575, 464),
    ("example_1", "10", "scale"): (2.283898, 0.3693347, 9.032281, 0.04654784, 0.04259575, 464),
    ("example_1", "10", "sim3-scale"): (2.221192, 0.3693347, 9.55738, 0.04669907, 0.04259575, 464),
    ("example_1", "10", "se3"): (2.293174, 0.3693347, 3.720668, 0.04655481, 0.04259575, 464),
    ("example_1", "10", "sim3"): (2.221192, 0.3693347, 3.356235, 0.04669907, 0.04259575, 464),
}

_cache: dict = {}


def _poses(path: Path):
    if path not in _cache:
        _cache[path] = read_poses(path)
    return _cache[path]


@pytest.mark.parametrize("key", sorted(KITTI_ODOM_EVAL), ids=lambda k: "-".join(k))
def test_kitti_odom_eval_examples(key):
    example, seq, align = key
    gf, gp = _poses(GT / "poses" / f"{seq}.txt")
    pf, pp = _poses(EXAMPLES / example / f"{seq}.txt")
    res = evaluate_trajectory(gf, gp, pf, pp, align)
    t_err, r_err, ate, rpe_t, rpe_r, count = KITTI_ODOM_EVAL[key]
    assert res["segment_count"] == count
    # 4 significant digits required; the tables hold 7.
    for ours, ref in ((res["t_err"], t_err), (res["r_err"], r_err), (res["ate"], ate),
                      (res["rpe_trans"], rpe_t), (res["rpe_rot"], rpe_r)):
        assert ours == pytest.approx(ref, rel=2e-6)


def test_example_quirks_index_column_and_missing_frames():
    frames, poses = read_poses(EXAMPLES / "example_0" / "09.txt")
    assert frames[0] == 2 and frames[-1] == 1590 and poses.shape == (1589, 4, 4)
    frames, poses = read_poses(EXAMPLES / "example_0" / "10.txt")
    assert frames[0] == 4 and frames[-1] == 1200
    frames, poses = read_poses(EXAMPLES / "example_1" / "09.txt")
    assert frames is None and poses.shape == (1591, 4, 4)


def test_snippets_3frame_match_reference(tmp_path):
    for seq, count in (("09", 1589), ("10", 1199)):
        _, gp = _poses(GT / "poses" / f"{seq}.txt")
        times = read_times(GT / "sequences" / seq / "times.txt")
        written = write_snippets(gp, times, 3, tmp_path / seq)
        assert len(written) == count
        ours = read_snippet_dir(tmp_path / seq)
        ref = read_snippet_dir(SNIPPETS / seq)
        np.testing.assert_array_equal(ours[0], ref[0])
        assert np.abs(ours[1] - ref[1]).max() < 5e-4          # 0.5 mm
        assert np.abs(ours[2] - ref[2]).max() < 1e-5          # quaternion
        ref_times = np.loadtxt(SNIPPETS / seq / "000100.txt")[:, 0]
        our_times = np.loadtxt(tmp_path / seq / "000100.txt")[:, 0]
        np.testing.assert_allclose(our_times, ref_times, atol=1e-6)


def test_ate5_snippet_counts_and_perfect_prediction():
    for seq, count in (("09", 1587), ("10", 1197)):
        _, gp = _poses(GT / "poses" / f"{seq}.txt")
        res = ate_snippets(gp, gp, length=5)
        assert res["count"] == count
        assert res["mean"] < 1e-9
        assert res["starts"][0] == 0 and res["starts"][-1] == gp.shape[0] - 5


def test_ate5_from_reference_snippet_folder_equals_ate_of_gt():
    # The GT snippets scored as a prediction: error = the generator's re-orthonormalisation only.
    from eval.summary import ate5_of, load_prediction

    pred = load_prediction(SNIPPETS / "09", gt_path=GT / "poses" / "09.txt")
    res = ate5_of(pred, length=3)
    assert res["count"] == 1589
    assert res["mean"] < 1e-4


def test_mean_odometry_baseline_reproduces_published_seq09():
    train = [_poses(GT / "poses" / f"{i:02d}.txt")[1] for i in range(9)]
    xyz = mean_snippet(train, 5)
    _, gp = _poses(GT / "poses" / "09.txt")
    res = ate_constant_snippet(gp, xyz)
    assert round(res["mean"], 3) == 0.032 and round(res["std"], 3) == 0.026
    # Sequence 10 gives 0.024 ± 0.023 against the published 0.028 ± 0.023 (docs/eval.md).
    _, gp10 = _poses(GT / "poses" / "10.txt")
    res10 = ate_constant_snippet(gp10, xyz)
    assert round(res10["mean"], 3) == 0.024 and round(res10["std"], 3) == 0.023


def test_evaluate_run_on_example_pose_file_finds_gt_by_sequence(monkeypatch):
    monkeypatch.setenv("VO_KITTI_GT", str(GT))
    res = evaluate_run(EXAMPLES / "example_1" / "10.txt", align="sim3")
    t_err, _r_err, ate, *_ = KITTI_ODOM_EVAL[("example_1", "10", "sim3")]
    assert res["ate"] == pytest.approx(ate, rel=1e-5)
    assert res["t_err"] == pytest.approx(t_err, rel=1e-5)
    assert res["ate5_count"] == 1197 and res["sequence"] == "10"


def test_example_0_ate5_skips_windows_over_missing_frames():
    _gf, gp = _poses(GT / "poses" / "09.txt")
    pf, pp = _poses(EXAMPLES / "example_0" / "09.txt")
    res = ate_snippets(gp[pf], pp, length=5, frames=pf)
    assert res["count"] == 1589 - 4 and res["starts"][0] == 2


def test_cli_table_on_examples_with_baselines(capsys):
    from eval.cli import main

    files = [str(EXAMPLES / ex / f"{s}.txt") for ex in ("example_0", "example_1") for s in ("09", "10")]
    assert main(["table", *files, "--gt-dir", str(GT), "--baselines", "--align", "7dof"]) == 0
    md = capsys.readouterr().out
    # regression snapshot, not a reference: this toolkit's own 5-frame ATE of example_1 (no
    # reference tool computed it; the snippet code is checked against SfMLearner's above)
    assert "| example_1 | 0.0142 ± 0.0077 | 0.0120 ± 0.0086 |" in md
    # sequence 09 rounds to Zhou et al. 2017 Table 3's 0.032 ± 0.026 (10: snapshot)
    assert "| Mean odometry | 0.0324 ± 0.0258 | 0.0238 ± 0.0233 |" in md
    # kitti-odom-eval's figures (KITTI_ODOM_EVAL, example_1 / 10 / sim3), rounded
    assert "| example_1 | 10 | 3.356 | 0.0467 | 0.0426 | 2.221 | 0.369 |" in md
