"""Differentiable multi-view geometry: SE(3), intrinsics, back-projection, projection, warping.

Conventions (see DESIGN.md): camera x right, y down, z forward; ``T_a_b`` maps points of frame
``b`` into frame ``a`` (``p_a = T_a_b @ p_b``); pixel ``(u, v)`` is the *centre* of column ``u``,
row ``v`` (so pixel centres sit on integer coordinates, and ``grid_sample(align_corners=True)``
samples them exactly). A 6-vector motion is ``[tx, ty, tz, rx, ry, rz]``: a translation and an
axis-angle rotation (the form of KITTI motion files and the run directory's ``objects.jsonl``),
i.e. ``T = [[R(r), t], [0, 1]]``; the translation is *not* passed through the SE(3) left
Jacobian.

Every public function is batched over a leading dimension ``B``, carries gradients, states the
shapes it accepts and raises :class:`GeometryShapeError` (a ``ValueError``) naming the shape it got.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F

__all__ = [
    "GeometryShapeError",
    "backproject",
    "bilinear_sample",
    "compose",
    "crop_intrinsics",
    "euler_to_matrix",
    "inverse_warp",
    "inverse_warp_pixels",
    "invert",
    "matrix_to_euler",
    "motion_vector_to_matrix",
    "pixel_grid",
    "project",
    "pyramid_intrinsics",
    "resize_intrinsics",
    "se3_exp",
    "se3_log",
    "skew",
    "so3_exp",
    "so3_log",
    "warp_depth",
]


class GeometryShapeError(ValueError):
    """A tensor handed to a geometry function does not have the documented shape."""


def _check(t: torch.Tensor, name: str, shape: tuple, what: str) -> None:
    """Check ``t`` against ``shape`` (``None`` = any size); raise naming the shape received."""
    if not isinstance(t, torch.Tensor):
        raise GeometryShapeError(f"{name} must be a torch.Tensor of shape {what}, got {type(t)}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        raise GeometryShapeError(f"{name} must have shape {what}, got {tuple(t.shape)}")


# --------------------------------------------------------------------------------------- SO(3)


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[v]_x`` of ``v``: (B, 3) -> (B, 3, 3)."""
    _check(v, "v", (None, 3), "(B, 3)")
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).view(-1, 3, 3)


def so3_exp(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: axis-angle (B, 3) in radians -> rotation matrices (B, 3, 3).

    ``R = I + A [r]_x + C [r]_x^2`` with ``A = sin(t)/t``, ``C = (1 - cos t)/t^2``, ``t = |r|``;
    Taylor expansions below ``t = 1e-3`` keep values and gradients finite at ``r = 0``.
    """
    _check(rotvec, "rotvec", (None, 3), "(B, 3)")
    theta2 = (rotvec * rotvec).sum(-1)
    small = theta2 < 1e-6
    # Evaluate the closed form on a safe angle so its (discarded) branch never produces NaN
    # gradients through torch.where.
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    safe = safe2.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(safe) / safe)
    c = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(safe)) / safe2)
    k = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a[:, None, None] * k + c[:, None, None] * (k @ k)


def so3_log(rotation: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`so3_exp`: rotation matrices (B, 3, 3) -> axis-angle (B, 3), |r| <= pi.

    Uses the antisymmetric part away from ``pi`` and the symmetric part (``R + I = 2 n n^T`` for
    ``t = pi``) near it, where the antisymmetric part vanishes.
    """
    _check(rotation, "rotation", (None, 3, 3), "(B, 3, 3)")
    R = rotation
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    vee = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                       R[:, 1, 0] - R[:, 0, 1]], dim=-1) / 2.0  # = sin(t) n
    sin = vee.norm(dim=-1)
    theta = torch.atan2(sin, cos)
    small = theta < 1e-3
    safe_sin = torch.where(small, torch.ones_like(sin), sin)
    factor = torch.where(small, 1.0 + theta * theta / 6.0, theta / safe_sin)
    result = factor[:, None] * vee
    near_pi = theta > math.pi - 1e-2
    if bool(near_pi.any()):
        # n n^T = (R + I) / 2 at t = pi; take the best-conditioned column, sign from vee.
        sym = (R + torch.eye(3, dtype=R.dtype, device=R.device)) / 2.0
        diag = sym.diagonal(dim1=-2, dim2=-1)
        col = diag.argmax(-1)
        n = sym[torch.arange(R.shape[0]), :, col]
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        sign = torch.sign((n * vee).sum(-1))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        result = torch.where(near_pi[:, None], (sign * theta)[:, None] * n, result)
    return result


