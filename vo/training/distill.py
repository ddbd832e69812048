"""A slimmer depth net distilled from a trained one (issue 25): the loop of ``vo-distill``
(command line: :mod:`vo.cli.distill`).

The student is :class:`vo.method.networks.DepthNet` at a channel width below 1 (``ModelConfig.
depth_width``; 0.5: a quarter of the arithmetic). It starts from the teacher itself: every
layer keeps the teacher's most important channels (:func:`prune_depth_net`: batch-norm scale
magnitudes in the encoder, weight norms in the decoder, one choice per residual stream so the
skips still add up), and is then trained to reproduce the teacher's multi-scale disparities on
training frames (:func:`distillation_loss`: L1 on log-disparity plus L1 on its x/y gradients,
scale ``s`` weighted ``2**-s``). The teacher runs on the same augmented frames (flips,
gray, brightness), so any frame is a valid target; no ground truth is used.

Training frames only: synthetic streets (``--synth-root``, its ``train*`` sequences) and KITTI
raw drive 2011_09_26_drive_0005's four cameras (``--raw-root``), without the drive's frames
that have velodyne scans (0-4: its depth validation). The student's checkpoint is a whole
``Struct2Depth`` (the teacher's ego- and object-motion nets, the student's depth net, the
teacher's config with ``depth_width`` set), so ``vo-run --checkpoint`` takes it as it takes any
other: the architecture is read from the file.

    vo-distill --teacher vo/checkpoints/struct2depth_synth.safetensors --out runs/distill \\
        --width 0.5 --steps 3000 --time-limit-s 3600 --export vo/checkpoints/NAME.safetensors

Resumable: ``--out`` holds ``last.safetensors`` (weights, Adam state, step, RNG); running the
same command again continues from it. ``scripts/distill.sh`` is the shipped student's recipe.

Nothing of the user's is written over (:func:`check_outputs`, rundir.outputs' guard): ``--out``
is a new or empty folder or one vo-distill wrote (its ``distill.json``); ``--export`` is never
an input (the teacher, ``--init``, ``OUT/last.safetensors``, a training frame) and replaces only
an earlier vo-distill export. A step whose loss or gradient is not finite is skipped (weights,
Adam state and batch-norm statistics as before it); ``--max-nonfinite`` in a row stop the run
without an export. Every write is atomic, so a Ctrl-C leaves each file whole.
"""


from __future__ import annotations

import json
import math
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vo.training.distill_options import (
    DistillInputs,
    DistillOptions,
    DistillSchedule,
    StudentShape,
    shares_encoder,
)
from vo.training.distill_outputs import (
    check_outputs,
    describe_last,
    is_distilled_export,
    open_out,
    owned_distill_folder,
)
from vo.training.distill_prune import prune_depth_net

#: drive 0005's frames with velodyne scans: its depth validation, never trained on
RAW_DRIVE = "2011_09_26_drive_0005_sync"
RAW_VALIDATION_FRAMES = frozenset(range(5))
RAW_CAMERAS = ("00", "01", "02", "03")




class DistillError(ValueError):
    """A bad flag or input of vo-distill (one line, exit 2)."""



# ------------------------------------------------------------------------------ the loss


