"""Small SE(3) helpers on stacks of 4x4 matrices (numpy only).

Conventions (DESIGN.md): ``T_a_b`` maps points of frame b into frame a; poses
are camera-to-world ``T_w_c``; 4x4 homogeneous matrices, metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from eval.errors import EvalInputError

#: Default tolerance of :func:`check_rigid`. KITTI's ground truth deviates from
#: orthonormality by about 2e-7 (printed with 7 digits); 1e-4 accepts that and
#: float32 output of any method, yet rejects a rotation scaled by 1.0001.
RIGID_TOL = 1e-4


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


def check_rigid(poses: np.ndarray, what: str = "poses", tol: float = RIGID_TOL,
                lines: np.ndarray | None = None) -> None:
    """Raise :class:`EvalInputError` unless every pose is a finite rigid transform.

    Args:
        poses: ``(N, 4, 4)``.
        what: name used in the message (usually the file).
        tol: allowed ``max |R^T R - I|`` and ``|det R - 1|``.
        lines: file line number of each pose for the message (default ``i + 1``).
    """
    arr = np.asarray(poses)
    lines = np.arange(1, arr.shape[0] + 1) if lines is None else np.asarray(lines)
    bad = ~np.isfinite(arr).all(axis=(1, 2))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise EvalInputError(f"{what}: pose {i} (line {lines[i]}) contains NaN or inf")
    rot = arr[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    bad = (ortho > tol) | (np.abs(det - 1.0) > tol)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise EvalInputError(
            f"{what}: pose {i} (line {lines[i]}) is not a rigid transform: "
            f"max|R^T R - I| = {ortho[i]:.3g}, det R = {det[i]:.6g} (tolerance {tol:g})"
        )
    if np.abs(arr[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0) > 1e-9:
        raise EvalInputError(f"{what}: the last row of a pose must be [0 0 0 1]")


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


def chain(motions: np.ndarray) -> np.ndarray:
    """Chain ``(N-1, 4, 4)`` motions ``T_k_k+1`` into ``(N, 4, 4)`` poses, first = identity.

    ``T_w_k+1 = T_w_k @ T_k_k+1`` (DESIGN.md).
    """
    out = np.empty((motions.shape[0] + 1, 4, 4))
    out[0] = np.eye(4)
    for k in range(motions.shape[0]):
        out[k + 1] = out[k] @ motions[k]
    return out


def motions_from_poses(poses: np.ndarray) -> np.ndarray:
    """``T_k_k+1 = inv(T_w_k) @ T_w_k+1`` for ``(N, 4, 4)`` poses; returns ``(N-1, 4, 4)``."""
    return relative(poses[:-1], poses[1:])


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