# --------------------------------------------------------------------------------------- SE(3)


def _make_transform(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros(rotation.shape[0], 1, 4, dtype=rotation.dtype, device=rotation.device)
    bottom[:, 0, 3] = 1.0
    top = torch.cat([rotation, translation[:, :, None]], dim=-1)
    return torch.cat([top, bottom], dim=1)


def se3_exp(motion: torch.Tensor) -> torch.Tensor:
    """6-vectors ``[tx, ty, tz, rx, ry, rz]`` (B, 6) -> rigid transforms (B, 4, 4).

    ``T = [[so3_exp(r), t], [0, 1]]`` (translation taken as is; see module docstring).
    """
    _check(motion, "motion", (None, 6), "(B, 6)")
    return _make_transform(so3_exp(motion[:, 3:]), motion[:, :3])


def se3_log(transform: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`se3_exp`: rigid transforms (B, 4, 4) -> ``[t, r]`` (B, 6)."""
    _check(transform, "transform", (None, 4, 4), "(B, 4, 4)")
    return torch.cat([transform[:, :3, 3], so3_log(transform[:, :3, :3])], dim=-1)


def compose(T_a_b: torch.Tensor, T_b_c: torch.Tensor) -> torch.Tensor:
    """``T_a_c = T_a_b @ T_b_c`` for (B, 4, 4) transforms (broadcasting over extra leading dims
    is not done: both must be (B, 4, 4) with the same B, or one of them B = 1)."""
    _check(T_a_b, "T_a_b", (None, 4, 4), "(B, 4, 4)")
    _check(T_b_c, "T_b_c", (None, 4, 4), "(B, 4, 4)")
    if T_a_b.shape[0] != T_b_c.shape[0] and 1 not in (T_a_b.shape[0], T_b_c.shape[0]):
        raise GeometryShapeError(
            f"compose: batch sizes differ, got {tuple(T_a_b.shape)} and {tuple(T_b_c.shape)}")
    return T_a_b @ T_b_c


def invert(T_a_b: torch.Tensor) -> torch.Tensor:
    """Rigid inverse ``T_b_a = [[R^T, -R^T t], [0, 1]]`` of (B, 4, 4) transforms."""
    _check(T_a_b, "T_a_b", (None, 4, 4), "(B, 4, 4)")
    R_t = T_a_b[:, :3, :3].transpose(1, 2)
    return _make_transform(R_t, -(R_t @ T_a_b[:, :3, 3:4])[:, :, 0])


def euler_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """Euler angles ``[rx, ry, rz]`` (B, 3), radians -> ``R = Rx(rx) @ Ry(ry) @ Rz(rz)`` (B, 3, 3).

    The parameterisation of the original struct2depth / SfMLearner motion networks.
    """
    _check(angles, "angles", (None, 3), "(B, 3)")
    cx, cy, cz = torch.cos(angles).unbind(-1)
    sx, sy, sz = torch.sin(angles).unbind(-1)
    o, one = torch.zeros_like(cx), torch.ones_like(cx)
    rx = torch.stack([one, o, o, o, cx, -sx, o, sx, cx], -1).view(-1, 3, 3)
    ry = torch.stack([cy, o, sy, o, one, o, -sy, o, cy], -1).view(-1, 3, 3)
    rz = torch.stack([cz, -sz, o, sz, cz, o, o, o, one], -1).view(-1, 3, 3)
    return rx @ ry @ rz


def matrix_to_euler(rotation: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`euler_to_matrix` (B, 3, 3) -> (B, 3), with ``ry`` in [-pi/2, pi/2].

    From ``R = Rx Ry Rz``: ``R[0,2] = sin ry``, ``R[1,2] = -sin rx cos ry``, ``R[2,2] = cos rx cos
    ry``, ``R[0,1] = -cos ry sin rz``, ``R[0,0] = cos ry cos rz``.
    """
    _check(rotation, "rotation", (None, 3, 3), "(B, 3, 3)")
    R = rotation
    ry = torch.asin(R[:, 0, 2].clamp(-1.0, 1.0))
    rx = torch.atan2(-R[:, 1, 2], R[:, 2, 2])
    rz = torch.atan2(-R[:, 0, 1], R[:, 0, 0])
    return torch.stack([rx, ry, rz], dim=-1)


def motion_vector_to_matrix(
    motion: torch.Tensor, rotation: Literal["euler", "axis_angle"] = "euler"
) -> torch.Tensor:
    """Network 6-vectors ``[tx, ty, tz, rx, ry, rz]`` (B, 6) -> (B, 4, 4).

    ``rotation="euler"``: ``R = Rx Ry Rz`` as the original; ``"axis_angle"``: :func:`so3_exp`.
    """
    _check(motion, "motion", (None, 6), "(B, 6)")
    if rotation == "euler":
        R = euler_to_matrix(motion[:, 3:])
    elif rotation == "axis_angle":
        R = so3_exp(motion[:, 3:])
    else:
        raise ValueError(f"rotation must be 'euler' or 'axis_angle', got {rotation!r}")
    return _make_transform(R, motion[:, :3])


# ---------------------------------------------------------------------------------- intrinsics


def _check_K(K: torch.Tensor, name: str = "K", batch: int | None = None) -> None:
    """``K`` is (B, 3, 3); with ``batch``, B must be it (one K per image of the batch)."""
    _check(K, name, (None, 3, 3), "(B, 3, 3)")
    if batch is not None and K.shape[0] != batch:
        raise GeometryShapeError(f"{name} must have shape ({batch}, 3, 3), got {tuple(K.shape)}")


def resize_intrinsics(
    K: torch.Tensor, scale_x: float, scale_y: float, half_pixel: bool = True
) -> torch.Tensor:
    """Intrinsics (B, 3, 3) of an image resized by ``(scale_x, scale_y)`` = new/old size.

    ``fx' = sx fx``, ``fy' = sy fy``; with ``half_pixel`` (pixel centres on integers, as OpenCV's
    and ``align_corners=False`` resizes map them) ``cx' = sx (cx + 0.5) - 0.5``, else ``cx' = sx
    cx`` (the plain scaling many KITTI pipelines, the original's included, use).
    """
    _check_K(K)
    S = torch.tensor([[scale_x, 0.0, 0.0], [0.0, scale_y, 0.0], [0.0, 0.0, 1.0]],
                     dtype=K.dtype, device=K.device)
    out = S @ K
    if half_pixel:
        shift = torch.tensor([0.5 * scale_x - 0.5, 0.5 * scale_y - 0.5], dtype=K.dtype,
                             device=K.device)
        out = out.clone()
        out[:, :2, 2] = out[:, :2, 2] + shift * K[:, 2:3, 2]
    return out


def crop_intrinsics(K: torch.Tensor, x0: float, y0: float) -> torch.Tensor:
    """Intrinsics (B, 3, 3) of the crop whose top-left pixel is ``(x0, y0)``: ``c -= (x0, y0)``."""
    _check_K(K)
    out = K.clone()
    out[:, 0, 2] = out[:, 0, 2] - x0
    out[:, 1, 2] = out[:, 1, 2] - y0
    return out


def pyramid_intrinsics(K: torch.Tensor, level: int, half_pixel: bool = True) -> torch.Tensor:
    """Intrinsics (B, 3, 3) at pyramid ``level`` (image size divided by ``2**level``)."""
    if level < 0:
        raise ValueError(f"pyramid level must be >= 0, got {level}")
    s = 1.0 / (2 ** level)
    return resize_intrinsics(K, s, s, half_pixel=half_pixel)


# -------------------------------------------------------------------------- projection, warping


def pixel_grid(height: int, width: int, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> torch.Tensor:
    """Homogeneous pixel centres ``(u, v, 1)``: (3, H, W), ``u`` = column, ``v`` = row."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u, v, torch.ones_like(u)], dim=0)


def backproject(depth: torch.Tensor, K_inv: torch.Tensor, flat: bool = False) -> torch.Tensor:
    """Lift every pixel to 3D: ``X = D(u, v) K^-1 (u, v, 1)^T``.

    depth (B, 1, H, W) (z-depth), K_inv (B, 3, 3) -> points (B, 3, H, W) in the camera frame, or
    (B, 3, H*W) with ``flat=True``.
    """
    _check(depth, "depth", (None, 1, None, None), "(B, 1, H, W)")
    _check(K_inv, "K_inv", (depth.shape[0], 3, 3), f"({depth.shape[0]}, 3, 3)")
    B, _, H, W = depth.shape
    pix = pixel_grid(H, W, depth.dtype, depth.device).view(1, 3, H * W)
    points = (K_inv @ pix) * depth.view(B, 1, H * W)
    return points if flat else points.view(B, 3, H, W)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-7,
            return_depth: bool = False):
    """Pinhole projection ``(u, v) = (K X)_{xy} / z``.

    points (B, 3, H, W) or (B, 3, N), K (B, 3, 3) -> pixels (B, 2, H, W) or (B, 2, N); with
    ``return_depth`` also ``z`` (B, 1, ...). ``|z|`` is floored at ``eps`` to keep division finite;
    points behind the camera still project (callers test ``z > 0``).
    """
    if not isinstance(points, torch.Tensor) or points.dim() not in (3, 4) or points.shape[1] != 3:
        got = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points)
        raise GeometryShapeError(f"points must have shape (B, 3, H, W) or (B, 3, N), got {got}")
    _check(K, "K", (points.shape[0], 3, 3), f"({points.shape[0]}, 3, 3)")
    spatial = points.shape[2:]
    flat = points.reshape(points.shape[0], 3, -1)
    cam = K @ flat
    z = cam[:, 2:3]
    z_safe = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    pixels = (cam[:, :2] / z_safe).view(points.shape[0], 2, *spatial)
    if return_depth:
        return pixels, z.view(points.shape[0], 1, *spatial)
    return pixels


# How far (in pixels) outside the outermost pixel centres a warped pixel may land and still
# count as valid: well above float32 rounding of a coordinate (~1e-4 px at 416 px), far below
# any real motion's sub-pixel shift that matters to the loss.
VALID_BORDER_TOLERANCE_PX = 1e-3


def _zero_bordered(image: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, L) flat image with a zero border, rows ``W + 2`` long.

    The border (1 column each side, 1 row on top, 2 below, plus one trailing element) lets the
    four bilinear neighbours be gathered without per-corner bounds tests: an out-of-image
    neighbour reads a zero, and a column index of W + 1 + 1 wraps onto the next row's zero
    padding column, always with weight 0 or a zero value.
    """
    B, C, H, W = image.shape
    return F.pad(F.pad(image, (1, 1, 1, 2)).reshape(B, C, (H + 3) * (W + 2)), (0, 1))


def _bilinear_taps(u: torch.Tensor, v: torch.Tensor, H: int, W: int, padding: str):
    """Pixel coordinates -> (index of the top-left neighbour in a :func:`_zero_bordered` image,
    the offsets of the four neighbours, their weights). A non-finite coordinate (a NaN depth
    or motion) reads as outside the image: the clamps below keep NaN, and its integer cast
    would index anywhere."""
    u = torch.nan_to_num(u, nan=-1.0)
    v = torch.nan_to_num(v, nan=-1.0)
    if padding == "border":
        u = u.clamp(0, W - 1)
        v = v.clamp(0, H - 1)
    elif padding == "zeros":
        # Beyond one pixel outside, every neighbour is padding: the value is 0 either way.
        u = u.clamp(-1, W)
        v = v.clamp(-1, H)
    else:
        raise ValueError(f"padding must be 'zeros' or 'border', got {padding!r}")
    Wp = W + 2
    x0 = torch.floor(u)
    y0 = torch.floor(v)
    wx1 = u - x0
    wy1 = v - y0
    wx0 = 1.0 - wx1
    wy0 = 1.0 - wy1
    base = (y0.long() + 1) * Wp + (x0.long() + 1)
    return base, (0, 1, Wp, Wp + 1), (wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1)


def bilinear_sample(
    image: torch.Tensor, u: torch.Tensor, v: torch.Tensor,
    padding: Literal["zeros", "border"] = "zeros",
) -> torch.Tensor:
    """Sample ``image`` (B, C, H, W) at pixel coordinates ``u, v`` (B, N) -> (B, C, N).

    Bilinear, differentiable in the image and the coordinates. Pixel centres are the integer
    coordinates, so sampling at integer positions returns the pixel values *exactly* (unlike
    ``grid_sample``, whose coordinate normalisation rounds by ~1e-5 px at 416 px width).
    ``padding="zeros"``: neighbours outside the image count as 0; ``"border"``: coordinates are
    clamped to the image.
    """
    _check(image, "image", (None, None, None, None), "(B, C, H, W)")
    B, C, H, W = image.shape
    _check(u, "u", (B, None), f"({B}, N)")
    _check(v, "v", (B, u.shape[1]), f"({B}, {u.shape[1]})")
    padded = _zero_bordered(image)
    base, offsets, weights = _bilinear_taps(u, v, H, W, padding)
    base = base[:, None, :].expand(B, C, -1)
    out = torch.gather(padded, 2, base) * weights[0][:, None]
    for o, w in zip(offsets[1:], weights[1:]):
        out = out + torch.gather(padded, 2, base + o) * w[:, None]
    return out


def _motion_in_pixels(K: torch.Tensor, T_src_tgt: torch.Tensor, dtype: torch.dtype
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 3, 3) intrinsics and (..., 4, 4) motions -> ``(K R K^-1 - I, K t)`` as (..., 3, 3)
    and (..., 3, 1) in ``dtype``, the two parts of the pixel displacement
    ``K (R D K^-1 p + t) - D p = (K R K^-1 - I)(D p) + K t`` (see :func:`inverse_warp`).

    ``K R K^-1 - I`` is formed as ``K (R - I) K^-1`` (float64), so identity motion gives a
    displacement of exactly zero on any CPU, hence an exact no-op warp (``K K^-1 - I`` leaves
    a ~1e-15 residual of the inverse that only rounding happens to absorb)."""
    K64 = K.double()
    eye = torch.eye(3, dtype=torch.float64, device=K.device)
    M = (K64 @ (T_src_tgt[..., :3, :3].double() - eye) @ torch.linalg.inv(K64)).to(dtype)
    Kt = (K64 @ T_src_tgt[..., :3, 3:4].double()).to(dtype)
    return M, Kt


def _displaced_uv(pix_xy: torch.Tensor, d: torch.Tensor, delta: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Source-image coordinates of target pixels ``pix_xy`` at depth ``d`` moved by the
    displacement ``delta`` (the channel axis is 1: (N, 2, ...), (N, 1, ...), (N, 3, ...)):
    ``uv = p + (delta_xy - p * delta_z) / z`` with ``z = d + delta_z``. Returns ``(uv, z)``;
    points at or behind the source camera get a tiny positive depth in the division, so they
    project far outside (callers test ``z > 0``)."""
    z = d + delta[:, 2:3]
    uv = pix_xy + (delta[:, :2] - pix_xy * delta[:, 2:3]) / z.clamp_min(1e-7)
    return uv, z


def _sample_displaced(source: torch.Tensor, pix: torch.Tensor, d: torch.Tensor,
                      delta: torch.Tensor, padding: str, compute_valid: bool
                      ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Sample ``source`` where target pixels ``pix`` (1, 3, HW) at depth ``d`` (B, 1, HW) land
    after the camera-frame displacement ``delta`` (B, 3, HW) (in pixel-scaled units, see
    :func:`inverse_warp`); returns the warped image and the validity mask."""
    B, C, H, W = source.shape
    # Points at or behind the source camera sample zeros (or the border), flagged invalid.
    uv, z = _displaced_uv(pix[:, :2], d, delta)
    u, v = uv[:, 0], uv[:, 1]
    warped = bilinear_sample(source, u, v, padding).view(B, C, H, W)
    if not compute_valid:
        return warped, None
    # A pixel-centre coordinate computed through a matmul can land one ulp outside the border
    # (a pixel of row 0 at v = -1e-7): the mask must not depend on that last bit, so the
    # border test has a small tolerance. The sampled values are not affected.
    tol = VALID_BORDER_TOLERANCE_PX
    inside = ((u >= -tol) & (u <= W - 1 + tol) & (v >= -tol) & (v <= H - 1 + tol)
              & (z[:, 0] > 0))
    return warped, inside.view(B, 1, H, W).to(source.dtype)


def _displaced_grid(depth_target: torch.Tensor, T_src_tgt: torch.Tensor, K: torch.Tensor,
                    dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every target pixel of depth_target (B, 1, H, W) and its displacement under T_src_tgt
    (B, 4, 4) and K (B, 3, 3): ``(pix (1, 3, H*W), depth (B, 1, H*W), delta (B, 3, H*W))`` in
    ``dtype`` (see :func:`_motion_in_pixels`)."""
    B, _, H, W = depth_target.shape
    M, Kt = _motion_in_pixels(K, T_src_tgt, dtype)
    pix = pixel_grid(H, W, dtype, depth_target.device).view(1, 3, H * W)
    d = depth_target.reshape(B, 1, H * W).to(dtype)
    return pix, d, M @ (pix * d) + Kt


def inverse_warp(
    source: torch.Tensor,
    depth_target: torch.Tensor,
    T_src_tgt: torch.Tensor,
    K: torch.Tensor,
    padding: Literal["zeros", "border"] = "zeros",
    compute_valid: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Inverse-warp ``source`` into the target view (view synthesis, struct2depth Eq. 1).

    Every target pixel ``p`` is lifted with its depth, moved into the source camera and sampled:
    ``I_hat(p) = I_src< pi(K T_src_tgt D_tgt(p) K^-1 p) >`` (bilinear, differentiable in image,
    depth and pose).

    source (B, C, H, W); depth_target (B, 1, H, W); T_src_tgt (B, 4, 4) (maps target-camera points
    into the source camera); K (B, 3, 3), shared by both views, in pixels of these tensors.
    Returns ``(warped (B, C, H, W), valid (B, 1, H, W))`` where ``valid`` is 1.0 for pixels that
    land inside the source image (within the outermost pixel centres, give or take
    ``VALID_BORDER_TOLERANCE_PX``) with positive source depth.
    Identity motion reproduces the image exactly (bit for bit). With ``compute_valid=False``
    the mask is skipped and ``None`` returned in its place (saves time when it is unused).
    """
    _check(source, "source", (None, None, None, None), "(B, C, H, W)")
    B, _C, H, W = source.shape
    _check(depth_target, "depth_target", (B, 1, H, W), f"({B}, 1, {H}, {W})")
    _check(T_src_tgt, "T_src_tgt", (B, 4, 4), f"({B}, 4, 4)")
    _check_K(K, batch=B)
    # The projection written as the target pixel plus a displacement: identity motion is an
    # exact no-op (see _motion_in_pixels).
    pix, d, delta = _displaced_grid(depth_target, T_src_tgt, K, source.dtype)
    return _sample_displaced(source, pix, d, delta, padding, compute_valid)


def inverse_warp_pixels(
    source: torch.Tensor,
    depth_target: torch.Tensor,
    batch_index: torch.Tensor,
    pixel_index: torch.Tensor,
    T_src_tgt: torch.Tensor,
    K: torch.Tensor,
    padding: Literal["zeros", "border"] = "zeros",
) -> torch.Tensor:
    """:func:`inverse_warp` evaluated at selected target pixels only, each with its own motion.

    For sparse regions (object instances) this costs in proportion to the pixels asked for,
    not to the image. source (B, C, H, W); depth_target (B, 1, H, W); batch_index (P,) and
    pixel_index (P,) (flat ``v * W + u``) name the target pixels; T_src_tgt (P, 4, 4) the
    motion of each; K (B, 3, 3). Returns the warped values (P, C).
    """
    _check(source, "source", (None, None, None, None), "(B, C, H, W)")
    B, C, H, W = source.shape
    _check(depth_target, "depth_target", (B, 1, H, W), f"({B}, 1, {H}, {W})")
    P = batch_index.shape[0]
    _check(pixel_index, "pixel_index", (P,), f"({P},)")
    _check(T_src_tgt, "T_src_tgt", (P, 4, 4), f"({P}, 4, 4)")
    _check_K(K)
    dtype = source.dtype
    b = batch_index.long()
    q = pixel_index.long()
    M, Kt = _motion_in_pixels(K[b], T_src_tgt, dtype)
    pix = torch.stack([(q % W).to(dtype), (q // W).to(dtype), torch.ones(P, dtype=dtype,
                                                                          device=q.device)], 1)
    d = depth_target.reshape(B, H * W)[b, q].to(dtype)[:, None]
    delta = (M @ (pix * d)[:, :, None])[:, :, 0] + Kt[:, :, 0]  # P, 3
    uv, _z = _displaced_uv(pix[:, :2], d, delta)
    padded = _zero_bordered(source)
    L = padded.shape[-1]
    flat = padded.transpose(0, 1).reshape(C, B * L)  # one gather over the whole batch
    base, offsets, weights = _bilinear_taps(uv[:, 0], uv[:, 1], H, W, padding)
    base = (b * L + base)[None].expand(C, P)
    out = torch.gather(flat, 1, base) * weights[0]
    for o, w in zip(offsets[1:], weights[1:]):
        out = out + torch.gather(flat, 1, base + o) * w
    return out.transpose(0, 1)


def warp_depth(
    depth_target: torch.Tensor,
    depth_source: torch.Tensor,
    T_src_tgt: torch.Tensor,
    K: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The target's depth moved into the source camera, beside the source's own depth there
    (the two depths of SC-SfMLearner's geometry consistency, Bian et al. 2019, Eq. 5).

    Every target pixel ``p`` is lifted with its depth and moved into the source camera:
    ``X_s = T_src_tgt D_tgt(p) K^-1 p``; its ``z`` is the *computed* depth ``D_tgt->src(p)``
    (the third row of ``K`` is ``(0, 0, 1)``, so ``z`` is that of ``K X_s``), and the source's
    depth is read where ``X_s`` projects, ``D'_src(p) = D_src< pi(K X_s) >`` (bilinear), the
    same projection :func:`inverse_warp` samples images with.

    depth_target, depth_source (B, 1, H, W) (> 0, one unit); T_src_tgt (B, 4, 4) (maps target
    points into the source camera); K (B, 3, 3) shared by both views. Returns
    ``(computed (B, 1, H, W), sampled (B, 1, H, W), valid (B, 1, H, W) float 0/1)``; ``valid``:
    the pixel lands inside the source image, in front of its camera (as :func:`inverse_warp`).
    Differentiable in both depths and the motion.
    """
    _check(depth_target, "depth_target", (None, 1, None, None), "(B, 1, H, W)")
    B, _, H, W = depth_target.shape
    _check(depth_source, "depth_source", (B, 1, H, W), f"({B}, 1, {H}, {W})")
    _check(T_src_tgt, "T_src_tgt", (B, 4, 4), f"({B}, 4, 4)")
    _check_K(K, batch=B)
    pix, d, delta = _displaced_grid(depth_target, T_src_tgt, K, depth_target.dtype)
    sampled, valid = _sample_displaced(depth_source, pix, d, delta, "zeros", True)
    _uv, z = _displaced_uv(pix[:, :2], d, delta)
    return z.view(B, 1, H, W), sampled, valid
