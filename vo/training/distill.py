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
import os
import random
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vo.method.networks import BasicBlock, DepthNet

#: drive 0005's frames with velodyne scans: its depth validation, never trained on
RAW_DRIVE = "2011_09_26_drive_0005_sync"
RAW_VALIDATION_FRAMES = frozenset(range(5))
RAW_CAMERAS = ("00", "01", "02", "03")


#: the marker of a folder vo-distill wrote: only such a folder is written into again
MARKER = "distill.json"
MARKER_FORMAT = "vo-distill"
#: what vo-distill writes into --out (and step_N.safetensors with --keep-steps)
OUT_FILES = frozenset({MARKER, "last.safetensors", "log.jsonl", "export.json",
                       "student.safetensors"})
_STEP_FILE = re.compile(r"^step_\d+\.safetensors$")
_TEMP_FILE = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)-[0-9a-f]{6}$")


class DistillError(ValueError):
    """A bad flag or input of vo-distill (one line, exit 2)."""


# ------------------------------------------------------------------------ outputs


def _abs(path) -> Path:
    return Path(os.path.abspath(os.path.expanduser(os.fspath(path)))).resolve()


def owned_distill_folder(folder: Path) -> bool:
    """A folder vo-distill wrote: its ``distill.json`` marker, or (a folder from before the
    marker) a ``last.safetensors`` that is a vo-distill training checkpoint."""
    from rundir.outputs import json_marker
    from vo.method.checkpoint import checkpoint_header

    if json_marker(MARKER, lambda d: d.get("format") == MARKER_FORMAT)(Path(folder)):
        return True
    meta = checkpoint_header(Path(folder) / "last.safetensors")
    if meta is None or meta.get("kind") != "training":
        return False
    try:
        cfg = json.loads(meta.get("config", "{}"))
    except ValueError:
        return False
    return isinstance(cfg, dict) and isinstance(cfg.get("distill"), dict)


def is_distilled_export(path: Path) -> bool:
    """A weights-only file vo-distill exported (its header: kind model, ``distilled_from``)."""
    from vo.method.checkpoint import checkpoint_header

    meta = checkpoint_header(path)
    if meta is None or meta.get("kind") != "model":
        return False
    try:
        info = json.loads(meta.get("info", "{}"))
    except ValueError:
        return False
    return isinstance(info, dict) and "distilled_from" in info


def check_outputs(args) -> tuple[Path, Path]:
    """``(out, export)`` once both are safe to write, before anything is read (the guard of
    rundir.outputs every writer asks): ``--out`` a new or empty folder or one vo-distill wrote,
    never a file, a user's folder, one holding an input or inside a frame root; ``--export``
    never a folder, an input (the teacher, ``--init``, ``OUT/last.safetensors``, a file under
    ``--synth-root`` / ``--raw-root``), another file vo-distill keeps in ``--out``, or an
    existing file that is not an earlier vo-distill export."""
    from rundir.outputs import OutputPathError, check_output_dir, check_output_file

    roots = [r for r in (args.synth_root, args.raw_root) if r]
    out = check_output_dir(args.out, "--out", owned_distill_folder,
                           f"{MARKER} of an earlier vo-distill",
                           inputs=[i for i in (args.teacher, args.init, *roots) if i])
    for flag, root in (("--synth-root", args.synth_root), ("--raw-root", args.raw_root)):
        if root and _abs(out).is_relative_to(_abs(root)):
            raise OutputPathError(f"--out {args.out} is inside the input folder {flag} {root}; "
                                  f"write somewhere else")
    export = Path(args.export) if args.export else out / "student.safetensors"
    name = _abs(export).name
    if (args.export and _abs(export).parent == _abs(out)
            and (name in OUT_FILES - {"student.safetensors"} or _STEP_FILE.match(name))):
        raise OutputPathError(f"--export {args.export}: {name} is a file vo-distill keeps in "
                              f"--out {args.out}; choose another name")
    check_output_file(export, "--export", inputs=(args.teacher, args.init,
                                                  out / "last.safetensors"),
                      input_dirs=roots, own=is_distilled_export)
    return out, export


