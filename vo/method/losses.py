"""The training losses of struct2depth: photometric (L1 + SSIM, minimum over sources),
edge-aware disparity smoothness, and the object size constraint; options from later work
(monodepth2's auto-mask, SC-SfMLearner's depth consistency).

Each function computes one term of the paper's objective for a batch; weights are applied by
the caller (:mod:`vo.method.model`), so each function here is testable on hand-made cases.
"""

from __future__ import annotations

import torch

__all__ = [
    "box3",
    "depth_consistency_loss",
    "l1_error",
    "mask_heights",
    "min_over_sources",
    "size_constraint_loss",
    "smoothness_loss",
    "ssim_error",
]


def _check_pair(x: torch.Tensor, y: torch.Tensor, name: str) -> None:
    if x.dim() != 4 or x.shape != y.shape:
        raise ValueError(f"{name}: expected two (B, C, H, W) tensors of equal shape, got "
                         f"{tuple(x.shape)} and {tuple(y.shape)}")


def l1_error(reconstruction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-pixel, per-channel absolute error |I_hat - I|: (B, C, H, W) x2 -> (B, C, H, W)."""
    _check_pair(reconstruction, target, "l1_error")
    return (reconstruction - target).abs()


def box3(x: torch.Tensor) -> torch.Tensor:
    """3x3 mean without padding ("VALID"): ``F.avg_pool2d(x, 3, 1)``, as two separable sums of
    shifted views. (..., H, W) -> (..., H - 2, W - 2).

    The same values (to float rounding: each output is the same nine terms, summed in another
    order) at a fifth of avg_pool2d's CPU time and a third with its backward (torch 2.13, one
    thread, 416x128): SSIM's five poolings were a fifth of a refinement step.
    """
    h = x[..., :, :-2] + x[..., :, 1:-1] + x[..., :, 2:]
    return (h[..., :-2, :] + h[..., 1:-1, :] + h[..., 2:, :]) * (1.0 / 9.0)


def ssim_error(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Structural dissimilarity ``clip((1 - SSIM(x, y)) / 2, 0, 1)`` as in the original.

    SSIM (Wang et al. 2004) from 3x3 average pooling without padding ("VALID", :func:`box3`),
    ``c1 = 0.01^2``, ``c2 = 0.03^2``. (B, C, H, W) x2 -> (B, C, H - 2, W - 2).
    """
    _check_pair(x, y, "ssim_error")
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    mu_x = box3(x)
    mu_y = box3(y)
    sigma_x = box3(x * x) - mu_x * mu_x
    sigma_y = box3(y * y) - mu_y * mu_y
    sigma_xy = box3(x * y) - mu_x * mu_y
    ssim = ((2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)) / (
        (mu_x * mu_x + mu_y * mu_y + c1) * (sigma_x + sigma_y + c2))
    return ((1.0 - ssim) / 2.0).clamp(0.0, 1.0)


def min_over_sources(errors: torch.Tensor) -> torch.Tensor:
    """Per-pixel minimum over reconstructions from different sources.

    errors (S, B, C, H, W), one error map per source -> (B, C, H, W). The minimum (struct2depth,
    following Godard et al.'s occlusion handling) lets each pixel be explained by the source in
    which it is visible.
    """
    if errors.dim() != 5:
        raise ValueError(f"min_over_sources expects (S, B, C, H, W), got {tuple(errors.shape)}")
    return errors.min(dim=0).values


