"""Supervised losses against synthetic ground truth (vo-synth: exact depth, camera and object poses).

Not part of struct2depth: an optional pre-training signal for from-scratch training, where the
self-supervised losses alone learn slowly (docs/training.md). Every term is written so that it
agrees with the self-supervised model's units: the networks' depth is up to scale (and, with
``depth_normalisation="mean"``, divided by its per-image mean), so

* depth is compared **scale-invariantly** (Eigen et al. 2014, Eq. 4 with lambda = 1: the
  variance of the log ratio ``g = log D - log D*``; see :class:`Supervision` for why not 0.85),
  and
* the same per-image scale ``s = exp(mean g)`` (the geometric mean of ``D / D*``, detached) puts
  the ground-truth translations, in metres, into the prediction's unit: ``t* s``. Pose and depth
  supervision thus teach one consistent scale, the one the photometric loss sees.

Ground truth in a batch (see :class:`vo.data.TripletDataset` with ``with_gt=True``):
``depth_gt`` (B, 1, H, W) metres of the middle frame (0 = none), ``ego_gt`` (B, 2, 4, 4)
``[T_k-1_k, T_k_k+1]``, ``gt_valid`` (B,) bool (depth and poses known), ``objects_gt``
(B, M, 2, 4, 4) ``[O_k-1, O_k+1]`` per instance (the semantics of
:mod:`vo.method.reconstruction`) and ``objects_gt_valid`` (B, M) bool.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch


@dataclass(frozen=True)
class Supervision:
    """Weights of the supervised terms (0 = off) and the scale-invariance of the depth term."""

    depth: float = 0.0
    ego: float = 0.0
    objects: float = 0.0
    # 1 (default): fully scale-invariant, the variance of the log ratio. Eigen's 0.85 keeps
    # (1 - lambda) mean(g)^2, which a mean-normalised net cannot lower by its scale; it can only
    # lower it by flattening its depth (mean(log D) - log mean(D) <= 0, 0 for a constant map),
    # a pull towards blobs. Use < 1 only for a network whose depth carries its own scale.
    depth_lambda: float = 1.0
    rotation_weight: float = 1.0  # relative to translation inside the pose terms

    @property
    def active(self) -> bool:
        return self.depth > 0 or self.ego > 0 or self.objects > 0

    @classmethod
    def from_dict(cls, d: dict | None) -> Supervision:
        if not d:
            return cls()
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"supervision: unknown keys {unknown}; known {sorted(known)}")
        values = {}
        for key, value in d.items():
            if (not isinstance(value, (int, float)) or isinstance(value, bool)
                    or not math.isfinite(value) or value < 0):
                raise ValueError(f"supervision.{key} must be a finite number >= 0, got {value!r}")
            values[key] = float(value)
        if values.get("depth_lambda", 1.0) > 1:
            raise ValueError(f"supervision.depth_lambda must be in [0, 1], got "
                             f"{values['depth_lambda']}")
        return cls(**values)


def scale_invariant_depth_loss(depth: torch.Tensor, depth_gt: torch.Tensor,
                               valid: torch.Tensor | None = None, lam: float = 1.0,
                               min_pixels: int = 16) -> tuple[torch.Tensor, torch.Tensor,
                                                               torch.Tensor]:
    """Eigen et al.'s scale-invariant log loss, per image, and the scale that aligns the two.

    depth (B, 1, H, W) > 0 predicted; depth_gt (B, 1, H, W) metres, <= 0 or non-finite = none;
    valid (B,) bool: images allowed to contribute (default all). Per image with at least
    ``min_pixels`` valid pixels: ``g = log depth - log depth_gt``, loss
    ``mean(g^2) - lam * mean(g)^2``; ``scale = exp(mean(g))`` (so ``depth ~ scale * depth_gt``).
    Returns ``(loss averaged over the contributing images (0 if none), scale (B,) detached,
    used (B,) bool)``.
    """
    if depth.shape != depth_gt.shape or depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth and depth_gt must both be (B, 1, H, W), got "
                         f"{tuple(depth.shape)} and {tuple(depth_gt.shape)}")
    B = depth.shape[0]
    pix = torch.isfinite(depth_gt) & (depth_gt > 0)
    count = pix.flatten(1).sum(-1)
    used = count >= min_pixels
    if valid is not None:
        used = used & valid.to(torch.bool)
    safe_gt = torch.where(pix, depth_gt, torch.ones_like(depth_gt))
    g = torch.where(pix, torch.log(depth.clamp_min(1e-6)) - torch.log(safe_gt),
                    torch.zeros_like(depth))
    n = count.clamp_min(1).to(depth.dtype)
    mean_g = g.flatten(1).sum(-1) / n
    mean_g2 = (g * g).flatten(1).sum(-1) / n
    per_image = mean_g2 - lam * mean_g * mean_g
    scale = torch.where(used, torch.exp(mean_g.detach()), torch.ones(B, dtype=depth.dtype,
                                                                     device=depth.device))
    if not bool(used.any()):
        return depth.new_zeros(()), scale, used
    return per_image[used].mean(), scale, used


def pose_loss(T_pred: torch.Tensor, T_gt: torch.Tensor, scale: torch.Tensor,
              valid: torch.Tensor, rotation_weight: float = 1.0) -> torch.Tensor:
    """L1 between predicted and ground-truth rigid motions, in the prediction's unit.

    T_pred, T_gt (N, K, 4, 4); scale (N,) multiplies the ground-truth translations (metres ->
    the prediction's unit); valid (N,) bool. Per motion: ``sum |t - scale t*|`` plus
    ``rotation_weight * sum |R - R*|`` (entries of the matrices: smooth at R = R*, where the
    angle's gradient is not). Mean over the valid motions (0 if none).
    """
    if T_pred.shape != T_gt.shape or T_pred.shape[-2:] != (4, 4):
        raise ValueError(f"T_pred and T_gt must both be (N, K, 4, 4), got "
                         f"{tuple(T_pred.shape)} and {tuple(T_gt.shape)}")
    valid = valid.to(torch.bool)
    if not bool(valid.any()):
        return T_pred.new_zeros(())
    Tp, Tg, s = T_pred[valid], T_gt[valid].to(T_pred.dtype), scale[valid].to(T_pred.dtype)
    t_err = (Tp[..., :3, 3] - s[:, None, None] * Tg[..., :3, 3]).abs().sum(-1)
    r_err = (Tp[..., :3, :3] - Tg[..., :3, :3]).abs().sum((-2, -1))
    return (t_err + rotation_weight * r_err).mean()


def supervised_terms(batch, sup: Supervision, depth, ego, O, idx_b, idx_j) -> dict:
    """Weighted supervised terms of one batch (``sup`` as
    :meth:`vo.method.model.Struct2Depth.forward` takes it); the ground-truth translations are
    put into the prediction's unit by the depth's scale."""
    for key in ("depth_gt", "ego_gt", "gt_valid"):
        if key not in batch:
            raise ValueError(f"supervision needs batch[{key!r}] (a dataset built with "
                             f"with_gt=True); the batch has {sorted(batch)}")
    valid = batch["gt_valid"].to(torch.bool)
    depth_loss, scale, used = scale_invariant_depth_loss(
        depth, batch["depth_gt"].to(depth.dtype), valid, lam=sup.depth_lambda)
    terms = {}
    if sup.depth > 0:
        terms["sup_depth"] = sup.depth * depth_loss
    if sup.ego > 0:
        terms["sup_ego"] = sup.ego * pose_loss(ego, batch["ego_gt"], scale, used,
                                               sup.rotation_weight)
    if sup.objects > 0:
        zero = depth.new_zeros(())
        if O is None or idx_b is None or idx_b.numel() == 0 or "objects_gt" not in batch:
            terms["sup_objects"] = zero
        else:
            ok = batch["objects_gt_valid"][idx_b, idx_j].to(torch.bool) & used[idx_b]
            terms["sup_objects"] = sup.objects * pose_loss(
                O, batch["objects_gt"][idx_b, idx_j], scale[idx_b], ok, sup.rotation_weight)
    return terms
