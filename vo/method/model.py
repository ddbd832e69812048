"""struct2depth for one triplet: the networks wired through the geometry into the training loss.

A training batch is a dict (see ``vo.data.TripletDataset``):

- ``images`` float (B, 3, 3, H, W): frames (k-1, k, k+1) in [0, 1];
- ``K`` float (B, 3, 3) at the network size;
- motion mode only: ``masks`` int64 (B, 3, H, W) instance ids aligned over the triplet (0 =
  background) and ``instance_classes`` int64 (B, M) class id of instance ``j + 1`` (-1 = none).

Frame names (DESIGN.md): the ego-motion net gives ``T_k-1_k`` and ``T_k_k+1``; inverse-warping
source ``s`` into the middle frame ``k`` needs ``T_s_k``: ``T_k-1_k`` itself, and
``T_k+1_k = inv(T_k_k+1)``.

Object motions ``O`` (their semantics, and the middle frame's reconstruction from them):
:mod:`vo.method.reconstruction`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from vo.method.config import ModelConfig
from vo.method.geometry import inverse_warp, invert, pyramid_intrinsics, warp_depth
from vo.method.losses import (
    auto_mask,
    depth_consistency_loss,
    l1_error,
    masked_mean,
    min_over_sources,
    size_constraint_loss,
    smoothness_loss,
    ssim_error,
)
from vo.method.networks import DepthNet, MotionNet
from vo.method.reconstruction import ObjectMotions, ObjectPixels, reconstruct_middle
from vo.method.supervision import Supervision, supervised_terms

__all__ = ["Struct2Depth"]


class _MotionInputs(NamedTuple):
    """Motion mode's inputs of :meth:`Struct2Depth.forward`: masks (B, 3, H, W) ids, classes
    (B, M), ids (M,) = 1..M, inst (B, 3, M, H, W) per-instance masks, present (B, M)."""

    masks: torch.Tensor
    classes: torch.Tensor
    ids: torch.Tensor
    inst: torch.Tensor
    present: torch.Tensor


class _ScaleInputs(NamedTuple):
    """What one scale's loss sees: depth (B, 1, h, w), images (B, 3, 3, h, w), K (B, 3, 3),
    masks (B, 3, h, w) and inst (B, 3, M, h, w) (None in baseline mode)."""

    depth: torch.Tensor
    images: torch.Tensor
    K: torch.Tensor
    masks: torch.Tensor | None
    inst: torch.Tensor | None


class _Objects(NamedTuple):
    """The object net's output on the present instances: O (N, 2, 4, 4), their sample and
    column indices idx_b, idx_j (N,), and the raw vectors (N, 2, 6)."""

    O: torch.Tensor
    idx_b: torch.Tensor
    idx_j: torch.Tensor
    vectors: torch.Tensor


def _resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class Struct2Depth(nn.Module):
    """Depth, ego-motion and object-motion networks plus the learnable object height priors.

    ``forward(batch)`` returns the training loss of a batch of triplets and its terms (see
    :meth:`forward`); ``predict_*`` give the quantities a run writes. No method switches
    ``train()`` / ``eval()`` or disables gradients: callers decide (inference should use
    ``model.eval()`` and ``torch.no_grad()``; online refinement needs gradients).
    """

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else ModelConfig()
        cfg = self.config
        t_scale, r_scale = cfg.motion_scales
        self.depth_net = DepthNet(scales=cfg.scales, activation=cfg.activation,
                                  initial_disparity=cfg.initial_disparity,
                                  width=cfg.depth_width,
                                  decoder_width=cfg.depth_decoder_width)
        self.ego_net = MotionNet(t_scale, r_scale, cfg.rotation)
        self.object_net = MotionNet(t_scale, r_scale, cfg.rotation)
        self.height_priors = nn.Parameter(torch.tensor(cfg.initial_height_priors()))

    # ------------------------------------------------------------------------ predictions

    def predict_disparities(self, images: torch.Tensor) -> list[torch.Tensor]:
        """images (B, 3, H, W) in [0, 1] -> disparities, finest first (see DepthNet)."""
        return self.depth_net(images)

    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, H, W) in [0, 1] -> depth (B, 1, H, W) at the finest scale, in the units
        the motion nets' translations use (see :meth:`depth_from_disparity`)."""
        return self.depth_from_disparity(self.depth_net(images)[0])

    def depth_from_disparity(self, disparity: torch.Tensor) -> torch.Tensor:
        """(B, 1, h, w) disparity -> the depth the losses use: ``1 / disparity``, divided by its
        per-image mean with ``depth_normalisation="mean"``."""
        depth = 1.0 / disparity
        if self.config.depth_normalisation == "mean":
            depth = depth / depth.mean(dim=(1, 2, 3), keepdim=True)
        return depth

    def predict_ego_motion(self, images: torch.Tensor,
                           masks: torch.Tensor | None = None) -> torch.Tensor:
        """images (B, 3, 3, H, W) frames (k-1, k, k+1) -> (B, 2, 4, 4) ``[T_k-1_k, T_k_k+1]``.

        masks: None, or (B, 3, H, W) instance ids: then the net sees only pixels that are
        background in all three frames (motion mode; a model trained in motion mode should be
        given masks whenever they exist).
        """
        static = None if masks is None else self.static_mask(masks)
        return self.ego_net.transforms(self.ego_net(images, static))

    def predict_object_motions(self, images: torch.Tensor, depth_mid: torch.Tensor,
                               ego: torch.Tensor, K: torch.Tensor, masks: torch.Tensor,
                               instance_ids: torch.Tensor | None = None) -> ObjectMotions:
        """Object motions of every instance of the middle frame.

        images (B, 3, 3, H, W); depth_mid (B, 1, H, W) middle-frame depth; ego (B, 2, 4, 4)
        ``[T_k-1_k, T_k_k+1]``; K (B, 3, 3); masks (B, 3, H, W) aligned instance ids;
        instance_ids (M,) ids to evaluate (default: every positive id of the middle frames).
        Returns :class:`ObjectMotions` (``O`` semantics: :mod:`vo.method.reconstruction`;
        convert with :func:`object_motions_in_camera_frames`).
        """
        if instance_ids is None:
            instance_ids = torch.unique(masks[:, 1])
            instance_ids = instance_ids[instance_ids > 0]
        instance_ids = instance_ids.to(masks.device)
        M = instance_ids.numel()
        B = images.shape[0]
        inst = masks[:, :, None] == instance_ids.view(1, 1, M, 1, 1)  # B, 3, M, H, W
        present = inst[:, 1].flatten(2).any(-1)
        T_src_tgt = torch.stack([ego[:, 0], invert(ego[:, 1])], dim=1)
        warped_img, _warped_any, warped_inst = self._ego_warp(images, depth_mid, T_src_tgt, K,
                                                             masks, inst)
        O, idx_b, idx_j, _ = self._object_transforms(images, warped_img, warped_inst, inst,
                                                     present)
        out = torch.eye(4, dtype=images.dtype, device=images.device).repeat(B, M, 2, 1, 1)
        out[idx_b, idx_j] = O
        return ObjectMotions(out, instance_ids, present)

    @contextmanager
    def loss_weights(self, **weights: float) -> Iterator[None]:
        """Temporarily override loss weights, e.g. ``with model.loss_weights(smooth=0.01):``
        for online refinement. Keys: ``l1``, ``ssim``, ``smooth``, ``size``."""
        names = {k: f"{k}_weight" for k in ("l1", "ssim", "smooth", "size")}
        unknown = sorted(set(weights) - set(names))
        if unknown:
            raise ValueError(f"loss_weights: unknown weights {unknown}; known {sorted(names)}")
        saved = {k: getattr(self.config, names[k]) for k in weights}
        try:
            for k, v in weights.items():
                if v is not None:
                    setattr(self.config, names[k], float(v))
            yield
        finally:
            for k, v in saved.items():
                setattr(self.config, names[k], v)

    # ----------------------------------------------------------------------------- pieces

    @staticmethod
    def static_mask(masks: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) ids -> (B, 1, H, W) float: 1 where background in all three frames."""
        if masks.dim() != 4 or masks.shape[1] != 3:
            raise ValueError(f"masks must be (B, 3, H, W) instance ids, got "
                             f"{tuple(masks.shape)}")
        return (masks == 0).all(dim=1, keepdim=True).float()

    def _ego_warp(self, images, depth, T_src_tgt, K, masks, inst=None):
        """Ego-warp sources k-1, k+1 into k, with their any-instance masks and (optionally) the
        per-instance masks as extra channels of one warp. Returns images (B, 2, 3, H, W),
        any-instance (B, 2, 1, H, W) and per-instance (B, 2, M, H, W) masks (thresholded), or
        None for the masks not requested."""
        B, _, C, H, W = images.shape
        src = images[:, [0, 2]]  # B, 2, 3, H, W
        chans = [src]
        if masks is not None:
            chans.append((masks[:, [0, 2], None] > 0).to(images.dtype))
        if inst is not None:
            chans.append(inst[:, [0, 2]].to(images.dtype))
        stack = torch.cat(chans, dim=2)
        Ctot = stack.shape[2]
        warped, _ = inverse_warp(stack.reshape(B * 2, Ctot, H, W),
                                 depth.repeat_interleave(2, 0),
                                 T_src_tgt.reshape(B * 2, 4, 4), K.repeat_interleave(2, 0),
                                 compute_valid=False)
        warped = warped.view(B, 2, Ctot, H, W)
        thr = self.config.mask_threshold
        w_img = warped[:, :, :C]
        w_any = (warped[:, :, C:C + 1] > thr).to(images.dtype) if masks is not None else None
        w_inst = (warped[:, :, C + 1:] > thr) if inst is not None else None
        return w_img, w_any, w_inst

    def _object_transforms(self, images, warped_img, warped_inst, inst, present):
        """Run the object net on each present instance (inputs detached, as the original).

        Returns ``(O (N, 2, 4, 4), idx_b (N,), idx_j (N,), raw vectors (N, 2, 6))``."""
        idx_b, idx_j = present.nonzero(as_tuple=True)
        frames = torch.stack([warped_img[:, 0], images[:, 1], warped_img[:, 1]], dim=1)
        frames_n = frames[idx_b].detach()
        masks_n = torch.stack([warped_inst[idx_b, 0, idx_j], inst[idx_b, 1, idx_j],
                               warped_inst[idx_b, 1, idx_j]], dim=1)[:, :, None]
        vectors = self.object_net(frames_n, masks_n.to(images.dtype))
        A = self.object_net.transforms(vectors)
        O = torch.stack([A[:, 0], invert(A[:, 1])], dim=1)
        return O, idx_b, idx_j, vectors

    def _priors_for(self, classes: torch.Tensor) -> torch.Tensor:
        """(B, M) class ids (-1 = none) -> (B, M) height priors (clamped positive)."""
        priors = self.height_priors.clamp_min(1e-4)
        if self.config.size_prior == "global":
            return priors[0].expand(classes.shape)
        if bool((classes >= self.config.num_classes).any()):
            raise ValueError(f"instance_classes holds class ids >= num_classes "
                             f"({self.config.num_classes}): {classes.max().item()}")
        return priors[classes.clamp_min(0)]

    # ------------------------------------------------------------------------------ loss

    def forward(self, batch: dict[str, torch.Tensor],
                supervision: Supervision | None = None) -> tuple[torch.Tensor, dict]:
        """Training loss of a batch of triplets (struct2depth Eq. 2-6, original defaults).

        Per scale ``s`` (depth upsampled to full resolution with ``depth_upsampling``): L1 and
        SSIM errors of the reconstructions of frame k from k-1 and k+1, each reduced by the
        per-pixel minimum over the two sources and averaged (no validity mask, as the
        original); smoothness of the mean-normalised disparity weighted ``1 / 2**s``; in motion
        mode the object size constraint on the middle frame's instances. Terms are summed over
        scales. ``total = l1_weight * l1 + ssim_weight * ssim + smooth_weight * smoothness_raw +
        size_weight * size_raw``.

        Motion mode (the paper's M), with the choices made where the paper and code leave room:
        the ego net sees the frames masked by :meth:`static_mask`; sources k-1 and k+1 are
        ego-warped into k together with their instance masks (thresholded at
        ``mask_threshold``); the object net runs once per instance present in the middle frame
        (class id >= 0), on the finest scale's ego-warped frames times that instance's warped
        masks, inputs detached (the original ran it at every scale but used the finest
        result); background pixels are those with id 0 in the middle frame and no instance in
        the *ego-warped* source (the original compared the unwarped source mask); object pixels
        are composed by :func:`reconstruct_middle`. The size constraint uses the middle frame's
        depth and masks (the only depth the losses use here), at every scale, averaged over
        instances and summed over scales like the photometric terms.

        Returns ``(total, terms)`` with weighted terms ``photometric`` (L1 + SSIM parts),
        ``smoothness``, ``size`` (0 in baseline mode), ``total``, and the unweighted ``l1``,
        ``ssim``, ``smoothness_raw``, ``size_raw`` (all 0-dim tensors; only ``total`` carries
        the graph that matters, the others may be detached by the caller).

        ``depth_consistency_weight`` > 0 (not the paper's; SC-SfMLearner, Bian et al. 2019):
        adds ``consistency`` (weighted) and ``consistency_raw`` (:meth:`_depth_consistency`).

        ``stereo`` (not the paper's; monodepth2's M+S): the other camera of a rectified pair
        joins the per-pixel minimum as a third source (:meth:`_stereo_inputs`).

        ``supervision`` (not the paper's; :mod:`vo.method.supervision`): weights of supervised terms
        against the batch's ground truth (``depth_gt``, ``ego_gt``, ``objects_gt``...), added to
        ``total`` as ``sup_depth``, ``sup_ego``, ``sup_objects`` (weighted) when active.
        """
        images, K = self._check_batch(batch)
        disps = self.depth_net(images[:, 1])
        motion = self._motion_inputs(batch, images)  # None in baseline mode
        ego, T_src_tgt = self._source_transforms(images, motion)
        stereo = self._stereo_inputs(batch, images) if self.config.stereo else None
        raw, objects, depth_full = self._losses_over_scales(disps, images, K, motion, T_src_tgt,
                                                            stereo)
        total, terms = self._weighted_terms(raw, objects)
        if self.config.depth_consistency_weight > 0:
            raw_gc = self._depth_consistency(images, K, depth_full, T_src_tgt, motion)
            weighted = self.config.depth_consistency_weight * raw_gc
            total = total + weighted
            terms.update(consistency=weighted, consistency_raw=raw_gc, total=total)
        if supervision is not None and supervision.active:
            total = self._add_supervised(batch, supervision, depth_full, ego, objects, total,
                                         terms)
        return total, terms

    # ------------------------------------------------------------------- steps of forward

    def _losses_over_scales(self, disps, images, K, motion, T_src_tgt, stereo):
        """``(raw, objects, depth_full)``: the unweighted ``l1``, ``ssim``, ``smooth``, ``size``
        terms summed over the scales of ``disps``, the object motions of the finest scale and
        its depth at full resolution."""
        H, W = images.shape[-2:]
        raw = dict.fromkeys(("l1", "ssim", "smooth", "size"), images.new_zeros(()))
        objects = depth_full = None
        identity: dict = {}  # auto-mask errors of the unwarped sources, by image size
        for s, disp in enumerate(disps):
            scale = self._scale_inputs(s, disp, images, K, motion)
            if s == 0:
                depth_full = _resize(scale.depth, (H, W))
            recon, objects = self._reconstruct(scale, T_src_tgt, motion, objects)
            stereo_s = None
            if stereo is not None:
                # the partner at this scale, warped into k with the known baseline: a third
                # source (static relative to k: objects need no motion of their own)
                stereo_s = (_resize(stereo[0], tuple(scale.images.shape[-2:])), stereo[2])
                warped, _ = inverse_warp(stereo_s[0], scale.depth, stereo[1], scale.K,
                                         compute_valid=False)
                recon = torch.cat([recon, warped[:, None]], dim=1)
            for name, value in self._scale_loss(s, disp, images[:, 1], scale, recon,
                                                motion, identity, stereo_s).items():
                raw[name] = raw[name] + value
        return raw, objects, depth_full

    def _add_supervised(self, batch, supervision, depth_full, ego, objects, total, terms):
        """``total`` plus the supervised terms, each recorded in ``terms`` (and the new total)."""
        O, idx_b, idx_j = objects[:3] if objects is not None else (None, None, None)
        sup = supervised_terms(batch, supervision, depth_full, ego, O, idx_b, idx_j)
        for name, value in sup.items():
            total = total + value
            terms[name] = value
        terms["total"] = total
        return total

    @staticmethod
    def _check_batch(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """The batch's ``images`` (B, 3, 3, H, W) and ``K`` (B, 3, 3), shapes checked."""
        images, K = batch["images"], batch["K"]
        if images.dim() != 5 or images.shape[1:3] != (3, 3):
            raise ValueError(f"batch['images'] must be (B, 3, 3, H, W), got "
                             f"{tuple(images.shape)}")
        B = images.shape[0]
        if K.shape != (B, 3, 3):
            raise ValueError(f"batch['K'] must be ({B}, 3, 3), got {tuple(K.shape)}")
        return images, K

    def _motion_inputs(self, batch: dict, images: torch.Tensor) -> _MotionInputs | None:
        """Motion mode: the batch's masks and classes (checked), trimmed to the columns up to
        the last real instance, with the per-instance masks; None in baseline mode."""
        if self.config.mode != "motion":
            return None
        B, _, _, H, W = images.shape
        for key in ("masks", "instance_classes"):
            if key not in batch:
                raise ValueError(f"motion mode needs batch[{key!r}] (instance masks); "
                                 f"the batch has {sorted(batch)}")
        masks = batch["masks"]
        classes = batch["instance_classes"]
        if masks.shape != (B, 3, H, W):
            raise ValueError(f"batch['masks'] must be ({B}, 3, {H}, {W}), got "
                             f"{tuple(masks.shape)}")
        if classes.dim() != 2 or classes.shape[0] != B:
            raise ValueError(f"batch['instance_classes'] must be ({B}, M), got "
                             f"{tuple(classes.shape)}")
        # Only the columns up to the last real instance matter (padding costs warps).
        used = (classes >= 0).any(0).nonzero()
        M = int(used.max().item()) + 1 if used.numel() else 0
        classes = classes[:, :M]
        ids = torch.arange(1, M + 1, device=masks.device)
        inst = masks[:, :, None] == ids.view(1, 1, M, 1, 1)  # B, 3, M, H, W
        present = inst[:, 1].flatten(2).any(-1) & (classes >= 0)
        return _MotionInputs(masks, classes, ids, inst, present)

    def _source_transforms(self, images: torch.Tensor, motion: _MotionInputs | None
                           ) -> tuple[torch.Tensor, torch.Tensor]:
        """Ego-motion ``[T_k-1_k, T_k_k+1]`` (B, 2, 4, 4) and the transforms that warp the
        sources into k, ``[T_k-1_k, T_k+1_k]`` (B, 2, 4, 4); the ego net sees only the static
        pixels in motion mode."""
        static = None if motion is None else self.static_mask(motion.masks)
        ego = self.ego_net.transforms(self.ego_net(images, static))
        return ego, torch.stack([ego[:, 0], invert(ego[:, 1])], dim=1)

    def _scale_inputs(self, s: int, disp: torch.Tensor, images: torch.Tensor, K: torch.Tensor,
                      motion: _MotionInputs | None) -> _ScaleInputs:
        """Depth, images, intrinsics and masks at which scale ``s``'s loss is taken: full
        resolution with ``depth_upsampling`` (depth upsampled), else the disparity's own."""
        if self.config.depth_upsampling:
            H, W = images.shape[-2:]
            depth = _resize(self.depth_from_disparity(disp), (H, W))
            masks, inst = (None, None) if motion is None else (motion.masks, motion.inst)
            return _ScaleInputs(depth, images, K, masks, inst)
        B, _, C, H, W = images.shape
        size = tuple(disp.shape[-2:])
        depth = self.depth_from_disparity(disp)
        images_s = _resize(images.view(B, 3 * C, H, W), size).view(B, 3, C, *size)
        masks = inst = None
        if motion is not None:
            M = motion.ids.numel()
            masks = F.interpolate(motion.masks.float(), size=size, mode="nearest").long()
            inst = masks[:, :, None] == motion.ids.view(1, 1, M, 1, 1)
        return _ScaleInputs(depth, images_s, pyramid_intrinsics(K, s), masks, inst)

    def _reconstruct(self, scale: _ScaleInputs, T_src_tgt: torch.Tensor,
                     motion: _MotionInputs | None, objects: _Objects | None
                     ) -> tuple[torch.Tensor, _Objects | None]:
        """Reconstructions (B, 2, 3, h, w) of frame k from k-1 and k+1 at one scale, and the
        object motions (computed once, from the first scale's ego warp)."""
        need_inst = motion is not None and objects is None
        w_img, w_any, w_inst = self._ego_warp(scale.images, scale.depth, T_src_tgt, scale.K,
                                              scale.masks, scale.inst if need_inst else None)
        if motion is None:
            return w_img, None
        if objects is None:
            objects = _Objects(*self._object_transforms(scale.images, w_img, w_inst, scale.inst,
                                                        motion.present))
        O, idx_b, idx_j, _ = objects
        target_bg = (scale.masks[:, 1:2] == 0).to(scale.images.dtype)[:, None]  # B,1,1,h,w
        background = target_bg * (1.0 - w_any)
        recon = reconstruct_middle(
            scale.images[:, [0, 2]], w_img, background, scale.depth, T_src_tgt, scale.K,
            ObjectPixels(O, scale.inst[idx_b, 1, idx_j], idx_b), self.config.object_warp)
        return recon, objects

    def _stereo_inputs(self, batch: dict, images: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``model.stereo``: the batch's ``stereo_image`` (B, 3, H, W), ``T_stereo`` (B, 4, 4)
        and ``stereo_valid`` (B,), checked (:class:`vo.data.TripletDataset` with ``stereo``).

        Monodepth2's M+S (Godard et al. 2019), not the paper's: the other camera of a rectified
        pair at frame k (``stereo_image``, ``T_stereo`` = ``T_partner_k`` in metres,
        ``stereo_valid``) is warped into k with frame k's depth at every scale and joins the
        per-pixel minimum (and the auto-mask) as a third source; samples without a partner
        never win the minimum. The known baseline ``b`` (metres) is only usable in the depth's
        unit: with ``depth_normalisation="none"`` the depth ``1 / disparity`` becomes metric
        through it (and the ego-motion with it); with ``"mean"`` the depth is in units of each
        image's mean depth, where the baseline is ``b / mean depth (m)``, unknown because the
        normalisation removes exactly that number, so the option is refused there
        (:class:`vo.method.config.ModelConfig`)."""
        B, _, C, H, W = images.shape
        missing = [k for k in ("stereo_image", "T_stereo", "stereo_valid") if k not in batch]
        if missing:
            raise ValueError(f"model.stereo needs batch keys {missing} (TripletDataset with "
                             f"stereo=True); the batch has {sorted(batch)}")
        img, T, valid = batch["stereo_image"], batch["T_stereo"], batch["stereo_valid"]
        if img.shape != (B, C, H, W) or T.shape != (B, 4, 4) or valid.shape != (B,):
            raise ValueError(f"stereo_image, T_stereo, stereo_valid must be ({B}, {C}, {H}, "
                             f"{W}), ({B}, 4, 4), ({B},), got {tuple(img.shape)}, "
                             f"{tuple(T.shape)}, {tuple(valid.shape)}")
        return img.to(images.dtype), T.to(images.dtype), valid.to(torch.bool)

    @staticmethod
    def _drop_invalid_stereo(maps: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        """Error maps (S, B, ...) whose last source is the stereo view: where a sample has no
        partner (``valid`` (B,) false) its error becomes 2, above any L1 or SSIM error of
        images in [0, 1], so the per-pixel minimum never picks it."""
        if valid is None:
            return maps
        bad = (~valid).view(1, -1, *([1] * (maps.dim() - 2)))
        last = torch.where(bad, torch.full_like(maps[-1:], 2.0), maps[-1:])
        return torch.cat([maps[:-1], last])

    def _scale_loss(self, s: int, disp: torch.Tensor, target: torch.Tensor,
                    scale: _ScaleInputs, recon: torch.Tensor, motion: _MotionInputs | None,
                    identity: dict | None = None, stereo: tuple | None = None
                    ) -> dict[str, torch.Tensor]:
        """Unweighted terms of scale ``s``: ``l1``, ``ssim`` (per-pixel minimum over the
        sources, auto-masked when configured), ``smooth`` (weighted ``1 / 2**s``) and, in
        motion mode with a size weight, ``size``. ``identity``: the auto-mask's errors of the
        unwarped sources already computed in this forward, by image size (filled here).
        ``stereo``: (partner image (B, 3, h, w), valid (B,)) when ``recon``'s last source is
        the stereo view."""
        cfg = self.config
        B, S = recon.shape[:2]
        valid = stereo[1] if stereo is not None else None
        tgt = scale.images[:, 1][:, None].expand_as(recon)
        l1_maps = l1_error(recon.flatten(0, 1), tgt.flatten(0, 1))
        l1_maps = l1_maps.view(B, S, *l1_maps.shape[1:]).transpose(0, 1)
        ssim_maps = ssim_error(recon.flatten(0, 1), tgt.flatten(0, 1))
        ssim_maps = ssim_maps.view(B, S, *ssim_maps.shape[1:]).transpose(0, 1)
        l1_maps = self._drop_invalid_stereo(l1_maps, valid)
        ssim_maps = self._drop_invalid_stereo(ssim_maps, valid)
        if cfg.auto_mask:
            sources = scale.images[:, [0, 2]]
            if stereo is not None:
                sources = torch.cat([sources, stereo[0][:, None]], dim=1)
            keep = self._auto_mask(sources, tgt, l1_maps, ssim_maps,
                                   {} if identity is None else identity, valid)
            terms = {"l1": masked_mean(min_over_sources(l1_maps),
                                       F.pad(keep, (1, 1, 1, 1), mode="replicate")),
                     "ssim": masked_mean(min_over_sources(ssim_maps), keep)}
        else:
            terms = {"l1": min_over_sources(l1_maps).mean(),
                     "ssim": min_over_sources(ssim_maps).mean()}
        terms["smooth"] = smoothness_loss(disp, _resize(target, tuple(disp.shape[-2:]))) \
            / (2 ** s)
        if motion is not None and cfg.size_weight > 0:
            terms["size"] = size_constraint_loss(
                scale.depth, scale.inst[:, 1], self._priors_for(motion.classes), scale.K[:, 1, 1],
                motion.present)[0]
        return terms

    def _depth_consistency(self, images: torch.Tensor, K: torch.Tensor, depth: torch.Tensor,
                           T_src_tgt: torch.Tensor, motion: _MotionInputs | None
                           ) -> torch.Tensor:
        """SC-SfMLearner's depth consistency (:func:`vo.method.losses.depth_consistency_loss`) of
        frame k against sources k-1 and k+1, at full resolution on the finest scale's depths
        (the depth net runs on the sources too, only for this term), averaged over both;
        scale-aligned per image with ``depth_normalisation="mean"`` (see the loss). In motion
        mode only the middle frame's background pixels count (objects move between frames).
        depth (B, 1, H, W) of frame k; T_src_tgt (B, 2, 4, 4) ``[T_k-1_k, T_k+1_k]``."""
        B, _, C, H, W = images.shape
        src_disp = self.depth_net(images[:, [0, 2]].reshape(B * 2, C, H, W))[0]
        src_depth = _resize(self.depth_from_disparity(src_disp), (H, W))  # 2B: (b, s) order
        computed, sampled, valid = warp_depth(
            depth.repeat_interleave(2, 0), src_depth, T_src_tgt.reshape(B * 2, 4, 4),
            K.repeat_interleave(2, 0))
        if motion is not None:
            valid = valid * (motion.masks[:, 1:2] == 0).to(valid.dtype).repeat_interleave(2, 0)
        loss, _ = depth_consistency_loss(
            computed, sampled, valid, align_scale=self.config.depth_normalisation == "mean")
        return loss

    def _weighted_terms(self, raw: dict, objects: _Objects | None) -> tuple[torch.Tensor, dict]:
        """``total`` and the terms :meth:`forward` returns, from the unweighted sums."""
        cfg = self.config
        photometric = cfg.l1_weight * raw["l1"] + cfg.ssim_weight * raw["ssim"]
        smoothness = cfg.smooth_weight * raw["smooth"]
        size_term = cfg.size_weight * raw["size"]
        total = photometric + smoothness + size_term
        if objects is not None:
            # Keeps the object net in the graph when a batch has no instance (DDP bookkeeping).
            total = total + 0.0 * objects.vectors.sum()
        terms = {"total": total, "photometric": photometric, "smoothness": smoothness,
                 "size": size_term, "l1": raw["l1"], "ssim": raw["ssim"],
                 "smoothness_raw": raw["smooth"], "size_raw": raw["size"]}
        return total, terms

    def _auto_mask(self, sources, target, l1_maps, ssim_maps, identity: dict,
                   stereo_valid: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 1, h-2, w-2) auto-mask (:func:`vo.method.losses.auto_mask`) on SSIM's valid grid, with
        the photometric loss's own weights combining L1 and SSIM into one error per pixel.

        The unwarped sources' error depends on the images only (no gradient): it is computed
        once per image size and kept in ``identity`` (with ``depth_upsampling`` every scale's
        loss is at full resolution, so one computation serves the four scales)."""
        cfg = self.config
        S, B = l1_maps.shape[:2]

        def combined(l1_m, ssim_m):
            return (cfg.l1_weight * l1_m[..., 1:-1, 1:-1].mean(2, keepdim=True)
                    + cfg.ssim_weight * ssim_m.mean(2, keepdim=True))

        key = tuple(target.shape)
        if key not in identity:
            with torch.no_grad():
                # both (S, B) order: sample b's sources against sample b's target
                flat_src = sources.transpose(0, 1).flatten(0, 1)
                flat_tgt = target.transpose(0, 1).flatten(0, 1)
                id_l1 = l1_error(flat_src, flat_tgt).view(S, B, *l1_maps.shape[2:])
                id_ssim = ssim_error(flat_src, flat_tgt).view(S, B, *ssim_maps.shape[2:])
                identity[key] = self._drop_invalid_stereo(combined(id_l1, id_ssim),
                                                          stereo_valid)
        return auto_mask(combined(l1_maps, ssim_maps), identity[key])
