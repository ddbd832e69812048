"""``vo-train``: train struct2depth (baseline or motion mode) on KITTI-layout sequences.

One command from a laptop to a GPU node::

    vo-train --data-root ROOT --sequences 00,01 --mode motion --steps 20000 --out runs/m
    torchrun --nproc_per_node=2 -m vo.train --data-root ROOT --sequences 00,01 ...
    vo-train --out runs/m --resume --steps 40000        # continue the same run

Configuration precedence: built-in defaults < ``--config FILE`` (JSON, the
sections below, any subset) < explicit flags. With ``--resume`` the saved
configuration takes the defaults' place, and any difference outside the
run-control section (``run``: out, steps, ckpt_every, log_every, workers,
device, tensorboard, time_limit_s) is an error that lists the differing keys.

The resolved configuration (sections ``data``, ``train``, ``model``, ``run``)
is written to ``DIR/config.json`` and into every checkpoint. ``DIR`` holds:

- ``metrics.jsonl``: one JSON object per logged step: ``step``, every loss term,
  ``lr``, ``grad_norm``, ``time`` (training seconds since the run began, summed
  over resumes), ``wall`` (unix time), ``it_per_s``, ``skipped`` (non-finite
  steps so far);
- ``last.safetensors`` and the newest ``run.keep_periodic`` ``step_NNNNNNN.safetensors``
  (``last`` is a hard link to the newest): checkpoints (see
  :mod:`vo.checkpoint`), written atomically;
- ``tb/`` with TensorBoard scalars when ``--tensorboard`` and tensorboard is installed.

Steps are numbered by completed optimisation iterations (1..steps). A step
whose loss or gradient is not finite is skipped (no optimiser update, a
warning); ``train.max_nonfinite`` consecutive ones stop the run with an error.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import random
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, default_collate

from vo import checkpoint as ckpt
from vo import distributed as vdist
from vo.progress import Progress

CONFIG_FORMAT = "vo-train-config"
CONFIG_VERSION = 1
# Keys that control how a run proceeds, not what it computes: they may change on --resume.
RUN_CONTROL_SECTION = "run"

# Loss-weight flags and the ModelConfig field each sets.
LOSS_FLAGS: dict[str, str] = {
    "w_l1": "l1_weight",
    "w_ssim": "ssim_weight",
    "w_smooth": "smooth_weight",
    "w_size": "size_weight",
    "size_prior": "size_prior",
}


class TrainingError(RuntimeError):
    """Training cannot go on (persistent non-finite losses, bad data, ...)."""


class ConfigError(ValueError):
    """The configuration (file, flags or resume) is invalid."""


# ---------------------------------------------------------------- configuration


def default_config() -> dict[str, Any]:
    """The built-in defaults: struct2depth's published training recipe."""
    return {
        "format": CONFIG_FORMAT,
        "version": CONFIG_VERSION,
        "data": {
            "format": "kitti",
            "data_root": None,
            "sequences": [],
            "camera": None,
            "size": [416, 128],
            "augment": True,
            "max_instances": 8,
            "id_alignment": "iou",
            "allow_test_drives": False,
            "K": None,
            "calib": None,
            "fov": None,
            "every": None,
            "frames": None,
            "fps": None,
            "domain_randomisation": False,
        },
        # Supervised terms against synthetic ground truth (vo.supervision; 0 = off, the
        # paper's recipe): depth (scale-invariant log), ego and object motion (L1).
        "supervision": {"depth": 0.0, "ego": 0.0, "objects": 0.0, "depth_lambda": 0.85,
                        "rotation_weight": 1.0},
        "train": {
            "batch": 4,
            "lr": 2e-4,
            "betas": [0.9, 0.999],
            "seed": 8964,
            "max_nonfinite": 10,
            "grad_clip": None,
            "init": None,
        },
        "model": _default_model_dict(),
        "run": {
            "out": "runs/train",
            "steps": 1000,
            "ckpt_every": 500,
            "log_every": 10,
            "workers": 0,
            "device": "auto",
            "tensorboard": False,
            "time_limit_s": None,
            "keep_periodic": 5,
        },
    }


def _default_model_dict() -> dict[str, Any]:
    from vo.config import ModelConfig

    return ModelConfig().to_dict()


