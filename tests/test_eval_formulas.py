"""Every trajectory formula of eval/ on hand-computed cases, and evo cross-checks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.align import align_trajectory, fit_alignment, rebase
from eval.ate5 import (
    ate_constant_snippet,
    ate_snippets,
    snippet_errors,
    snippet_positions_from_motions,
    snippet_positions_from_poses,
    snippet_starts,
)
from eval.errors import DegenerateAlignmentError, EvalInputError
from eval.geometry import chain, matrix_to_quaternion_xyzw, motions_from_poses, rotation_angle
from eval.kitti_odom import (
    ate_rmse,
    path_distances,
    rpe_consecutive,
    segment_errors,
    summarise_segments,
)
from eval.trajectory import evaluate_trajectory


def poses_from_xyz(xyz, rotvecs=None):
    xyz = np.asarray(xyz, dtype=float)
    out = np.tile(np.eye(4), (xyz.shape[0], 1, 1))
    out[:, :3, 3] = xyz
    if rotvecs is not None:
        out[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    return out


def wiggly(n=60, seed=0):
    """A planar-ish curved drive with small rotations (not collinear)."""
    rng = np.random.default_rng(seed)
    s = np.arange(n, dtype=float)
    xyz = np.stack([3.0 * np.sin(s / 9.0), 0.05 * rng.standard_normal(n), s], axis=1)
    rot = np.stack([np.zeros(n), 0.02 * s, np.zeros(n)], axis=1)
    return poses_from_xyz(xyz, rot)


# --------------------------------------------------------------------------- snippet ATE

def test_snippet_error_hand_computed():
    gt = np.array([[[0, 0, 0], [1, 0, 0], [2, 0, 0]]], dtype=float)
    exact = np.array([[[0, 0, 0], [0.5, 0, 0], [1, 0, 0]]], dtype=float)      # s = 2 fits exactly
    off = np.array([[[0, 0, 0], [1, 1, 0], [2, 0, 0]]], dtype=float)          # s = 5/6
    assert snippet_errors(gt, exact)[0] == pytest.approx(0.0, abs=1e-15)
    # residuals (-1/6, 5/6, 0), (-1/3, 0, 0): sum of squares 5/6; sqrt(5/6) / 3
    assert snippet_errors(gt, off)[0] == pytest.approx(np.sqrt(5 / 6) / 3, rel=1e-12)
    # The first positions are made to coincide before the scale fit.
    assert snippet_errors(gt, off + 7.0)[0] == pytest.approx(np.sqrt(5 / 6) / 3, rel=1e-12)


def test_zero_motion_snippet_error():
    gt = np.array([[[0, 0, 0], [1, 0, 0], [2, 0, 0]]], dtype=float)
    assert snippet_errors(gt, np.zeros_like(gt))[0] == pytest.approx(np.sqrt(5) / 3)


def test_ate_snippets_mean_and_population_std():
    gt = poses_from_xyz([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    pred = poses_from_xyz([[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 0]])
    res = ate_snippets(gt, pred, length=3)
    assert res["count"] == 2
    # snippet 0: gt (0,1,2)x, pred (0,0),(1,0),(2,1): s = 5/6 -> sqrt(5/6)/3 ; snippet 1: pred
    # (0,0),(1,1),(2,1) relative: s = 5/7, residuals (-2/7,5/7),(-4/7,5/7): sum 70/49
    e0, e1 = np.sqrt(5 / 6) / 3, np.sqrt(70 / 49) / 3
    assert res["errors"] == pytest.approx([e0, e1], rel=1e-12)
    assert res["mean"] == pytest.approx((e0 + e1) / 2)
    assert res["std"] == pytest.approx(abs(e0 - e1) / 2)       # population std (np.std)


def test_snippet_starts_every_frame_and_gaps():
    assert snippet_starts(None, 1591, 5).shape[0] == 1587
    assert snippet_starts(None, 1591, 5)[-1] == 1586
    frames = np.array([0, 1, 2, 3, 5, 6, 7, 8, 9])
    np.testing.assert_array_equal(snippet_starts(frames, frames.size, 3), [0, 1, 4, 5, 6])
    with pytest.raises(EvalInputError):
        snippet_starts(None, 10, 1)


def test_snippet_positions_in_first_camera_frame_and_from_motions():
    poses = wiggly(20)
    starts = snippet_starts(None, 20, 5)
    a = snippet_positions_from_poses(poses, starts, 5)
    b = snippet_positions_from_motions(motions_from_poses(poses), starts, 5)
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(a[:, 0], 0.0, atol=1e-12)
    # Invariant to the world frame: re-expressing every pose by one rigid transform changes nothing.
    world = poses_from_xyz([[5, -2, 3]], [[0.3, -1.0, 0.2]])[0]
    np.testing.assert_allclose(snippet_positions_from_poses(world @ poses, starts, 5), a, atol=1e-9)
    # Hand case: camera turned +90 deg about y looks along world +x (R e_z = e_x), so moving
    # along world x is moving forward (+z) in its own frame.
    turned = poses_from_xyz([[0, 0, 0], [1, 0, 0]], [[0, np.pi / 2, 0]] * 2)
    np.testing.assert_allclose(snippet_positions_from_poses(turned, np.array([0]), 2)[0, 1], [0, 0, 1],
                               atol=1e-12)


def test_ate_snippets_scale_invariant_and_uses_motions():
    gt = wiggly(30)
    pred = gt.copy()
    pred[:, :3, 3] *= 0.01                      # monocular scale is free per snippet
    assert ate_snippets(gt, pred, 5)["mean"] < 1e-12
    res = ate_snippets(gt, None, 5, pred_motions=motions_from_poses(pred))
    assert res["mean"] < 1e-12 and res["count"] == 26


def test_constant_snippet_baseline_equals_zero_motion_prediction():
    gt = wiggly(12)
    ident = np.tile(np.eye(4), (12, 1, 1))
    a = ate_constant_snippet(gt, np.zeros((5, 3)))
    b = ate_snippets(gt, ident, 5)
    assert a["mean"] == pytest.approx(b["mean"]) and a["count"] == b["count"] == 8


# --------------------------------------------------------------------------- alignment

def test_rebase():
    poses = wiggly(5)
    r = rebase(poses)
    np.testing.assert_allclose(r[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(r[3], np.linalg.inv(poses[0]) @ poses[3], atol=1e-12)


def test_scale_alignment_hand_computed():
    gt = poses_from_xyz([[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    pred = poses_from_xyz([[0, 0, 0], [1, 1, 0], [2, 0, 0]])
    _, _, s = fit_alignment(gt, pred, "scale")
    assert s == pytest.approx(5 / 6)
    np.testing.assert_allclose(align_trajectory(gt, pred, "scale")[1, :3, 3], [5 / 6, 5 / 6, 0])


@pytest.mark.parametrize("method,scale", [("se3", 1.0), ("sim3", 0.37)])
def test_umeyama_recovers_known_transform(method, scale):
    gt = poses_from_xyz(wiggly(40)[:, :3, 3])               # identity rotations
    rot = Rotation.from_rotvec([0.2, -0.5, 0.1]).as_matrix()
    pred = gt.copy()
    pred[:, :3, 3] = scale * gt[:, :3, 3] @ rot.T + np.array([1.0, 2.0, 3.0])
    pred = rebase(pred)
    aligned = align_trajectory(gt, pred, method)
    np.testing.assert_allclose(aligned[:, :3, 3], gt[:, :3, 3], atol=1e-9)
    r, _t, s = fit_alignment(gt, pred, method)
    np.testing.assert_allclose(r, rot.T, atol=1e-9)
    assert s == pytest.approx(1.0 / scale)
    # The rigid part is applied to the rotations too (kitti-odom-eval: A @ P).
    np.testing.assert_allclose(aligned[:, :3, :3], np.broadcast_to(rot.T, (40, 3, 3)), atol=1e-9)


def test_align_trajectory_returns_prediction_in_gt_world():
    gt = wiggly(30)
    world = poses_from_xyz([[50, 1, -20]], [[0.1, 2.0, -0.3]])[0]
    pred = world @ gt
    pred[:, :3, 3] *= 3.0                       # other world, other scale
    for method in ("scale", "sim3"):
        np.testing.assert_allclose(align_trajectory(gt, pred, method), gt, atol=1e-8)
    # none: the prediction is only moved to start at gt[0]
    same = align_trajectory(gt, world @ gt, "none")
    np.testing.assert_allclose(same, gt, atol=1e-8)


def test_sim3_scale_applies_only_the_scale():
    gt = wiggly(30)
    pred = gt.copy()
    pred[:, :3, 3] *= 2.0
    _, _, s_full = fit_alignment(gt, pred, "sim3")
    r, t, s = fit_alignment(gt, pred, "sim3-scale")
    assert s == pytest.approx(s_full) and s == pytest.approx(0.5)
    np.testing.assert_array_equal(r, np.eye(3))
    np.testing.assert_array_equal(t, np.zeros(3))


def test_degenerate_alignments_raise():
    line = poses_from_xyz([[0, 0, z] for z in range(10)])
    with pytest.raises(DegenerateAlignmentError, match="collinear"):
        fit_alignment(line, line, "sim3")
    with pytest.raises(DegenerateAlignmentError, match="at least 3"):
        fit_alignment(line[:2], line[:2], "se3")
    zero = np.tile(np.eye(4), (10, 1, 1))
    with pytest.raises(DegenerateAlignmentError, match="zero"):
        fit_alignment(line, zero, "scale")
    with pytest.raises(DegenerateAlignmentError):
        fit_alignment(line, zero, "sim3")
    with pytest.raises(EvalInputError, match="unknown alignment"):
        fit_alignment(line, line, "affine")
    # A straight line is fine under scale.
    assert fit_alignment(line, line, "scale")[2] == pytest.approx(1.0)


# --------------------------------------------------------------------------- ATE, RPE, segments

def test_ate_rmse_hand_computed():
    gt = poses_from_xyz([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    pred = gt.copy()
    pred[1:, :3, 3] += [0.3, 0.4, 0.0]                     # 0.5 m off on 3 of 4 frames
    ate, err = ate_rmse(gt, pred)
    assert ate == pytest.approx(np.sqrt(3 / 4 * 0.25))
    np.testing.assert_allclose(err, [0, 0.5, 0.5, 0.5])


def test_rpe_hand_computed_mean_not_rmse():
    n = 6
    gt = poses_from_xyz([[0, 0, k] for k in range(n)])
    step = [1.1, 1.0, 1.3, 1.0, 1.0]
    z = np.concatenate([[0], np.cumsum(step)])
    pred = poses_from_xyz([[0, 0, zz] for zz in z], [[0, 0.01 * k, 0] for k in range(n)])
    t, r, pairs = rpe_consecutive(gt, pred, np.arange(n))
    assert pairs == 5
    # gt_rel = [I | e_z]; pred_rel translation = Ry(-0.01 k) (0, 0, step_k), so the error
    # translation is (-step sin(0.01k), 0, step cos(0.01k) - 1).
    expected_t = np.mean([np.sqrt(st ** 2 - 2 * st * np.cos(0.01 * k) + 1) for k, st in enumerate(step)])
    assert t == pytest.approx(expected_t)
    assert r == pytest.approx(np.degrees(0.01))
    # Gaps: only pairs of consecutive frame indices count.
    _t2, _r2, pairs2 = rpe_consecutive(gt[[0, 1, 3, 4]], pred[[0, 1, 3, 4]], np.array([0, 1, 3, 4]))
    assert pairs2 == 2


def test_rotation_angle():
    for angle in (0.0, 0.3, 1.0, np.pi - 1e-6):
        m = Rotation.from_rotvec([0, 0, angle]).as_matrix()
        assert rotation_angle(m) == pytest.approx(angle, abs=1e-6)
    assert rotation_angle(np.eye(3) * 1.0000001) == 0.0          # clipped, no NaN


def test_segment_errors_straight_drive_hand_computed():
    n = 1001
    gt = poses_from_xyz([[0, 0, k] for k in range(n)])
    pred = poses_from_xyz([[0, 0, 1.01 * k] for k in range(n)])   # 1 % too long
    assert path_distances(gt)[-1] == pytest.approx(1000.0)
    seg = segment_errors(gt, np.arange(n), pred, np.arange(n))
    # End frame of a segment of length L from s: the first with distance > L, i.e. s + L + 1;
    # its translation error is 0.01 (L + 1), divided by L. Start frames 0, 10, ...: s <= 999 - L.
    counts = {L: len(range(0, 1000 - L, 10)) for L in range(100, 900, 100)}
    assert seg.shape[0] == sum(counts.values()) == 440
    expected = sum(c * 0.01 * (L + 1) / L for L, c in counts.items()) / 440
    summary = summarise_segments(seg)
    assert summary["t_err"] == pytest.approx(100 * expected, rel=1e-9)
    assert summary["r_err"] == pytest.approx(0.0, abs=1e-9)
    assert summary["segments_by_length"]["800"]["count"] == 20


def test_segment_errors_skip_segments_whose_frames_are_missing():
    n = 400
    gt = poses_from_xyz([[0, 0, k] for k in range(n)])
    frames = np.array([f for f in range(n) if f != 111])           # end frame of segment 10 -> 111
    seg = segment_errors(gt, np.arange(n), gt[frames], frames, lengths=(100.0,))
    assert 10.0 not in seg[:, 0] and 0.0 in seg[:, 0]
    assert summarise_segments(segment_errors(gt[:50], np.arange(50), gt[:50], np.arange(50)))["segment_count"] == 0


def test_evaluate_trajectory_rebases_on_first_shared_frame():
    gt = wiggly(50)
    world = poses_from_xyz([[10, 0, -4]], [[0, 0.7, 0]])[0]
    pred = world @ gt[5:]                                          # other world frame, frames 5..49
    res = evaluate_trajectory(None, gt, np.arange(5, 50), pred, "none")
    assert res["ate"] < 1e-9 and res["rpe_trans"] < 1e-9 and res["first_frame"] == 5
    with pytest.raises(EvalInputError, match="no ground truth for frame 50"):
        evaluate_trajectory(None, gt, np.arange(5, 51), np.concatenate([pred, pred[:1]]), "none")
    with pytest.raises(EvalInputError, match="same frames"):
        evaluate_trajectory(None, gt, None, pred, "none")


# --------------------------------------------------------------------------- evo agrees

def test_matches_evo_ape_and_rpe():
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    rng = np.random.default_rng(3)
    gt = wiggly(80)
    noise = poses_from_xyz(0.05 * rng.standard_normal((80, 3)), 0.003 * rng.standard_normal((80, 3)))
    pred = gt @ noise
    pred[:, :3, 3] *= 0.5
    ours = evaluate_trajectory(None, gt, None, pred, "sim3")
    ref, est = PosePath3D(poses_se3=list(rebase(gt))), PosePath3D(poses_se3=list(rebase(pred)))
    est.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert ours["ate"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames,
                      all_pairs=False)
    rpe.process_data((ref, est))
    assert ours["rpe_trans"] == pytest.approx(rpe.get_statistic(metrics.StatisticsType.mean), rel=1e-9)
    rpe_r = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=metrics.Unit.frames,
                        all_pairs=False)
    rpe_r.process_data((ref, est))
    assert ours["rpe_rot"] == pytest.approx(rpe_r.get_statistic(metrics.StatisticsType.mean), rel=1e-6)


def test_chain_and_quaternions():
    poses = wiggly(10)
    np.testing.assert_allclose(chain(motions_from_poses(rebase(poses))), rebase(poses), atol=1e-10)
    q = matrix_to_quaternion_xyzw(Rotation.from_rotvec([[0, 0, 0.5], [0, 0, -3.0]]).as_matrix())
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(q[0], [0, 0, np.sin(0.25), np.cos(0.25)], atol=1e-12)