def _open_out(out: Path, step: int) -> None:
    """Create ``out`` with its marker; remove what a killed vo-distill left there (temporary
    files of its own names, whose process is gone) and the log lines past ``step``, the one
    ``last.safetensors`` holds (a run stopped between a log line and its checkpoint), so a
    resumed log has each step once."""
    from rundir.atomic import write_text_atomic

    out.mkdir(parents=True, exist_ok=True)
    if not (out / MARKER).is_file():
        write_text_atomic(out / MARKER, json.dumps(
            {"format": MARKER_FORMAT, "version": 1, "files": sorted(OUT_FILES)}, indent=1) + "\n")
    for tmp in out.iterdir():
        m = _TEMP_FILE.match(tmp.name)
        if m and (m["name"] in OUT_FILES or _STEP_FILE.match(m["name"])) and tmp.is_file() \
                and not _alive(int(m["pid"])):
            tmp.unlink(missing_ok=True)
    log = out / "log.jsonl"
    if log.is_file() and not log.is_symlink():
        lines = log.read_text(encoding="utf-8", errors="replace").splitlines(keepends=True)
        kept = [x for x in lines if _log_step(x) is not None and _log_step(x) <= step]
        if kept != lines:
            write_text_atomic(log, "".join(kept))


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's: alive
        return True
    return True


def _log_step(line: str) -> int | None:
    try:
        rec = json.loads(line)
    except ValueError:
        return None
    step = rec.get("step") if isinstance(rec, dict) else None
    return step if isinstance(step, int) and not isinstance(step, bool) else None


def describe_last(out) -> str:
    """``OUT/last.safetensors (step N)``, or why there is none (for a stopped run's line)."""
    from vo.method.checkpoint import describe_checkpoint

    return describe_checkpoint(Path(out) / "last.safetensors")


# ----------------------------------------------------------------------------- pruning


def _top(score: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the ``k`` largest entries of ``score``, in increasing index order."""
    return torch.sort(torch.topk(score, k).indices).values


def _copy_conv(dst: nn.Module, src: nn.Module, out_idx, in_idx, transposed: bool = False):
    w = src.weight.detach()
    w = w[in_idx][:, out_idx] if transposed else w[out_idx][:, in_idx]
    dst.weight.data.copy_(w)
    if src.bias is not None:
        dst.bias.data.copy_(src.bias.detach()[out_idx])


def _copy_bn(dst: nn.BatchNorm2d, src: nn.BatchNorm2d, idx) -> None:
    for name in ("weight", "bias", "running_mean", "running_var"):
        getattr(dst, name).data.copy_(getattr(src, name).detach()[idx])
    dst.num_batches_tracked.data.copy_(src.num_batches_tracked)


def _gamma(bn: nn.BatchNorm2d) -> torch.Tensor:
    return bn.weight.detach().abs()


def prune_depth_net(teacher: DepthNet, width: float,
                    decoder_width: float | None = None) -> DepthNet:
    """A :class:`DepthNet` of ``width`` (its decoder of ``decoder_width`` where given) whose
    every layer is a sub-layer of ``teacher``'s (at width 1 the encoder is the teacher's).

    Each residual stream (the stem with layer1, and layers 2, 3, 4) keeps the channels with the
    largest summed ``|gamma|`` of the batch norms that write into it; a block's inner channels
    the largest ``|gamma|`` of its first norm; each decoder conv the output channels of largest
    weight L2 norm. The inputs of every layer follow the choice of what feeds them (the
    decoder's skips take the encoder's streams, the upsampled-disparity channel is kept)."""
    dec = width if decoder_width is None else decoder_width
    if not (0.0 < width <= 1.0 and 0.0 < dec <= 1.0 and min(width, dec) < 1.0):
        raise ValueError(f"prune_depth_net: width {width!r} and decoder width {dec!r} must be "
                         f"in (0, 1], one of them below 1")
    act = "elu" if isinstance(teacher.upconvs[0][1], nn.ELU) else "relu"
    student = DepthNet(scales=teacher.scales, activation=act, width=width,
                       decoder_width=decoder_width)
    if width == 1.0:
        student.encoder.load_state_dict(teacher.encoder.state_dict())
        streams = [torch.arange(c) for c in student.encoder.channels[1:]]
    else:
        streams = _prune_encoder(teacher.encoder, student.encoder)
    # the encoder's outputs: f1 (stem), f2 (layer1) share streams[0]; f3..f5 streams 1..3
    _prune_decoder(teacher, student, [streams[0], streams[0], streams[1], streams[2],
                                      streams[3]])
    return student


def _prune_encoder(te, se) -> list[torch.Tensor]:
    """Copy the kept channels of encoder ``te`` into ``se``; the four streams' indices."""
    c = se.channels
    score = _gamma(te.bn1) + sum(_gamma(b.bn2) for b in te.layer1)
    streams = [_top(score, c[0])]  # stem and layer1 share one stream (identity shortcuts)
    for name, k in (("layer2", c[2]), ("layer3", c[3]), ("layer4", c[4])):
        layer = getattr(te, name)
        score = sum(_gamma(b.bn2) for b in layer) + _gamma(layer[0].downsample[1])
        streams.append(_top(score, k))
    _copy_conv(se.conv1, te.conv1, streams[0], torch.arange(3))
    _copy_bn(se.bn1, te.bn1, streams[0])
    stream_in = streams[0]
    for li, name in enumerate(("layer1", "layer2", "layer3", "layer4")):
        out = streams[li]
        for tb, sb in zip(getattr(te, name), getattr(se, name), strict=True):
            tb: BasicBlock
            inner = _top(_gamma(tb.bn1), sb.conv1.out_channels)
            _copy_conv(sb.conv1, tb.conv1, inner, stream_in)
            _copy_bn(sb.bn1, tb.bn1, inner)
            _copy_conv(sb.conv2, tb.conv2, out, inner)
            _copy_bn(sb.bn2, tb.bn2, out)
            if tb.downsample is not None:
                _copy_conv(sb.downsample[0], tb.downsample[0], out, stream_in)
                _copy_bn(sb.downsample[1], tb.downsample[1], out)
            stream_in = out
    return streams


