"""Pose algebra for viz: ground-truth alignment, per-frame errors, object motion.

Conventions (DESIGN.md): ``T_a_b`` maps points of frame b into frame a;
poses are ``T_w_k`` (camera-to-world); metres where ground truth exists,
network units otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# vo-eval's names (eval.align.METHODS) and the kitti-odom-eval synonyms it accepts.
ALIGN_METHODS = ("none", "scale", "se3", "sim3", "sim3-scale")
ALIGN_ALIASES = {"6dof": "se3", "7dof": "sim3", "scale_7dof": "sim3-scale"}


@dataclass
class Sim3:
    """``x' = s * R @ x + t``: maps the predicted world frame onto the ground-truth world."""

    s: float = 1.0
    R: np.ndarray | None = None
    t: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.R = np.eye(3) if self.R is None else np.asarray(self.R, dtype=float)
        self.t = np.zeros(3) if self.t is None else np.asarray(self.t, dtype=float)

    def points(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3)."""
        return self.s * np.asarray(X, float) @ self.R.T + self.t

    def vectors(self, V: np.ndarray) -> np.ndarray:
        """Free vectors (N, 3) -> (N, 3): no translation."""
        return self.s * np.asarray(V, float) @ self.R.T

    def poses(self, T_w_k: np.ndarray) -> np.ndarray:
        """(N, 4, 4) -> (N, 4, 4): rotation ``R @ R_k``, position ``s R t_k + t``."""
        out = np.array(T_w_k, dtype=float, copy=True)
        out[:, :3, :3] = self.R @ out[:, :3, :3]
        out[:, :3, 3] = self.points(out[:, :3, 3])
        return out


def rebase(poses: np.ndarray) -> np.ndarray:
    """``inv(P_first) @ P`` for (N, 4, 4): the first pose becomes the identity (KITTI protocol)."""
    return np.linalg.inv(poses[0]) @ poses


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> Sim3:
    """Least-squares similarity ``dst ~ s R src + t`` of (N, 3) point sets (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale and var_s > 0 else 1.0
    return Sim3(s, R, mu_d - s * R @ mu_s)


def fallback_fit(gt: np.ndarray, pred: np.ndarray, method: str) -> Sim3:
    """Fit the similarity that aligns predicted poses (N, 4, 4) to GT (N, 4, 4), both re-based.

    REFERENCE.md protocol, vo-eval's method names: ``scale``: ``s =
    sum(pred*gt)/sum(pred^2)`` on positions; ``sim3`` (7dof): Umeyama with
    scale on positions; ``se3`` (6dof): without scale; ``sim3-scale``: only
    the scale of the Umeyama fit. Used only when ``eval.align`` is not importable.
    """
    method = ALIGN_ALIASES.get(method, method)
    p, g = pred[:, :3, 3], gt[:, :3, 3]
    if method == "none":
        return Sim3()
    if method == "scale":
        den = float((p * p).sum())
        return Sim3(float((p * g).sum()) / den if den > 0 else 1.0)
    if method in ("sim3", "se3", "sim3-scale"):
        fit = umeyama(p, g, with_scale=method != "se3")
        return Sim3(fit.s) if method == "sim3-scale" else fit
    raise ValueError(f"unknown alignment {method!r}, expected one of {ALIGN_METHODS}")


def fallback_align(gt: np.ndarray, pred: np.ndarray, method: str) -> np.ndarray:
    """Aligned predicted poses (N, 4, 4): :func:`fallback_fit` applied to ``pred``."""
    return fallback_fit(gt, pred, method).poses(pred)


def fit_sim3(gt: np.ndarray, pred: np.ndarray, method: str) -> tuple[Sim3, str]:
    """``(similarity, implementation)`` aligning re-based ``pred`` to re-based ``gt`` as vo-eval does.

    Prefers ``eval.align.fit_alignment`` (vo-eval's own fit, returning R, t, s);
    else ``eval.align.align_trajectory`` with the similarity recovered from its
    output; else the local :func:`fallback_fit`.
    """
    try:
        from eval.align import fit_alignment  # torch-free sibling package
    except ImportError:
        fit_alignment = None
    if fit_alignment is not None:
        R, t, s = fit_alignment(gt, pred, method)
        return Sim3(float(s), np.asarray(R, float), np.asarray(t, float)), \
            "eval.align.fit_alignment"
    try:
        from eval.align import align_trajectory
    except ImportError:
        return fallback_fit(gt, pred, method), "viz.geometry.fallback_fit"
    aligned = np.asarray(align_trajectory(gt, pred, method), dtype=float)
    return sim3_between(pred, aligned), "eval.align.align_trajectory"


def sim3_between(pred: np.ndarray, aligned: np.ndarray) -> Sim3:
    """Recover the similarity that turned ``pred`` poses into ``aligned`` poses (both (N, 4, 4)).

    Needed because ``eval.align`` returns aligned poses, while depth, point
    clouds and object tracks must move with the same transform. The rotation
    is the chordal mean of ``R_aligned,k @ R_pred,k^T`` (well defined even for
    straight trajectories); the scale is the least-squares ratio of the
    centred positions.
    """
    Rs = aligned[:, :3, :3] @ np.transpose(pred[:, :3, :3], (0, 2, 1))
    U, _, Vt = np.linalg.svd(Rs.sum(0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    p, a = pred[:, :3, 3], aligned[:, :3, 3]
    pc = (p - p.mean(0)) @ R.T
    ac = a - a.mean(0)
    den = float((pc * pc).sum())
    s = float((pc * ac).sum()) / den if den > 1e-12 else 1.0
    t = a.mean(0) - s * R @ p.mean(0)
    return Sim3(s, R, t)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Geodesic angle (deg) of rotation matrices (..., 3, 3): ``arccos((tr R - 1) / 2)``."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def per_frame_errors(gt: np.ndarray, aligned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame absolute trajectory errors of aligned poses: (translation (N,), rotation deg (N,))."""
    trans = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    rot = rotation_angle_deg(np.transpose(gt[:, :3, :3], (0, 2, 1)) @ aligned[:, :3, :3])
    return trans, rot


def motion_matrix(t: np.ndarray, r: np.ndarray) -> np.ndarray:
    """4x4 rigid motion from translation (3,) and axis-angle rotation (3,)."""
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec(np.asarray(r, float)).as_matrix()
    M[:3, 3] = t
    return M


def object_motion_vector(M_k: np.ndarray, centroid_cam: np.ndarray) -> np.ndarray:
    """3D motion vector ``M_k @ c - c`` (camera-k coordinates) of an object centroid c (3,)."""
    c = np.asarray(centroid_cam, float)
    return M_k[:3, :3] @ c + M_k[:3, 3] - c


def gt_object_motion(T_w_k: np.ndarray, T_w_o_k: np.ndarray, T_w_o_k1: np.ndarray) -> np.ndarray:
    """GT object motion in camera-k coordinates, docs/run-directory.md:
    ``M_k = T_k_w @ T_w_o(k+1) @ inv(T_w_o(k)) @ T_w_k``."""
    return np.linalg.inv(T_w_k) @ T_w_o_k1 @ np.linalg.inv(T_w_o_k) @ T_w_k
