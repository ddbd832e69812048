"""``vo-train``'s command line: flags into a configuration, then :func:`vo.training.trainer.train`.

The loop, the configuration's layers and what a run directory holds: :mod:`vo.training.trainer`
and :mod:`vo.training.train_config`.
"""

from __future__ import annotations

import argparse
import json
import sys

from vo.method import checkpoint as ckpt
from vo.training.train_config import DATASET_BUILDERS, ConfigError, resolve_config
from vo.training.trainer import TrainingError, train


def build_parser() -> argparse.ArgumentParser:
    """vo-train's flags, by group; every default SUPPRESSed, so only typed flags override."""
    S = argparse.SUPPRESS
    p = argparse.ArgumentParser(
        prog="vo-train",
        description="Train struct2depth (depth, ego-motion, object motion) on KITTI-layout "
                    "sequences. Precedence: defaults < --config FILE < flags; with --resume "
                    "the saved run's config replaces the defaults.",
        argument_default=S,
    )
    for add in (_add_data_flags, _add_optimisation_flags,
                _add_loss_flags, _add_run_control_flags):
        add(p)
    return p


def _add_data_flags(p: argparse.ArgumentParser) -> None:
    """The data: root, sequences, format, size, camera, mixes, footage, frames, augmentation."""
    from vo.data.intrinsics import add_footage_flags

    g = p.add_argument_group("data")
    g.add_argument("--data-root", help="data root in KITTI layout (default: vo.common.paths default)")
    g.add_argument("--sequences", help="comma-separated sequence names, e.g. 00,01,02")
    g.add_argument("--format", help=f"dataset layout (default kitti; known: {', '.join(sorted(DATASET_BUILDERS))})")
    g.add_argument("--size", help="network input WIDTHxHEIGHT (default 416x128)")
    g.add_argument("--camera", type=int, help="camera index 0-3 (default: 2 if present, else 0)")
    g.add_argument("--allow-test-drives", action="store_true",
                   help="train on odometry 09/10 (raw 2011_09_30_drive_0033/0034) anyway; "
                        "they are the pose test set, so this leaks it (warns loudly)")
    g.add_argument("--mix-root", action="append", metavar="ROOT",
                   help="data root of the data.mix sources (a --config's further sources): once "
                        "for every entry without one, or once per entry in order")
    add_footage_flags(g)
    g.add_argument("--frames", metavar="A:B", help="folder/video: source frame range (B "
                   "exclusive), applied before --every/--fps")
    g.add_argument("--augment", action=argparse.BooleanOptionalAction,
                   help="colour jitter + horizontal flip (default on)")


def _add_optimisation_flags(p: argparse.ArgumentParser) -> None:
    """Mode, batch, steps, Adam, seed, the non-finite guard, clipping, --init."""
    g = p.add_argument_group("optimisation")
    g.add_argument("--mode", choices=("baseline", "motion"), help="struct2depth mode (default baseline)")
    g.add_argument("--batch", type=int, help="batch size per process (default 4)")
    g.add_argument("--steps", type=int, help="train until this step (default 1000)")
    g.add_argument("--lr", type=float, help="Adam learning rate (default 2e-4)")
    g.add_argument("--beta1", type=float, help="Adam beta1 (default 0.9)")
    g.add_argument("--beta2", type=float, help="Adam beta2 (default 0.999)")
    g.add_argument("--seed", type=int, help="seed of weights init and data order (default 8964)")
    g.add_argument("--max-nonfinite", type=int,
                   help="stop after this many consecutive non-finite steps (default 10)")
    g.add_argument("--grad-clip", type=float, help="clip the gradient norm (default: off)")
    g.add_argument("--init", help="start from this checkpoint's weights (another training "
                   "stage; a fresh optimiser)")


def _add_loss_flags(p: argparse.ArgumentParser) -> None:
    """Loss weights and the size prior (the model configuration), --set."""
    g = p.add_argument_group("loss weights (model config)")
    g.add_argument("--w-l1", type=float, help="photometric L1 weight (default 0.85)")
    g.add_argument("--w-ssim", type=float, help="photometric SSIM weight (default 0.15)")
    g.add_argument("--w-smooth", type=float, help="disparity smoothness weight (default 0.04)")
    g.add_argument("--w-size", type=float, help="object size constraint weight (default 0.0005)")
    g.add_argument("--size-prior", choices=("per_class", "global"),
                   help="object height prior: per_class (paper, default) or global (original code)")
    g.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="set any config key, VALUE as JSON (repeatable), e.g. model.smooth_weight=0.02")


def _add_run_control_flags(p: argparse.ArgumentParser) -> None:
    """--out, --resume, --config, checkpoints, logs, workers, device, limits."""
    g = p.add_argument_group("run control")
    g.add_argument("--out", help="run directory for checkpoints and logs (default runs/train)")
    g.add_argument("--resume", action="store_true", help="continue the run in --out")
    g.add_argument("--config", help="JSON file with sections data/train/model/run (any subset)")
    g.add_argument("--ckpt-every", type=int, help="checkpoint period in steps (default 500)")
    g.add_argument("--log-every", type=int, help="metrics.jsonl period in steps (default 10)")
    g.add_argument("--workers", type=int, help="DataLoader worker processes (default 0)")
    g.add_argument("--device", choices=("auto", "cpu", "cuda"), help="default auto: GPU if present")
    g.add_argument("--tensorboard", action="store_true", help="also write TensorBoard scalars")
    g.add_argument("--keep-periodic", type=int,
                   help="keep the newest N step_*.safetensors (default 5; 0 keeps all)")
    g.add_argument("--time-limit-s", type=float,
                   help="stop (with a checkpoint) after this many seconds of training")
    g.add_argument("--print-config", action="store_true",
                   help="print the resolved configuration and exit")


def main(argv: list[str] | None = None) -> int:
    """Console entry point of ``vo-train``; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        cfg, _ = resolve_config(args)
        if vars(args).get("print_config"):
            print(json.dumps(cfg, indent=2, sort_keys=True))
            return 0
        summary = train(cfg, resume=bool(vars(args).get("resume")))
    except (ConfigError, ckpt.CheckpointError, TrainingError, ValueError, FileNotFoundError) as exc:
        print(f"vo-train: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a read-only or full disk outside a checkpoint write
        from rundir.errors import os_error_text

        print(f"vo-train: error: {os_error_text(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vo-train: interrupted; resume with --resume from the last checkpoint",
              file=sys.stderr)
        return 130
    if summary["rank"] == 0:
        print(f"vo-train: reached step {summary['step']} "
              f"({summary['skipped']} skipped); checkpoints in {summary['out']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
