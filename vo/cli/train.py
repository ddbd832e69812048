"""``vo-train``'s command line: flags into a configuration, then :func:`vo.training.trainer.train`.

The loop, the configuration's layers and what a run directory holds: :mod:`vo.training.trainer`
and :mod:`vo.training.train_config`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from vo.method import checkpoint as ckpt
from vo.training.train_config import (
    DATASET_BUILDERS,
    LOSS_FLAGS,
    ConfigError,
    default_config,
    parse_set,
    resolve_config,
)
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


def flag_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The configuration fragment of the flags the user typed (every default is SUPPRESSed):
    ``data``, ``train``, ``model`` and ``run`` keys, ``--set`` merged last."""
    from vo.data import parse_size

    given = vars(args)
    o: dict[str, dict[str, Any]] = {"data": {}, "train": {}, "model": {}, "run": {}}
    if "data_root" in given:
        o["data"]["data_root"] = str(Path(given["data_root"]).expanduser().resolve())
    if "sequences" in given:
        seqs = [s.strip() for s in given["sequences"].split(",") if s.strip()]
        if not seqs:
            raise ConfigError("--sequences: give at least one sequence name (A,B,...)")
        o["data"]["sequences"] = seqs
    if "format" in given:
        o["data"]["format"] = given["format"]
    if "size" in given:
        o["data"]["size"] = list(parse_size(given["size"]))
    if "camera" in given:
        o["data"]["camera"] = given["camera"]
    if given.get("allow_test_drives"):
        o["data"]["allow_test_drives"] = True
    if "K" in given:
        try:
            o["data"]["K"] = [float(v) for v in given["K"].split(",")]
        except ValueError:
            raise ConfigError(f"--K must be fx,fy,cx,cy, got {given['K']!r}") from None
    for name in ("calib", "fps", "fov", "every", "frames"):
        if name in given:
            o["data"][name] = given[name]
    if "augment" in given:
        o["data"]["augment"] = given["augment"]
    for name in ("batch", "lr", "seed", "max_nonfinite", "grad_clip"):
        if name in given:
            o["train"][name] = given[name]
    if "init" in given:
        o["train"]["init"] = str(Path(given["init"]).expanduser().resolve())
    if "beta1" in given or "beta2" in given:
        o["train"]["betas"] = [given.get("beta1", 0.9), given.get("beta2", 0.999)]
    if "mode" in given:
        o["model"]["mode"] = given["mode"]
    for flag, field in LOSS_FLAGS.items():
        if flag in given:
            o["model"][field] = given[flag]
    for name in ("steps", "ckpt_every", "log_every", "workers", "device", "tensorboard",
                 "time_limit_s", "keep_periodic"):
        if name in given:
            o["run"][name] = given[name]
    if "out" in given:
        o["run"]["out"] = str(Path(given["out"]).expanduser().resolve())
    if given.get("set"):
        for sec, vals in parse_set(given["set"]).items():
            o.setdefault(sec, {}).update(vals)
    return {k: v for k, v in o.items() if v}


def config_from_flags(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """:func:`vo.training.train_config.resolve_config` of vo-train's flags: ``(config,
    saved_config_or_None)``."""
    given = vars(args)
    resume_from = None
    if given.get("resume"):
        resume_from = given.get("out", default_config()["run"]["out"])
    return resolve_config(flag_overrides(args), config_file=given.get("config"),
                          resume_from=resume_from, mix_roots=given.get("mix_root"))


def main(argv: list[str] | None = None) -> int:
    """Console entry point of ``vo-train``; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        cfg, _ = config_from_flags(args)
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
