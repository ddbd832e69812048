"""Configuration of ``vo-train``: the built-in defaults, ``--config`` files, flags, resume
checks, and the dataset each ``data.format`` names.

Precedence: built-in defaults < ``--config FILE`` (JSON, the sections ``data``, ``supervision``,
``train``, ``model``, ``run``, any subset) < explicit flags. With ``--resume`` the saved
configuration takes the defaults' place, and any difference outside the run-control section
(``run``) is an error that lists the differing keys. Every error is a
:class:`vo.method.config.ConfigError` naming the key, the flag or the file.
"""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path
from typing import Any

from vo.method.config import ConfigError

__all__ = [
    "CONFIG_FORMAT",
    "CONFIG_VERSION",
    "DATASET_BUILDERS",
    "LOSS_FLAGS",
    "MIX_ENTRY_DEFAULTS",
    "RUN_CONTROL_SECTION",
    "ConfigError",
    "build_dataset",
    "config_differences",
    "deep_update",
    "default_config",
    "flatten",
    "load_config_file",
    "normalise_mix",
    "parse_set",
    "register_format",
    "resolve_config",
    "supervision_of",
    "validate_config",
]

CONFIG_FORMAT = "vo-train-config"
CONFIG_VERSION = 1
# Keys that control how a run proceeds, not what it computes: they may change on --resume.
RUN_CONTROL_SECTION = "run"

# The keys of a data.mix entry and their defaults (format and data_root have none).
MIX_ENTRY_DEFAULTS: dict[str, Any] = {
    "format": None, "data_root": None, "sequences": [], "repeat": 1, "camera": None,
}

# Loss-weight flags and the ModelConfig field each sets.
LOSS_FLAGS: dict[str, str] = {
    "w_l1": "l1_weight",
    "w_ssim": "ssim_weight",
    "w_smooth": "smooth_weight",
    "w_size": "size_weight",
    "size_prior": "size_prior",
}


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
            # Further sources in the same run (vo.data.formats.dataset_from_config): a list of
            # {format, data_root, sequences, repeat, camera}; see normalise_mix.
            "mix": [],
        },
        # Supervised terms against synthetic ground truth (vo.method.supervision; 0 = off, the
        # paper's recipe): depth (scale-invariant log), ego and object motion (L1).
        "supervision": _default_supervision_dict(),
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


def _default_supervision_dict() -> dict[str, Any]:
    from dataclasses import asdict

    from vo.method.supervision import Supervision

    return asdict(Supervision())


def _default_model_dict() -> dict[str, Any]:
    from vo.method.config import ModelConfig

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


def parse_set(items: list[str]) -> dict[str, Any]:
    """``--set SECTION.KEY=VALUE`` items as a configuration fragment (VALUE read as JSON where
    it is JSON, else kept as the string)."""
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


def normalise_mix(mix: Any, mix_roots: list[str] | None = None) -> list[dict[str, Any]]:
    """``data.mix`` with every entry complete (:data:`MIX_ENTRY_DEFAULTS` filled, data roots
    absolute), so that a resumed run compares equal to its saved config.

    Each entry: ``format`` (one of :data:`vo.data.formats.MIX_FORMATS`), ``data_root`` (null:
    filled by ``--mix-root``), ``sequences`` (names; empty = all of the root), ``repeat`` (int
    >= 1: the source is oversampled that many times), ``camera`` (kitti's camera index, as
    ``--camera``; a kitti-raw entry picks cameras by a ``_00``..``_03`` name suffix).
    ``mix_roots`` (``--mix-root``, repeatable): one root fills every entry whose ``data_root``
    is null; several set the entries' roots in order (as many as entries).
    """
    from vo.data.formats import MIX_FORMATS

    if not isinstance(mix, list):
        raise ConfigError(f"data.mix must be a list of sources, got {mix!r}")
    out = [_mix_entry(j, entry, MIX_FORMATS) for j, entry in enumerate(mix)]
    _set_mix_roots(out, mix_roots)
    return out


