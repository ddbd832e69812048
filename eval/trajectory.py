"""Full-trajectory evaluation: re-base, align, then ATE, RPE and KITTI segment errors.

Protocol (kitti-odom-eval, see docs/eval.md): the prediction may lack frames
(a 13-column file); both trajectories are re-based on the first predicted
frame (``inv(P_first) @ P``), the alignment is fitted on the positions of the
predicted frames, and every metric is computed on those frames; path lengths of
the segment errors are measured along the whole ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eval.align import apply_alignment, canonical_method, fit_alignment
from eval.errors import EvalInputError
from eval.geometry import as_pose_stack, inverse
from eval.io import select_frames
from eval.kitti_odom import ate_rmse, rpe_consecutive, segment_errors, summarise_segments


@dataclass
class AlignedTrajectory:
    """A prediction re-based and aligned to ground truth.

    Attributes:
        frames: ``(N,)`` frame indices of the prediction.
        gt: ``(N, 4, 4)`` ground truth at those frames, re-based on ``frames[0]``.
        pred: ``(N, 4, 4)`` prediction re-based and aligned.
        gt_all, gt_frames_all: the whole ground truth, re-based likewise.
        method: the alignment method; ``rotation``, ``translation``, ``scale`` its parameters.
    """

    frames: np.ndarray
    gt: np.ndarray
    pred: np.ndarray
    gt_all: np.ndarray
    gt_frames_all: np.ndarray
    method: str
    rotation: np.ndarray
    translation: np.ndarray
    scale: float


def align_to_gt(gt_frames_all: np.ndarray | None, gt_poses_all: np.ndarray,
                pred_frames: np.ndarray | None, pred_poses: np.ndarray, method: str = "sim3",
                what: str = "prediction") -> AlignedTrajectory:
    """Re-base both trajectories on the first predicted frame and align the prediction.

    Args:
        gt_frames_all: ``(M,)`` frame indices of the ground truth, ``None`` = ``0..M-1``.
        gt_poses_all: ``(M, 4, 4)`` ground-truth poses ``T_w_k``.
        pred_frames: ``(N,)`` frame indices of the prediction, ``None`` = ``0..N-1``
            (then N must equal M, as for two 12-column files).
        pred_poses: ``(N, 4, 4)`` predicted poses.
        method: alignment (:data:`eval.align.METHODS`).
        what: name of the prediction in error messages.
    """
    method = canonical_method(method)
    gt_poses_all = as_pose_stack(gt_poses_all, "ground truth")
    pred_poses = as_pose_stack(pred_poses, what)
    if gt_frames_all is None:
        gt_frames_all = np.arange(gt_poses_all.shape[0], dtype=np.int64)
    if pred_frames is None:
        if pred_poses.shape[0] != gt_poses_all.shape[0]:
            raise EvalInputError(
                f"{what}: {pred_poses.shape[0]} poses but the ground truth has "
                f"{gt_poses_all.shape[0]}; without a frame-index column both must cover the same frames"
            )
        pred_frames = gt_frames_all.copy()
    pred_frames = np.asarray(pred_frames, dtype=np.int64)
    if pred_frames.shape[0] != pred_poses.shape[0]:
        raise EvalInputError(f"{what}: {pred_frames.shape[0]} frame indices for {pred_poses.shape[0]} poses")
    if pred_frames.shape[0] < 2:
        raise EvalInputError(f"{what}: a trajectory needs at least 2 frames, got {pred_frames.shape[0]}")
    if np.any(np.diff(pred_frames) <= 0):
        raise EvalInputError(f"{what}: frame indices must be strictly increasing")
    gt_at = select_frames(gt_frames_all, gt_poses_all, pred_frames, what)
    base_gt = inverse(gt_at[:1])
    gt_rebased_all = base_gt @ gt_poses_all
    gt_rebased = base_gt @ gt_at
    pred_rebased = inverse(pred_poses[:1]) @ pred_poses
    rot, trans, s = fit_alignment(gt_rebased, pred_rebased, method)
    return AlignedTrajectory(
        frames=pred_frames, gt=gt_rebased, pred=apply_alignment(pred_rebased, rot, trans, s),
        gt_all=gt_rebased_all, gt_frames_all=np.asarray(gt_frames_all, dtype=np.int64),
        method=method, rotation=rot, translation=trans, scale=s,
    )


def trajectory_metrics(aligned: AlignedTrajectory) -> dict:
    """Metrics of an :class:`AlignedTrajectory` (JSON keys of docs/eval.md).

    ``ate`` (m), ``rpe_trans`` (m), ``rpe_rot`` (deg), ``t_err`` (%),
    ``r_err`` (deg/100 m), counts, the alignment and its scale.
    """
    ate, _ = ate_rmse(aligned.gt, aligned.pred)
    rpe_t, rpe_r, pairs = rpe_consecutive(aligned.gt, aligned.pred, aligned.frames)
    seg = segment_errors(aligned.gt_all, aligned.gt_frames_all, aligned.pred, aligned.frames)
    out = {
        "align": aligned.method, "align_scale": aligned.scale,
        "ate": ate, "rpe_trans": rpe_t, "rpe_rot": rpe_r, "rpe_pairs": pairs,
        "frame_count": int(aligned.frames.shape[0]),
        "first_frame": int(aligned.frames[0]), "last_frame": int(aligned.frames[-1]),
    }
    out.update(summarise_segments(seg))
    out.update(alignment_conditioning(aligned))
    return out


def alignment_conditioning(aligned: AlignedTrajectory) -> dict:
    """How well the data pin the alignment's rotation (the same test vo-viz applies).

    ``align_roll_uncertainty_deg``: :func:`eval.align.roll_uncertainty_deg` of the fit (about the
    path's main direction; ``nan`` for methods that fit no rotation); ``align_determined``:
    whether it is within :data:`eval.align.MAX_ROLL_UNCERTAINTY_DEG`. The metrics keep the
    requested alignment (the published protocols'); a recording of the run falls back to
    ``FALLBACKS[method]`` where this is false, and says so."""
    from eval.align import FALLBACKS, MAX_ROLL_UNCERTAINTY_DEG, roll_uncertainty_deg

    if aligned.method not in FALLBACKS:
        return {"align_roll_uncertainty_deg": float("nan"), "align_determined": True}
    roll = roll_uncertainty_deg(aligned.gt, aligned.pred, np.eye(3), np.zeros(3), 1.0)
    return {"align_roll_uncertainty_deg": roll,
            "align_determined": bool(roll <= MAX_ROLL_UNCERTAINTY_DEG)}


def evaluate_trajectory(gt_frames_all: np.ndarray | None, gt_poses_all: np.ndarray,
                        pred_frames: np.ndarray | None, pred_poses: np.ndarray,
                        method: str = "sim3", what: str = "prediction") -> dict:
    """:func:`align_to_gt` then :func:`trajectory_metrics`."""
    return trajectory_metrics(align_to_gt(gt_frames_all, gt_poses_all, pred_frames, pred_poses,
                                          method, what))
