"""Online refinement (the paper's "R"): adapt the model to each triplet at inference.

Casser et al., Sec. 3.4 "Online refinement": before predicting a triplet, take K optimisation
steps of the training losses on that triplet alone, predict, then restore the trained weights.
Defaults follow the original implementation: K = 20, Adam lr 1e-4, batch 1, smoothness 0.01,
object size 0.0005; if the refined ego-motion translation is nearly zero the unrefined
prediction is kept (the original's test was ``|t| < 0.01`` in its network's units; monocular units
are arbitrary, so by default we test ``|t| / median depth < 0.001`` instead, and offer the
original's absolute test as ``small_motion="absolute"``).

Differences from the original, on purpose:

* A fresh Adam state for every triplet (the original carried its moment estimates over from one
  triplet to the next, so "restore the weights" did not fully restore the optimiser).
* Batch-norm layers stay in evaluation mode while refining (running statistics are neither used
  from a batch of one nor corrupted by it); their affine parameters still adapt.
* Collapse guard: self-supervised adaptation on hard real video can collapse to zero motion with
  disparity saturated at its upper bound. After refining we check for that: at least half of
  the pixels of the network's *raw* disparity (``10 sigmoid + 0.01``, before any depth
  normalisation: a mean-normalised depth is ~1 whatever the saturation) at >= 95% of its
  ceiling, or a translation that vanished (below a tenth of the unrefined prediction's); then
  the unrefined prediction is kept and, in the continuous variant, the weights go back to the
  trained ones.

``continuous=True`` is the cheaper variant: the adapted weights (and one optimiser) carry over
from triplet to triplet with fewer steps each; a detected collapse resets them to the trained
weights.
"""

from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass, field

import torch

DISPARITY_CEILING = 10.01  # 10 * sigmoid + 0.01 at its upper bound


@dataclass
class RefineConfig:
    steps: int = 20
    lr: float = 1e-4
    smooth_weight: float = 0.01
    size_weight: float = 0.0005
    min_translation: float = 0.001
    small_motion: str = "relative"  # "relative": |t| / median depth; "absolute": |t| (original, 0.01)
    collapse_translation_ratio: float = 0.1
    continuous: bool = False
    continuous_steps: int = 5
    collapse_disp_fraction: float = 0.5  # fraction of pixels at >= 95% of the disparity ceiling
    # Cheaper adaptation (issue 12; predictions stay at the run's resolution and precision):
    # the triplet resized by this factor for the adaptation steps only (0.5: a quarter of the
    # pixels; K scaled with it, masks nearest-neighbour), ...
    adapt_scale: float = 1.0
    # ... the adaptation loss over the finest N disparity scales only (None: all of the model's),
    loss_scales: int | None = None
    # ... and the networks of the adaptation's forward pass in bfloat16 autocast ("bf16", CPUs
    # with native bf16 or CUDA; geometry, losses, weights, gradients and Adam stay float32).
    adapt_precision: str = "fp32"
    # ... and the depth net's encoder (the ResNet, ~2/3 of its weights) held fixed: the steps
    # adapt its decoder and the motion nets, and backpropagate through no encoder layer.
    freeze_depth_encoder: bool = False

    def __post_init__(self) -> None:
        if not 0.1 <= self.adapt_scale <= 1.0:
            raise ValueError(f"adapt_scale must be in [0.1, 1], got {self.adapt_scale!r}")
        if self.loss_scales is not None and not 1 <= self.loss_scales <= 4:
            raise ValueError(f"loss_scales must be 1..4 or None, got {self.loss_scales!r}")
        if self.adapt_precision not in ("fp32", "bf16"):
            raise ValueError(f"adapt_precision must be fp32 or bf16, got "
                             f"{self.adapt_precision!r}")

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class RefineStats:
    triplets: int = 0
    kept_unrefined_small_motion: int = 0
    collapsed: int = 0
    resets: int = 0
    steps_taken: int = 0
    skipped_nonfinite: int = 0  # steps whose loss or gradients held NaN / inf: not applied
    history: list = field(default_factory=list)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d.pop("history")
        return d


def adaptation_batch(batch: dict[str, torch.Tensor], scale: float) -> dict[str, torch.Tensor]:
    """``batch`` with its frames resized by ``scale`` (antialiased bilinear), ``K`` scaled to
    match (pixel-centre convention) and the instance masks resized nearest-neighbour.
    ``scale == 1``: ``batch`` itself."""
    import torch.nn.functional as F

    from vo.method.geometry import resize_intrinsics

    if scale >= 1.0:
        return batch
    images = batch["images"]
    B, T, _, H, W = images.shape
    h, w = max(8, round(H * scale)), max(8, round(W * scale))
    out = dict(batch)
    out["images"] = F.interpolate(images.flatten(0, 1), size=(h, w), mode="bilinear",
                                  align_corners=False, antialias=True).unflatten(0, (B, T))
    out["K"] = resize_intrinsics(batch["K"], w / W, h / H)
    if "masks" in batch:
        m = batch["masks"]
        out["masks"] = F.interpolate(m.float(), size=(h, w), mode="nearest").to(m.dtype)
    return out