def deep_update(base: dict[str, Any], override: dict[str, Any], where: str) -> dict[str, Any]:
    """Return ``base`` updated by ``override`` section by section; unknown keys are errors."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if key not in out:
            raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(out))})")
        if isinstance(out[key], dict) and key != "model":
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: {key!r} must be an object")
            out[key] = deep_update(out[key], value, f"{where}: {key}")
        elif key == "model":
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: 'model' must be an object")
            unknown = sorted(set(value) - set(out["model"]))
            if unknown:
                raise ConfigError(
                    f"{where}: unknown model keys {unknown} (known: {', '.join(sorted(out['model']))})"
                )
            out["model"] = {**out["model"], **copy.deepcopy(value)}
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """Read a ``--config`` JSON file (any subset of the sections)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config {p}: no such file") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--config {p}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config {p}: expected a JSON object with sections data/train/model/run")
    data.pop("format", None)
    data.pop("version", None)
    data.pop("comment", None)
    return data


def flatten(cfg: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}``."""
    out: dict[str, Any] = {}
    for k, v in cfg.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Keys (dotted) outside the ``run`` section whose values differ, as readable lines."""
    a = {k: v for k, v in flatten(saved).items() if not k.startswith(RUN_CONTROL_SECTION + ".")}
    b = {k: v for k, v in flatten(current).items() if not k.startswith(RUN_CONTROL_SECTION + ".")}
    # A key added to the built-in defaults after the run was saved reads as its default.
    defaults = flatten(default_config())
    diffs = []
    for key in sorted(set(a) | set(b)):
        if key not in a and key in defaults and b.get(key) == defaults[key]:
            continue
        if a.get(key, "<absent>") != b.get(key, "<absent>"):
            diffs.append(f"{key}: saved {a.get(key, '<absent>')!r}, now {b.get(key, '<absent>')!r}")
    return diffs


def _parse_set(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) != 2:
            raise ConfigError(f"--set {item!r}: the key must be SECTION.KEY, e.g. model.smooth_weight")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out.setdefault(parts[0], {})[parts[1]] = value
    return out


def _flag_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """Only the flags the user typed (argparse defaults are SUPPRESSed)."""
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
        for sec, vals in _parse_set(given["set"]).items():
            o.setdefault(sec, {}).update(vals)
    return {k: v for k, v in o.items() if v}


def _check_numbers(t: dict[str, Any], d: dict[str, Any]) -> None:
    """Finite, in-range optimisation numbers (a negative grad_clip reverses the gradient)."""
    from vo.validate import FlagError, check_number

    rules = [("train.grad_clip (--grad-clip)", t.get("grad_clip"), {"above": 0}),
             ("train.lr (--lr)", t.get("lr"), {"above": 0}),
             ("train.seed (--seed)", t.get("seed"), {"minimum": 0, "integer": True}),
             ("data.fps (--fps)", d.get("fps"), {"above": 0})]
    betas = t.get("betas")
    if not (isinstance(betas, (list, tuple)) and len(betas) == 2):
        raise ConfigError(f"train.betas must be [beta1, beta2], got {betas!r}")
    rules += [(f"train.betas[{i}] (--beta{i + 1})", b, {"minimum": 0, "maximum": 0.999999,
                                                        "optional": False})
              for i, b in enumerate(betas)]
    for name, value, rule in rules:
        try:
            check_number(name, value, **rule)
        except FlagError as exc:
            raise ConfigError(str(exc)) from None


