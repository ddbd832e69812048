"""Checkpoints that load without unpickling: one safetensors file each.

Format (version 1). A checkpoint is a **single** ``.safetensors`` file, so a
write is one atomic ``os.replace`` and there is no sidecar that could disagree
with the tensors. Everything that is not a tensor lives in the safetensors
header's string metadata as JSON:

========================  ==================================================
metadata key              contents
========================  ==================================================
``format``                ``"struct2depth-vo-checkpoint"``
``version``               ``"1"``
``kind``                  ``"training"`` (resumable) or ``"model"`` (weights only)
``config``                JSON: the full resolved configuration; the model's
                          part is ``config["model"]`` (``ModelConfig.to_dict()``)
``step``                  completed optimiser steps (decimal string)
``dtype``                 how float weights are stored: ``float32`` (training),
                          ``float16`` or ``int8`` (weights-only files)
``optimizer``             JSON: ``param_groups`` and non-tensor per-parameter
                          state (training checkpoints only)
``rng``                   JSON: python ``random`` and numpy generator states
``info``                  JSON: torch version, world size, time written, ...
``content_sha256``        SHA-256 over every tensor (name, dtype, shape, bytes)
                          and every other metadata entry (:func:`content_hash`);
                          checked on load, so an edited header (``elu`` ->
                          ``relu``) or tensor is refused. Files written before
                          it existed have none and load unchecked.
========================  ==================================================

Tensor names: ``model/<state-dict key>`` (weights and buffers),
``optim/<param index>/<state key>`` (Adam moments and step counters),
``rng/torch_cpu``, ``rng/cuda/<device>`` (uint8 generator states) and, in
``int8`` files, ``qscale/<state-dict key>`` (float32 per-output-channel scales:
weight = int8 value * scale).

Every tensor read or written is finite (:func:`check_finite`): a checkpoint holding a NaN
or an infinity (a diverged run, a weight beyond float16's range) is refused on load and never
written, with the tensor and the file named.

Writes go through rundir's one atomic write (:mod:`rundir.atomic`): a
temporary file in the same directory, ``fsync``-ed and renamed over the
target, then the directory ``fsync``-ed: a reader sees the old file or the
new one, never half of one, whatever moment the writer is killed at.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from rundir.atomic import atomic_path, publish_atomic, write_bytes_atomic, write_text_atomic
from vo.method.checkpoint_state import (
    capture_rng_state,
    optimizer_from_flat,
    optimizer_to_flat,
    restore_rng_state,
)

FORMAT = "struct2depth-vo-checkpoint"
VERSION = 1
MODEL_ONLY_LIMIT_BYTES = 30 * 1024 * 1024


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable, or does not fit the model."""


class CheckpointWriteError(CheckpointError, OSError):
    """A checkpoint could not be written (a full disk, say); the file it would have replaced
    is untouched. Also an OSError, as the failure it reports."""