def _mix_entry(j: int, entry: Any, formats) -> dict[str, Any]:
    """Entry ``j`` of ``data.mix``, checked and completed (its data root as given)."""
    where = f"data.mix[{j}]"
    if not isinstance(entry, dict):
        raise ConfigError(f"{where} must be an object {{format, data_root, sequences, "
                          f"repeat, camera}}, got {entry!r}")
    unknown = sorted(set(entry) - set(MIX_ENTRY_DEFAULTS))
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown} (known: "
                          f"{', '.join(MIX_ENTRY_DEFAULTS)})")
    e = {**copy.deepcopy(MIX_ENTRY_DEFAULTS), **copy.deepcopy(entry)}
    if e["format"] not in formats:
        raise ConfigError(f"{where}.format must be one of {', '.join(formats)}, got "
                          f"{e['format']!r}")
    seqs = e["sequences"]
    if isinstance(seqs, str):
        seqs = [x.strip() for x in seqs.split(",") if x.strip()]
    if not isinstance(seqs, list) or not all(isinstance(x, str) for x in seqs):
        raise ConfigError(f"{where}.sequences must be a list of names, got {seqs!r}")
    if e["format"] == "kitti" and not seqs:
        raise ConfigError(f"{where}.sequences is empty: a kitti source names its sequences")
    e["sequences"] = seqs
    r = e["repeat"]
    if not isinstance(r, int) or isinstance(r, bool) or r < 1:
        raise ConfigError(f"{where}.repeat must be an int >= 1, got {r!r}")
    if e["camera"] is not None and (not isinstance(e["camera"], int) or isinstance(
            e["camera"], bool) or not 0 <= e["camera"] <= 3):
        raise ConfigError(f"{where}.camera must be 0-3 or null, got {e['camera']!r}")
    return e


def _set_mix_roots(out: list[dict[str, Any]], mix_roots: list[str] | None) -> None:
    """``--mix-root`` into the entries (one for every entry without a root, or one each in
    order); every entry's root then made absolute."""
    if mix_roots:
        if not out:
            raise ConfigError("--mix-root: data.mix is empty (no source to give a root to)")
        if len(mix_roots) == 1:
            for e in out:
                if e["data_root"] is None:
                    e["data_root"] = mix_roots[0]
        elif len(mix_roots) == len(out):
            for e, root in zip(out, mix_roots):
                e["data_root"] = root
        else:
            raise ConfigError(f"--mix-root given {len(mix_roots)} times for {len(out)} data.mix "
                              f"entries: give one root (for every entry without one) or one per "
                              f"entry, in order")
    for j, e in enumerate(out):
        if e["data_root"] is None:
            raise ConfigError(f"data.mix[{j}].data_root is not set: give it in the config or "
                              f"with --mix-root ROOT")
        if not isinstance(e["data_root"], str):
            raise ConfigError(f"data.mix[{j}].data_root must be a path, got {e['data_root']!r}")
        e["data_root"] = str(Path(e["data_root"]).expanduser().resolve())


def _check_numbers(t: dict[str, Any], d: dict[str, Any]) -> None:
    """Finite, in-range optimisation numbers (a negative grad_clip reverses the gradient)."""
    from vo.common.validate import FlagError, check_number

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


def _is_int(value) -> bool:
    """An integer, not a boolean (``true`` is an int in Python, and was taken for 1)."""
    return isinstance(value, int) and not isinstance(value, bool)


def validate_config(cfg: dict[str, Any]) -> None:
    """Check types and ranges; raise :class:`ConfigError` with the offending key."""
    d, t, r = cfg["data"], cfg["train"], cfg["run"]
    _check_data_and_train(d, t)
    _check_run(r)
    _check_model_and_sources(cfg, d, t)


