"""One entry point for every data source: open sequences or a training dataset by format name.

Formats:

``kitti``
    KITTI odometry layout (``ROOT/sequences/NN``), :func:`vo.data.open_sequence`.
``kitti-raw``
    KITTI raw drives (``ROOT/DATE/DATE_drive_NNNN_sync``), both colour cameras of each drive
    as separate sequences, or one camera 0-3 with a suffix ``_00``..``_03``
    (:mod:`vo.data.kitti_raw`).
``cityscapes``
    ``leftImg8bit_sequence`` with the seed paper's crop (:mod:`vo.data.cityscapes`).
``folder``
    ``ROOT`` itself, or ``ROOT/NAME`` for each name, is a folder of frames
    (:mod:`vo.data.image_folder`); intrinsics from ``K``/``calib`` or files in the folder.
``struct2depth``
    the original's strip folder (:mod:`vo.data.struct2depth`); a dataset only.

A training run may mix sources of different formats (``data.mix``, :func:`dataset_from_config`).

Split hygiene: odometry sequences 09 and 10 (raw drives 2011_09_30_drive_0033/0034) are the
standard pose test sequences. Training sets refuse them unless ``allow_test_drives``; with
``names=None`` they are left out with a warning.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

from vo.common.paths import resolve_data_root
from vo.data.intrinsics import FootageOptions
from vo.data.kitti import SequenceError, available_sequences, open_sequence
from vo.data.kitti_raw import TestDriveError, open_raw_sequences

if TYPE_CHECKING:  # vo.data.dataset imports torch; opening sequences does not need it
    from vo.data.dataset import TripletOptions

FORMATS = ("kitti", "kitti-raw", "cityscapes", "folder", "video", "struct2depth")
SEQUENCE_FORMATS = FORMATS[:-1]
ODOMETRY_TEST_SEQUENCES = ("09", "10")


def _check_format(fmt: str, allowed=FORMATS) -> None:
    if fmt not in allowed:
        raise ValueError(f"unknown data format {fmt!r}; choose one of {', '.join(allowed)}")


def open_sequences(fmt: str, data_root: str | os.PathLike | None,
                   names: list[str] | None = None, *, footage: FootageOptions | None = None,
                   size: tuple[int, int] | None = None, camera: int | None = None,
                   frame_step: int | None = None) -> list:
    """Sequences of any format, without split checks (for inference and preparation).

    ``names=None`` opens every sequence of the root. ``size`` (W, H) sets the Cityscapes crop
    aspect (default 416x128); ``footage`` (K, calib, fov, fps, every, frames) applies to
    ``folder`` and ``video`` (:mod:`vo.data.video`); ``camera`` to ``kitti``; ``frame_step`` to
    ``cityscapes`` (default 2, as the original).
    """
    f = footage if footage is not None else FootageOptions()
    _check_format(fmt, SEQUENCE_FORMATS)
    if fmt == "kitti":
        root = resolve_data_root(data_root)
        if names is None:
            names = available_sequences(root)
            if not names:
                raise SequenceError(f"{root}: no sequences in KITTI layout (ROOT/sequences/NN)")
        return [open_sequence(n, root, camera=camera) for n in names]
    if data_root is None:
        raise ValueError(f"format {fmt!r} needs --data-root")
    root = Path(data_root).expanduser()
    if fmt == "kitti-raw":
        return open_raw_sequences(root, names, check_split=False)
    if fmt == "cityscapes":
        from vo.data.cityscapes import open_cityscapes

        aspect = size[0] / size[1] if size else 416 / 128
        return open_cityscapes(root, names, frame_step=frame_step or 2, aspect=aspect)
    if fmt == "video":
        from vo.data.video import open_videos

        return open_videos(root, names, K=f.K, calib=f.calib, fov=f.fov, fps=f.fps,
                           frames=f.frames, every=f.every)
    from vo.data.image_folder import list_images, open_image_folder
    from vo.data.video import subsample

    def folder(p):
        seq = open_image_folder(p, K=f.K, calib=f.calib, fps=f.fps, fov=f.fov)
        return subsample(seq, f.frames, f.every)

    if names is None:
        try:
            list_images(root)
            return [folder(root)]
        except SequenceError:
            subs = sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
            if not subs:
                raise
            return [folder(p) for p in subs]
    return [folder(root / n if (root / n).is_dir() else Path(n)) for n in names]


def open_training_sequences(fmt: str, data_root: str | os.PathLike | None,
                            names: list[str] | None = None, *,
                            allow_test_drives: bool = False, **kwargs) -> list:
    """Sequences for training: like :func:`open_sequences`, with the split-hygiene check.

    Raises :class:`vo.data.kitti_raw.TestDriveError` (a ``SequenceError``) when the set holds
    odometry 09/10 (``kitti``) or raw drives 2011_09_30_drive_0033/0034 (``kitti-raw``), unless
    ``allow_test_drives`` (then a loud warning). With ``names=None`` they are skipped instead.
    """
    _check_format(fmt, SEQUENCE_FORMATS)
    if fmt == "kitti-raw":
        if data_root is None:
            raise ValueError("format 'kitti-raw' needs --data-root (the KITTI raw root)")
        return open_raw_sequences(data_root, names, allow_test_drives=allow_test_drives)
    if fmt == "kitti":
        root = resolve_data_root(data_root)
        if names is None:
            names = available_sequences(root)
            test = [n for n in names if n in ODOMETRY_TEST_SEQUENCES]
            if test and not allow_test_drives:
                warnings.warn(f"skipping the odometry test sequences {test} from the training "
                              f"set; pass allow_test_drives to include them", stacklevel=2)
                names = [n for n in names if n not in ODOMETRY_TEST_SEQUENCES]
            if not names:
                raise SequenceError(f"{root}: no training sequences in KITTI layout")
        for n in names:
            if str(n) in ODOMETRY_TEST_SEQUENCES:
                msg = (f"KITTI odometry sequence {n} is a standard pose test sequence; "
                       f"training on it leaks the test set into pose evaluation")
                if not allow_test_drives:
                    raise TestDriveError(msg + " (pass allow_test_drives=True / "
                                               "--allow-test-drives to train on it anyway)")
                warnings.warn("WARNING: " + msg, stacklevel=2)
        kwargs.pop("size", None)
        return open_sequences("kitti", root, names, **kwargs)
    return open_sequences(fmt, data_root, names, **kwargs)


def _warn_test_strips(data_root, allow_test_drives: bool) -> None:
    """Strips cut from a test drive (vo-prep strips names its folders after the sequence):
    the odometry test sequences 09/10 and the Eigen depth test drives; trained on silently
    before. Refused like the sequences themselves unless ``allow_test_drives``."""
    import re

    from vo.data.kitti_raw import (
        EIGEN_TEST_DRIVES,
        ODOMETRY_TEST_DRIVES,
        TestDriveError,
        eigen_test_drive_warning,
    )
    from vo.data.struct2depth import read_train_list

    root = Path(data_root).expanduser()
    if not (root / "train.txt").is_file():
        return  # Struct2DepthStrips says what is missing
    for folder in sorted({folder for folder, _ in read_train_list(root)}):
        base = re.sub(r"_0[23]$", "", Path(folder).name)
        if base in ODOMETRY_TEST_SEQUENCES or base in ODOMETRY_TEST_DRIVES:
            msg = (f"struct2depth strips {folder} come from a standard pose test sequence "
                   f"(odometry 09/10); training on them leaks the test set into pose evaluation")
            if not allow_test_drives:
                raise TestDriveError(msg + " (pass --allow-test-drives to train on them anyway)")
            warnings.warn("WARNING: " + msg, stacklevel=3)
        elif base in EIGEN_TEST_DRIVES:
            eigen_test_drive_warning(f"struct2depth strips {folder}", base)


def build_training_dataset(fmt: str, data_root: str | os.PathLike | None,
                           names: list[str] | None = None, options: TripletOptions | None = None,
                           *, allow_test_drives: bool = False,
                           footage: FootageOptions | None = None, camera: int | None = None,
                           frame_step: int | None = None):
    """A torch Dataset of training triplets for any format (items as TripletDataset's).

    ``struct2depth``: :class:`vo.data.struct2depth.Struct2DepthStrips` over ``data_root``
    (``names`` are not used: ``train.txt`` lists the strips). Other formats:
    :class:`vo.data.TripletDataset` over :func:`open_training_sequences`, which ``footage``
    (folder, video), ``camera`` (kitti) and ``frame_step`` (cityscapes) go to.
    ``options`` (:class:`vo.data.dataset.TripletOptions`; None: its defaults with ``augment``
    on): ``id_alignment`` ``"iou"`` (greedy IoU per triplet, the default for sequences) or
    ``"ids"`` (trust stored ids; the default for strips, whose ids were aligned when written);
    ``with_gt``, ``domain_randomisation`` and ``stereo`` apply to sequence formats (strips have
    none of them).
    """
    from vo.data.dataset import TripletOptions

    o = options if options is not None else TripletOptions(augment=True)
    size, augment, max_instances, seed = o.size, o.augment, o.max_instances, o.seed
    id_alignment, stereo = o.id_alignment, o.stereo
    _check_format(fmt)
    if fmt == "struct2depth":
        from vo.data.struct2depth import Struct2DepthStrips

        if data_root is None:
            raise ValueError("format 'struct2depth' needs --data-root (the strip folder)")
        _warn_test_strips(data_root, allow_test_drives)
        if names:
            warnings.warn("struct2depth format: sequence names are ignored (train.txt lists "
                          "the strips)", stacklevel=2)
        if stereo:
            raise ValueError("model.stereo: struct2depth strips hold one camera; train stereo "
                             "on a sequence format (kitti, kitti-raw)")
        return Struct2DepthStrips(data_root, size=size, augment=augment,
                                  max_instances=max_instances, seed=seed,
                                  id_alignment=id_alignment or "ids")
    from vo.data.dataset import TripletDataset

    openers = {k: v for k, v in (("footage", footage), ("camera", camera),
                                 ("frame_step", frame_step)) if v is not None}
    if fmt == "cityscapes":
        openers["size"] = size
    seqs = open_training_sequences(fmt, data_root, names, allow_test_drives=allow_test_drives,
                                   **openers)
    return TripletDataset(seqs, dataclasses.replace(o, id_alignment=id_alignment or "iou"))


#: Formats a ``data.mix`` entry may name (sequence formats whose intrinsics come with the data).
MIX_FORMATS = ("kitti", "kitti-raw", "cityscapes", "folder")
#: Seed offset of mix source j (seed + MIX_SEED_STRIDE * (j + 1)): each source its own
#: augmentation draws; the main source keeps the run's seed.
MIX_SEED_STRIDE = 1000


def dataset_from_config(cfg: dict, with_gt: bool = False) -> object:
    """The training dataset of a ``vo-train`` configuration (``vo.training.train_config`` registers it
    for every format).

    Reads ``cfg["data"]``: ``format``, ``data_root``, ``sequences`` (empty = all; ignored for
    struct2depth), ``size``, ``augment``, ``max_instances``, ``id_alignment``, optional
    ``allow_test_drives``, ``camera`` (kitti), ``K``, ``calib``, ``fps``, ``fov``, ``every``,
    ``frames`` (folder, video), ``domain_randomisation``, ``mix``; the seed from
    ``cfg["train"]["seed"]``; ``with_gt``: the supervised terms' ground truth in every item
    (of every source: items without it carry ``gt_valid`` false and zero depth, so the
    supervised terms skip them).

    ``mix``: further sources trained in the same run, each a dict ``{format, data_root,
    sequences, repeat, camera}`` (formats :data:`MIX_FORMATS`; the network size, augmentation,
    instance and split settings are the main source's). They are concatenated after the main
    source (:class:`vo.data.dataset.MixedDataset`), a source with ``repeat`` n > 1 oversampled
    n times (:class:`vo.data.dataset.RepeatedDataset`); split hygiene applies to each.

    In motion mode (``cfg["model"]["mode"] == "motion"``) a set without any instance masks is
    an error (ValueError); sequences without masks in a set that has some are warned about
    (their triplets train as if the whole scene were static).
    """
    d = cfg["data"]
    fmt = d["format"]
    seed = int(cfg.get("train", {}).get("seed", 8964))
    stereo = bool(cfg.get("model", {}).get("stereo", False))
    ds = _source_dataset(d, seed, with_gt, stereo)
    mix = list(d.get("mix") or [])
    if not mix:
        if cfg.get("model", {}).get("mode") == "motion":
            _check_motion_masks(getattr(ds, "sequences", None), fmt, d)
        if stereo:
            _check_stereo([ds])
        return ds
    from vo.data.dataset import MixedDataset

    if fmt == "struct2depth":
        raise ValueError("data.mix: the main source (data.format) must be a sequence format "
                         "to mix with, not struct2depth (its strips carry other keys)")
    parts, names = [ds], [f"{fmt} {d.get('data_root')}"]
    for j, entry in enumerate(mix):
        part, name = _mix_source(d, j, entry, seed, with_gt, stereo)
        parts.append(part)
        names.append(name)
    mixed = MixedDataset(parts, names)
    if cfg.get("model", {}).get("mode") == "motion":
        _check_motion_masks(mixed.sequences, "mix", {
            "data_root": ", ".join(str(p) for p in [d.get("data_root")]
                                   + [e["data_root"] for e in mix])})
    if stereo:
        _check_stereo([getattr(p, "base", p) for p in parts])
    return mixed


def _mix_source(d: dict, j: int, entry: dict, seed: int, with_gt: bool, stereo: bool):
    """``(dataset, name)`` of ``data.mix[j]``: the main source's settings with the entry's
    format, root, sequences and camera, its own seed, oversampled ``repeat`` times."""
    from vo.data.dataset import RepeatedDataset

    if entry.get("format") not in MIX_FORMATS:
        raise ValueError(f"data.mix[{j}].format must be one of {', '.join(MIX_FORMATS)}, "
                         f"got {entry.get('format')!r}")
    if not entry.get("data_root"):
        raise ValueError(f"data.mix[{j}].data_root is not set (give it in the config or "
                         f"with vo-train --mix-root)")
    sub = {**d, "format": entry["format"], "data_root": entry["data_root"],
           "sequences": list(entry.get("sequences") or []), "camera": entry.get("camera"),
           "mix": [], **dict.fromkeys(("K", "calib", "fps", "fov", "every", "frames"))}
    part = _source_dataset(sub, seed + MIX_SEED_STRIDE * (j + 1), with_gt, stereo)
    repeat = int(entry.get("repeat", 1))
    n = len(part)
    if repeat > 1:
        part = RepeatedDataset(part, repeat)
    return part, (f"mix[{j}] {entry['format']} {entry['data_root']}"
                  + (f" ({n} x {repeat})" if repeat > 1 else ""))


def _source_dataset(d: dict, seed: int, with_gt: bool, stereo: bool = False):
    """The training dataset of one source (a ``data`` section without its ``mix``)."""
    from vo.data.dataset import TripletOptions

    fmt = d["format"]
    footage = None
    if fmt in ("folder", "video"):
        footage = FootageOptions(**{k: d.get(k) for k in ("K", "calib", "fps", "fov", "every",
                                                          "frames")})
    # Strips hold ids aligned when they were written (ours and the original's): trust them.
    id_alignment = "ids" if fmt == "struct2depth" else d.get("id_alignment")
    sequences = fmt != "struct2depth"
    options = TripletOptions(
        size=tuple(d.get("size", (416, 128))), augment=bool(d.get("augment", True)),
        max_instances=int(d.get("max_instances", 8)), seed=seed, id_alignment=id_alignment,
        with_gt=with_gt and sequences,
        domain_randomisation=sequences and bool(d.get("domain_randomisation", False)),
        stereo=bool(stereo))
    return build_training_dataset(
        fmt, d.get("data_root"), list(d.get("sequences") or []) or None, options,
        allow_test_drives=bool(d.get("allow_test_drives", False)), footage=footage,
        camera=d.get("camera") if fmt == "kitti" else None)


def _check_stereo(parts) -> None:
    """``model.stereo``: at least one sequence with a stereo partner; warn about those without
    (their triplets train on the temporal sources only)."""
    pairs = [(s, p) for ds in parts for s, p in zip(getattr(ds, "sequences", []),
                                                     getattr(ds, "partners", []))]
    if not any(p is not None for _, p in pairs):
        raise ValueError("model.stereo needs rectified stereo pairs, but no training sequence "
                         "has the other camera of its pair (kitti: image_2 + image_3 and P2/P3 "
                         "in calib.txt; kitti-raw: image_02 + image_03 or image_00 + image_01)")
    without = [s.name for s, p in pairs if p is None]
    if without:
        warnings.warn(f"model.stereo: sequences {', '.join(without)} have no stereo partner; "
                      "their triplets train on the temporal sources only", stacklevel=3)


def _check_motion_masks(seqs, fmt: str, d: dict) -> None:
    """Motion mode: at least one sequence with instance masks; warn about those without."""
    if seqs is None:
        return
    if not any(s.has_masks for s in seqs):
        names = ", ".join((d.get("sequences") if fmt != "mix" else None)
                          or [s.name for s in seqs])
        layout = " (expected sequences/NN/instances_C/NNNNNN.png)" if fmt == "kitti" else ""
        raise ValueError(
            f"mode 'motion' needs instance masks, but none of the sequences {names} under "
            f"{d.get('data_root')} has them{layout}; make them with `vo-prep masks` or "
            f"`vo-prep import-masks`, or train with --mode baseline")
    without = [s.name for s in seqs if not s.has_masks]
    if without:
        warnings.warn(f"mode motion: sequences {', '.join(without)} have no instance masks; "
                      "their triplets train as if the whole scene were static", stacklevel=3)