def _prune_decoder(teacher: DepthNet, student: DepthNet, feat_idx: list) -> None:
    """Copy the kept channels of ``teacher``'s decoder and heads into ``student``'s, the skips'
    inputs following the encoder features' kept indices ``feat_idx`` (f1..f5)."""
    skip_idx = {4: feat_idx[3], 3: feat_idx[2], 2: feat_idx[1], 1: feat_idx[0], 0: None}
    skip_ch_t = {lvl: (0 if lvl == 0 else teacher.encoder.channels[lvl - 1])
                 for lvl in range(5)}
    prev = feat_idx[4]
    for i, level in enumerate(range(4, -1, -1)):
        tu, su = teacher.upconvs[i][0], student.upconvs[i][0]
        up = _top(tu.weight.detach().pow(2).sum(dim=(0, 2, 3)), su.out_channels)
        _copy_conv(su, tu, up, prev, transposed=True)
        ti, si = teacher.iconvs[i][0], student.iconvs[i][0]
        parts = [up]
        offset = tu.out_channels
        if skip_idx[level] is not None:
            parts.append(offset + skip_idx[level])
            offset += skip_ch_t[level]
        if ti.in_channels > offset:  # the upsampled coarser disparity
            parts.append(torch.arange(offset, ti.in_channels))
        out = _top(ti.weight.detach().pow(2).sum(dim=(1, 2, 3)), si.out_channels)
        _copy_conv(si, ti, out, torch.cat(parts))
        if str(level) in teacher.heads:
            _copy_conv(student.heads[str(level)], teacher.heads[str(level)], torch.arange(1), out)
        prev = out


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


def shares_encoder(args) -> bool:
    """Whether the student keeps the teacher's encoder (width 1, a slimmer decoder): it is
    then frozen, and each batch's features are computed once for both."""
    return args.width == 1.0 and args.decoder_width is not None


def _lr(step: int, steps: int, lr: float, warmup: int = 50) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, steps - warmup))
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * t)))


def distill(args) -> Path:
    """The training loop of vo-distill (see the module docstring); returns ``--out``."""
    from rundir.atomic import write_text_atomic
    from vo.method.checkpoint import publish_as, save_model_only, save_training_checkpoint

    out, export = check_outputs(args)
    teacher, student, opt, cfg, frames, rng, step = _setup(args, out / "last.safetensors")
    if args.export_only:  # the weights of last.safetensors, written while a run goes on
        return _export(student, cfg, step, export, out, save_model_only, write_text_atomic)
    _open_out(out, step)
    step = _train(args, out, teacher, student, opt, cfg, frames, rng, step,
                  save_training_checkpoint)
    if args.keep_steps:
        publish_as(out / "last.safetensors", out / f"step_{step}.safetensors")
    return _export(student, cfg, step, export, out, save_model_only, write_text_atomic)


