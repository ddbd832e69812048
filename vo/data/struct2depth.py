"""The original struct2depth training format: 3-frame strips (reader dataset and writer).

Layout (as written by the original ``gen_data_kitti.py`` / ``gen_data_city.py``)::

    DIR/train.txt                       lines ``FOLDER NNNNNNNNNN`` (the strip's file number)
    DIR/FOLDER/NNNNNNNNNN.png           frames k-1, k, k+1 side by side: (3*W) x H, colour
    DIR/FOLDER/NNNNNNNNNN_cam.txt       the 9 numbers of K at W x H, row-major, comma-separated
                                        on one line (``fx,0.0,cx,0.0,fy,cy,0.0,0.0,1.0``)
    DIR/FOLDER/NNNNNNNNNN-fseg.png      the triplet's aligned instance ids, side by side
    DIR/FOLDER/NNNNNNNNNN_classes.json  ours, optional: {id: class name} of the fseg ids

The number is the middle frame's index (the original counted strips from 1 with the first
strip centred on frame 1, which is the same thing).

Mask encodings. The original wrote ``-fseg.png`` as an 8-bit 3-channel image whose value in
every channel is the instance id, and compared each channel with the id. We write a 16-bit
single-channel PNG by default, so sequence-stable ids above 255 stay exact
(``fseg_bits=8`` writes the original's encoding, renumbering a triplet's ids compactly when any
exceeds 255). The reader takes both: 16-bit single channel as ids; 8-bit gray or 3-channel
with equal channels as ids; colour-coded 3-channel (unequal channels) as one id per colour.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from rundir.atomic import write_bytes_atomic, write_text_atomic
from vo.data.dataset import augment_triplet, class_index
from vo.data.instances import align_triplet_ids, renumber
from vo.data.kitti import SequenceError, read_image_file
from vo.data.preprocess import Preprocess, scale_intrinsics

FILE_DIGITS = 10


# --- writing ------------------------------------------------------------------------------

def _write_png(path: Path, array: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", array)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    write_bytes_atomic(path, buf.tobytes(), durable=False)  # one of many frame files


def format_cam(K: np.ndarray) -> str:
    """The 9 numbers of K, row-major, comma-separated on one line (the original's format)."""
    return ",".join(repr(float(v)) for v in np.asarray(K, dtype=np.float64).reshape(-1))


def parse_cam(path: Path) -> np.ndarray:
    """``_cam.txt`` -> 3x3 K. Commas or whitespace separate the 9 numbers."""
    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: intrinsics file not found")
    from rundir.kitti import read_text_file

    text = read_text_file(path, "camera file").replace(",", " ").split()
    try:
        values = [float(v) for v in text]
    except ValueError:
        raise SequenceError(f"{path}: non-numeric intrinsics") from None
    if len(values) != 9:
        raise SequenceError(f"{path}: expected the 9 numbers of K, got {len(values)}")
    return np.array(values, dtype=np.float64).reshape(3, 3)


def _compact_ids(masks: list[np.ndarray]) -> tuple[list[np.ndarray], dict[int, int]]:
    ids = sorted(set(np.unique(np.stack(masks))) - {0})
    lut = {int(old): new for new, old in enumerate(ids, start=1)}
    out = []
    for m in masks:
        r = np.zeros_like(m)
        for old, new in lut.items():
            r[m == old] = new
        out.append(r)
    return out, lut


def _write_strip_masks(seq_dir: Path, number: str, masks: list[np.ndarray], class_map: dict,
                       fseg_bits: int) -> None:
    """A strip's ``NUMBER-fseg.png`` (the triplet's ids aligned by IoU, 8 or 16 bits) and its
    ``NUMBER_classes.json``."""
    aligned = align_triplet_ids(masks)
    ids = sorted(set(np.unique(np.stack(aligned))) - {0})
    classes = {int(i): class_map[int(i)] for i in ids if int(i) in class_map}
    if fseg_bits == 8:
        if ids and max(ids) > 255:
            aligned, lut = _compact_ids(aligned)
            classes = {lut[i]: c for i, c in classes.items()}
        seg = np.concatenate(aligned, axis=1).astype(np.uint8)
        seg = np.repeat(seg[:, :, None], 3, axis=2)
    else:
        seg = np.concatenate(aligned, axis=1).astype(np.uint16)
    _write_png(seq_dir / f"{number}-fseg.png", seg)
    write_text_atomic(seq_dir / f"{number}_classes.json",
                      json.dumps({str(k): v for k, v in classes.items()}), durable=False)


def write_strips(sequence, out_dir: str | os.PathLike, size: tuple[int, int] = (416, 128),
                 folder: str | None = None, fseg_bits: int = 16, step: int = 1,
                 append_list: bool = True, progress=None) -> list[str]:
    """Write every triplet of ``sequence`` as struct2depth strips under ``out_dir/folder``.

    Frames are brought to ``size`` (W, H) with the same :class:`Preprocess` as
    :class:`vo.data.TripletDataset`; masks are aligned across the triplet by greedy IoU on the
    resized masks (struct2depth's alignment), keeping the first frame's ids; K is scaled to
    ``size``. ``step`` takes every step-th frame (the original used 2 for Cityscapes).
    ``train.txt`` is updated atomically (existing lines of other folders are kept).

    Returns the ``FOLDER NNNNNNNNNN`` lines written.
    """
    if fseg_bits not in (8, 16):
        raise ValueError(f"fseg_bits must be 8 or 16, got {fseg_bits}")
    out_dir = Path(out_dir)
    folder = folder or sequence.name
    seq_dir = out_dir / folder
    seq_dir.mkdir(parents=True, exist_ok=True)
    pre = Preprocess(tuple(size), tuple(sequence.native_size))
    K = pre.K(sequence.K_native)
    cam_text = format_cam(K) + "\n"
    class_map = dict(sequence.class_map) if sequence.has_masks else {}
    frames = list(range(0, len(sequence), step))
    if len(frames) < 3:
        raise SequenceError(f"{sequence.path}: {len(frames)} frames at step {step}; a strip "
                            f"needs 3")
    cache: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}

    def load(j: int):
        if j not in cache:
            img = pre.image(sequence.read_image(j))
            mask = pre.mask(sequence.read_mask(j)) if sequence.has_masks else None
            cache[j] = (img, mask)
            for old in [k for k in cache if k < j - 2 * step]:
                del cache[old]
        return cache[j]

    lines = []
    for n in range(1, len(frames) - 1):
        trip = [frames[n - 1], frames[n], frames[n + 1]]
        loaded = [load(j) for j in trip]
        # The middle frame's index in the sequence names the strip (frame index at step 1).
        number = f"{trip[1]:0{FILE_DIGITS}d}"
        strip = np.concatenate([im for im, _ in loaded], axis=1)
        _write_png(seq_dir / f"{number}.png", cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
        write_text_atomic(seq_dir / f"{number}_cam.txt", cam_text, durable=False)
        if sequence.has_masks:
            _write_strip_masks(seq_dir, number, [m for _, m in loaded], class_map, fseg_bits)
        lines.append(f"{folder} {number}")
        if progress is not None:
            progress(n, len(frames) - 2)
    if append_list:
        update_train_list(out_dir / "train.txt", folder, lines)
    return lines


def update_train_list(path: Path, folder: str, lines: list[str]) -> None:
    """Replace ``folder``'s lines in a ``train.txt`` (other folders kept), atomically."""
    path = Path(path)
    keep = []
    if path.is_file():
        keep = [ln for ln in path.read_text().splitlines()
                if ln.strip() and ln.split()[0] != folder]
    text = "\n".join(keep + lines) + "\n"
    write_text_atomic(path, text)


# --- reading ------------------------------------------------------------------------------

def decode_fseg(seg: np.ndarray, path: Path | str = "fseg") -> np.ndarray:
    """A decoded ``-fseg.png`` -> integer ids (H, W) int64 (see the module doc for encodings)."""
    if seg.ndim == 2:
        return seg.astype(np.int64)
    if seg.ndim == 3 and seg.shape[2] in (3, 4):
        seg = seg[:, :, :3]
        if np.array_equal(seg[:, :, 0], seg[:, :, 1]) and np.array_equal(seg[:, :, 0],
                                                                           seg[:, :, 2]):
            return seg[:, :, 0].astype(np.int64)
        key = (seg[:, :, 0].astype(np.int64) << 16) | (seg[:, :, 1].astype(np.int64) << 8) \
            | seg[:, :, 2].astype(np.int64)
        colours, inverse = np.unique(key, return_inverse=True)
        ids = np.arange(len(colours), dtype=np.int64)
        if colours[0] != 0:
            ids += 1  # no black in the image: every colour is an instance
        return ids[inverse].reshape(key.shape)
    raise SequenceError(f"{path}: unexpected fseg image shape {seg.shape}")


def read_train_list(root: Path, split: str = "train") -> list[tuple[str, str]]:
    """``ROOT/<split>.txt`` -> [(folder, number)], with a clear error when absent or malformed."""
    path = Path(root) / f"{split}.txt"
    if not path.is_file():
        raise SequenceError(f"{path}: list file not found (a struct2depth folder has "
                            f"{split}.txt with 'FOLDER NNNNNNNNNN' lines)")
    out = []
    from rundir.kitti import read_text_file

    for lineno, line in enumerate(read_text_file(path, "list file").splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 2:
            raise SequenceError(f"{path}:{lineno}: expected 'FOLDER NNNNNNNNNN', got {line!r}")
        out.append((parts[0], parts[1]))
    if not out:
        raise SequenceError(f"{path}: no entries")
    return out


class Struct2DepthStrips(Dataset):
    """Training triplets read from a struct2depth strip folder.

    Items are exactly those of :class:`vo.data.TripletDataset`: ``images`` float32
    (3, 3, H, W) in [0, 1], ``K`` float32 (3, 3) at the network size, ``masks`` int64
    (3, H, W) renumbered 1..M (largest in the middle frame first; 0 = background),
    ``instance_classes`` int64 (max_instances,) (-1 padding), ``index`` int64 ().

    Stored ids are already aligned across the strip; ``id_alignment="iou"`` re-runs the greedy
    IoU alignment instead (for strips whose fseg ids are not aligned). Strips without
    ``_classes.json`` (the original's) give their instances the class ``other``.
    ``size=None`` keeps the strips' frame size; another size resizes frames, masks and K.
    The strip width must be 3 x the frame width (``frame_width`` may be given when not).
    """

    def __init__(self, root: str | os.PathLike, size: tuple[int, int] | None = None,
                 augment: bool = False, max_instances: int = 8, seed: int = 8964,
                 split: str = "train", id_alignment: str = "ids", seq_length: int = 3):
        if id_alignment not in ("ids", "iou"):
            raise ValueError(f"id_alignment must be 'ids' or 'iou', got {id_alignment!r}")
        if seq_length != 3:
            raise ValueError("only 3-frame strips are supported")
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise SequenceError(f"struct2depth folder {self.root} not found")
        self.entries = read_train_list(self.root, split)
        first = self.root / self.entries[0][0] / f"{self.entries[0][1]}.png"
        strip = read_image_file(first, cv2.IMREAD_UNCHANGED)
        if strip.shape[1] % 3:
            raise SequenceError(f"{first}: strip width {strip.shape[1]} is not 3 x a frame width")
        self.frame_size = (strip.shape[1] // 3, strip.shape[0])
        self.size = tuple(size) if size is not None else self.frame_size
        self.augment = augment
        self.max_instances = max_instances
        self.seed = seed
        self.id_alignment = id_alignment
        self.epoch = 0
        self.pre = Preprocess(self.size, self.frame_size)

    def set_epoch(self, epoch: int) -> None:
        """Reseed augmentation per epoch (as :class:`vo.data.TripletDataset`)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.entries)

    def paths(self, index: int) -> dict[str, Path]:
        folder, number = self.entries[index]
        d = self.root / folder
        return {"image": d / f"{number}.png", "cam": d / f"{number}_cam.txt",
                "fseg": d / f"{number}-fseg.png", "classes": d / f"{number}_classes.json"}

    def _split(self, strip: np.ndarray, path: Path) -> list[np.ndarray]:
        w, h = self.frame_size
        if strip.shape[1] != 3 * w or strip.shape[0] != h:
            raise SequenceError(f"{path}: strip {strip.shape[1]}x{strip.shape[0]}, expected "
                                f"{3 * w}x{h} (3 frames of {w}x{h})")
        return [strip[:, i * w:(i + 1) * w] for i in range(3)]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        p = self.paths(index)
        raw = read_image_file(p["image"], cv2.IMREAD_COLOR)
        frames = [self.pre.image(f) for f in self._split(cv2.cvtColor(raw, cv2.COLOR_BGR2RGB),
                                                         p["image"])]
        images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0
        K_strip = parse_cam(p["cam"])
        sx, sy = self.size[0] / self.frame_size[0], self.size[1] / self.frame_size[1]
        K = K_strip if (sx, sy) == (1.0, 1.0) else scale_intrinsics(K_strip, sx, sy)
        w, h = self.size
        if p["fseg"].is_file():
            seg = decode_fseg(read_image_file(p["fseg"], cv2.IMREAD_UNCHANGED), p["fseg"])
            masks = [self.pre.mask(m.astype(np.int32)).astype(np.int64)
                     for m in self._split(seg, p["fseg"])]
            if self.id_alignment == "iou":
                masks = align_triplet_ids(masks)
            if p["classes"].is_file():
                try:
                    names = json.loads(p["classes"].read_text())
                    class_of = {int(k): class_index(str(v)) for k, v in names.items()}
                except (ValueError, AttributeError) as exc:
                    raise SequenceError(f"{p['classes']}: expected {{id: class}} ({exc})") from None
            else:
                ids = set(np.unique(np.stack(masks))) - {0}
                class_of = {int(i): class_index("other") for i in ids}
            masks_np, classes, _ = renumber(masks, class_of, self.max_instances)
        else:
            masks_np = np.zeros((3, h, w), dtype=np.int64)
            classes = np.full(self.max_instances, -1, dtype=np.int64)
        masks_t = torch.from_numpy(masks_np)

        if self.augment:
            # The same draw as TripletDataset, so both readers augment a triplet identically.
            images, masks_t, K, _, _ = augment_triplet(images, masks_t, K, None, self.seed,
                                                    self.epoch, index)
        return {
            "images": images.contiguous(),
            "K": torch.from_numpy(np.asarray(K, dtype=np.float64)).float(),
            "masks": masks_t.contiguous(),
            "instance_classes": torch.from_numpy(classes),
            "index": torch.tensor(index, dtype=torch.int64),
        }