def validate_config(cfg: dict[str, Any]) -> None:
    """Check types and ranges; raise :class:`ConfigError` with the offending key."""
    d, t, r = cfg["data"], cfg["train"], cfg["run"]
    if not d["sequences"] and d["format"] == "kitti":
        raise ConfigError("data.sequences is empty: pass --sequences A,B,... (or put them in --config)")
    if not isinstance(d["sequences"], list) or not all(isinstance(s, str) for s in d["sequences"]):
        raise ConfigError(f"data.sequences must be a list of names, got {d['sequences']!r}")
    if d["format"] not in DATASET_BUILDERS:
        raise ConfigError(
            f"data.format {d['format']!r} is not supported (known: {', '.join(sorted(DATASET_BUILDERS))})"
        )
    size = d["size"]
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise ConfigError(f"data.size must be [W, H] positive ints, got {size!r}")
    _check_numbers(t, d)
    for key, lo in (("batch", 1),):
        if not isinstance(t[key], int) or t[key] < lo:
            raise ConfigError(f"train.{key} must be an int >= {lo}, got {t[key]!r}")
    if not (isinstance(t["lr"], (int, float)) and t["lr"] > 0):
        raise ConfigError(f"train.lr must be > 0, got {t['lr']!r}")
    if not isinstance(t["max_nonfinite"], int) or t["max_nonfinite"] < 1:
        raise ConfigError(f"train.max_nonfinite must be an int >= 1, got {t['max_nonfinite']!r}")
    for key in ("steps", "ckpt_every", "log_every"):
        if not isinstance(r[key], int) or r[key] < (0 if key == "steps" else 1):
            raise ConfigError(f"run.{key} must be a positive int, got {r[key]!r}")
    if not isinstance(r["workers"], int) or r["workers"] < 0:
        raise ConfigError(f"run.workers must be an int >= 0, got {r['workers']!r}")
    if r["time_limit_s"] is not None and not (
            isinstance(r["time_limit_s"], (int, float)) and r["time_limit_s"] > 0):
        raise ConfigError(f"run.time_limit_s must be > 0 seconds or null, got {r['time_limit_s']!r}")
    if not isinstance(r["keep_periodic"], int) or r["keep_periodic"] < 0:
        raise ConfigError(f"run.keep_periodic must be an int >= 0, got {r['keep_periodic']!r}")
    if r["device"] not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"run.device must be auto, cpu or cuda, got {r['device']!r}")
    from vo.config import ModelConfig
    from vo.supervision import Supervision

    try:
        ModelConfig.from_dict(cfg["model"])
    except (TypeError, ValueError, KeyError) as exc:
        raise ConfigError(f"model config invalid: {exc}") from exc
    try:
        Supervision.from_dict(cfg.get("supervision"))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if t.get("init") is not None and not Path(str(t["init"])).is_file():
        raise ConfigError(f"train.init (--init): no checkpoint file at {t['init']}")
    if not isinstance(d.get("domain_randomisation", False), bool):
        raise ConfigError(f"data.domain_randomisation must be true or false, got "
                          f"{d['domain_randomisation']!r}")