def _setup(args, last: Path):
    """The teacher, the student (resumed from ``last`` when it exists), its optimiser, the
    config to save, the frames, the sampler's RNG and the step reached."""
    from vo.method.checkpoint import CheckpointError, load_model, load_training_state

    teacher, tcfg, _ = load_model(args.teacher)
    if teacher.config.depth_width != 1.0:
        raise DistillError(f"--teacher {args.teacher}: its depth net has width "
                           f"{teacher.config.depth_width}; distil from a full-width model")
    size = tuple(tcfg.get("data", {}).get("size", (416, 128)))
    frames = TrainingFrames(size, args.synth_root, args.raw_root, args.real_fraction)
    torch.manual_seed(args.seed)
    rng = random.Random(args.seed)
    student = student_model(teacher, args.width, args.decoder_width)
    if args.init:
        _init_from(student, args.init, args.width, args.decoder_width)
    net = student.depth_net
    params = ([p for n, p in net.named_parameters() if not n.startswith("encoder.")]
              if shares_encoder(args) else list(net.parameters()))
    opt = torch.optim.Adam(params, lr=args.lr)
    cfg = {**tcfg, "model": student.config.to_dict(),
           "distill": {"teacher": str(Path(args.teacher).name),
                       "teacher_sha256": _sha256(args.teacher), "width": args.width,
                       "decoder_width": args.decoder_width,
                       "steps": args.steps, "batch": args.batch, "lr": args.lr,
                       "grad_weight": args.grad_weight, "real_fraction": args.real_fraction,
                       "seed": args.seed, "frames": frames.counts(),
                       "init": Path(args.init).name if args.init else None,
                       "freeze_bn": bool(args.freeze_bn),
                       "raw_excluded_frames": sorted(RAW_VALIDATION_FRAMES)}}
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
        rng.seed(args.seed + step)
        print(f"vo-distill: resumed from {last} at step {step}", flush=True)
    elif args.export_only:
        raise DistillError(f"--export-only: {last} does not exist")
    return teacher, student, opt, cfg, frames, rng, step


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


def _train(args, out: Path, teacher, student, opt, cfg, frames, rng, step: int,
           save_training_checkpoint) -> int:
    """Steps until ``--steps`` or ``--time-limit-s``; saves ``last.safetensors`` every
    ``--ckpt-every`` steps and at the end; returns the step reached. ``--max-nonfinite``
    consecutive skipped steps (:func:`_distill_step`) are a :class:`DistillError`."""
    last, log = out / "last.safetensors", out / "log.jsonl"
    tnet = teacher.depth_net.eval()  # batch norm on running statistics, no gradients
    for p in tnet.parameters():
        p.requires_grad_(False)
    net = (_frozen_bn(student.depth_net) if args.freeze_bn
           else student.depth_net.train())
    shared = shares_encoder(args)
    if shared:
        net.encoder.eval()  # the teacher's, frozen: its running statistics, no gradients
    t0 = time.monotonic()
    sums, count, bad = {"loss": 0.0, "log_l1": 0.0, "grad_l1": 0.0}, 0, 0
    stop = args.steps if args.stop_at is None else args.stop_at
    max_bad, start = getattr(args, "max_nonfinite", 10), step
    while step < stop:  # the time limit after one step at least: never an untrained export
        if args.time_limit_s and step > start and time.monotonic() - t0 > args.time_limit_s:
            print(f"vo-distill: time limit reached at step {step}", flush=True)
            break
        done = _distill_step(args, tnet, net, opt, frames.sample(rng, args.batch), step, shared)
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
        if step % args.log_every == 0 and count:
            rec = {"step": step, **{k: v / count for k, v in sums.items()},
                   "lr": opt.param_groups[0]["lr"], "elapsed_s": time.monotonic() - t0}
            with open(log, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            print(json.dumps(rec), flush=True)
            sums, count = dict.fromkeys(sums, 0.0), 0
        if step % args.ckpt_every == 0 or step == stop:
            save_training_checkpoint(last, student, opt, step, cfg)
    if step % args.ckpt_every != 0 and step != stop:
        save_training_checkpoint(last, student, opt, step, cfg)
    return step


def _distill_step(args, tnet, net, opt, x: torch.Tensor, step: int,
                  shared: bool) -> dict[str, float] | None:
    """One optimiser step of ``net`` towards the teacher ``tnet`` on the batch ``x``; its
    loss terms, or None when the loss or a gradient is not finite: the step is then skipped,
    the weights, Adam's state and the batch-norm statistics left as they were before it."""
    with torch.no_grad():
        feats = tnet.encoder(tnet.normalise(x))
        target = tnet.decode(feats, x.shape[-2:])
    for g in opt.param_groups:
        g["lr"] = _lr(step, args.steps, args.lr)
    buffers = [b.detach().clone() for b in net.buffers()]  # a NaN forward poisons them
    pred = net.decode(feats, x.shape[-2:]) if shared else net(x)
    loss, terms = distillation_loss(pred, target, args.grad_weight)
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