def _grad(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return x[..., :, 1:] - x[..., :, :-1], x[..., 1:, :] - x[..., :-1, :]


def distillation_loss(student: list[torch.Tensor], teacher: list[torch.Tensor],
                      grad_weight: float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Sum over scales ``s`` of ``2**-s * (mean |log d_s - log t_s| + grad_weight * mean |grad
    log d_s - grad log t_s|)`` (x and y forward differences): the teacher's disparities as
    targets, in log space (depth's ratios, what the mean-normalised depth keeps) and with
    their edges (gradient matching)."""
    if len(student) != len(teacher):
        raise ValueError(f"distillation_loss: {len(student)} student scales vs "
                         f"{len(teacher)} teacher scales")
    total = student[0].new_zeros(())
    l1_sum = grad_sum = 0.0
    for s, (d, t) in enumerate(zip(student, teacher, strict=True)):
        if d.shape != t.shape:
            raise ValueError(f"distillation_loss: scale {s}: student {tuple(d.shape)} vs "
                             f"teacher {tuple(t.shape)}")
        diff = d.log() - t.detach().log()
        l1 = diff.abs().mean()
        gx, gy = _grad(diff)
        g = gx.abs().mean() + gy.abs().mean()
        total = total + 2.0 ** -s * (l1 + grad_weight * g)
        l1_sum += float(l1.detach())
        grad_sum += float(g.detach())
    return total, {"log_l1": l1_sum, "grad_l1": grad_sum}


# ------------------------------------------------------------------------------ frames


class TrainingFrames:
    """Training frames preprocessed as vo-run does: synthetic ``train*`` sequences and drive
    0005's four cameras without its velodyne frames; ``sample(rng, n)`` draws a batch (a
    frame from the real pool with probability ``real_fraction``) with flips, gray and
    brightness augmentation."""

    def __init__(self, size: tuple[int, int], synth_root: str | Path | None,
                 raw_root: str | Path | None, real_fraction: float = 0.4):
        from vo.data import open_sequence
        from vo.data.formats import open_sequences
        from vo.data.preprocess import Preprocess

        self.size = tuple(size)
        self.pools: dict[str, list[tuple[object, int]]] = {"synth": [], "real": []}
        self.pre: dict[int, Preprocess] = {}
        if synth_root is not None:
            root = Path(synth_root)
            names = sorted(p.name for p in (root / "sequences").glob("train*") if p.is_dir())
            if not names:
                raise DistillError(f"--synth-root {root}: no sequences/train* folders")
            for name in names:
                seq = open_sequence(name, root)
                self.pools["synth"] += [(seq, j) for j in range(len(seq))]
        if raw_root is not None:
            root = Path(raw_root)
            if not (root / "2011_09_26" / RAW_DRIVE).is_dir():
                raise DistillError(f"--raw-root {root}: no 2011_09_26/{RAW_DRIVE} folder")
            seqs = open_sequences("kitti-raw", root, [f"{RAW_DRIVE}_{c}" for c in RAW_CAMERAS])
            for seq in seqs:
                self.pools["real"] += [(seq, j) for j in range(len(seq))
                                       if j not in RAW_VALIDATION_FRAMES]
        if not self.pools["synth"] and not self.pools["real"]:
            raise DistillError("vo-distill: no training frames (give --synth-root and/or "
                               "--raw-root)")
        self.real_fraction = real_fraction if self.pools["real"] and self.pools["synth"] else (
            1.0 if self.pools["real"] else 0.0)

    def counts(self) -> dict[str, int]:
        return {k: len(v) for k, v in self.pools.items()}

    def _image(self, seq, j: int) -> np.ndarray:
        from vo.data.preprocess import Preprocess

        pre = self.pre.get(id(seq))
        if pre is None:
            pre = self.pre[id(seq)] = Preprocess(self.size, seq.native_size)
        return pre.image(seq.read_image(j))

    def sample(self, rng: random.Random, n: int) -> torch.Tensor:
        imgs = []
        for _ in range(n):
            pool = self.pools["real" if rng.random() < self.real_fraction else "synth"]
            seq, j = pool[rng.randrange(len(pool))]
            img = self._image(seq, j).astype(np.float32) / 255.0
            if rng.random() < 0.5:
                img = img[:, ::-1]
            if rng.random() < 0.25:  # the scored clips are gray: show gray frames too
                img = np.repeat(img.mean(axis=2, keepdims=True), 3, axis=2)
            img = np.clip(img * rng.uniform(0.8, 1.2), 0.0, 1.0)
            imgs.append(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1))
        return torch.stack(imgs)


# ------------------------------------------------------------------------------ training


def student_model(teacher_model, width: float, decoder_width: float | None = None):
    """A ``Struct2Depth`` like ``teacher_model`` (its config with ``depth_width=width`` and
    ``depth_decoder_width=decoder_width``, its motion nets and priors) whose depth net is
    :func:`prune_depth_net` of the teacher's."""
    from dataclasses import replace

    from vo.method.model import Struct2Depth

    cfg = replace(teacher_model.config, depth_width=width, depth_decoder_width=decoder_width)
    student = Struct2Depth(cfg)
    state = {k: v for k, v in teacher_model.state_dict().items()
             if not k.startswith("depth_net.")}
    student.load_state_dict({**student.state_dict(), **state})
    student.depth_net = prune_depth_net(teacher_model.depth_net, width, decoder_width)
    return student


def _lr(step: int, steps: int, lr: float, warmup: int = 50) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, steps - warmup))
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * t)))


