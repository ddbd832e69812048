"""Readers and bad input: pose files, run directories, snippet folders."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.errors import EvalInputError
from eval.io import format_poses, read_poses, read_run, read_snippet_dir, read_times, write_poses
from eval.summary import evaluate_run, load_prediction


def drive(n=30):
    s = np.arange(n, dtype=float)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(np.stack([0 * s, 0.03 * s, 0 * s], 1)).as_matrix()
    out[:, :3, 3] = np.stack([2 * np.sin(s / 7), 0 * s, s], 1)
    return out


def make_run(root, gt, pred, first=0, write_motions=True, write_poses_file=True, **manifest):
    root.mkdir(parents=True, exist_ok=True)
    pred = np.linalg.inv(pred[:1]) @ pred
    gt_file = root.parent / f"gt_{root.name}.txt"
    write_poses(gt_file, gt)
    if write_poses_file:
        write_poses(root / "poses.txt", pred)
    if write_motions:
        write_poses(root / "motions.txt", np.linalg.inv(pred[:-1]) @ pred[1:])
    m = {"format": "vo-run", "version": 1, "sequence": "77", "first_frame": first,
         "frame_count": pred.shape[0], "gt_poses": str(gt_file)}
    m.update(manifest)
    (root / "run.json").write_text(json.dumps(m))
    return root


def test_read_poses_12_and_13_columns(tmp_path):
    poses = drive(5)
    write_poses(tmp_path / "a.txt", poses)
    frames, back = read_poses(tmp_path / "a.txt")
    assert frames is None
    np.testing.assert_allclose(back, poses, atol=1e-8)
    # 13 columns, unsorted: sorted on read, indices returned.
    text = format_poses(poses[[2, 0, 1]], frames=np.array([7, 3, 5]))
    (tmp_path / "b.txt").write_text(text)
    frames, back = read_poses(tmp_path / "b.txt")
    np.testing.assert_array_equal(frames, [3, 5, 7])
    np.testing.assert_allclose(back[0], poses[0], atol=1e-8)


@pytest.mark.parametrize("content,match", [
    ("", "empty"),
    ("1 0 0 0 0 1 0 0 0 0 1\n", "expected 12 numbers"),
    ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0 5\n", "expected 12 numbers like the first"),
    ("1 0 0 0 0 1 0 0 0 0 1 nan\n", "NaN"),
    ("1 0 0 0 0 1 0 0 0 0 1 x\n", "not a number"),
    ("1.05 0 0 0 0 1 0 0 0 0 1 0\n", "not a rigid transform"),
    ("-1 0 0 0 0 1 0 0 0 0 1 0\n", "not a rigid transform"),
    ("2.5 1 0 0 0 0 1 0 0 0 0 1 0\n", "integer frame index"),
    ("3 1 0 0 0 0 1 0 0 0 0 1 0\n3 1 0 0 0 0 1 0 0 0 0 1 0\n", "appears more than once"),
])
def test_read_poses_rejects_bad_input(tmp_path, content, match):
    f = tmp_path / "bad.txt"
    f.write_text(content)
    with pytest.raises(EvalInputError, match=match) as info:
        read_poses(f)
    assert str(f) in str(info.value)


def test_read_poses_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_poses(tmp_path / "nope.txt")


def test_kitti_like_non_orthonormality_is_accepted(tmp_path):
    pose = drive(2)
    pose[1, :3, :3] *= 1 + 2e-7
    write_poses(tmp_path / "k.txt", pose)
    read_poses(tmp_path / "k.txt")
    with pytest.raises(EvalInputError):
        read_poses(tmp_path / "k.txt", rigid_tol=1e-8)


def test_read_run_reads_slices_gt_and_checks(tmp_path):
    gt = drive(30)
    run = make_run(tmp_path / "r", gt, gt[10:25], first=10)
    data = read_run(run)
    assert data.poses.shape == (15, 4, 4) and data.motions.shape == (14, 4, 4)
    np.testing.assert_array_equal(data.frames, np.arange(10, 25))
    np.testing.assert_allclose(data.gt_poses, gt[10:25])
    np.testing.assert_allclose(data.poses[0], np.eye(4), atol=1e-9)
    res = evaluate_run(run, align="se3")
    assert res["ate"] < 1e-6 and res["ate5_count"] == 11 and res["first_frame"] == 10


def test_read_run_from_motions_only(tmp_path):
    gt = drive(12)
    run = make_run(tmp_path / "m", gt, gt, write_poses_file=False)
    data = read_run(run)
    np.testing.assert_allclose(data.poses, np.linalg.inv(gt[:1]) @ gt, atol=1e-7)


def test_read_run_errors(tmp_path):
    gt = drive(12)
    run = make_run(tmp_path / "c", gt, gt, frame_count=13)
    with pytest.raises(EvalInputError, match="frame_count 13"):
        read_run(run)
    run = make_run(tmp_path / "d", gt, gt, first=5)        # frames 5..16, GT has 0..11
    with pytest.raises(EvalInputError, match="no ground truth for frame 12"):
        read_run(run)
    run = make_run(tmp_path / "e", gt, gt)
    write_poses(run / "motions.txt", gt[:5])
    with pytest.raises(EvalInputError, match="5 motions for 12 poses"):
        read_run(run)
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "run.json").write_text("{not json")
    with pytest.raises(EvalInputError, match="not valid JSON"):
        read_run(tmp_path / "f")


def test_prediction_of_different_length_is_rejected(tmp_path):
    gt = drive(20)
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "pred.txt", gt[:19])
    with pytest.raises(EvalInputError, match="19 poses but .* has 20"):
        load_prediction(tmp_path / "pred.txt", gt_path=tmp_path / "gt.txt")


def test_snippet_dir_reader_and_errors(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    (d / "000000.txt").write_text("0 0 0 0 0 0 0 1\n0.1 0 0 1 0 0 0 1\n0.2 0 0 2 0 0 0 1\n")
    (d / "000001.txt").write_text("0.1 0 0 0 0 0 0 1\n0.2 0 0 1 0 0 0 1\n0.3 0 0 2 0 0 0 1\n")
    starts, xyz, _q = read_snippet_dir(d)
    np.testing.assert_array_equal(starts, [0, 1])
    assert xyz.shape == (2, 3, 3) and xyz[0, 2, 2] == 2
    (d / "000002.txt").write_text("0.1 0 0 0 0 0 0 1\n")
    with pytest.raises(EvalInputError, match="1 lines"):
        read_snippet_dir(d)
    (d / "000002.txt").write_text("0.1 0 0 0 0 0 1\n" * 3)
    with pytest.raises(EvalInputError, match="8 columns"):
        read_snippet_dir(d)


def test_read_times(tmp_path):
    f = tmp_path / "times.txt"
    f.write_text("0.0\n1.0e-01\n2.0e-01\n")
    np.testing.assert_allclose(read_times(f), [0, 0.1, 0.2])
    with pytest.raises(EvalInputError, match="need at least 5"):
        read_times(f, expected=5)
