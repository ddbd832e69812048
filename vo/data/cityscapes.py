"""Cityscapes video sequences (``leftImg8bit_sequence``) as training sequences (torch-free).

::

    ROOT/leftImg8bit_sequence/{train,val,test}/CITY/CITY_SEQ_FRAME_leftImg8bit.png
    ROOT/camera/{train,val,test}/CITY/CITY_SEQ_FRAME_camera.json    "intrinsic": fx fy u0 v0
    ROOT/instances_sequence/{split}/CITY/CITY_SEQ/<frame name>.png  optional masks (ours)

Each run of consecutive frame numbers of one ``CITY_SEQ`` is a sequence named ``CITY_SEQ``
(``CITY_SEQ_FFFFFF``, its first frame number, when a ``CITY_SEQ`` holds several runs).

Crop, as the seed paper's ``gen_data_city.py`` did: keep the middle 50 % of the rows (drops the
sky and the ego car's hood: rows 0.25 H .. 0.75 H), scale to the network height keeping the
aspect ratio, then centre-crop the width to the network aspect (416x128 from 2048x1024: the
box x 192..1856, y 256..768). We serve that box as the native frame, so the network-size resize
is a uniform scale. The intrinsics follow the crop exactly (``cx - x0``, ``cy - y0``); the
original adjusted them approximately (``cy / 2`` and ``cx`` divided by the width ratio, which
equals the exact value only when the principal point sits at the image centre).
Also as the original: every second frame (``frame_step=2``; Cityscapes records at 17 Hz).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from vo.data.image_folder import FrameExtras, ImageListSequence, image_size
from vo.data.kitti import SequenceError

SPLITS = ("train", "val", "test")
FRAME_RATE_HZ = 17.0
NAME_RE = re.compile(r"^(?P<city>.+?)_(?P<seq>\d{6})_(?P<frame>\d{6})_leftImg8bit$")


def read_camera_json(path: Path) -> np.ndarray:
    """A Cityscapes ``*_camera.json`` -> 3x3 K from its ``intrinsic`` fx, fy, u0, v0."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        intr = data["intrinsic"]
        fx, fy, u0, v0 = (float(intr[k]) for k in ("fx", "fy", "u0", "v0"))
    except FileNotFoundError:
        raise SequenceError(f"{path}: camera file not found") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise SequenceError(f"{path}: expected JSON with intrinsic fx, fy, u0, v0 ({exc})") from None
    return np.array([[fx, 0.0, u0], [0.0, fy, v0], [0.0, 0.0, 1.0]])


def crop_box(size: tuple[int, int], aspect: float = 416 / 128,
             keep_rows: float = 0.5) -> tuple[int, int, int, int]:
    """The seed paper's Cityscapes crop in file pixels: the middle ``keep_rows`` of the rows,
    then the centred width of ``aspect`` (W/H) -> (x0, y0, x1, y1)."""
    w, h = size
    half = (1.0 - keep_rows) / 2.0
    y0, y1 = int(h * half), int(h * (1.0 - half))
    crop_w = min(w, round((y1 - y0) * aspect))
    x0 = (w - crop_w) // 2
    return x0, y0, x0 + crop_w, y1


class CityscapesSequence(ImageListSequence):
    """One consecutive run of a Cityscapes ``CITY_SEQ``, cropped as the seed paper did."""

    def __init__(self, root: Path, split: str, city: str, name: str, files: list[Path],
                 frame_numbers: list[int], K_file: np.ndarray, aspect: float = 416 / 128):
        box = crop_box(image_size(files[0]), aspect)
        times = np.asarray(frame_numbers, dtype=np.float64) / FRAME_RATE_HZ
        self.split, self.city = split, city
        super().__init__(name, Path(root) / "leftImg8bit_sequence" / split / city, files,
                         K_file, times, FrameExtras(
                             camera=0, box=box,
                             mask_dir=Path(root) / "instances_sequence" / split / city / name))


def _index(root: Path, split: str) -> dict[str, dict[str, list[tuple[int, Path]]]]:
    """{city: {seq: [(frame, path)]}} of one split."""
    base = root / "leftImg8bit_sequence" / split
    out: dict[str, dict[str, list[tuple[int, Path]]]] = {}
    if not base.is_dir():
        return out
    for city_dir in sorted(p for p in base.iterdir() if p.is_dir()):
        for f in sorted(city_dir.glob("*_leftImg8bit.png")):
            m = NAME_RE.match(f.stem)
            if not m:
                continue
            out.setdefault(m["city"], {}).setdefault(m["seq"], []).append((int(m["frame"]), f))
    return out


def _camera_for(root: Path, split: str, city: str, seq: str) -> np.ndarray:
    cam_dir = root / "camera" / split / city
    found = sorted(cam_dir.glob(f"{city}_{seq}_*_camera.json")) if cam_dir.is_dir() else []
    if not found and cam_dir.is_dir():
        found = sorted(cam_dir.glob("*_camera.json"))  # the city's camera is the same rig
    if not found:
        raise SequenceError(f"no camera file for {city}_{seq}: expected "
                            f"{cam_dir}/{city}_{seq}_FFFFFF_camera.json (camera_trainvaltest)")
    return read_camera_json(found[0])


def open_cityscapes(root: str | os.PathLike, names: list[str] | None = None,
                    split: str | None = None, frame_step: int = 2,
                    aspect: float = 416 / 128, min_frames: int = 3) -> list[CityscapesSequence]:
    """Cityscapes sequences. ``names`` are ``CITY_SEQ`` (or a run's ``CITY_SEQ_FFFFFF``);
    None = all of ``split`` (default ``train``). ``frame_step`` keeps every n-th frame of a
    run; runs shorter than ``min_frames`` after that are skipped."""
    root = Path(root).expanduser()
    if not (root / "leftImg8bit_sequence").is_dir():
        raise SequenceError(f"{root}: no leftImg8bit_sequence folder (Cityscapes layout "
                            f"ROOT/leftImg8bit_sequence/train/CITY/CITY_SEQ_FRAME_leftImg8bit.png)")
    if frame_step < 1:
        raise ValueError(f"frame_step must be >= 1, got {frame_step}")
    splits = [split] if split else (SPLITS if names else ("train",))
    seqs: dict[str, CityscapesSequence] = {}
    for sp in splits:
        for city, by_seq in _index(root, sp).items():
            for seq, frames in by_seq.items():
                frames.sort()
                runs: list[list[tuple[int, Path]]] = []
                for fr in frames:
                    if runs and fr[0] == runs[-1][-1][0] + 1:
                        runs[-1].append(fr)
                    else:
                        runs.append([fr])
                for run in runs:
                    run = run[::frame_step]
                    if len(run) < min_frames:
                        continue
                    base = f"{city}_{seq}"
                    name = base if len(runs) == 1 else f"{base}_{run[0][0]:06d}"
                    if names is not None and name not in names and base not in names:
                        continue
                    K = _camera_for(root, sp, city, seq)
                    seqs[name] = CityscapesSequence(root, sp, city, name, [p for _, p in run],
                                                    [n for n, _ in run], K, aspect)
    if names is not None:
        missing = [n for n in names if n not in seqs
                   and not any(k.startswith(n + "_") for k in seqs)]
        if missing:
            raise SequenceError(f"Cityscapes sequence(s) {missing} not found under "
                                f"{root / 'leftImg8bit_sequence'} (names look like aachen_000000)")
    if not seqs:
        raise SequenceError(f"{root}: no Cityscapes sequences with >= {min_frames} frames "
                            f"in {', '.join(splits)}")
    return [seqs[k] for k in sorted(seqs)]