def resolve_config(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Defaults (or the saved run's config with --resume) < --config < flags.

    Returns ``(config, saved_config_or_None)``.
    """
    base = default_config()
    saved = None
    given = vars(args)
    if given.get("resume"):
        out = Path(given.get("out", base["run"]["out"])).expanduser().resolve()
        last = out / "last.safetensors"
        if not last.is_file():
            raise ConfigError(f"--resume: no checkpoint to resume from at {last}")
        _, meta = ckpt.read_checkpoint(last)
        if meta.get("kind") != "training":
            raise ConfigError(f"--resume: {last} is a {meta.get('kind')!r} checkpoint; a "
                              f"weights-only file cannot resume (it has no optimiser state); "
                              f"start a new run with --init {last} instead")
        saved = meta["config"]
        base = deep_update(base, {k: v for k, v in saved.items() if k in base and
                                  k not in ("format", "version")}, f"{last} config")
    cfg = base
    if given.get("config"):
        cfg = deep_update(cfg, load_config_file(given["config"]), f"--config {given['config']}")
    cfg = deep_update(cfg, _flag_overrides(args), "command line")
    if cfg["run"]["out"]:
        cfg["run"]["out"] = str(Path(cfg["run"]["out"]).expanduser().resolve())
    if cfg["data"]["data_root"] is None:
        from vo.paths import resolve_data_root

        cfg["data"]["data_root"] = str(resolve_data_root(None).resolve())
    validate_config(cfg)
    if saved is not None:
        diffs = config_differences(saved, cfg)
        if diffs:
            raise ConfigError(
                "--resume: the configuration differs from the saved run's "
                f"({cfg['run']['out']}/last.safetensors) in {len(diffs)} key(s):\n  "
                + "\n  ".join(diffs)
                + "\nOnly run-control keys (steps, ckpt_every, log_every, workers, device, "
                "tensorboard, time_limit_s) may change on resume; start a new --out for a different configuration."
            )
    return cfg, saved


# ------------------------------------------------------------------------ data


def _build_kitti(cfg: dict[str, Any]) -> Dataset:
    from vo.data import TripletDataset
    from vo.data.formats import open_training_sequences

    d = cfg["data"]
    # split hygiene: odometry 09/10 are refused unless data.allow_test_drives
    seqs = open_training_sequences("kitti", d["data_root"], list(d["sequences"]),
                                   allow_test_drives=bool(d.get("allow_test_drives")),
                                   camera=d["camera"])
    if cfg["model"].get("mode") == "motion":
        with_masks = [s.name for s in seqs if s.has_masks]
        if not with_masks:
            raise ConfigError(
                "mode 'motion' needs instance masks, but none of the sequences "
                f"{', '.join(d['sequences'])} under {d['data_root']} has them "
                "(expected sequences/NN/instances_C/NNNNNN.png; run vo-prep to make them, "
                "or train with --mode baseline)"
            )
        without = [s.name for s in seqs if not s.has_masks]
        if without:
            warnings.warn(
                f"mode motion: sequences {', '.join(without)} have no instance masks; their "
                "triplets train as if the whole scene were static", stacklevel=2
            )
    return TripletDataset(
        seqs,
        size=tuple(d["size"]),
        augment=bool(d["augment"]),
        max_instances=int(d["max_instances"]),
        seed=int(cfg["train"]["seed"]),
        id_alignment=d["id_alignment"],
        with_gt=_supervision(cfg).active,
        domain_randomisation=bool(d.get("domain_randomisation", False)),
    )


def _supervision(cfg: dict[str, Any]):
    from vo.supervision import Supervision

    return Supervision.from_dict(cfg.get("supervision"))


DATASET_BUILDERS: dict[str, Callable[[dict[str, Any]], Dataset]] = {"kitti": _build_kitti}


def register_format(name: str, builder: Callable[[dict[str, Any]], Dataset]) -> None:
    """Add a ``--format`` (e.g. kitti-raw, cityscapes): ``builder(cfg) -> Dataset``."""
    DATASET_BUILDERS[name] = builder


def _build_other_format(cfg: dict[str, Any]) -> Dataset:
    from vo.data.formats import dataset_from_config

    try:
        return dataset_from_config(cfg)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


for _fmt in ("kitti-raw", "cityscapes", "folder", "video", "struct2depth"):
    register_format(_fmt, _build_other_format)


def build_dataset(cfg: dict[str, Any]) -> Dataset:
    """The training dataset the config describes, dispatched on ``data.format``.

    Items are :class:`vo.data.TripletDataset` samples (dicts of fixed-shape tensors).
    """
    fmt = cfg["data"]["format"]
    if fmt not in DATASET_BUILDERS:
        raise ConfigError(f"data.format {fmt!r} is not supported (known: {', '.join(sorted(DATASET_BUILDERS))})")
    return DATASET_BUILDERS[fmt](cfg)


class _EpochItems(Dataset):
    """Reads ``(index, epoch)`` pairs, so augmentation depends on the epoch, not on worker state."""

    def __init__(self, base: Dataset) -> None:
        self.base = base

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: tuple[int, int]):
        index, epoch = key
        if hasattr(self.base, "set_epoch"):
            self.base.set_epoch(epoch)
        return self.base[index]


class StepBatchSampler(Sampler):
    """Batches of ``(index, epoch)`` for steps ``start .. stop-1`` of this rank (see vo.distributed)."""

    def __init__(self, n: int, batch: int, seed: int, start: int, stop: int,
                 rank: int = 0, world_size: int = 1) -> None:
        self.n, self.batch, self.seed = n, batch, seed
        self.start, self.stop = start, stop
        self.rank, self.world_size = rank, world_size
        self.spe = vdist.steps_per_epoch(n, batch, world_size)

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __iter__(self):
        for step in range(self.start, self.stop):
            epoch = step // self.spe
            idx = vdist.batch_indices(step, self.n, self.batch, self.seed, self.rank, self.world_size)
            yield [(i, epoch) for i in idx]


# ----------------------------------------------------------------------- model


def build_model(cfg: dict[str, Any]) -> torch.nn.Module:
    """``Struct2Depth`` from the ``model`` section."""
    from vo.config import ModelConfig
    from vo.model import Struct2Depth

    return Struct2Depth(ModelConfig.from_dict(cfg["model"]))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v)
            for k, v in batch.items()}


def _grad_norm(params: list[torch.nn.Parameter], clip: float | None) -> torch.Tensor:
    grads = [p for p in params if p.grad is not None]
    if not grads:
        return torch.tensor(0.0)
    return torch.nn.utils.clip_grad_norm_(grads, clip if clip else float("inf"))


def _trim_metrics(path: Path, last_step: int) -> None:
    """Drop log lines of steps after the checkpoint: they will be trained again."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= last_step:
                kept.append(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
    ckpt.atomic_write_text(path, "".join(x + "\n" for x in kept))


class _Writers:
    """metrics.jsonl (and TensorBoard) on rank 0; nothing elsewhere."""

    def __init__(self, out: Path, enabled: bool, tensorboard: bool) -> None:
        self.enabled = enabled
        # Held open for the whole run and closed in close().
        self.fh = open(out / "metrics.jsonl", "a", encoding="utf-8") if enabled else None  # noqa: SIM115
        self.tb = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out / "tb"))
            except ImportError:
                warnings.warn("--tensorboard: the tensorboard package is not installed; "
                              "writing metrics.jsonl only", stacklevel=2)

    def log(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.fh.write(json.dumps(record) + "\n")
        self.fh.flush()
        if self.tb is not None:
            for k, v in record.items():
                if k not in ("step", "wall") and isinstance(v, (int, float)):
                    self.tb.add_scalar(f"train/{k}", v, record["step"])

    def close(self) -> None:
        if self.fh:
            self.fh.close()
        if self.tb is not None:
            self.tb.close()


def train(
    cfg: dict[str, Any],
    resume: bool = False,
    model_factory: Callable[[dict[str, Any]], torch.nn.Module] | None = None,
    dataset: Dataset | None = None,
    stream=None,
) -> dict[str, Any]:
    """Run (or continue) the training that ``cfg`` describes.

    Args:
        cfg: a resolved config (:func:`resolve_config`).
        resume: continue from ``run.out/last.safetensors``.
        model_factory: builds the model from ``cfg`` (default :func:`build_model`);
            it must return ``(loss, terms)`` from ``model(batch)``.
        dataset: overrides :func:`build_dataset` (tests).
        stream: where the progress bar writes (default stderr).

    Returns:
        A summary: ``step`` reached, ``skipped`` steps, ``out`` dir, last ``terms``.
    """
    info = vdist.setup(cfg["run"]["device"])
    try:
        return _train(cfg, resume, model_factory or build_model, dataset, stream, info)
    finally:
        vdist.cleanup()


def _init_weights(model: torch.nn.Module, path: str) -> None:
    """Start from another run's weights (a training or weights-only checkpoint of the same
    architecture): a second training stage with another recipe, e.g. self-supervised
    fine-tuning after supervised pre-training. The optimiser starts fresh."""
    tensors, _meta = ckpt.read_checkpoint(path)
    state = ckpt.dequantized_state(tensors)
    ckpt.check_state_dict(path, model, state)
    expected = model.state_dict()
    model.load_state_dict({k: v.to(expected[k].dtype) for k, v in state.items()}, strict=True)


def _train(cfg, resume, model_factory, dataset, stream, info: vdist.DistInfo) -> dict[str, Any]:
    out = Path(cfg["run"]["out"])
    last_path = out / "last.safetensors"
    if last_path.exists() and not resume:
        raise ConfigError(
            f"{out} already holds a run ({last_path}); pass --resume to continue it or "
            "choose another --out"
        )
    # Open the data first: a bad sequence fails before anything is written.
    ds = dataset if dataset is not None else build_dataset(cfg)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        for stale in out.glob(".*.tmp-*"):
            stale.unlink(missing_ok=True)  # left by a process killed mid-write
        ckpt.atomic_write_text(out / "config.json", json.dumps(cfg, indent=2, sort_keys=True) + "\n")
    vdist.barrier(info)

    t, r = cfg["train"], cfg["run"]
    seed_everything(int(t["seed"]))
    if info.device.type == "cpu" and info.distributed:
        # Ranks share the cores: one intra-op thread each keeps them from fighting.
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // info.world_size))

    model = model_factory(cfg).to(info.device)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=float(t["lr"]), betas=tuple(t["betas"]))

    start = 0
    elapsed_before = 0.0
    skipped_total = 0
    if t.get("init") and not resume:
        _init_weights(model, t["init"])
    supervision = _supervision(cfg)
    if resume:
        meta = ckpt.load_training_state(last_path, model, optimizer, device=info.device)
        start = int(meta["step"])
        prev = meta.get("info", {})
        elapsed_before = float(prev.get("train_time_s", 0.0))
        skipped_total = int(prev.get("skipped", 0))
        if int(prev.get("world_size", info.world_size)) != info.world_size:
            warnings.warn(
                f"resuming a run made with {prev.get('world_size')} processes on "
                f"{info.world_size}: the data order differs from the uninterrupted run",
                stacklevel=2,
            )
        if info.is_main:
            _trim_metrics(out / "metrics.jsonl", start)
    total = int(r["steps"])

    train_model: torch.nn.Module = model
    if info.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        # Object-motion net and height priors see no gradient on triplets without instances.
        train_model = DDP(
            model,
            device_ids=[info.device.index] if info.device.type == "cuda" else None,
            find_unused_parameters=True,
        )

    sampler = StepBatchSampler(len(ds), int(t["batch"]), int(t["seed"]), start, total,
                               info.rank, info.world_size)
    loader = DataLoader(
        _EpochItems(ds), batch_sampler=sampler, num_workers=int(r["workers"]),
        collate_fn=default_collate, pin_memory=info.device.type == "cuda",
        persistent_workers=False,
    )
    writers = _Writers(out, info.is_main, bool(r["tensorboard"]))
    bar = Progress(total, start, stream=stream, enabled=info.is_main)
    max_bad = int(t["max_nonfinite"])
    consecutive_bad = 0
    step = start
    last_terms: dict[str, float] = {}
    t_start = time.monotonic()
    t_window, steps_window = t_start, 0

    def save(step_done: int) -> None:
        if not info.is_main:
            return
        extra = {
            "world_size": info.world_size,
            "train_time_s": elapsed_before + (time.monotonic() - t_start),
            "skipped": skipped_total,
        }
        periodic = out / f"step_{step_done:07d}.safetensors"
        try:
            ckpt.save_training_checkpoint(periodic, model, optimizer, step_done, cfg, extra)
            ckpt.publish_as(periodic, last_path)
        except (OSError, ckpt.CheckpointError) as exc:  # full disk: say what is left intact
            raise TrainingError(f"step {step_done}: {exc}; the last good checkpoint is "
                                f"{ckpt.describe_checkpoint(last_path)}") from None
        keep = int(r["keep_periodic"])
        if keep:
            for old in sorted(out.glob("step_*.safetensors"))[:-keep]:
                old.unlink(missing_ok=True)

    try:
        for batch in loader:
            batch = _to_device(batch, info.device)
            loss, terms = (train_model(batch, supervision=supervision) if supervision.active
                           else train_model(batch))
            finite = vdist.all_true(bool(torch.isfinite(loss.detach()).all()), info)
            optimizer.zero_grad(set_to_none=True)
            grad_norm = torch.tensor(float("nan"))
            if finite or info.distributed:
                # Under DDP every rank must run the backward (it holds the gradient all-reduce),
                # even when the step will be thrown away.
                if loss.requires_grad:
                    loss.backward()
                grad_norm = _grad_norm(params, t["grad_clip"])
                finite = finite and vdist.all_true(bool(torch.isfinite(grad_norm)), info)
            step += 1
            if finite:
                optimizer.step()
                consecutive_bad = 0
            else:
                optimizer.zero_grad(set_to_none=True)
                consecutive_bad += 1
                skipped_total += 1
                bar.write(
                    f"warning: step {step}: non-finite loss or gradient "
                    f"(loss {loss.detach().item():.4g}); step skipped "
                    f"({consecutive_bad} in a row, stopping at {max_bad})"
                )
                if consecutive_bad >= max_bad:
                    raise TrainingError(
                        f"{consecutive_bad} consecutive steps (up to step {step}) had a non-finite "
                        "loss or gradient; stopping. Check the data (blank frames, bad intrinsics), "
                        f"lower --lr, or set train.grad_clip. Last good checkpoint: {last_path}"
                    )

            steps_window += 1
            names = sorted(k for k, v in terms.items() if isinstance(v, torch.Tensor))
            values = torch.stack([terms[k].detach().float().reshape(()) for k in names]).to(info.device)
            if step % int(r["log_every"]) == 0 or step == total:
                values = vdist.mean_over_ranks(values, info)
            last_terms = dict(zip(names, values.cpu().tolist()))
            bar.update(step, last_terms)
            if step % int(r["log_every"]) == 0 or step == total:
                now = time.monotonic()
                record = {"step": step, **last_terms,
                          "lr": optimizer.param_groups[0]["lr"],
                          "grad_norm": float(grad_norm),
                          "time": elapsed_before + (now - t_start),
                          "wall": time.time(),
                          "it_per_s": steps_window / max(now - t_window, 1e-9),
                          "skipped": skipped_total}
                record = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                          for k, v in record.items()}
                writers.log(record)
                t_window, steps_window = now, 0
            out_of_time = (r["time_limit_s"] is not None
                           and time.monotonic() - t_start >= float(r["time_limit_s"]))
            if r["time_limit_s"] is not None:
                out_of_time = not vdist.all_true(not out_of_time, info)
            if step % int(r["ckpt_every"]) == 0 or step == total or out_of_time:
                save(step)
            if out_of_time:
                bar.write(f"time limit of {r['time_limit_s']} s reached at step {step}; "
                          "checkpoint written (continue with --resume)")
                break
    finally:
        bar.close()
        writers.close()
    if info.distributed:
        # Batch-norm running statistics are updated locally by each rank's last forward;
        # rank 0's (the ones checkpointed) become everyone's.
        for buf in model.buffers():
            torch.distributed.broadcast(buf, src=0)
    vdist.barrier(info)
    return {"step": step, "skipped": skipped_total, "out": str(out), "terms": last_terms,
            "rank": info.rank, "world_size": info.world_size}


