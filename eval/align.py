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

:func:`choose_alignment` adds a conditioning test: on a near-straight or short
path the rotation about the direction of travel (the roll) is not determined by
the positions, and Umeyama returns whatever the noise suggests (13 degrees on
the demo drive). There it falls back to what the data do determine (the first
pose and the scale) and says so. ``vo-viz`` uses it; it is the one place where
that choice is made.
"""

from __future__ import annotations

from dataclasses import dataclass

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
    with np.errstate(over="ignore", invalid="ignore"):
        denom = float(np.sum(pred_xyz ** 2))
        num = float(np.sum(gt_xyz * pred_xyz))
    if not (np.isfinite(denom) and np.isfinite(num)):
        # 1e300 m translations overflow: an inf denominator would give scale 0 and a finite,
        # wrong error, so refuse instead
        raise EvalInputError(
            f"scale alignment: the least-squares sums are not finite (sum pred^2 = {denom:g}, "
            f"sum gt*pred = {num:g}); the positions are too large to score (max |pred| = "
            f"{float(np.max(np.abs(pred_xyz))):g})"
        )
    if not denom > 0.0:
        raise DegenerateAlignmentError(
            "scale alignment: all predicted positions are zero (a zero-motion trajectory has no scale)"
        )
    scale = num / denom
    if not np.isfinite(scale):
        raise EvalInputError(f"scale alignment: the scale {scale:g} is not finite")
    return scale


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
        with np.errstate(over="ignore", invalid="ignore"):
            rot, trans, s = umeyama_alignment(pred_xyz.T, gt_xyz.T, with_scale=(method != "se3"))
    except GeometryException as exc:
        raise DegenerateAlignmentError(f"{method} alignment failed: {exc}") from None
    except np.linalg.LinAlgError as exc:  # SVD of an overflowed (inf/nan) covariance
        raise EvalInputError(f"{method} alignment: not finite ({exc}); the positions are too "
                             f"large to score") from None
    if not (np.isfinite(s) and np.all(np.isfinite(rot)) and np.all(np.isfinite(trans))
            and s > 0):
        raise EvalInputError(f"{method} alignment: the fitted scale {float(s):g} / rotation / "
                             f"translation is not finite (positions too large to score?)")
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


#: Largest roll uncertainty (degrees) :func:`choose_alignment` accepts from a rotation fit.
MAX_ROLL_UNCERTAINTY_DEG = 5.0
#: Method used in place of each rotation-fitting method when its rotation is undetermined.
FALLBACKS = {"sim3": "scale", "se3": "none"}


@dataclass(frozen=True)
class AlignmentChoice:
    """The alignment :func:`choose_alignment` applied, and why.

    Attributes:
        requested: the method asked for (canonical name).
        method: the method applied (``requested`` unless it fell back).
        rotation, translation, scale: ``x -> s R x + t`` (as :func:`fit_alignment`).
        roll_uncertainty_deg: how far the fitted rotation about the path's main
            direction is from being pinned by the data (see :func:`roll_uncertainty_deg`);
            ``nan`` where no rotation was fitted.
        reason: empty when ``method == requested``, else why it fell back.
    """

    requested: str
    method: str
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    roll_uncertainty_deg: float
    reason: str = ""

    @property
    def fell_back(self) -> bool:
        return self.method != self.requested

    def describe(self) -> str:
        """One line for a report: ``sim3`` or ``scale (sim3 undetermined: ...)``."""
        return self.method if not self.fell_back else f"{self.method} ({self.reason})"


def roll_uncertainty_deg(gt: np.ndarray, pred: np.ndarray, rot: np.ndarray, trans: np.ndarray,
                         scale: float) -> float:
    """How loosely a fitted rotation is pinned about the ground truth's main direction (degrees).

    The rotation about the direction the ground-truth positions mostly follow
    (their first principal axis) is held only by how far they leave that line:
    a roll of theta moves them by about ``theta * r_perp``, with ``r_perp`` the
    RMS distance of the re-based GT positions from the line. The fit's own RMS
    residual ``e`` hides any such motion, so the roll is known to about
    ``atan(e / r_perp)``: 90 degrees for positions on a line, 0 for an exact fit.

    Args:
        gt, pred: ``(N, 4, 4)`` re-based poses of the same frames.
        rot, trans, scale: the fitted ``x -> s R x + t``.
    """
    gt_xyz = as_pose_stack(gt, "gt")[:, :3, 3]
    pred_xyz = as_pose_stack(pred, "pred")[:, :3, 3]
    residual = gt_xyz - (scale * pred_xyz @ np.asarray(rot).T + np.asarray(trans))
    e = float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))))
    sv = np.linalg.svd(gt_xyz - gt_xyz.mean(axis=0), compute_uv=False) / np.sqrt(len(gt_xyz))
    r_perp = float(np.hypot(sv[1], sv[2])) if len(sv) >= 3 else 0.0
    if r_perp <= _COLLINEAR_RATIO * max(float(sv[0]), 1e-300):
        return 90.0
    return float(np.degrees(np.arctan2(e, r_perp)))


def choose_alignment(gt: np.ndarray, pred: np.ndarray, method: str,
                     max_roll_uncertainty_deg: float = MAX_ROLL_UNCERTAINTY_DEG) -> AlignmentChoice:
    """:func:`fit_alignment`, falling back where the data do not determine the fit.

    ``se3`` / ``sim3`` fall back (:data:`FALLBACKS`) to ``none`` / ``scale``,
    i.e. the first poses stay on each other (both are re-based) and only the
    scale is fitted, when the positions are degenerate (fewer than 3, identical
    or collinear) or when :func:`roll_uncertainty_deg` exceeds
    ``max_roll_uncertainty_deg`` (a near-straight or short path). ``scale`` on
    an all-zero prediction falls back to ``none``. Other methods are
    :func:`fit_alignment` unchanged.

    Args:
        gt, pred: ``(N, 4, 4)`` poses of the same frames, already re-based.
        method: one of :data:`METHODS` (or a kitti-odom-eval synonym).
    """
    method = canonical_method(method)
    nan = float("nan")
    try:
        rot, trans, s = fit_alignment(gt, pred, method)
    except DegenerateAlignmentError as exc:
        fallback = FALLBACKS.get(method, "none" if method == "scale" else None)
        if fallback is None:
            raise
        reason = f"{method} undetermined: {str(exc).split('; use')[0]}"
        inner = choose_alignment(gt, pred, fallback, max_roll_uncertainty_deg)
        return AlignmentChoice(method, inner.method, inner.rotation, inner.translation,
                               inner.scale, nan, reason if not inner.fell_back
                               else f"{reason}; {inner.reason}")
    if method not in FALLBACKS:
        return AlignmentChoice(method, method, rot, trans, s, nan)
    roll = roll_uncertainty_deg(gt, pred, rot, trans, s)
    if roll <= max_roll_uncertainty_deg:
        return AlignmentChoice(method, method, rot, trans, s, roll)
    fallback = FALLBACKS[method]
    inner = choose_alignment(gt, pred, fallback, max_roll_uncertainty_deg)
    reason = (f"{method} undetermined: the path is too straight or short to fix the roll about "
              f"its direction (uncertain by {roll:.0f} deg > {max_roll_uncertainty_deg:g}); "
              "first poses kept on each other" + (", scale fitted" if inner.method == "scale" else ""))
    if inner.fell_back:
        reason += f"; {inner.reason}"
    return AlignmentChoice(method, inner.method, inner.rotation, inner.translation, inner.scale,
                           roll, reason)
