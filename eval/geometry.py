"""Small SE(3) helpers on stacks of 4x4 matrices (numpy only).

Conventions (DESIGN.md): ``T_a_b`` maps points of frame b into frame a; poses
are camera-to-world ``T_w_c``; 4x4 homogeneous matrices, metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from eval.errors import EvalInputError
from rundir.kitti import RIGID_TOL, check_rigid  # noqa: F401  (re-exported)
from rundir.reader import chain, motions_from_poses  # noqa: F401  (re-exported)


def as_pose_stack(poses: np.ndarray, what: str = "poses") -> np.ndarray:
    """Return ``poses`` as a float64 ``(N, 4, 4)`` array; accepts ``(N, 3, 4)`` too."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim == 3 and arr.shape[1:] == (3, 4):
        full = np.zeros((arr.shape[0], 4, 4))
        full[:, :3, :] = arr
        full[:, 3, 3] = 1.0
        return full
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise EvalInputError(f"{what}: expected an (N, 4, 4) or (N, 3, 4) array, got shape {arr.shape}")
    return arr


def inverse(poses: np.ndarray) -> np.ndarray:
    """Batched matrix inverse of ``(N, 4, 4)`` poses.

    A general inverse, not ``[R^T | -R^T t]``: the KITTI tools invert KITTI's
    slightly non-orthonormal matrices exactly, and reproducing them to the last
    digits needs the same.
    """
    return np.linalg.inv(poses)


def relative(poses_a: np.ndarray, poses_b: np.ndarray) -> np.ndarray:
    """``inv(A_i) @ B_i`` for stacks ``(N, 4, 4)``: B expressed in the frame of A."""
    return inverse(poses_a) @ poses_b


def rotation_angle(matrices: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of ``(..., 4, 4)`` or ``(..., 3, 3)`` matrices.

    ``arccos(clip((trace R - 1) / 2, -1, 1))``, the formula of the KITTI
    development kit, applied to the matrix as it is (no re-orthonormalisation).
    """
    m = np.asarray(matrices)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


def matrix_to_quaternion_xyzw(rotations: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(N, 4)`` as ``qx qy qz qw`` (TUM order) with ``qw >= 0``.

    scipy projects slightly non-orthonormal matrices (KITTI's) onto the
    nearest rotation first, which is what the widely used snippet generator
    achieves by its detour through Euler angles.
    """
    quat = Rotation.from_matrix(np.asarray(rotations)[..., :3, :3]).as_quat()
    quat *= np.where(quat[:, 3:4] < 0.0, -1.0, 1.0)
    return quat


def se3_from_rt(rotvec: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """4x4 transforms ``(N, 4, 4)`` from axis-angle ``(N, 3)`` (radians) and translations ``(N, 3)``."""
    rotvec = np.atleast_2d(np.asarray(rotvec, dtype=np.float64))
    trans = np.atleast_2d(np.asarray(trans, dtype=np.float64))
    out = np.tile(np.eye(4), (rotvec.shape[0], 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:, :3, 3] = trans
    return out