@dataclass
class _RunState:
    """What :func:`_train` steps: the run's settings, its folder, the teacher, the student and
    its optimiser, the config saved with each checkpoint, the frames, the sampler's RNG, the
    step reached and the checkpoint writer."""

    opts: DistillOptions
    out: Path
    teacher: object
    student: object
    opt: torch.optim.Optimizer
    cfg: dict
    frames: TrainingFrames
    rng: random.Random
    step: int
    save_training_checkpoint: object


def distill(opts: DistillOptions) -> Path:
    """The training loop of vo-distill (see the module docstring); returns ``--out``."""
    from rundir.atomic import write_text_atomic
    from vo.method.checkpoint import publish_as, save_model_only, save_training_checkpoint

    out, export = check_outputs(opts.inputs, opts.outputs)
    teacher, student, opt, cfg, frames, rng, step = _setup(opts, out / "last.safetensors")
    if opts.outputs.export_only:  # the weights of last.safetensors, written while a run goes on
        return _export(student, cfg, step, export, out, save_model_only, write_text_atomic)
    open_out(out, step)
    step = _train(_RunState(opts, out, teacher, student, opt, cfg, frames, rng, step,
                            save_training_checkpoint))
    if opts.schedule.keep_steps:
        publish_as(out / "last.safetensors", out / f"step_{step}.safetensors")
    return _export(student, cfg, step, export, out, save_model_only, write_text_atomic)


def _setup(opts: DistillOptions, last: Path):
    """The teacher, the student (resumed from ``last`` when it exists), its optimiser, the
    config to save, the frames, the sampler's RNG and the step reached."""
    from vo.method.checkpoint import CheckpointError, load_model, load_training_state

    inputs, shape, sched = opts.inputs, opts.shape, opts.schedule
    teacher, tcfg, _ = load_model(inputs.teacher)
    if teacher.config.depth_width != 1.0:
        raise DistillError(f"--teacher {inputs.teacher}: its depth net has width "
                           f"{teacher.config.depth_width}; distil from a full-width model")
    size = tuple(tcfg.get("data", {}).get("size", (416, 128)))
    frames = TrainingFrames(size, inputs.synth_root, inputs.raw_root, inputs.real_fraction)
    torch.manual_seed(sched.seed)
    rng = random.Random(sched.seed)
    student = student_model(teacher, shape.width, shape.decoder_width)
    if inputs.init:
        _init_from(student, inputs.init, shape.width, shape.decoder_width)
    net = student.depth_net
    params = ([p for n, p in net.named_parameters() if not n.startswith("encoder.")]
              if shares_encoder(shape) else list(net.parameters()))
    opt = torch.optim.Adam(params, lr=sched.lr)
    cfg = {**tcfg, "model": student.config.to_dict(), "distill": _distill_config(
        inputs, shape, sched, frames)}
    step = 0
    if last.is_file():
        try:
            meta = load_training_state(last, student, opt)
        except CheckpointError as exc:
            raise DistillError(str(exc)) from None
        saved = meta["config"].get("distill", {})
        for key in ("teacher_sha256", "width", "decoder_width", "batch", "grad_weight", "seed",
                    "freeze_bn"):
            was = saved.get(key, False if key == "freeze_bn" else None)
            if was != cfg["distill"][key]:
                raise DistillError(f"{last}: saved with distill.{key}={was!r}, "
                                   f"this command has {cfg['distill'][key]!r}; use a new --out")
        step = meta["step"]
        rng.seed(sched.seed + step)
        print(f"vo-distill: resumed from {last} at step {step}", flush=True)
    elif opts.outputs.export_only:
        raise DistillError(f"--export-only: {last} does not exist")
    return teacher, student, opt, cfg, frames, rng, step