def _check_data_and_train(d: dict[str, Any], t: dict[str, Any]) -> None:
    if not d["sequences"] and d["format"] == "kitti":
        raise ConfigError("data.sequences is empty: pass --sequences A,B,... (or put them in --config)")
    if not isinstance(d["sequences"], list) or not all(isinstance(s, str) for s in d["sequences"]):
        raise ConfigError(f"data.sequences must be a list of names, got {d['sequences']!r}")
    if d["format"] not in DATASET_BUILDERS:
        raise ConfigError(
            f"data.format {d['format']!r} is not supported (known: {', '.join(sorted(DATASET_BUILDERS))})"
        )
    size = d["size"]
    if not (isinstance(size, list) and len(size) == 2
            and all(_is_int(v) and v >= 8 for v in size)):
        raise ConfigError(f"data.size must be [W, H] integers >= 8, got {size!r}")
    _check_numbers(t, d)
    for key, lo in (("batch", 1),):
        if not _is_int(t[key]) or t[key] < lo:  # "batch": true was taken for 1
            raise ConfigError(f"train.{key} must be an int >= {lo}, got {t[key]!r}")
    if not (isinstance(t["lr"], (int, float)) and t["lr"] > 0):
        raise ConfigError(f"train.lr must be > 0, got {t['lr']!r}")
    if not _is_int(t["max_nonfinite"]) or t["max_nonfinite"] < 1:
        raise ConfigError(f"train.max_nonfinite (--max-nonfinite) must be an int >= 1, got {t['max_nonfinite']!r}")


def _check_run(r: dict[str, Any]) -> None:
    for key in ("steps", "ckpt_every", "log_every"):
        if not _is_int(r[key]) or r[key] < 1:  # --steps 0 trained nothing, wrote nothing
            raise ConfigError(f"run.{key} (--{key.replace('_', '-')}) must be an integer >= 1, "
                              f"got {r[key]!r}")
    if not _is_int(r["workers"]) or r["workers"] < 0:
        raise ConfigError(f"run.workers (--workers) must be an int >= 0, got {r['workers']!r}")
    if r["time_limit_s"] is not None and not (
            isinstance(r["time_limit_s"], (int, float)) and r["time_limit_s"] > 0):
        raise ConfigError(f"run.time_limit_s (--time-limit-s) must be > 0 seconds or null, got {r['time_limit_s']!r}")
    if not _is_int(r["keep_periodic"]) or r["keep_periodic"] < 0:
        raise ConfigError(f"run.keep_periodic (--keep-periodic) must be an int >= 0, got {r['keep_periodic']!r}")
    if r["device"] not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"run.device must be auto, cpu or cuda, got {r['device']!r}")


def _check_model_and_sources(cfg: dict[str, Any], d: dict[str, Any], t: dict[str, Any]) -> None:
    from vo.method.config import ModelConfig
    from vo.method.supervision import Supervision

    try:
        ModelConfig.from_dict(cfg["model"])
    except (TypeError, ValueError, KeyError) as exc:
        # name the flag too: "ModelConfig.l1_weight" did not say --w-l1
        flags = [f"--{f.replace('_', '-')}" for f, field in LOSS_FLAGS.items()
                 if f"ModelConfig.{field} " in str(exc)]
        raise ConfigError(f"model config invalid: {exc}"
                          + (f" ({', '.join(flags)})" if flags else "")) from exc
    try:
        Supervision.from_dict(cfg.get("supervision"))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if t.get("init") is not None and not Path(str(t["init"])).is_file():
        raise ConfigError(f"train.init (--init): no checkpoint file at {t['init']}")
    if d.get("mix"):
        normalise_mix(d["mix"])
        if d["format"] == "struct2depth":
            raise ConfigError("data.mix: the main source (data.format) must be a sequence "
                              "format to mix with, not struct2depth")
    if not isinstance(d.get("domain_randomisation", False), bool):
        raise ConfigError(f"data.domain_randomisation must be true or false, got "
                          f"{d['domain_randomisation']!r}")