@contextlib.contextmanager
def adaptation_networks(model: torch.nn.Module, loss_scales: int | None = None,
                        bf16: bool = False):
    """While adapting: the depth net returns only its ``loss_scales`` finest disparities (the
    loss sums over what it returns; the coarser heads still run, they feed the finer levels),
    and with ``bf16`` the depth network (only it: the warps, projections and losses stay
    float32, bf16 pixel coordinates would be off by a pixel at 416 wide; the motion nets see
    below) runs under bfloat16 autocast, its outputs cast back to float32."""
    nets = [n for n in (getattr(model, "depth_net", None), getattr(model, "ego_net", None),
                        getattr(model, "object_net", None)) if n is not None]
    if loss_scales is None and not bf16:
        yield
        return

    def patched(net, truncate):
        full = type(net).forward

        def forward(*args, **kwargs):
            if bf16:
                with torch.autocast(args[0].device.type, dtype=torch.bfloat16):
                    out = full(net, *args, **kwargs)
                out = ([t.float() for t in out] if isinstance(out, (list, tuple))
                       else out.float())
            else:
                out = full(net, *args, **kwargs)
            return out[:truncate] if truncate else out
        return forward

    # bf16: the depth net only. oneDNN's bf16 weight gradient of the ego-motion net's last,
    # tiny (1-2 pixel) convolutions came back non-finite in about half the runs, with a finite
    # loss and the same inputs (torch 2.13 CPU; tests/test_fast_inference.py); that net is
    # ~5 % of the arithmetic, so it (and the object-motion net, built alike) stays float32.
    patchable = nets[:1]
    for net in patchable:
        net.forward = patched(net, loss_scales)
    try:
        yield
    finally:
        for net in patchable:
            del net.forward


def finest_scales(model: torch.nn.Module, n: int | None):
    """:func:`adaptation_networks` with ``loss_scales=n`` only."""
    return adaptation_networks(model, loss_scales=n)


def _grads_finite(opt: torch.optim.Optimizer) -> bool:
    """Whether every gradient the optimiser is about to apply is finite (one fused check)."""
    grads = [p.grad for g in opt.param_groups for p in g["params"] if p.grad is not None]
    if not grads:
        return True
    return bool(torch.isfinite(torch.stack([g.detach().float().abs().sum() for g in grads]))
                .all())