def _distill_config(inputs: DistillInputs, shape: StudentShape, sched: DistillSchedule,
                    frames: TrainingFrames) -> dict:
    """The ``distill`` entry of the saved config (what a resumed run must match)."""
    return {"teacher": str(Path(inputs.teacher).name),
            "teacher_sha256": _sha256(inputs.teacher), "width": shape.width,
            "decoder_width": shape.decoder_width,
            "steps": sched.steps, "batch": sched.batch, "lr": sched.lr,
            "grad_weight": sched.grad_weight, "real_fraction": inputs.real_fraction,
            "seed": sched.seed, "frames": frames.counts(),
            "init": Path(inputs.init).name if inputs.init else None,
            "freeze_bn": bool(shape.freeze_bn),
            "raw_excluded_frames": sorted(RAW_VALIDATION_FRAMES)}


def _init_from(student, path, width: float, decoder_width: float | None = None) -> None:
    """Load the depth net of the vo-distill export ``path`` (width ``width``, decoder width
    ``decoder_width``) into ``student``."""
    from vo.method.checkpoint import CheckpointError, load_model

    try:
        init, _, _ = load_model(path)
    except CheckpointError as exc:
        raise DistillError(f"--init {path}: {exc}") from None
    have = (init.config.depth_width, init.config.depth_decoder_width)
    if have != (width, decoder_width):
        raise DistillError(f"--init {path}: its depth net has width / decoder width {have[0]} / "
                           f"{have[1]}, --width / --decoder-width are {width} / {decoder_width}")
    student.depth_net.load_state_dict(
        {k: v.float() for k, v in init.depth_net.state_dict().items()})


def _frozen_bn(net: nn.Module) -> nn.Module:
    """``net`` in training mode with every batch norm on its running statistics."""
    net.train()
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eval()
    return net


