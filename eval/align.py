"""Re-basing and alignment of a predicted trajectory to ground truth.

Methods (``--align``):

``none``
    no change.
``scale``
    one factor ``s = sum(pred * gt) / sum(pred**2)`` over all positions, applied
    to the predicted translations (kitti-odom-eval ``scale``).
``se3``
    Umeyama (1991) rigid fit of the positions, applied to the poses
    (kitti-odom-eval ``6dof``).
``sim3``
    Umeyama with scale: translations scaled by ``s``, then the rigid part
    applied to the poses (kitti-odom-eval ``7dof``).
``sim3-scale``
    the scale of the Umeyama Sim(3) fit only (kitti-odom-eval ``scale_7dof``).

The Umeyama solution is evo's (``evo.core.geometry.umeyama_alignment``), the
same equations that kitti-odom-eval uses.
"""

from __future__ import annotations

import numpy as np
from evo.core.geometry import GeometryException, umeyama_alignment

from eval.errors import DegenerateAlignmentError, EvalInputError
from eval.geometry import as_pose_stack, inverse

METHODS = ("none", "scale", "se3", "sim3", "sim3-scale")
#: Names of the kitti-odom-eval tool accepted as synonyms.
ALIASES = {"6dof": "se3", "7dof": "sim3", "scale_7dof": "sim3-scale", "None": "none"}

# Below this ratio of the second to the first singular value of the position
# covariance the positions lie on a line and the rotation about it is free.
_COLLINEAR_RATIO = 1e-9


def canonical_method(method: str) -> str:
    """Map a method name or kitti-odom-eval synonym to one of :data:`METHODS`."""
    name = ALIASES.get(method, method)
    if name not in METHODS:
        raise EvalInputError(f"unknown alignment {method!r}; choose one of {', '.join(METHODS)}")
    return name


def rebase(poses: np.ndarray) -> np.ndarray:
    """Express ``(N, 4, 4)`` poses relative to the first: ``inv(P_0) @ P_i``."""
    poses = as_pose_stack(poses)
    return inverse(poses[:1]) @ poses


def scale_factor(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> float:
    """Least-squares scale ``sum(gt * pred) / sum(pred**2)`` of ``(N, 3)`` positions."""
    denom = float(np.sum(pred_xyz ** 2))
    if not denom > 0.0:
        raise DegenerateAlignmentError(
            "scale alignment: all predicted positions are zero (a zero-motion trajectory has no scale)"
        )
    return float(np.sum(gt_xyz * pred_xyz)) / denom


def fit_alignment(gt: np.ndarray, pred: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Fit the alignment ``x -> s R x + t`` of predicted to ground-truth positions.

    Args:
        gt, pred: ``(N, 4, 4)`` poses of the same frames (already re-based).
        method: one of :data:`METHODS` (or a kitti-odom-eval synonym).

    Returns:
        ``(R (3, 3), t (3,), s)``; for ``scale`` and ``sim3-scale`` R = I and t = 0.

    Raises:
        DegenerateAlignmentError: fewer than 3 frames or collinear positions for
            ``se3``/``sim3``/``sim3-scale``, or an all-zero prediction for ``scale``.
    """
    method = canonical_method(method)
    gt, pred = as_pose_stack(gt, "gt"), as_pose_stack(pred, "pred")
    if gt.shape != pred.shape:
        raise EvalInputError(f"alignment needs poses of the same frames: gt {gt.shape}, pred {pred.shape}")
    eye, zero = np.eye(3), np.zeros(3)
    if method == "none":
        return eye, zero, 1.0
    gt_xyz, pred_xyz = gt[:, :3, 3], pred[:, :3, 3]
    if method == "scale":
        return eye, zero, scale_factor(gt_xyz, pred_xyz)
    n = gt.shape[0]
    if n < 3:
        raise DegenerateAlignmentError(f"{method} alignment needs at least 3 frames, got {n}")
    centred = pred_xyz - pred_xyz.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0.0 or sv[1] <= _COLLINEAR_RATIO * sv[0]:
        raise DegenerateAlignmentError(
            f"{method} alignment is undetermined: the predicted positions are "
            f"{'identical' if sv[0] == 0.0 else 'collinear (a straight line)'}; "
            "use --align scale (or none)"
        )
    try:
        rot, trans, s = umeyama_alignment(pred_xyz.T, gt_xyz.T, with_scale=(method != "se3"))
    except GeometryException as exc:
        raise DegenerateAlignmentError(f"{method} alignment failed: {exc}") from None
    if method == "sim3-scale":
        return eye, zero, float(s)
    return rot, trans, float(s)


def apply_alignment(pred: np.ndarray, rot: np.ndarray, trans: np.ndarray, scale: float) -> np.ndarray:
    """Apply ``x -> s R x + t`` to ``(N, 4, 4)`` poses: ``[R R_i | s R t_i + t]``."""
    pred = as_pose_stack(pred).copy()
    pred[:, :3, 3] *= scale
    transform = np.eye(4)
    transform[:3, :3] = rot
    transform[:3, 3] = trans
    return transform @ pred


def align_trajectory(gt: np.ndarray, pred: np.ndarray, method: str) -> np.ndarray:
    """Align predicted poses to ground truth; returns the aligned ``(N, 4, 4)`` prediction
    expressed in the ground truth's world frame (ready to overlay on ``gt``).

    Both trajectories hold the same N frames, in any world frames. As
    kitti-odom-eval does, both are re-based on their first pose, the alignment
    is fitted on the re-based positions (Umeyama 1991 for se3/sim3, the
    least-squares factor for scale) and applied to the full poses; the result
    is then mapped back by ``gt[0]``: ``gt[0] @ A(inv(pred[0]) @ pred)``. With
    ``none`` this just makes the prediction start at ``gt[0]``.
    """
    gt, pred = as_pose_stack(gt, "gt"), as_pose_stack(pred, "pred")
    gt_rebased, pred_rebased = rebase(gt), rebase(pred)
    rot, trans, s = fit_alignment(gt_rebased, pred_rebased, method)
    return gt[:1] @ apply_alignment(pred_rebased, rot, trans, s)
