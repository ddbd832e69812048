"""Pose algebra for viz: the alignment's similarity, per-frame errors, object motion.

The alignment itself (fit, conditioning test, fallback) and the pose helpers
are :mod:`eval.align` / :mod:`eval.geometry`, so a recording shows what
``vo-eval`` measures; this module only carries the fitted similarity over to
points and vectors (clouds, object arrows), which eval never needs.

Conventions (DESIGN.md): ``T_a_b`` maps points of frame b into frame a;
poses are ``T_w_k`` (camera-to-world); metres where ground truth exists,
network units otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from eval.align import apply_alignment
from eval.geometry import inverse, relative, rotation_angle, se3_from_rt


@dataclass(frozen=True)
class Similarity:
    """``x' = s R x + t`` of :func:`eval.align.fit_alignment`: predicted world -> GT world."""

    s: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def points(self, X: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3)."""
        return self.s * np.asarray(X, float) @ np.asarray(self.R).T + self.t

    def vectors(self, V: np.ndarray) -> np.ndarray:
        """Free vectors (N, 3) -> (N, 3): no translation."""
        return self.s * np.asarray(V, float) @ np.asarray(self.R).T

    def poses(self, T_w_k: np.ndarray) -> np.ndarray:
        """(N, 4, 4) -> (N, 4, 4): :func:`eval.align.apply_alignment`."""
        return apply_alignment(T_w_k, self.R, self.t, self.s)


def frame_errors(gt: np.ndarray, aligned: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame errors of aligned poses against ground truth, all ``(N,)``, 0 at frame 0.

    ``position_m``: ``||t_pred,k - t_gt,k||`` (the per-frame ATE term; 0 at
    frame 0 only when the alignment keeps the first poses together).
    ``relative_translation_m`` / ``relative_rotation_deg``: the error of the
    step ``k-1 -> k``, ``inv(G_k-1^-1 G_k) @ (P_k-1^-1 P_k)`` (vo-eval's RPE
    per pair), defined as 0 at frame 0, where there is no step.
    """
    err = {"position_m": np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)}
    step_err = inverse(relative(gt[:-1], gt[1:])) @ relative(aligned[:-1], aligned[1:])
    err["relative_translation_m"] = np.concatenate([[0.0], np.linalg.norm(step_err[:, :3, 3], axis=1)])
    err["relative_rotation_deg"] = np.concatenate([[0.0], np.degrees(rotation_angle(step_err))])
    return err


def motion_matrix(t: np.ndarray, r: np.ndarray) -> np.ndarray:
    """4x4 rigid motion from translation (3,) and axis-angle rotation (3,)."""
    return se3_from_rt(np.asarray(r, float), np.asarray(t, float))[0]


def object_motion_vector(M_k: np.ndarray, centroid_cam: np.ndarray) -> np.ndarray:
    """3D motion vector ``M_k @ c - c`` (camera-k coordinates) of an object centroid c (3,)."""
    c = np.asarray(centroid_cam, float)
    return M_k[:3, :3] @ c + M_k[:3, 3] - c


def gt_object_motion(T_w_k: np.ndarray, T_w_o_k: np.ndarray, T_w_o_k1: np.ndarray) -> np.ndarray:
    """GT object motion in camera-k coordinates, docs/run-directory.md:
    ``M_k = T_k_w @ T_w_o(k+1) @ inv(T_w_o(k)) @ T_w_k``."""
    return np.linalg.inv(T_w_k) @ T_w_o_k1 @ np.linalg.inv(T_w_o_k) @ T_w_k
