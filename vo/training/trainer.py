"""``vo-train``'s loop: train struct2depth (baseline or motion mode) on KITTI-layout sequences.

This module holds the loop (:class:`Trainer`, :func:`train`); the command line is
:mod:`vo.cli.train`, the
configuration (defaults, files, flags, resume checks, the dataset of each ``data.format``) is
:mod:`vo.training.train_config`, whose names are importable from here as well.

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
  :mod:`vo.method.checkpoint`), written atomically;
- ``tb/`` with TensorBoard scalars when ``--tensorboard`` and tensorboard is installed.

Steps are numbered by completed optimisation iterations (1..steps). A step
whose loss or gradient is not finite is skipped (no optimiser update, a
warning); ``train.max_nonfinite`` consecutive ones stop the run with an error.
"""

from __future__ import annotations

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

from vo.common.progress import Progress
from vo.method import checkpoint as ckpt
from vo.method.config import ConfigError
from vo.training import distributed as vdist
from vo.training.train_config import build_dataset, supervision_of


class TrainingError(RuntimeError):
    """Training cannot go on (persistent non-finite losses, bad data, ...)."""


# ------------------------------------------------------------------- data order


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
    """Batches of ``(index, epoch)`` for steps ``start .. stop-1`` of this rank (see vo.training.distributed)."""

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
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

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
        cfg: a resolved config (:func:`vo.training.train_config.resolve_config`).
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
        return Trainer(cfg, info, resume, model_factory or build_model, dataset, stream).run()
    finally:
        vdist.cleanup()


#: Model settings that change what the same weights compute (an --init across them warns).
_INIT_SENSITIVE = frozenset({"activation", "rotation", "motion_scaling", "translation_scale",
                             "rotation_scale", "mode", "auto_mask"})


def _init_weights(model: torch.nn.Module, path: str, model_cfg: dict | None = None) -> None:
    """Start from another run's weights (a training or weights-only checkpoint of the same
    architecture): a second training stage with another recipe, e.g. self-supervised
    fine-tuning after supervised pre-training. The optimiser starts fresh."""
    tensors, meta = ckpt.read_checkpoint(path)
    if model_cfg is not None:
        theirs = (meta.get("config") or {}).get("model") or {}
        differ = sorted(k for k in set(theirs) & set(model_cfg)
                        if theirs[k] != model_cfg[k] and k in _INIT_SENSITIVE)
        if differ:  # same tensor shapes, another function: say so (it said nothing)
            print("vo-train: warning: --init " + str(path) + " was trained with " + ", ".join(
                f"model.{k}={theirs[k]!r}" for k in differ) + "; this run uses " + ", ".join(
                f"{model_cfg[k]!r}" for k in differ) + ": its weights start from another "
                "model", file=sys.stderr)
    state = ckpt.dequantized_state(tensors)
    ckpt.check_state_dict(path, model, state)
    expected = model.state_dict()
    model.load_state_dict({k: v.to(expected[k].dtype) for k, v in state.items()}, strict=True)


def _owned_train_folder(folder: Path) -> bool:
    """A folder vo-train wrote: its config.json holds the sections of a resolved config."""
    try:
        cfg = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(cfg, dict) and all(isinstance(cfg.get(k), dict)
                                         for k in ("model", "train", "run"))


