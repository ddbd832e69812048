"""The pinhole camera's back-projection, once for the whole house: pixels at depths to camera
points (x right, y down, z forward; pixel centres on integers, as ``K`` says)."""

from __future__ import annotations

import numpy as np


def backproject(u, v, z, K) -> np.ndarray:
    """Pixel coordinates ``u``, ``v`` at depths ``z`` (arrays of one shape) -> camera points of
    that shape plus a last axis of 3: ``z * K^-1 [u v 1]``."""
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)