def resolve_config(overrides: dict[str, Any] | None = None, *, config_file: str | None = None,
                   resume_from: str | Path | None = None, mix_roots: list[str] | None = None
                   ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Defaults (or, with ``resume_from``, the saved run's config) < ``config_file`` (--config)
    < ``overrides`` (a configuration fragment: the flags, :func:`vo.cli.train.flag_overrides`).

    ``resume_from``: the run folder whose ``last.safetensors`` is resumed (--resume --out);
    ``mix_roots``: --mix-root, the data roots of ``data.mix`` entries without one
    (:func:`normalise_mix`). Returns ``(config, saved_config_or_None)``.
    """
    base = default_config()
    saved = None
    if resume_from is not None:
        out = Path(resume_from).expanduser().resolve()
        last = out / "last.safetensors"
        if not last.is_file():
            raise ConfigError(f"--resume: no checkpoint to resume from at {last}")
        from vo.method.checkpoint import read_checkpoint

        _, meta = read_checkpoint(last)
        if meta.get("kind") != "training":
            raise ConfigError(f"--resume: {last} is a {meta.get('kind')!r} checkpoint; a "
                              f"weights-only file cannot resume (it has no optimiser state); "
                              f"start a new run with --init {last} instead")
        saved = meta["config"]
        base = deep_update(base, {k: v for k, v in saved.items() if k in base and
                                  k not in ("format", "version")}, f"{last} config")
    cfg = base
    if config_file:
        cfg = deep_update(cfg, load_config_file(config_file), f"--config {config_file}")
    cfg = deep_update(cfg, overrides or {}, "command line")
    if cfg["run"]["out"]:
        cfg["run"]["out"] = str(Path(cfg["run"]["out"]).expanduser().resolve())
    if cfg["data"]["data_root"] is None:
        from vo.common.paths import resolve_data_root

        cfg["data"]["data_root"] = str(resolve_data_root(None).resolve())
    cfg["data"]["mix"] = normalise_mix(cfg["data"].get("mix", []), mix_roots)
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


def supervision_of(cfg: dict[str, Any]):
    """The :class:`vo.method.supervision.Supervision` of the ``supervision`` section."""
    from vo.method.supervision import Supervision

    return Supervision.from_dict(cfg.get("supervision"))


def _dataset_from_config(cfg: dict[str, Any]):
    """:func:`vo.data.formats.dataset_from_config`; a bad value is a :class:`ConfigError`, a
    sequence on disk that cannot be read stays a ``SequenceError``."""
    from vo.data.formats import dataset_from_config
    from vo.data.kitti import SequenceError

    try:
        return dataset_from_config(cfg, with_gt=supervision_of(cfg).active)
    except SequenceError:
        raise
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


# data.format -> builder(cfg) -> Dataset; every format of vo.data.formats by default.
DATASET_BUILDERS: dict[str, Any] = {}


def register_format(name: str, builder) -> None:
    """Add a ``--format``: ``builder(cfg) -> Dataset`` (items as ``vo.data.TripletDataset``'s)."""
    DATASET_BUILDERS[name] = builder


for _fmt in ("kitti", "kitti-raw", "cityscapes", "folder", "video", "struct2depth"):
    register_format(_fmt, _dataset_from_config)


def build_dataset(cfg: dict[str, Any]):
    """The training dataset the config describes, dispatched on ``data.format``.

    Items are :class:`vo.data.TripletDataset` samples (dicts of fixed-shape tensors).
    """
    fmt = cfg["data"]["format"]
    if fmt not in DATASET_BUILDERS:
        raise ConfigError(f"data.format {fmt!r} is not supported (known: {', '.join(sorted(DATASET_BUILDERS))})")
    return DATASET_BUILDERS[fmt](cfg)