def _train(run: _RunState) -> int:
    """Steps until ``--steps`` or ``--time-limit-s``; saves ``last.safetensors`` every
    ``--ckpt-every`` steps and at the end; returns the step reached. ``--max-nonfinite``
    consecutive skipped steps (:func:`_distill_step`) are a :class:`DistillError`."""
    sched, out, student, opt, step = run.opts.schedule, run.out, run.student, run.opt, run.step
    last, log = out / "last.safetensors", out / "log.jsonl"
    tnet = run.teacher.depth_net.eval()  # batch norm on running statistics, no gradients
    for p in tnet.parameters():
        p.requires_grad_(False)
    net = (_frozen_bn(student.depth_net) if run.opts.shape.freeze_bn
           else student.depth_net.train())
    shared = shares_encoder(run.opts.shape)
    if shared:
        net.encoder.eval()  # the teacher's, frozen: its running statistics, no gradients
    t0 = time.monotonic()
    sums, count, bad = {"loss": 0.0, "log_l1": 0.0, "grad_l1": 0.0}, 0, 0
    stop = sched.steps if sched.stop_at is None else sched.stop_at
    max_bad, start = sched.max_nonfinite, step
    while step < stop:  # the time limit after one step at least: never an untrained export
        if sched.time_limit_s and step > start and time.monotonic() - t0 > sched.time_limit_s:
            print(f"vo-distill: time limit reached at step {step}", flush=True)
            break
        done = _distill_step(sched, tnet, net, opt, run.frames.sample(run.rng, sched.batch), step,
                             shared)
        step += 1
        if done is None:
            bad += 1
            print(f"vo-distill: warning: step {step}: non-finite loss or gradient; step "
                  f"skipped ({bad} in a row, stopping at {max_bad})", file=sys.stderr, flush=True)
            if bad >= max_bad:
                raise DistillError(f"{bad} consecutive steps (up to step {step}) had a "
                                   f"non-finite loss or gradient; stopped without an export "
                                   f"(lower --lr?); the last checkpoint: {describe_last(out)}")
        else:
            bad, count = 0, count + 1
            for k, v in done.items():
                sums[k] += v
        if step % sched.log_every == 0 and count:
            rec = {"step": step, **{k: v / count for k, v in sums.items()},
                   "lr": opt.param_groups[0]["lr"], "elapsed_s": time.monotonic() - t0}
            with open(log, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            print(json.dumps(rec), flush=True)
            sums, count = dict.fromkeys(sums, 0.0), 0
        if step % sched.ckpt_every == 0 or step == stop:
            run.save_training_checkpoint(last, student, opt, step, run.cfg)
    if step % sched.ckpt_every != 0 and step != stop:
        run.save_training_checkpoint(last, student, opt, step, run.cfg)
    return step


def _distill_step(sched: DistillSchedule, tnet, net, opt, x: torch.Tensor, step: int,
                  shared: bool) -> dict[str, float] | None:
    """One optimiser step of ``net`` towards the teacher ``tnet`` on the batch ``x``; its
    loss terms, or None when the loss or a gradient is not finite: the step is then skipped,
    the weights, Adam's state and the batch-norm statistics left as they were before it."""
    with torch.no_grad():
        feats = tnet.encoder(tnet.normalise(x))
        target = tnet.decode(feats, x.shape[-2:])
    for g in opt.param_groups:
        g["lr"] = _lr(step, sched.steps, sched.lr)
    buffers = [b.detach().clone() for b in net.buffers()]  # a NaN forward poisons them
    pred = net.decode(feats, x.shape[-2:]) if shared else net(x)
    loss, terms = distillation_loss(pred, target, sched.grad_weight)
    opt.zero_grad(set_to_none=True)
    finite = bool(torch.isfinite(loss.detach()))
    if finite:
        loss.backward()
        finite = all(bool(torch.isfinite(p.grad).all()) for g in opt.param_groups
                     for p in g["params"] if p.grad is not None)
    if not finite:
        opt.zero_grad(set_to_none=True)
        with torch.no_grad():
            for b, saved in zip(net.buffers(), buffers, strict=True):
                b.copy_(saved)
        return None
    opt.step()
    return {"loss": float(loss.detach()), **terms}


def _export(student, cfg, step, export, out, save_model_only, write_text_atomic) -> Path:
    student.eval()
    export = Path(export)
    # a student with the teacher's encoder is nearly the teacher's size: stored as the shipped
    # model is (per-channel int8 weights; the teacher's encoder re-quantised exactly), else fp16
    dtype = "float16" if cfg["distill"]["decoder_width"] is None else "int8"
    size_b = save_model_only(student, cfg, export, dtype=dtype,
                             info={"step": step, "distilled_from": cfg["distill"]["teacher"]})
    if out.is_dir():
        write_text_atomic(out / "export.json", json.dumps(
            {"export": str(export), "bytes": size_b, "step": step}, indent=1) + "\n")
    print(f"vo-distill: step {step}; exported {export} ({size_b / 1e6:.1f} MB)", flush=True)
    return out


def _sha256(path) -> str:
    from rundir.outputs import sha256_file

    return sha256_file(path)


__all__ = ["DistillError", "TrainingFrames", "check_outputs", "describe_last", "distill",
           "distillation_loss", "is_distilled_export", "owned_distill_folder", "prune_depth_net",
           "shares_encoder", "student_model"]
