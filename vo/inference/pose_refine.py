"""Direct photometric refinement of one pair's ego-motion on learned depth (``vo-run
--pose-refine STEPS``).

The network (or the geometric back-end, :mod:`vo.inference.geometric`) gives ``T_k_k+1``; this module
adjusts its six parameters, and nothing else, so that frame k+1 warped into frame k with frame
k's depth matches frame k: the direct image alignment of DSO (Engel et al. 2017) and D3VO
(Yang et al. 2020) on the network's depth, with the photometric error of training
(struct2depth Eq. 1-3, :mod:`vo.method.losses`). The network's weights are not touched (compare
:mod:`vo.inference.refine`, the paper's online refinement, which adapts them and costs a backward pass
through both networks per step).

Warp (struct2depth Eq. 1, :func:`vo.method.geometry.inverse_warp`): the target is frame k (its
depth is known), the source is k+1, so the motion the warp needs is ``T_src_tgt = T_k+1_k =
T_k_k+1^-1``: ``I_hat_k(p) = I_k+1< pi(K T_k+1_k D_k(p) K^-1 p) >``.

Objective (the training loss's mix, masked to pixels that land inside frame k+1 and have a
positive finite depth): ``E(T) = l1_weight * mean_valid |I_hat_k - I_k| + ssim_weight *
mean_valid (1 - SSIM(I_hat_k, I_k)) / 2``, SSIM's 3x3 windows counted where all nine pixels
are valid.

Update: a left perturbation of the source camera, ``T_k+1_k <- exp(xi) T_k+1_k`` with ``xi =
[t, r]`` (:func:`vo.method.geometry.se3_exp`), by one of two solvers:

- ``"gn"`` (default): Gauss-Newton / Levenberg-Marquardt on the per-pixel photometric
  residual ``r(p) = I_hat_k(p) - I_k(p)`` with Huber weights (IRLS; the L1 part of ``E``),
  the analytic Jacobian ``dr/dxi = grad I_k+1(uv) . d pi / dX . [I | -[X]_x]`` (``X`` the
  point in camera k+1). Each step is accepted only where ``E`` itself (SSIM included)
  decreases; otherwise the damping grows and the step is retried (the next iteration).
  Translation and depth share a unit, so the solver has no scale to tune.
- ``"adam"``: Adam on ``E`` through autograd, the translation measured in units of the median
  depth (so one learning rate fits metres and mean-normalised units alike).

Either way the pose returned is the evaluated one of lowest ``E``; where none beats the
initial pose the initial pose is returned unchanged and ``info.improved`` is False: the
refinement never returns a pose of higher photometric loss than the one it was given.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F

from vo.inference.options import PoseRefineOptions
from vo.method.geometry import (
    GeometryShapeError,
    inverse_warp,
    invert,
    pixel_grid,
    pyramid_intrinsics,
    se3_exp,
)
from vo.method.losses import box3, l1_error, ssim_error

__all__ = [
    "METHODS",
    "PoseRefineConfig",
    "PoseRefineInfo",
    "PoseRefineStats",
    "pair_photometric_loss",
    "refine_pair_pose",
]

METHODS = ("gn", "adam")
DOFS = ("se3", "so3")

#: fewer valid pixels than this fraction of the image: the pair is not refined
MIN_VALID_FRACTION = 0.2


@dataclass
class PoseRefineInfo:
    """What :func:`refine_pair_pose` did to one pair."""

    method: str
    steps: int                 # iterations run (over all pyramid levels)
    accepted: int = 0          # iterations whose pose lowered the loss (GN) / improved the best
    loss_initial: float = float("nan")
    loss_final: float = float("nan")
    improved: bool = False     # False: the initial pose is returned unchanged
    reason: str = ""           # why it was kept, where it was
    valid_fraction: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class PoseRefineStats:
    """run.json's summary of every pair's :class:`PoseRefineInfo` (the ``pose.refine``
    section): how many pairs the refinement improved, how many it kept and why."""

    steps: int = 0
    method: str = "gn"
    levels: int = 1
    pairs: int = 0
    improved: int = 0
    kept: int = 0
    kept_reasons: dict | None = None
    loss_ratio_median: float | None = None  # final / initial loss over the pairs
    ms_per_pair: float | None = None

    def __post_init__(self) -> None:
        self._ratios: list[float] = []
        self._seconds = 0.0
        self.kept_reasons = dict(self.kept_reasons or {})

    def add(self, info: PoseRefineInfo, seconds: float = 0.0) -> None:
        self.pairs += 1
        self._seconds += seconds
        if info.improved:
            self.improved += 1
        else:
            self.kept += 1
            self.kept_reasons[info.reason] = self.kept_reasons.get(info.reason, 0) + 1
        if info.loss_initial > 0 and info.loss_final == info.loss_final:
            self._ratios.append(info.loss_final / info.loss_initial)

    def to_dict(self) -> dict:
        out = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        if self._ratios:
            out["loss_ratio_median"] = float(torch.tensor(self._ratios).median())
        if self.pairs:
            out["ms_per_pair"] = 1000.0 * self._seconds / self.pairs
        return out


# ----------------------------------------------------------------------------------- loss


def pair_photometric_loss(target: torch.Tensor, warped: torch.Tensor, valid: torch.Tensor,
                          l1_weight: float = 0.85, ssim_weight: float = 0.15) -> torch.Tensor:
    """The training loss's photometric mix on one warped pair, masked: 0-dim tensor.

    ``l1_weight * mean_valid |warped - target| + ssim_weight * mean_valid' ssim_error``, where
    ``valid'`` keeps the SSIM windows (3x3, :func:`vo.method.losses.ssim_error`) whose nine pixels are
    all valid. target, warped (B, C, H, W); valid (B, 1, H, W) 0/1. ``inf`` where no pixel is
    valid (so an empty overlap never counts as an improvement).
    """
    if target.dim() != 4 or warped.shape != target.shape:
        raise GeometryShapeError(f"pair_photometric_loss: target and warped must both be "
                                 f"(B, C, H, W), got {tuple(target.shape)} and "
                                 f"{tuple(warped.shape)}")
    if valid.shape != (target.shape[0], 1, *target.shape[2:]):
        raise GeometryShapeError(f"pair_photometric_loss: valid must be "
                                 f"{(target.shape[0], 1, *target.shape[2:])}, got "
                                 f"{tuple(valid.shape)}")
    C = target.shape[1]
    n = valid.sum()
    if float(n) == 0:
        return target.new_tensor(float("inf"))
    l1 = (l1_error(warped, target) * valid).sum() / (n * C)
    v_ssim = (box3(valid) > 1.0 - 1e-6).to(valid.dtype)
    n_ssim = v_ssim.sum().clamp_min(1.0)
    ssim = (ssim_error(warped, target) * v_ssim).sum() / (n_ssim * C)
    return l1_weight * l1 + ssim_weight * ssim


# ------------------------------------------------------------------------------- helpers


def _as_batch(x: torch.Tensor, name: str, tail: tuple, what: str) -> torch.Tensor:
    """``x`` of shape ``tail`` or (1, *tail) -> (1, *tail)."""
    if not isinstance(x, torch.Tensor):
        raise GeometryShapeError(f"{name} must be a torch.Tensor of shape {what}, got {type(x)}")
    if tuple(x.shape) == tail:
        return x[None]
    if x.dim() == len(tail) + 1 and x.shape[0] == 1 and tuple(x.shape[1:]) == tail:
        return x
    raise GeometryShapeError(f"{name} must have shape {what}, got {tuple(x.shape)}")


def _downsample(image: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, K: torch.Tensor,
                level: int):
    """Pyramid level ``level`` (size / 2**level) of an image (1, C, H, W), its depth and
    usable-pixel mask (1, 1, H, W) and intrinsics (1, 3, 3); a depth is averaged over the
    usable pixels of each block only."""
    if level == 0:
        return image, depth, mask, K
    f = 2 ** level
    img = F.avg_pool2d(image, f)
    num = F.avg_pool2d(depth * mask, f)
    den = F.avg_pool2d(mask, f)
    d = torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num))
    return img, d, (den > 0.999).to(mask.dtype), pyramid_intrinsics(K, level)


def _gradients(image: torch.Tensor) -> torch.Tensor:
    """Central-difference image gradients: (1, C, H, W) -> (1, 2C, H, W), d/du then d/dv."""
    p = F.pad(image, (1, 1, 1, 1), mode="replicate")
    gu = (p[..., 1:-1, 2:] - p[..., 1:-1, :-2]) * 0.5
    gv = (p[..., 2:, 1:-1] - p[..., :-2, 1:-1]) * 0.5
    return torch.cat([gu, gv], dim=1)


class _Level:
    """One pyramid level of the problem: what the loss and the GN step need."""

    def __init__(self, image_k, image_k1, depth, mask, K, l1_weight, ssim_weight, stride=1):
        self.image_k, self.image_k1, self.depth, self.mask, self.K = (
            image_k, image_k1, depth, mask, K)
        self.l1_weight, self.ssim_weight = l1_weight, ssim_weight
        _, C, H, W = image_k.shape
        self.C, self.H, self.W = C, H, W
        # points of camera k (3, N) at the usable pixels, and their target values (C, N)
        pix = pixel_grid(H, W, torch.float64, image_k.device).view(3, H * W)
        use = mask[0, 0] > 0
        if stride > 1:
            use = use.clone()
            keep = torch.zeros_like(use)
            keep[::stride, ::stride] = True
            use &= keep
        use = use.reshape(-1)
        self.index = use.nonzero()[:, 0]
        Kd = K[0].double()
        self.X = (torch.linalg.inv(Kd) @ pix[:, self.index]) * depth.view(-1)[self.index].double()
        self.target = image_k.view(C, -1)[:, self.index]
        self.stack = torch.cat([image_k1, _gradients(image_k1)], dim=1)  # values, d/du, d/dv

    def loss(self, T_k1_k: torch.Tensor):
        """(E, valid fraction) at ``T_k1_k`` (1, 4, 4), float64."""
        warped, valid = inverse_warp(self.image_k1, self.depth, T_k1_k.to(self.depth.dtype),
                                     self.K)
        valid = valid * self.mask
        e = pair_photometric_loss(self.image_k, warped, valid, self.l1_weight,
                                  self.ssim_weight)
        return e, float(valid.mean())

    def gn_system(self, T_k1_k: torch.Tensor, huber: float):
        """The IRLS normal equations ``(J^T W J, J^T W r)`` (6, 6), (6,) at ``T_k1_k``."""
        from vo.method.geometry import bilinear_sample

        T = T_k1_k[0].double()
        X1 = T[:3, :3] @ self.X + T[:3, 3:4]  # 3, N in camera k+1
        z = X1[2]
        Kd = self.K[0].double()
        fx, fy, cx, cy = Kd[0, 0], Kd[1, 1], Kd[0, 2], Kd[1, 2]
        zs = z.clamp_min(1e-9)
        u = fx * X1[0] / zs + cx
        v = fy * X1[1] / zs + cy
        ok = (z > 1e-9) & (u >= 0) & (u <= self.W - 1) & (v >= 0) & (v <= self.H - 1)
        if int(ok.sum()) < 6:
            return None
        dt = self.stack.dtype
        X1, u, v = X1[:, ok].to(dt), u[ok].to(dt), v[ok].to(dt)
        s = bilinear_sample(self.stack, u[None], v[None])[0]  # 3C, n: values, d/du, d/dv
        C = self.C
        r = s[:C] - self.target[:, ok]                 # C, n
        gu, gv = s[C:2 * C], s[2 * C:]                 # C, n
        x, y, iz = X1[0], X1[1], 1.0 / X1[2]
        fx, fy = float(fx), float(fy)
        xz, yz = x * iz, y * iz
        # d(u, v)/dX1 (2 x 3) times dX1/dxi = [I | -[X1]_x] (3 x 6), written out per point
        du = torch.stack([fx * iz, torch.zeros_like(iz), -fx * xz * iz,
                          -fx * xz * yz, fx * (1 + xz * xz), -fx * yz], 0)  # 6, n
        dv = torch.stack([torch.zeros_like(iz), fy * iz, -fy * yz * iz,
                          -fy * (1 + yz * yz), fy * xz * yz, fy * xz], 0)
        J = (gu[:, None] * du[None] + gv[:, None] * dv[None]).permute(1, 0, 2).reshape(6, -1)
        r = r.reshape(-1)
        a = r.abs()
        w = torch.where(a <= huber, torch.ones_like(a), huber / a.clamp_min(1e-12))  # IRLS
        Jw = J * w
        # float32 products (the pair's 6x6 system needs no more), solved in float64
        return (Jw @ J.T).double(), (Jw @ r).double()


def _check_inputs(image_k, image_k1, depth_k, K, T_k_k1_init, mask):
    if not isinstance(image_k, torch.Tensor) or image_k.dim() != 4 or image_k.shape[0] != 1:
        got = tuple(image_k.shape) if isinstance(image_k, torch.Tensor) else type(image_k)
        raise GeometryShapeError(f"refine_pair_pose: image_k must have shape (1, C, H, W), "
                                 f"got {got}")
    H, W = image_k.shape[-2:]
    if not isinstance(image_k1, torch.Tensor) or tuple(image_k1.shape) != tuple(image_k.shape):
        got = tuple(image_k1.shape) if isinstance(image_k1, torch.Tensor) else type(image_k1)
        raise GeometryShapeError(f"refine_pair_pose: image_k1 must have shape "
                                 f"{tuple(image_k.shape)} (that of image_k), got {got}")
    if H < 8 or W < 8:
        raise GeometryShapeError(f"refine_pair_pose: images of at least 8x8 pixels, got {H}x{W}")
    if not isinstance(depth_k, torch.Tensor) or tuple(depth_k.shape) not in ((H, W),
                                                                             (1, 1, H, W)):
        got = tuple(depth_k.shape) if isinstance(depth_k, torch.Tensor) else type(depth_k)
        raise GeometryShapeError(f"refine_pair_pose: depth_k must have shape ({H}, {W}) or "
                                 f"(1, 1, {H}, {W}), got {got}")
    depth = depth_k
    depth = depth.reshape(1, 1, H, W)
    K = _as_batch(K, "K", (3, 3), "(3, 3) or (1, 3, 3)")
    T = _as_batch(T_k_k1_init, "T_k_k1_init", (4, 4), "(4, 4) or (1, 4, 4)")
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or mask.numel() != H * W:
            got = tuple(mask.shape) if isinstance(mask, torch.Tensor) else type(mask)
            raise GeometryShapeError(f"refine_pair_pose: mask must have shape ({H}, {W}), "
                                     f"got {got}")
        mask = mask.reshape(1, 1, H, W)
    return depth, K, T


# ----------------------------------------------------------------------------- the solver


@dataclass(frozen=True)
class PoseRefineConfig:
    """How :func:`refine_pair_pose` solves.

    ``steps``: iterations per pyramid level; ``levels``: pyramid levels, coarse to fine
    (1: the given resolution only); ``method``: ``"gn"`` (Levenberg-Marquardt on Huber-weighted
    residuals, ``huber`` in intensity units, initial ``damping`` relative to the diagonal) or
    ``"adam"`` (learning rate ``lr`` in radians and median-depth units per step).
    ``stride``: GN's normal equations from every ``stride``-th pixel of every ``stride``-th row
    (the loss that accepts a step always uses every pixel). ``dof``: ``"se3"`` all six
    parameters, ``"so3"`` the rotation only (the translation kept as given).
    ``l1_weight``, ``ssim_weight``: the photometric mix of training (struct2depth's defaults).
    """

    steps: int = 10
    method: str = "gn"
    levels: int = 1
    dof: str = "se3"
    stride: int = 1
    huber: float = 0.05
    damping: float = 1e-3
    lr: float = 1e-3
    l1_weight: float = 0.85
    ssim_weight: float = 0.15


def refine_pair_pose(image_k: torch.Tensor, image_k1: torch.Tensor, depth_k: torch.Tensor,
                     K: torch.Tensor, T_k_k1_init: torch.Tensor,
                     config: PoseRefineConfig | None = None,
                     mask: torch.Tensor | None = None) -> tuple[torch.Tensor, PoseRefineInfo]:
    """Refine ``T_k_k+1`` by direct photometric alignment of frame k+1 to frame k (see the
    module docstring), as ``config`` says (:class:`PoseRefineConfig`; None: its defaults):
    returns ``(T_k_k1 (4, 4) float64, info)``.

    image_k, image_k1 (1, C, H, W) in [0, 1] (the network's input resolution); depth_k (H, W)
    or (1, 1, H, W), frame k's depth in the unit of ``T_k_k1_init``'s translation; K (3, 3) or
    (1, 3, 3) at that resolution; T_k_k1_init (4, 4) or (1, 4, 4), maps points of camera k+1
    into camera k. ``mask`` (H, W) bool: pixels of frame k that may be used (e.g. not on
    possibly-moving objects); non-positive or non-finite depths are never used.
    The pose returned never has a higher loss (at the given resolution) than the initial one.
    """
    c = config if config is not None else PoseRefineConfig()
    steps, method, levels, dof, stride = c.steps, c.method, c.levels, c.dof, c.stride
    l1_weight, ssim_weight = c.l1_weight, c.ssim_weight
    _check_solver(method, dof, steps, levels, stride)
    depth, K, T_init = _check_inputs(image_k, image_k1, depth_k, K, T_k_k1_init, mask)
    image_k, image_k1, depth, usable, K = _usable(image_k, image_k1, depth, K, mask)
    T_init = T_init.double()
    T_k1_k = invert(T_init)
    info = PoseRefineInfo(method=method, steps=0)
    with torch.no_grad():
        fine = _Level(image_k, image_k1, depth, usable, K, l1_weight, ssim_weight, stride)
        e0, frac0 = fine.loss(T_k1_k)
    info.loss_initial = info.loss_final = float(e0)
    info.valid_fraction = frac0
    if steps == 0:
        info.reason = "no steps"
        return T_init[0], info
    if frac0 < MIN_VALID_FRACTION or not torch.isfinite(e0):
        info.reason = "too few valid pixels"
        return T_init[0], info
    best = T_k1_k
    for level in reversed(range(levels)):  # coarse to fine
        lv = fine if level == 0 else _Level(
            *_pyramid(image_k, image_k1, depth, usable, K, level), l1_weight, ssim_weight,
            stride)
        if lv.index.numel() < 6:
            continue
        if method == "gn":
            best, run, acc = _gauss_newton(lv, best, steps, c.huber, c.damping, dof)
        else:
            best, run, acc = _adam(lv, best, steps, c.lr, depth, usable, dof)
        info.steps += run
        info.accepted += acc
    return _keep_if_better(fine, best, e0, T_init, info)


def _check_solver(method: str, dof: str, steps: int, levels: int, stride: int) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if dof not in DOFS:
        raise ValueError(f"dof must be one of {', '.join(DOFS)}, got {dof!r}")
    if steps < 0 or levels < 1 or stride < 1:
        raise ValueError(f"steps must be >= 0, levels and stride >= 1, got {steps}, {levels} "
                         f"and {stride}")


def _usable(image_k, image_k1, depth, K, mask):
    """The inputs in one float dtype, the pixels that may be used (finite positive depth,
    inside ``mask``) and the depth with 1 where it may not."""
    dtype = image_k.dtype if image_k.is_floating_point() else torch.float32
    image_k, image_k1 = image_k.to(dtype), image_k1.to(dtype)
    depth, K = depth.to(dtype), K.to(dtype)
    usable = (torch.isfinite(depth) & (depth > 0)).to(dtype)
    if mask is not None:
        usable = usable * mask.to(dtype)
    depth = torch.where(usable > 0, depth, torch.ones_like(depth))
    return image_k, image_k1, depth, usable, K


def _keep_if_better(fine, best, e0, T_init, info: PoseRefineInfo):
    """``(T_k_k1, info)``: the refined pose where its loss at full resolution is lower than the
    initial ``e0``, else the initial pose."""
    with torch.no_grad():
        e1, frac1 = fine.loss(best)
    if not (float(e1) < float(e0)):
        info.reason = "loss did not decrease"
        return T_init[0], info
    info.improved = True
    info.loss_final = float(e1)
    info.valid_fraction = frac1
    return invert(best)[0], info


def _pyramid(image_k, image_k1, depth, usable, K, level):
    img_k, d, m, Kl = _downsample(image_k, depth, usable, K, level)
    img_k1 = F.avg_pool2d(image_k1, 2 ** level)
    d = torch.where(m > 0, d, torch.ones_like(d))
    return img_k, img_k1, d, m, Kl


def _gauss_newton(lv: _Level, T_k1_k: torch.Tensor, steps: int, huber: float, damping: float,
                  dof: str = "se3"):
    """Levenberg-Marquardt on one level: (best T_k1_k, iterations run, accepted)."""
    with torch.no_grad():
        e_best, _ = lv.loss(T_k1_k)
        lam, accepted, run = damping, 0, 0
        system = lv.gn_system(T_k1_k, huber)
        for _ in range(steps):
            run += 1
            if system is None:
                break
            Hm, g = system
            if dof == "so3":  # the rotation's block alone: translation held
                Hm, g = Hm[3:, 3:], g[3:]
            A = Hm + lam * torch.diag(torch.diagonal(Hm).clamp_min(1e-12))
            try:
                xi = -torch.linalg.solve(A, g)
            except RuntimeError:  # singular (a textureless overlap)
                break
            if dof == "so3":
                xi = torch.cat([xi.new_zeros(3), xi])
            cand = se3_exp(xi[None]) @ T_k1_k
            e, _ = lv.loss(cand)
            if float(e) < float(e_best):
                T_k1_k, e_best, accepted = cand, e, accepted + 1
                lam = max(lam / 3.0, 1e-7)
                system = lv.gn_system(T_k1_k, huber)
            else:
                lam *= 10.0
    return T_k1_k, run, accepted


def _adam(lv: _Level, T_k1_k: torch.Tensor, steps: int, lr: float, depth, usable,
          dof: str = "se3"):
    """Adam on the loss itself: (best T_k1_k, iterations run, improvements of the best)."""
    d = depth[usable > 0]
    scale = float(d.median()) if d.numel() else 1.0
    xi = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    scale = 0.0 if dof == "so3" else scale
    unit = torch.tensor([scale] * 3 + [1.0] * 3, dtype=torch.float64)
    opt = torch.optim.Adam([xi], lr=lr)
    with torch.no_grad():
        e_best, _ = lv.loss(T_k1_k)
    best, improved = T_k1_k, 0
    for _ in range(steps):
        T = se3_exp(xi * unit) @ T_k1_k
        e, _ = lv.loss(T)
        if float(e.detach()) < float(e_best):
            e_best, best, improved = e.detach(), T.detach(), improved + 1
        opt.zero_grad()
        e.backward()
        opt.step()
    with torch.no_grad():  # the pose after the last update
        T = se3_exp(xi * unit) @ T_k1_k
        e, _ = lv.loss(T)
        if float(e) < float(e_best):
            best, improved = T, improved + 1
    return best, steps, improved


# ---------------------------------------------------------------------------- vo-run glue


class PairPoseRefiner:
    """``vo-run --pose-refine STEPS``'s glue: each pair's final motion (the network's or the
    geometric back-end's) refined on the network-resolution frames the run holds (a
    :class:`vo.inference.engine.FrameSource`'s ``cache``: frames k and k+1 are both still there when
    pair k is emitted, which is right after the triplet centred at k+1) and frame k's depth in
    the run's unit (the engine's, as it wrote it).
    Pixels on instance masks (possibly-moving objects), where the run has them, are not used.
    """

    def __init__(self, source, K: torch.Tensor, steps: int,
                 options: PoseRefineOptions | None = None) -> None:
        o = options if options is not None else PoseRefineOptions()
        if o.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {o.method!r}")
        self.source, self.steps, self.method, self.levels = source, steps, o.method, o.levels
        self.config = PoseRefineConfig(steps=steps, method=o.method, levels=o.levels, dof=o.dof,
                                       stride=o.stride)
        self.K = K.detach().float().cpu().reshape(3, 3)
        self.stats = PoseRefineStats(steps=steps, method=o.method, levels=o.levels)

    def pair(self, k: int, T_k_k1, depth_k):
        """``T_k_k+1`` (4, 4) numpy refined, or as given where the loss did not decrease."""
        import time

        import numpy as np

        if k not in self.source.cache or k + 1 not in self.source.cache:
            raise RuntimeError(f"internal error: --pose-refine needs frames {k} and {k + 1}, "
                               f"the run holds {sorted(self.source.cache)}")
        image_k, ids_k = self.source.cache[k]
        image_k1 = self.source.cache[k + 1][0]
        depth = torch.as_tensor(np.asarray(depth_k), dtype=torch.float32)
        mask = torch.from_numpy(np.asarray(ids_k) == 0) if ids_k is not None else None
        t0 = time.perf_counter()
        T, info = refine_pair_pose(image_k[None].float().cpu(), image_k1[None].float().cpu(),
                                   depth, self.K, torch.as_tensor(np.asarray(T_k_k1)),
                                   self.config, mask=mask)
        self.stats.add(info, time.perf_counter() - t0)
        return T.numpy() if info.improved else np.asarray(T_k_k1)

    def summary(self) -> dict:
        return {**self.stats.to_dict(),
                "options": {"stride": self.config.stride, "dof": self.config.dof}}
