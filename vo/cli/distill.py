"""``vo-distill``: the command line of :mod:`vo.training.distill` (a half-width depth net
distilled from a trained one, issue 25; ``scripts/distill.sh`` is the shipped student's recipe).
Bad flags and inputs: one line naming the flag, exit 2."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from vo.training.distill import RAW_DRIVE, DistillError, distill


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
    p.add_argument("--time-limit-s", type=float, default=0.0, help="stop (and export) after")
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
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--init", help="start from this student checkpoint (a vo-distill export of "
                                  "the same --width) instead of pruning the teacher")
    p.add_argument("--freeze-bn", action="store_true",
                   help="train with batch norm on its running statistics (the pruned "
                        "teacher's), as inference runs, instead of a batch's statistics")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.decoder_width is None and not 0.0 < args.width < 1.0:
            raise DistillError(f"--width must be in (0, 1), got {args.width}")
        if args.decoder_width is not None and not (0.0 < args.width <= 1.0
                                                   and 0.0 < args.decoder_width < 1.0):
            raise DistillError(f"--decoder-width must be in (0, 1) and --width in (0, 1], got "
                               f"{args.decoder_width} / {args.width}")
        if args.stop_at is not None and not 1 <= args.stop_at <= args.steps:
            raise DistillError(f"--stop-at must be in [1, --steps], got {args.stop_at}")
        for flag in ("steps", "batch", "ckpt_every", "log_every"):
            if getattr(args, flag) < 1:
                raise DistillError(f"--{flag.replace('_', '-')} must be >= 1, got "
                                   f"{getattr(args, flag)}")
        if not 0.0 <= args.real_fraction <= 1.0:
            raise DistillError(f"--real-fraction must be in [0, 1], got {args.real_fraction}")
        if not Path(args.teacher).is_file():
            raise DistillError(f"--teacher {args.teacher}: no such file")
        if args.init and not Path(args.init).is_file():
            raise DistillError(f"--init {args.init}: no such file")
        if args.threads:
            torch.set_num_threads(args.threads)
        distill(args)
    except (DistillError, ValueError) as exc:
        print(f"vo-distill: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