class Trainer:
    """One training run (or its continuation): :meth:`run` loops :meth:`step`, :meth:`log`
    and :meth:`save` over the step-numbered batches of this rank."""

    def __init__(self, cfg: dict[str, Any], info: vdist.DistInfo, resume: bool,
                 model_factory: Callable[[dict[str, Any]], torch.nn.Module],
                 dataset: Dataset | None = None, stream=None) -> None:
        self.cfg, self.info = cfg, info
        self.t, self.r = cfg["train"], cfg["run"]
        self.out = Path(self.r["out"])
        self.last_path = self.out / "last.safetensors"
        ds = self._open_run(resume, dataset)
        self._build_model(model_factory)
        self.start, self.elapsed_before, self.skipped_total = 0, 0.0, 0
        if self.t.get("init") and not resume:
            _init_weights(self.model, self.t["init"], self.cfg.get("model"))
        self.supervision = supervision_of(cfg)
        if resume:
            self._restore()
        self.total = int(self.r["steps"])
        self.train_model = self._distributed_model()
        sampler = StepBatchSampler(len(ds), int(self.t["batch"]), int(self.t["seed"]),
                                   self.start, self.total, info.rank, info.world_size)
        self.loader = DataLoader(
            _EpochItems(ds), batch_sampler=sampler, num_workers=int(self.r["workers"]),
            collate_fn=default_collate, pin_memory=info.device.type == "cuda",
            persistent_workers=False,
        )
        self.writers = _Writers(self.out, info.is_main, bool(self.r["tensorboard"]))
        self.bar = Progress(self.total, self.start, stream=stream, enabled=info.is_main)
        self.max_bad = int(self.t["max_nonfinite"])
        self.consecutive_bad = 0
        self.at_step = self.start
        self.last_terms: dict[str, float] = {}

    # ---------------------------------------------------------------------------- set-up

    def _open_run(self, resume: bool, dataset: Dataset | None) -> Dataset:
        """Refuse to start over an existing run; open the data first (a bad sequence fails
        before anything is written); then the run folder and its config.json."""
        if self.last_path.exists() and not resume:
            raise ConfigError(
                f"{self.out} already holds a run ({self.last_path}); pass --resume to continue "
                "it or choose another --out"
            )
        # rundir.outputs: only a new, empty or vo-train folder (never a user's or a vo-run's)
        from rundir.outputs import check_output_dir

        check_output_dir(self.out, "--out", _owned_train_folder,
                         "config.json with the model, train and run sections vo-train writes")
        ds = dataset if dataset is not None else build_dataset(self.cfg)
        if self.info.is_main and hasattr(ds, "summary"):
            print(f"vo-train: data: {ds.summary()}", file=sys.stderr)
        if self.info.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            if not resume and (self.out / "metrics.jsonl").is_file():
                # left by a run of this folder that never wrote a checkpoint: start it over
                (self.out / "metrics.jsonl").unlink()
            for stale in self.out.glob(".*.tmp-*"):
                stale.unlink(missing_ok=True)  # left by a process killed mid-write
            ckpt.atomic_write_text(self.out / "config.json",
                                   json.dumps(self.cfg, indent=2, sort_keys=True) + "\n")
        vdist.barrier(self.info)
        return ds

    def _build_model(self, model_factory) -> None:
        """Seeded model in training mode and its Adam optimiser."""
        info = self.info
        seed_everything(int(self.t["seed"]))
        if info.device.type == "cpu" and info.distributed:
            # Ranks share the cores: one intra-op thread each keeps them from fighting.
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // info.world_size))
        self.model = model_factory(self.cfg).to(info.device)
        self.model.train()
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=float(self.t["lr"]),
                                          betas=tuple(self.t["betas"]))

    def _restore(self) -> None:
        """Weights, optimiser, step, time and skip counts of ``last.safetensors``."""
        info = self.info
        meta = ckpt.load_training_state(self.last_path, self.model, self.optimizer,
                                        device=info.device)
        self.start = int(meta["step"])
        prev = meta.get("info", {})
        self.elapsed_before = float(prev.get("train_time_s", 0.0))
        self.skipped_total = int(prev.get("skipped", 0))
        if int(prev.get("world_size", info.world_size)) != info.world_size:
            warnings.warn(
                f"resuming a run made with {prev.get('world_size')} processes on "
                f"{info.world_size}: the data order differs from the uninterrupted run",
                stacklevel=2,
            )
        if info.is_main:
            _trim_metrics(self.out / "metrics.jsonl", self.start)

    def _distributed_model(self) -> torch.nn.Module:
        """The model under DDP when distributed, else itself."""
        if not self.info.distributed:
            return self.model
        from torch.nn.parallel import DistributedDataParallel as DDP

        # Object-motion net and height priors see no gradient on triplets without instances.
        return DDP(
            self.model,
            device_ids=[self.info.device.index] if self.info.device.type == "cuda" else None,
            find_unused_parameters=True,
        )

    # ------------------------------------------------------------------------------ loop

    def run(self) -> dict[str, Any]:
        """Train to ``run.steps`` (or the time limit); returns the summary of :func:`train`."""
        self.t_start = time.monotonic()
        self.t_window, self.steps_window = self.t_start, 0
        try:
            for batch in self.loader:
                terms, grad_norm = self.step(batch)
                self.log(terms, grad_norm)
                out_of_time = self._out_of_time()
                if (self.at_step % int(self.r["ckpt_every"]) == 0 or self.at_step == self.total
                        or out_of_time):
                    self.save(self.at_step)
                if out_of_time:
                    self.bar.write(f"time limit of {self.r['time_limit_s']} s reached at step "
                                   f"{self.at_step}; checkpoint written (continue with --resume)")
                    break
        finally:
            self.bar.close()
            self.writers.close()
        if self.info.distributed:
            # Batch-norm running statistics are updated locally by each rank's last forward;
            # rank 0's (the ones checkpointed) become everyone's.
            for buf in self.model.buffers():
                torch.distributed.broadcast(buf, src=0)
        vdist.barrier(self.info)
        return {"step": self.at_step, "skipped": self.skipped_total, "out": str(self.out),
                "terms": self.last_terms, "rank": self.info.rank,
                "world_size": self.info.world_size}

    def step(self, batch: dict[str, torch.Tensor]) -> tuple[dict, torch.Tensor]:
        """One optimisation step; one whose loss or gradient is not finite is skipped.
        Returns the loss terms and the gradient norm (NaN when there was no backward)."""
        info = self.info
        batch = _to_device(batch, info.device)
        loss, terms = (self.train_model(batch, supervision=self.supervision)
                       if self.supervision.active else self.train_model(batch))
        finite = vdist.all_true(bool(torch.isfinite(loss.detach()).all()), info)
        self.optimizer.zero_grad(set_to_none=True)
        grad_norm = torch.tensor(float("nan"))
        if finite or info.distributed:
            # Under DDP every rank must run the backward (it holds the gradient all-reduce),
            # even when the step will be thrown away.
            if loss.requires_grad:
                loss.backward()
            grad_norm = _grad_norm(self.params, self.t["grad_clip"])
            finite = finite and vdist.all_true(bool(torch.isfinite(grad_norm)), info)
        self.at_step += 1
        if finite:
            self.optimizer.step()
            self.consecutive_bad = 0
        else:
            self._skip(loss)
        return terms, grad_norm

    def _skip(self, loss: torch.Tensor) -> None:
        """Throw the step away; too many in a row is a :class:`TrainingError`."""
        self.optimizer.zero_grad(set_to_none=True)
        self.consecutive_bad += 1
        self.skipped_total += 1
        step, bad = self.at_step, self.consecutive_bad
        self.bar.write(
            f"warning: step {step}: non-finite loss or gradient "
            f"(loss {loss.detach().item():.4g}); step skipped "
            f"({bad} in a row, stopping at {self.max_bad})"
        )
        if bad >= self.max_bad:
            raise TrainingError(
                f"{bad} consecutive steps (up to step {step}) had a non-finite "
                "loss or gradient; stopping. Check the data (blank frames, bad intrinsics), "
                f"lower --lr, or set train.grad_clip. Last good checkpoint: {self.last_path}"
            )

    def log(self, terms: dict, grad_norm: torch.Tensor) -> None:
        """Progress bar every step; metrics.jsonl (terms averaged over ranks) every
        ``run.log_every`` steps and at the last."""
        self.steps_window += 1
        step, info = self.at_step, self.info
        names = sorted(k for k, v in terms.items() if isinstance(v, torch.Tensor))
        values = torch.stack([terms[k].detach().float().reshape(()) for k in names]).to(info.device)
        due = step % int(self.r["log_every"]) == 0 or step == self.total
        if due:
            values = vdist.mean_over_ranks(values, info)
        self.last_terms = dict(zip(names, values.cpu().tolist()))
        self.bar.update(step, self.last_terms)
        if not due:
            return
        now = time.monotonic()
        record = {"step": step, **self.last_terms,
                  "lr": self.optimizer.param_groups[0]["lr"],
                  "grad_norm": float(grad_norm),
                  "time": self.elapsed_before + (now - self.t_start),
                  "wall": time.time(),
                  "it_per_s": self.steps_window / max(now - self.t_window, 1e-9),
                  "skipped": self.skipped_total}
        record = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                  for k, v in record.items()}
        self.writers.log(record)
        self.t_window, self.steps_window = now, 0

    def _out_of_time(self) -> bool:
        """``run.time_limit_s`` reached (on any rank: all stop at the same step)."""
        limit = self.r["time_limit_s"]
        if limit is None:
            return False
        out_of_time = time.monotonic() - self.t_start >= float(limit)
        return not vdist.all_true(not out_of_time, self.info)

    def save(self, step_done: int) -> None:
        """Checkpoint ``step_NNNNNNN.safetensors``, published as ``last.safetensors``; keep
        the newest ``run.keep_periodic`` (rank 0 only)."""
        if not self.info.is_main:
            return
        extra = {
            "world_size": self.info.world_size,
            "train_time_s": self.elapsed_before + (time.monotonic() - self.t_start),
            "skipped": self.skipped_total,
        }
        periodic = self.out / f"step_{step_done:07d}.safetensors"
        try:
            ckpt.save_training_checkpoint(periodic, self.model, self.optimizer, step_done,
                                          self.cfg, extra)
            ckpt.publish_as(periodic, self.last_path)
        except (OSError, ckpt.CheckpointError) as exc:  # full disk: say what is left intact
            raise TrainingError(f"step {step_done}: {exc}; the last good checkpoint is "
                                f"{ckpt.describe_checkpoint(self.last_path)}") from None
        keep = int(self.r["keep_periodic"])
        if keep:
            for old in sorted(self.out.glob("step_*.safetensors"))[:-keep]:
                old.unlink(missing_ok=True)