def _set_bn_eval(module: torch.nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


class Refiner:
    """Per-triplet (or continuous) online refinement around a trained :class:`Struct2Depth`."""

    def __init__(self, model: torch.nn.Module, cfg: RefineConfig | None = None):
        self.model = model
        self.cfg = cfg or RefineConfig()
        self.trained_state = copy.deepcopy(model.state_dict())
        self.stats = RefineStats()
        self._optimizer = None

    def _new_optimizer(self) -> torch.optim.Optimizer:
        """Adam, fused where torch has the kernel (the same update to float rounding; on a
        CPU thread 19 ms a step instead of 62 for the 17.5 M weights, torch 2.13)."""
        frozen = self._frozen_ids()
        params = [p for p in self.model.parameters() if p.requires_grad and id(p) not in frozen]
        try:
            return torch.optim.Adam(params, lr=self.cfg.lr, betas=(0.9, 0.999), fused=True)
        except (RuntimeError, TypeError, ValueError):  # no fused kernel for this device/dtype
            return torch.optim.Adam(params, lr=self.cfg.lr, betas=(0.9, 0.999))

    def _frozen_ids(self) -> set[int]:
        enc = getattr(getattr(self.model, "depth_net", None), "encoder", None)
        if not self.cfg.freeze_depth_encoder or enc is None:
            return set()
        return {id(p) for p in enc.parameters()}

    def restore(self) -> None:
        """Back to the trained weights (and, in continuous mode, a fresh optimiser)."""
        self.model.load_state_dict(self.trained_state)
        self._optimizer = None

    def adapt(self, batch: dict[str, torch.Tensor], steps: int) -> list[float]:
        """Take ``steps`` optimisation steps of the refinement losses on ``batch``."""
        model = self.model
        if self._optimizer is None or not self.cfg.continuous:
            self._optimizer = self._new_optimizer()
        opt = self._optimizer
        model.train()
        _set_bn_eval(model)
        batch = adaptation_batch(batch, self.cfg.adapt_scale)
        frozen_ids = self._frozen_ids()
        frozen = [p for p in model.parameters() if id(p) in frozen_ids and p.requires_grad]
        for p in frozen:  # no gradient is computed for them, nor through the layers below
            p.requires_grad_(False)
        try:
            return self._steps(model, opt, batch, steps)
        finally:
            for p in frozen:
                p.requires_grad_(True)

    def _steps(self, model, opt, batch, steps: int) -> list[float]:
        losses = []
        with model.loss_weights(smooth=self.cfg.smooth_weight, size=self.cfg.size_weight), \
                adaptation_networks(model, self.cfg.loss_scales,
                                    bf16=self.cfg.adapt_precision == "bf16"):
            for _ in range(steps):
                opt.zero_grad(set_to_none=True)
                loss, _terms = model(batch)
                if not torch.isfinite(loss):
                    self.stats.skipped_nonfinite += 1
                    break
                loss.backward()
                if not _grads_finite(opt):
                    # a non-finite gradient (e.g. bf16 overflow in one pixel's warp) would put
                    # NaN into every weight Adam touches: skip the step, keep the weights
                    opt.zero_grad(set_to_none=True)
                    self.stats.skipped_nonfinite += 1
                    continue
                opt.step()
                losses.append(float(loss.detach()))
        model.eval()
        self.stats.steps_taken += len(losses)
        return losses

    @staticmethod
    def collapsed(disparity: torch.Tensor, translation_norm: float, base_translation_norm: float,
                  cfg: RefineConfig) -> bool:
        """Collapse: most pixels of the raw disparity at its ceiling, or the motion vanished.

        ``disparity``: the depth net's raw output (``10 sigmoid + 0.01``), not 1 / depth."""
        saturated = (disparity >= 0.95 * DISPARITY_CEILING).float().mean().item()
        vanished = translation_norm < cfg.collapse_translation_ratio * base_translation_norm
        return saturated >= cfg.collapse_disp_fraction or vanished

    @staticmethod
    def translation_measure(pred: dict, cfg: RefineConfig) -> float:
        """Mean translation norm, absolute or relative to the median depth (translations and
        ``inverse_depth`` share one unit; ``disparity`` where a predictor gives no
        ``inverse_depth``, i.e. depth = 1 / disparity)."""
        t_norm = float(pred["ego"][..., :3, 3].norm(dim=-1).mean())
        if cfg.small_motion == "absolute":
            return t_norm
        inv = pred.get("inverse_depth", pred["disparity"])
        return t_norm * float(inv.median())

    def refine_and_predict(self, batch: dict[str, torch.Tensor], predict) -> dict:
        """Refine on one triplet, run ``predict(model, batch) -> dict`` and decide what to keep.

        ``predict`` must return at least ``ego`` (1, 2, 4, 4) and ``disparity`` (1, 1, H, W), the
        raw middle disparity; ``inverse_depth`` (1 / depth in the translations' unit) too when
        the model normalises its depth. A ``predict`` with a ``motion(model, batch) -> ego``
        method gets the unrefined prediction lazily: before adapting only the ego-motion (what
        the vanished-motion guard compares with) is computed, and the whole unrefined
        prediction only where a guard keeps it, from the weights as they were before adapting
        (the same prediction, without its depth passes in the common case).
        Returns the chosen prediction dict with ``refined`` (bool) and ``reason``.
        """
        cfg = self.cfg
        self.stats.triplets += 1
        lazy = callable(getattr(predict, "motion", None))
        before = None
        with torch.no_grad():
            if lazy:
                base, base_ego = None, predict.motion(self.model, batch)
                if cfg.continuous:  # the carried-over weights, should a guard need them
                    before = self._snapshot()
            else:
                base = predict(self.model, batch)
                base_ego = base["ego"]
        steps = cfg.continuous_steps if cfg.continuous else cfg.steps
        losses = self.adapt(batch, steps)
        with torch.no_grad():
            refined = predict(self.model, batch)
        t_norm = float(refined["ego"][..., :3, 3].norm(dim=-1).mean())
        t_base = float(base_ego[..., :3, 3].norm(dim=-1).mean())
        reason = "refined"
        if not losses:
            reason = "non-finite loss"
        elif self.collapsed(refined["disparity"], t_norm, t_base, cfg):
            reason = "collapse"
            self.stats.collapsed += 1
        elif self.translation_measure(refined, cfg) < cfg.min_translation:
            reason = "small motion"
            self.stats.kept_unrefined_small_motion += 1
        reset = not cfg.continuous or reason in ("collapse", "non-finite loss")
        if reason == "refined":
            chosen = refined
        elif base is not None:
            chosen = base
        else:
            chosen = self._unrefined(batch, predict, before, keep_adapted=not reset)
        if reset:
            if cfg.continuous:
                self.stats.resets += 1
            self.restore()
        chosen = dict(chosen)
        chosen["refined"] = reason == "refined"
        chosen["reason"] = reason
        self.stats.history.append({"reason": reason, "loss_first": losses[0] if losses else None,
                                   "loss_last": losses[-1] if losses else None})
        return chosen

    def _snapshot(self) -> dict:
        """A copy of the model's current weights and buffers."""
        return {k: v.clone() for k, v in self.model.state_dict().items()}

    def _unrefined(self, batch, predict, before: dict | None, keep_adapted: bool) -> dict:
        """``predict`` with the weights the triplet started from (``before``, or the trained
        ones when None); the adapted weights are put back when ``keep_adapted``."""
        adapted = self._snapshot() if keep_adapted else None
        self.model.load_state_dict(before if before is not None else self.trained_state)
        with torch.no_grad():
            out = predict(self.model, batch)
        if adapted is not None:
            self.model.load_state_dict(adapted)
        return out