def auto_mask(reprojection: torch.Tensor, identity: torch.Tensor) -> torch.Tensor:
    """Auto-masking of stationary pixels (Godard et al. 2019, monodepth2, Eq. 5; not struct2depth).

    ``mu = [min_s pe(I_t, I_s->t) < min_s pe(I_t, I_s)]``: a pixel counts only where warping
    explains it better than not moving at all, which drops pixels that do not change between
    frames (a camera at rest, objects moving with the camera, uniform regions). reprojection,
    identity (S, B, 1, H, W) per-pixel photometric errors of the warped and of the unwarped
    sources -> (B, 1, H, W) float 0/1 (no gradient).
    """
    if reprojection.shape != identity.shape or reprojection.dim() != 5:
        raise ValueError(f"auto_mask expects two (S, B, 1, H, W) tensors, got "
                         f"{tuple(reprojection.shape)} and {tuple(identity.shape)}")
    return (reprojection.min(0).values < identity.min(0).values).to(reprojection.dtype).detach()


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` (B, C, H, W) over the pixels where ``mask`` (B, 1, H, W) is 1 (0 if none)."""
    weight = mask.expand_as(x)
    return (x * weight).sum() / weight.sum().clamp_min(1.0)


def smoothness_loss(disparity: torch.Tensor, image: torch.Tensor,
                    normalise: bool = True) -> torch.Tensor:
    """Edge-aware smoothness (struct2depth / Godard et al.): scalar.

    ``mean |d_x d| exp(-mean_c |d_x I|) + mean |d_y d| exp(-mean_c |d_y I|)`` on the disparity
    divided by its per-image mean (``normalise``), which removes the incentive to shrink depth.
    disparity (B, 1, h, w), image (B, 3, h, w) at the same resolution.
    """
    if disparity.dim() != 4 or disparity.shape[1] != 1:
        raise ValueError(f"smoothness_loss: disparity must be (B, 1, h, w), got "
                         f"{tuple(disparity.shape)}")
    if image.dim() != 4 or image.shape[0] != disparity.shape[0] or \
            image.shape[-2:] != disparity.shape[-2:]:
        raise ValueError(f"smoothness_loss: image must be (B, C, h, w) matching disparity "
                         f"{tuple(disparity.shape)}, got {tuple(image.shape)}")
    d = disparity
    if normalise:
        d = d / d.mean(dim=(1, 2, 3), keepdim=True).clamp_min(1e-7)
    d_dx = (d[..., :, :-1] - d[..., :, 1:]).abs()
    d_dy = (d[..., :-1, :] - d[..., 1:, :]).abs()
    w_x = torch.exp(-(image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True))
    w_y = torch.exp(-(image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True))
    return (d_dx * w_x).mean() + (d_dy * w_y).mean()


def mask_heights(masks: torch.Tensor) -> torch.Tensor:
    """Pixel height of each mask: ``y_max - y_min + 1`` over its rows, 0 for an empty mask.

    masks (B, M, H, W) bool -> (B, M) float. (The original used ``y_max - y_min``, which is 0
    for a one-row mask; the +1 counts the rows the mask spans.)
    """
    if masks.dim() != 4:
        raise ValueError(f"mask_heights expects (B, M, H, W), got {tuple(masks.shape)}")
    rows = masks.any(dim=-1)  # B, M, H
    H = rows.shape[-1]
    first = rows.float().argmax(dim=-1)
    last = H - 1 - rows.flip(-1).float().argmax(dim=-1)
    present = rows.any(dim=-1)
    return torch.where(present, (last - first + 1).float(), torch.zeros_like(first).float())


def size_constraint_loss(depth: torch.Tensor, masks: torch.Tensor, heights_prior: torch.Tensor,
                         fy: torch.Tensor, valid: torch.Tensor | None = None,
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Object size constraint (struct2depth, Sec. 3.2).

    For instance j with mask ``m_j`` of pixel height ``h_j`` and height prior ``p_j`` (of its
    class): ``D_approx = f_y p_j / h_j`` and
    ``L_j = mean_{m_j} | D / mean(D) - D_approx / mean(D) |``,
    where ``mean(D)`` is the mean depth over the whole image (as in the original code: it makes
    the loss invariant to the global scale of depth, so it cannot be lowered by shrinking).

    depth (B, 1, H, W); masks (B, M, H, W) bool; heights_prior (B, M) (per instance, already
    looked up by class); fy (B,); valid (B, M) bool or None (default: non-empty masks).
    Returns ``(loss, per_instance)``: the mean of ``L_j`` over valid instances (0 when there
    are none, still connected to the graph) and the (B, M) per-instance values (0 where invalid).
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"size_constraint_loss: depth must be (B, 1, H, W), got "
                         f"{tuple(depth.shape)}")
    B, _, H, W = depth.shape
    if masks.dim() != 4 or masks.shape[0] != B or masks.shape[-2:] != (H, W):
        raise ValueError(f"size_constraint_loss: masks must be (B, M, H, W) = ({B}, M, {H}, {W}),"
                         f" got {tuple(masks.shape)}")
    M = masks.shape[1]
    if heights_prior.shape != (B, M):
        raise ValueError(f"size_constraint_loss: heights_prior must be ({B}, {M}), got "
                         f"{tuple(heights_prior.shape)}")
    if fy.shape != (B,):
        raise ValueError(f"size_constraint_loss: fy must be ({B},), got {tuple(fy.shape)}")
    masks = masks.bool()
    heights = mask_heights(masks)
    count = masks.flatten(2).sum(-1).to(depth.dtype)
    ok = count > 0
    if valid is not None:
        ok = ok & valid.bool()
    approx = fy[:, None] * heights_prior / heights.clamp_min(1.0)  # B, M
    mean_depth = depth.mean(dim=(1, 2, 3)).clamp_min(1e-7)  # B
    err = (depth - approx[:, :, None, None]).abs() * masks.to(depth.dtype)  # B, M, H, W
    per_instance = err.flatten(2).sum(-1) / count.clamp_min(1.0) / mean_depth[:, None]
    per_instance = torch.where(ok, per_instance, torch.zeros_like(per_instance))
    n = ok.sum()
    loss = per_instance.sum() / n.clamp_min(1).to(depth.dtype)
    return loss, per_instance


def depth_consistency_loss(computed: torch.Tensor, sampled: torch.Tensor,
                           valid: torch.Tensor | None = None, align_scale: bool = False,
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Geometry consistency of two views' depths (Bian et al. 2019, SC-SfMLearner, Eq. 5-6).

    ``D_diff(p) = |D_k->s(p) - D'_s(p)| / (D_k->s(p) + D'_s(p))`` and
    ``L_GC = mean_{valid p} D_diff(p)``, where ``computed`` is ``D_k->s``, frame k's depth
    moved into view s (the ``z`` of ``T_s_k D_k(p) K^-1 p``) and ``sampled`` is ``D'_s``, view
    s's predicted depth read where that point projects (:func:`vo.method.geometry.warp_depth`). The
    normalised difference lies in [0, 1) and is 0 exactly where the two agree; it is
    invariant to a common scale of both.

    Mean-normalised depth (``depth_normalisation: mean``): each frame's depth is divided by
    its own per-image mean, so ``D_k`` (hence ``D_k->s``, whose unit the motion's translation
    shares) and ``D_s`` are in different units, whose ratio is that of the two frames' true
    mean depths (it changes as the camera approaches the scene or near objects leave the
    view). The paper's term would then penalise a correct pair by ``|r - 1| / (r + 1)`` and
    push the depth net to distort its structure to equalise the means. With ``align_scale``
    ``D'_s`` is first multiplied by the per-image ratio ``s = sum_valid D_k->s / sum_valid D'_s``
    (detached): the term then compares the *shape* of the two depths (the structural part of
    the consistency), not SC-SfMLearner's scale consistency across frames, which a
    mean-normalised network cannot express through its depth (its per-frame unit is fixed by
    the normalisation). Without normalisation (``align_scale`` False) it is the paper's term.

    computed, sampled (B, 1, H, W) > 0 where valid; valid (B, 1, H, W) 0/1 or None (all).
    Returns ``(loss (0-dim; 0 when no pixel is valid, still in the graph), D_diff (B, 1, H, W),
    0 where invalid)``.
    """
    if computed.dim() != 4 or computed.shape[1] != 1 or computed.shape != sampled.shape:
        raise ValueError(f"depth_consistency_loss: computed and sampled must both be "
                         f"(B, 1, H, W), got {tuple(computed.shape)} and {tuple(sampled.shape)}")
    if valid is None:
        valid = torch.ones_like(computed)
    elif valid.shape != computed.shape:
        raise ValueError(f"depth_consistency_loss: valid must be {tuple(computed.shape)}, got "
                         f"{tuple(valid.shape)}")
    valid = valid.to(computed.dtype)
    if align_scale:
        num = (computed * valid).sum((1, 2, 3), keepdim=True)
        den = (sampled * valid).sum((1, 2, 3), keepdim=True)
        scale = torch.where(den > 0, num / den.clamp_min(1e-12), torch.ones_like(den))
        sampled = sampled * scale.detach()
    total = (computed + sampled).clamp_min(1e-7)
    diff = (computed - sampled).abs() / total * valid
    return diff.sum() / valid.sum().clamp_min(1.0), diff