def describe_checkpoint(path: str | os.PathLike) -> str:
    """``"PATH (step N)"`` for an intact checkpoint, or why there is none (header only)."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        return f"none ({path} was never written)"
    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            step = (fh.metadata() or {}).get("step", "?")
    except (OSError, SafetensorError) as exc:
        return f"none ({path} is unreadable: {exc})"
    return f"{path} (step {step})"


def checkpoint_header(path: str | os.PathLike) -> dict[str, str] | None:
    """The string metadata of the checkpoint ``path`` (this module's format), read from the
    header alone; None when it is not one (absent, a symlink, a folder, not safetensors,
    another format). The output guards ask it whether a file is the toolkit's to replace."""
    from safetensors import safe_open

    p = Path(path)
    if p.is_symlink() or not p.is_file():
        return None
    try:
        with safe_open(str(p), framework="pt", device="cpu") as fh:
            meta = fh.metadata() or {}
    except Exception:  # noqa: BLE001 - safetensors' own error for a file that is not one
        return None
    return meta if meta.get("format") == FORMAT else None


# --------------------------------------------------------------------- file I/O


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (rundir's one atomic write)."""
    write_bytes_atomic(path, data)


def publish_as(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Make ``dst`` an atomic copy of the finished file ``src`` (a hard link when possible).

    A training checkpoint holds weights and two Adam moments (~210 MB for the
    full model); linking avoids writing it twice for ``step_N`` and ``last``.
    """
    publish_atomic(src, dst)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    write_text_atomic(path, text)


def _flat(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    flat, seen = {}, set()
    for k, v in tensors.items():
        v = v.detach().to("cpu").contiguous()
        ptr = (v.untyped_storage().data_ptr(), v.storage_offset()) if v.numel() else None
        # Tied or viewed tensors must not share storage (safetensors refuses that).
        if ptr is not None and ptr in seen:
            v = v.clone()
        elif ptr is not None:
            seen.add(ptr)
        flat[k] = v
    return flat


HASH_KEY = "content_sha256"


def content_hash(flat: dict[str, torch.Tensor], metadata: dict[str, str]) -> str:
    """SHA-256 over the tensors (sorted by name: name, dtype, shape, raw bytes) and the
    metadata entries other than :data:`HASH_KEY` (sorted by key)."""
    import hashlib

    h = hashlib.sha256()
    for key in sorted(k for k in metadata if k != HASH_KEY):
        h.update(json.dumps([key, metadata[key]]).encode("utf-8"))
    for name in sorted(flat):
        t = flat[name].detach().to("cpu").contiguous()
        h.update(json.dumps([name, str(t.dtype), list(t.shape)]).encode("utf-8"))
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def check_finite(tensors: dict[str, torch.Tensor], path: str | os.PathLike,
                 writing: bool = False) -> None:
    """Raise :class:`CheckpointError` naming the first tensor (by name) of ``tensors`` that
    holds a NaN or an infinity, and the file ``path`` it was read from (or would have been
    written to, ``writing``): such weights give all-NaN depth and motion."""
    for name in sorted(tensors):
        t = tensors[name]
        if not t.is_floating_point() or t.numel() == 0:
            continue
        finite = torch.isfinite(t.detach())
        if bool(finite.all()):
            continue
        bad = int((~finite).sum())
        if writing:
            raise CheckpointError(
                f"checkpoint {path}: tensor {name} holds {bad} non-finite value(s) (NaN or "
                f"inf) of {t.numel()}; not written (the weights diverged, or exceed the "
                f"storage type's range)")
        raise CheckpointError(
            f"checkpoint {path}: tensor {name} holds {bad} non-finite value(s) (NaN or inf) "
            f"of {t.numel()}; its network would output NaN: refusing it")


def _hashed(flat: dict[str, torch.Tensor], metadata: dict[str, str]) -> dict[str, str]:
    return {**metadata, HASH_KEY: content_hash(flat, metadata)}


def _serialise(tensors: dict[str, torch.Tensor], metadata: dict[str, str],
               path: str | os.PathLike) -> bytes:
    from safetensors.torch import save

    flat = _flat(tensors)
    check_finite(flat, path, writing=True)
    return save(flat, metadata=_hashed(flat, metadata))


def atomic_save_tensors(
    path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict[str, str]
) -> int:
    """Write a safetensors file atomically, streaming it to disk (no copy in memory).

    Returns the size in bytes.
    """
    from safetensors.torch import save_file

    path = Path(path)
    flat = _flat(tensors)
    check_finite(flat, path, writing=True)
    try:
        with atomic_path(path) as tmp:
            save_file(flat, str(tmp), metadata=_hashed(flat, metadata))
            size = tmp.stat().st_size
    except Exception as exc:  # OSError, or safetensors' own error for ENOSPC
        raise CheckpointWriteError(f"cannot write checkpoint {path}: {exc} (is the disk "
                                   f"full?); {path.name} was not replaced") from exc
    return size


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a checkpoint file without unpickling anything.

    Returns:
        ``(tensors, meta)``: every tensor on the CPU, and the metadata with the
        JSON entries (``config``, ``optimizer``, ``rng``, ``info``) decoded and
        ``step`` / ``version`` as ints.

    Raises:
        CheckpointError: naming the file, when it is absent, truncated, not a
            safetensors file, or not a checkpoint of this format.
    """
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            raw_meta = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 - not a dict
    except CheckpointError:
        raise
    except Exception as exc:  # safetensors raises its own error type for corrupt headers
        raise CheckpointError(
            f"checkpoint {path}: not a readable safetensors file ({exc})"
        ) from exc
    if raw_meta.get("format") != FORMAT:
        raise CheckpointError(
            f"checkpoint {path}: metadata 'format' is {raw_meta.get('format')!r}, "
            f"expected {FORMAT!r} (a file written by vo.method.checkpoint)"
        )
    meta: dict[str, Any] = dict(raw_meta)
    try:
        meta["version"] = int(raw_meta.get("version", "0"))
        meta["step"] = int(raw_meta.get("step", "0"))
        for key in ("config", "optimizer", "rng", "info"):
            if key in raw_meta:
                meta[key] = json.loads(raw_meta[key])
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {path}: corrupt metadata ({exc})") from exc
    if meta["version"] > VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {meta['version']} is newer than this "
            f"toolkit reads ({VERSION})"
        )
    if "config" not in meta:
        raise CheckpointError(f"checkpoint {path}: metadata has no 'config'")
    stored = raw_meta.get(HASH_KEY)
    if stored is not None and stored != content_hash(tensors, raw_meta):
        raise CheckpointError(
            f"checkpoint {path}: content hash mismatch: its weights or metadata (config) were "
            f"changed after it was written, so it may not be the network it says; refusing it"
        )
    check_finite(tensors, path)
    meta["content_verified"] = stored is not None
    return tensors, meta


# --------------------------------------------------------------- state capture


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


# ------------------------------------------------------------ training state


def save_training_checkpoint(
    path: str | os.PathLike,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    step: int,
    config: dict[str, Any],
    info: dict[str, Any] | None = None,
) -> int:
    """Write a resumable checkpoint (weights, Adam state, step, RNG, config).

    Args:
        path: target ``.safetensors`` file; written atomically.
        model: the model (a DDP wrapper is unwrapped).
        optimizer: its optimiser.
        step: number of completed training steps.
        config: the full resolved configuration (JSON-serialisable).
        info: extra JSON facts (world size, ...).

    Returns:
        Size of the file in bytes.
    """
    model = _unwrap(model)
    tensors = {f"model/{k}": v for k, v in model.state_dict().items()}
    opt_tensors, opt_js = optimizer_to_flat(optimizer)
    tensors.update(opt_tensors)
    rng_tensors, rng_js = capture_rng_state()
    tensors.update(rng_tensors)
    full_info = {"torch": torch.__version__, "written_unix": time.time(), **(info or {})}
    metadata = {
        "format": FORMAT,
        "version": str(VERSION),
        "kind": "training",
        "step": str(int(step)),
        "dtype": "float32",
        "config": json.dumps(config, sort_keys=True),
        "optimizer": json.dumps(opt_js),
        "rng": json.dumps(rng_js),
        "info": json.dumps(full_info, sort_keys=True),
    }
    return atomic_save_tensors(path, tensors, metadata)


def model_state_from(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The ``model/`` tensors of a checkpoint as a state dict."""
    return {k[len("model/"):]: v for k, v in tensors.items() if k.startswith("model/")}


def check_state_dict(
    path: str | os.PathLike, model: torch.nn.Module, state: dict[str, torch.Tensor]
) -> None:
    """Raise :class:`CheckpointError` listing missing/unexpected keys and shape mismatches."""
    expected = _unwrap(model).state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = sorted(
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in set(expected) & set(state)
        if tuple(state[k].shape) != tuple(expected[k].shape)
    )
    if not (missing or unexpected or shapes):
        return

    def _few(items: list[str]) -> str:
        head = ", ".join(items[:8])
        return head + (f", ... ({len(items)} in all)" if len(items) > 8 else "")

    parts = []
    if missing:
        parts.append(f"missing keys: {_few(missing)}")
    if unexpected:
        parts.append(f"unexpected keys: {_few(unexpected)}")
    if shapes:
        parts.append(f"shape mismatches: {_few(shapes)}")
    raise CheckpointError(
        f"checkpoint {path}: weights do not fit the architecture its config describes "
        f"({'; '.join(parts)})"
    )


def load_training_state(
    path: str | os.PathLike,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None,
    device: torch.device | str = "cpu",
    restore_rng: bool = True,
) -> dict[str, Any]:
    """Restore model, optimiser and RNG states from a training checkpoint in place.

    Returns:
        The decoded metadata (``step``, ``config``, ``info``, ...).
    """
    device = torch.device(device)
    tensors, meta = read_checkpoint(path)
    if meta.get("kind") != "training":
        raise CheckpointError(
            f"checkpoint {path}: kind is {meta.get('kind')!r}, a weights-only file cannot "
            "resume training (it has no optimiser state)"
        )
    state = model_state_from(tensors)
    check_state_dict(path, model, state)
    _unwrap(model).load_state_dict(state, strict=True)
    if optimizer is not None:
        try:
            optimizer.load_state_dict(
                optimizer_from_flat(tensors, meta.get("optimizer", {}), device)
            )
        except (KeyError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"checkpoint {path}: optimiser state does not fit ({exc})") from exc
    if restore_rng:
        restore_rng_state(tensors, meta.get("rng"))
    return meta


# --------------------------------------------------------------- model only


def quantize_int8(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric per-output-channel int8 quantisation of a weight tensor (ndim >= 2).

    Returns ``(q, scale)`` with ``q`` int8 of ``weight``'s shape and ``scale``
    float32 of shape ``(out, 1, ...)`` so that ``q * scale`` approximates
    ``weight`` to within ``scale / 2`` per element.
    """
    w = weight.detach().float()
    amax = w.abs().reshape(w.shape[0], -1).amax(dim=1).clamp_min(1e-12)
    scale = (amax / 127.0).reshape(-1, *([1] * (w.dim() - 1)))
    q = torch.round(w / scale).clamp(-127, 127).to(torch.int8)
    return q, scale


def _model_tensors(model: torch.nn.Module, kind: str) -> dict[str, torch.Tensor]:
    tensors = {}
    for k, v in model.state_dict().items():
        if not v.is_floating_point():
            tensors[f"model/{k}"] = v
        elif kind == "int8" and v.dim() >= 2 and v.numel() >= 1024:
            q, scale = quantize_int8(v)
            tensors[f"model/{k}"] = q
            tensors[f"qscale/{k}"] = scale
        elif kind == "float32":
            tensors[f"model/{k}"] = v.float()
        else:  # float16, and the small tensors (biases, norms) of int8 files
            tensors[f"model/{k}"] = v.half()
    return tensors


def _encode_model_only(model: torch.nn.Module, cfg: dict[str, Any], kind: str,
                       info: dict[str, Any] | None, path: str | os.PathLike) -> bytes:
    """The bytes of a weights-only file of ``model`` stored as ``kind`` (float16, float32,
    int8), with its metadata (format, version, step, config, torch and parameter count)."""
    n_params = sum(p.numel() for p in model.parameters())
    metadata = {
        "format": FORMAT,
        "version": str(VERSION),
        "kind": "model",
        "step": str(int((info or {}).get("step", 0))),
        "dtype": kind,
        "config": json.dumps(cfg, sort_keys=True),
        "info": json.dumps(
            {"torch": torch.__version__, "parameters": n_params, **(info or {})},
            sort_keys=True,
        ),
    }
    return _serialise(_model_tensors(model, kind), metadata, path)


def save_model_only(
    model: torch.nn.Module,
    cfg: dict[str, Any],
    path: str | os.PathLike,
    dtype: torch.dtype | str = "auto",
    info: dict[str, Any] | None = None,
    limit_bytes: int | None = MODEL_ONLY_LIMIT_BYTES,
) -> int:
    """Write the weights of ``model`` and its config, for shipping and for ``vo-run``.

    Storage (``dtype``): ``torch.float32``; ``torch.float16``; ``"int8"``:
    weight tensors (conv/linear, >= 1024 elements) quantised symmetrically per
    output channel (:func:`quantize_int8`, scales in ``qscale/<key>``), the
    small tensors in float16; ``"auto"`` (default): float16 if the file fits
    ``limit_bytes``, else int8. The full model (ResNet-18 depth net 14.3M
    parameters, ego and object nets 1.6M each) is 35 MB in float16, over the
    30 MB budget of the shipped checkpoint, and about 18 MB as int8. Integer
    buffers (batch-norm counters) keep their type. :func:`load_model` restores
    float32 weights.

    Args:
        model: a ``Struct2Depth`` (DDP wrapper unwrapped).
        cfg: full config dict with the model's part under ``"model"``.
        path: target ``.safetensors`` file; written atomically.
        limit_bytes: refuse to write a file larger than this (default 30 MiB).

    Returns:
        Size of the file in bytes.
    """
    kinds = {torch.float16: "float16", torch.float32: "float32", "float16": "float16",
             "float32": "float32", "int8": "int8", "auto": "auto"}
    if dtype not in kinds:
        raise ValueError(f"save_model_only: dtype must be float16, float32, 'int8' or 'auto', "
                         f"got {dtype!r}")
    kind = kinds[dtype]
    if "model" not in cfg:
        raise ValueError("save_model_only: cfg must hold the model config under 'model'")
    model = _unwrap(model)

    def encode(kind: str) -> bytes:
        return _encode_model_only(model, cfg, kind, info, path)

    if kind == "auto":
        data = encode("float16")
        if limit_bytes is not None and len(data) > limit_bytes:
            data = encode("int8")
    else:
        data = encode(kind)
    if limit_bytes is not None and len(data) > limit_bytes:
        raise ValueError(
            f"save_model_only: {path} would be {len(data) / 1e6:.1f} MB, over the "
            f"{limit_bytes / 1e6:.1f} MB limit (store as float16 or int8?)"
        )
    atomic_write_bytes(path, data)
    return len(data)


def dequantized_state(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The ``model/`` state dict with int8 weights multiplied back by their ``qscale/``."""
    state = model_state_from(tensors)
    for k in list(state):
        scale = tensors.get(f"qscale/{k}")
        if scale is not None:
            state[k] = state[k].float() * scale.float()
    return state


def load_model(
    path: str | os.PathLike, device: str | torch.device = "cpu"
) -> tuple[torch.nn.Module, dict[str, Any], dict[str, Any]]:
    """Build a ``Struct2Depth`` from a checkpoint (training or weights-only), in eval mode.

    Args:
        path: a ``.safetensors`` file written by this module.
        device: where the model goes.

    Returns:
        ``(model, cfg, info)``: the model in ``eval()`` mode with float32
        weights, the full config dict stored in the file, and facts about the
        file (``step``, ``kind``, ``dtype``, ``path``, plus the stored ``info``).

    Raises:
        CheckpointError: naming the file and the mismatch (unknown model
            config keys, missing/unexpected keys, shape mismatches).
    """
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    tensors, meta = read_checkpoint(path)
    cfg = meta["config"]
    model_cfg = cfg.get("model") if isinstance(cfg, dict) else None
    if not isinstance(model_cfg, dict):
        raise CheckpointError(f"checkpoint {path}: config has no 'model' section")
    try:
        mc = ModelConfig.from_dict(model_cfg)
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"checkpoint {path}: model config does not fit ModelConfig ({exc})") from exc
    model = Struct2Depth(mc)
    state = dequantized_state(tensors)
    check_state_dict(path, model, state)
    expected = model.state_dict()
    state = {k: v.to(expected[k].dtype) for k, v in state.items()}
    model.load_state_dict(state, strict=True)
    model.to(device).eval()
    info = dict(meta.get("info", {}))
    info.update(
        {"path": str(Path(path)), "step": meta["step"], "kind": meta.get("kind"),
         "dtype": meta.get("dtype")}
    )
    return model, cfg, info
