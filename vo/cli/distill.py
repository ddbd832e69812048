"""``vo-distill``: the command line of :mod:`vo.training.distill` (a half-width depth net
distilled from a trained one, issue 25; ``scripts/distill.sh`` is the shipped student's recipe).
Bad flags and inputs: one line naming the flag, exit 2."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

from vo.training.distill import RAW_DRIVE, DistillError, describe_last, distill
from vo.training.distill_options import (
    DistillInputs,
    DistillOptions,
    DistillOutputs,
    DistillSchedule,
    StudentShape,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vo-distill", description="Distil a slimmer depth net "
                                "from a trained checkpoint (issue 25).")
    p.add_argument("--teacher", required=True, help="the full-width checkpoint to distil")
    p.add_argument("--out", required=True, help="training folder (last.safetensors, log)")
    p.add_argument("--width", type=float, default=0.5,
                   help="student channel width (0, 1]; 1 with --decoder-width: the teacher's "
                        "encoder, frozen")
    p.add_argument("--decoder-width", type=float, default=None,
                   help="the student decoder's own channel width (0, 1) (default: --width)")
    p.add_argument("--steps", type=int, default=2000,
                   help="optimiser steps (the cosine schedule's length; default 2000)")
    p.add_argument("--batch", type=int, default=4, help="frames a step (default 4)")
    p.add_argument("--lr", type=float, default=5e-4, help="peak Adam learning rate")
    p.add_argument("--grad-weight", type=float, default=1.0,
                   help="weight of the log-disparity gradient term (default 1)")
    p.add_argument("--real-fraction", type=float, default=0.4,
                   help="share of each batch drawn from the real drive's frames")
    p.add_argument("--synth-root", help="root of the synthetic streets (sequences/train*)")
    p.add_argument("--raw-root", help="KITTI raw root holding 2011_09_26/" + RAW_DRIVE)
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--time-limit-s", type=float, default=0.0,
                   help="stop (and export) after this many seconds of training (default 0: no "
                        "limit)")
    p.add_argument("--max-nonfinite", type=int, default=10,
                   help="consecutive steps with a non-finite loss or gradient (each skipped) "
                        "that stop the run, without an export (default 10)")
    p.add_argument("--stop-at", type=int, default=None,
                   help="stop (and export) at this step, the schedule still --steps long (the "
                        "shipped student is the 2,600-step schedule's step 1,500)")
    p.add_argument("--ckpt-every", type=int, default=100,
                   help="steps between OUT/last.safetensors writes (default 100)")
    p.add_argument("--log-every", type=int, default=20,
                   help="steps between OUT/log.jsonl lines (default 20)")
    p.add_argument("--export-only", action="store_true",
                   help="only write --export from OUT/last.safetensors (no training)")
    p.add_argument("--keep-steps", action="store_true", help="also keep step_N.safetensors")
    p.add_argument("--export", help="weights-only file to write at the end (default "
                                    "OUT/student.safetensors)")
    p.add_argument("--threads", type=int, help="torch CPU threads (>= 1)")
    p.add_argument("--init", help="start from this student checkpoint (a vo-distill export of "
                                  "the same --width) instead of pruning the teacher")
    p.add_argument("--freeze-bn", action="store_true",
                   help="train with batch norm on its running statistics (the pruned "
                        "teacher's), as inference runs, instead of a batch's statistics")
    return p


#: (flag, lowest, highest, lowest included, highest included) of each number flag (None: no
#: upper bound)
_RANGES = (("width", 0.0, 1.0, False, True), ("decoder_width", 0.0, 1.0, False, False),
           ("lr", 0.0, 1.0, False, True), ("grad_weight", 0.0, None, True, None),
           ("real_fraction", 0.0, 1.0, True, True), ("time_limit_s", 0.0, None, True, None),
           ("steps", 1, None, True, None), ("batch", 1, None, True, None),
           ("ckpt_every", 1, None, True, None), ("log_every", 1, None, True, None),
           ("max_nonfinite", 1, None, True, None), ("threads", 1, None, True, None),
           ("seed", 0, 2**32 - 1, True, True))


def _interval(lo, hi, lo_in, hi_in) -> str:
    if hi is None:
        return f"{'>=' if lo_in else '>'} {lo}"
    return f"in {'[' if lo_in else '('}{lo}, {hi}{']' if hi_in else ')'}"


def check_args(args) -> None:
    """Every number flag finite and in its range, before anything is read or written
    (``--grad-weight nan`` trained a student of NaN weights; ``--lr 0`` one that never moved;
    ``--threads -2`` was a traceback)."""
    for name, lo, hi, lo_in, hi_in in _RANGES:
        value = getattr(args, name)
        if value is None:
            continue
        ok = math.isfinite(value) and (value >= lo if lo_in else value > lo)
        if hi is not None:
            ok = ok and (value <= hi if hi_in else value < hi)
        if not ok:
            raise DistillError(f"--{name.replace('_', '-')} must be "
                               f"{_interval(lo, hi, lo_in, hi_in)}, got {value}")
    if args.decoder_width is None and args.width == 1.0:
        raise DistillError("--width must be in (0, 1), got 1.0 (width 1 needs --decoder-width)")
    if args.stop_at is not None and not 1 <= args.stop_at <= args.steps:
        raise DistillError(f"--stop-at must be in [1, --steps], got {args.stop_at}")
    if not Path(args.teacher).is_file():
        raise DistillError(f"--teacher {args.teacher}: no such file")
    if args.init and not Path(args.init).is_file():
        raise DistillError(f"--init {args.init}: no such file")


def options(args) -> DistillOptions:
    """The flags in their typed groups (what :func:`vo.training.distill.distill` takes)."""
    return DistillOptions(
        inputs=DistillInputs(teacher=args.teacher, init=args.init, synth_root=args.synth_root,
                             raw_root=args.raw_root, real_fraction=args.real_fraction),
        outputs=DistillOutputs(out=args.out, export=args.export, export_only=args.export_only),
        shape=StudentShape(width=args.width, decoder_width=args.decoder_width,
                           freeze_bn=args.freeze_bn),
        schedule=DistillSchedule(steps=args.steps, stop_at=args.stop_at, batch=args.batch,
                                 lr=args.lr, grad_weight=args.grad_weight, seed=args.seed,
                                 log_every=args.log_every, ckpt_every=args.ckpt_every,
                                 time_limit_s=args.time_limit_s, keep_steps=args.keep_steps,
                                 max_nonfinite=args.max_nonfinite))


def _error_line(exc: Exception) -> str:
    """The one line of a bad input (DistillError, CheckpointError, OutputPathError: their
    text) or of a read-only or full disk outside the atomic writes (rundir's wording)."""
    if isinstance(exc, ValueError):
        return f"vo-distill: error: {exc}"
    from rundir.errors import os_error_text

    return f"vo-distill: error: {os_error_text(exc)}"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        check_args(args)
        if args.threads:
            torch.set_num_threads(args.threads)
        distill(options(args))
    except (ValueError, OSError) as exc:
        print(_error_line(exc), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vo-distill: interrupted; every file is whole (written atomically); the last "
              f"checkpoint: {describe_last(args.out)}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
