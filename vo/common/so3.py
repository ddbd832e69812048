"""Rotations as rotation vectors, batched in numpy: the skew matrix, the exponential map and
its right Jacobian (the geometric back-end's essential-matrix polish and the sliding window's
bundle adjustment share them)."""

from __future__ import annotations

import numpy as np


def hat(v: np.ndarray) -> np.ndarray:
    """(N, 3) vectors -> (N, 3, 3) skew matrices, ``hat(v) @ x == cross(v, x)``."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1),
                     np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], 1)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) rotations (Rodrigues about the unit axis)."""
    theta = np.linalg.norm(w, axis=1)
    safe = np.where(theta < 1e-12, 1.0, theta)
    Kx = hat(w / safe[:, None])
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)


def right_jacobian(w: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) right Jacobians of SO(3): ``exp(w + e) ~ exp(w)
    exp(Jr(w) e)``."""
    theta = np.linalg.norm(w, axis=1)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta ** 2 / 24.0, (1.0 - np.cos(theta)) / safe ** 2)
    b = np.where(small, 1.0 / 6.0 - theta ** 2 / 120.0, (theta - np.sin(theta)) / safe ** 3)
    W = hat(w)
    return np.eye(3) - a[:, None, None] * W + b[:, None, None] * (W @ W)