# ------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    S = argparse.SUPPRESS
    p = argparse.ArgumentParser(
        prog="vo-train",
        description="Train struct2depth (depth, ego-motion, object motion) on KITTI-layout "
                    "sequences. Precedence: defaults < --config FILE < flags; with --resume "
                    "the saved run's config replaces the defaults.",
        argument_default=S,
    )
    g = p.add_argument_group("data")
    g.add_argument("--data-root", help="data root in KITTI layout (default: vo.paths default)")
    g.add_argument("--sequences", help="comma-separated sequence names, e.g. 00,01,02")
    g.add_argument("--format", help=f"dataset layout (default kitti; known: {', '.join(sorted(DATASET_BUILDERS))})")
    g.add_argument("--size", help="network input WIDTHxHEIGHT (default 416x128)")
    g.add_argument("--camera", type=int, help="camera index 0-3 (default: 2 if present, else 0)")
    g.add_argument("--allow-test-drives", action="store_true",
                   help="train on odometry 09/10 (raw 2011_09_30_drive_0033/0034) anyway; "
                        "they are the pose test set, so this leaks it (warns loudly)")
    g.add_argument("--K", help="folder/video: intrinsics fx,fy,cx,cy in pixels of the frames")
    g.add_argument("--calib", metavar="FILE", help="folder/video: calibration file (KITTI "
                   "calib.txt, a 3x3 matrix or 'fx fy cx cy')")
    g.add_argument("--fov", type=float, metavar="DEG", help="folder/video: horizontal field of "
                   "view when K is unknown (principal point at the centre; default: 60, warned)")
    g.add_argument("--fps", type=float, help="folder: frame rate when there is no times.txt "
                   "(default 10); video: subsample to this many frames per second")
    g.add_argument("--every", type=int, metavar="N", help="folder/video: keep every N-th frame")
    g.add_argument("--frames", metavar="A:B", help="folder/video: source frame range (B "
                   "exclusive), applied before --every/--fps")
    g.add_argument("--augment", action=argparse.BooleanOptionalAction,
                   help="colour jitter + horizontal flip (default on)")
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
    g = p.add_argument_group("loss weights (model config)")
    g.add_argument("--w-l1", type=float, help="photometric L1 weight (default 0.85)")
    g.add_argument("--w-ssim", type=float, help="photometric SSIM weight (default 0.15)")
    g.add_argument("--w-smooth", type=float, help="disparity smoothness weight (default 0.04)")
    g.add_argument("--w-size", type=float, help="object size constraint weight (default 0.0005)")
    g.add_argument("--size-prior", choices=("per_class", "global"),
                   help="object height prior: per_class (paper, default) or global (original code)")
    g.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="set any config key, VALUE as JSON (repeatable), e.g. model.smooth_weight=0.02")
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
    return p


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
