"""Sequences from a list of image files: the common base of every non-KITTI-odometry source,
and the ``folder`` format for a user's own video.

Every class here offers the interface of :class:`vo.data.kitti.Sequence` (``name``, ``path``,
``camera``, ``image_files``, ``frame_names``, ``native_size``, ``K_native``, ``times``,
``poses``, ``has_masks``, ``class_map``, ``read_image``, ``read_mask``, ``has_depth``,
``read_depth``, ``objects``), so :class:`vo.data.TripletDataset`, ``vo-train`` and ``vo-run``
take them unchanged.

A source may serve a crop of its files (Cityscapes drops the sky and the car hood): ``box`` is
``(x0, y0, x1, y1)`` in the pixels of the files, ``native_size`` is then the crop's size and
``K_native`` the crop's intrinsics. Instance masks (``mask_dir/<frame name>.png``, uint16, plus
``classes.json``) may be stored at either size; masks at the file size are cropped on reading.

Folder format (``--format folder``)::

    FOLDER/*.png|*.jpg         frames, in the order of their names
    FOLDER/calib.txt           optional: KITTI ``P0: ...`` lines (P2 if present, else the first)
    FOLDER/K.txt               optional: a 3x3 matrix, or the 4 numbers ``fx fy cx cy``
    FOLDER/times.txt           optional: one timestamp (s) per frame; otherwise from ``fps``
    FOLDER/instances/          optional instance masks (written by ``vo-prep masks|import-masks``)
"""

from __future__ import annotations

import json
import os
import re
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vo.data.kitti import (
    IMAGE_SUFFIXES,
    SequenceError,
    read_image_file,
)

DEFAULT_FPS = 10.0
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def image_size(path: Path) -> tuple[int, int]:
    """(W, H) of an image file; PNG from its header, other formats by decoding."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return int(w), int(h)
    img = read_image_file(path)
    return img.shape[1], img.shape[0]


def list_images(folder: Path) -> list[Path]:
    """Image files (*.png, *.jpg, *.jpeg) of a folder sorted by name; SequenceError if none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SequenceError(f"{folder}: image folder not found")
    from vo.data.kitti import list_frame_files

    # a FIFO / directory / dangling symlink named like a frame is refused by name
    files = list_frame_files(folder, IMAGE_SUFFIXES)
    if not files:
        raise SequenceError(f"{folder}: no images (*.png, *.jpg)")
    return files


def to_rgb(img: np.ndarray, path: Path) -> np.ndarray:
    """A decoded OpenCV image (BGR, BGRA, gray, 8 or 16 bit) -> uint8 (H, W, 3) RGB."""
    if img.dtype == np.uint16:
        img = (img / 257.0).round().astype(np.uint8)
    elif img.dtype != np.uint8:
        raise SequenceError(f"{path}: unsupported image type {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_class_map(path: Path) -> dict[int, str]:
    """``classes.json`` ({"id": "class"}) -> {int id: class}; {} when the file is absent."""
    path = Path(path)
    if not path.is_file():
        return {}
    try:
        raw = json.loads(path.read_text())
        return {int(k): str(v) for k, v in raw.items()}
    except (ValueError, AttributeError) as exc:
        raise SequenceError(f"{path}: expected a JSON object mapping instance ids to class "
                            f"names ({exc})") from None


@dataclass(frozen=True)
class FrameExtras:
    """What an :class:`ImageListSequence` may know beyond its files, K and times."""

    #: camera index (KITTI numbering where it applies)
    camera: int = 0
    #: (N, 4, 4) ``T_w_c`` or None
    poses: np.ndarray | None = None
    #: where instance masks live (``<frame name>.png`` + ``classes.json``); None: PATH/instances
    mask_dir: Path | None = None
    #: crop ``(x0, y0, x1, y1)`` in file pixels served instead of the full frame
    box: tuple[int, int, int, int] | None = None


class ImageListSequence:
    """A sequence given by its image files and one pinhole camera.

    Args:
        name: sequence name (used in run directories and ``train.txt``).
        path: the folder the sequence lives in (for messages).
        image_files: the frames, in order.
        K_file: 3x3 intrinsics in pixels of the files (before ``box``).
        times: (N,) seconds.
        extras: camera index, poses, mask folder and crop box (:class:`FrameExtras`; None:
            camera 0, no poses, PATH/instances, the full frame).
    """

    def __init__(self, name: str, path: Path, image_files: list[Path], K_file: np.ndarray,
                 times: np.ndarray, extras: FrameExtras | None = None):
        x = extras if extras is not None else FrameExtras()
        camera, poses, mask_dir, box = x.camera, x.poses, x.mask_dir, x.box
        if not image_files:
            raise SequenceError(f"{path}: no images")
        self.name = str(name)
        self.path = Path(path)
        self.camera = int(camera)
        self.image_files = list(image_files)
        self.image_dir = self.image_files[0].parent
        self.frame_names = [p.stem for p in self.image_files]
        self.file_size = image_size(self.image_files[0])
        K_file = np.asarray(K_file, dtype=np.float64)
        if K_file.shape != (3, 3):
            raise SequenceError(f"{path}: intrinsics must be 3x3, got shape {K_file.shape}")
        self.K_file = K_file
        self.box = tuple(int(v) for v in box) if box is not None else None
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            fw, fh = self.file_size
            if not (0 <= x0 < x1 <= fw and 0 <= y0 < y1 <= fh):
                raise SequenceError(f"{path}: crop box {self.box} outside the {fw}x{fh} frames")
            self.native_size = (x1 - x0, y1 - y0)
            self.K_native = K_file.copy()
            self.K_native[0, 2] -= x0
            self.K_native[1, 2] -= y0
        else:
            self.native_size = self.file_size
            self.K_native = K_file.copy()
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        if len(times) != len(self.image_files):
            raise SequenceError(f"{path}: {len(times)} timestamps for {len(self)} frames")
        self.times = times
        if poses is not None and len(poses) != len(self):
            raise SequenceError(f"{path}: {len(poses)} poses for {len(self)} frames")
        self.poses = poses
        self.pose_file: Path | None = None  # ground truth from a KITTI pose file, if any
        self.mask_dir = Path(mask_dir) if mask_dir is not None else self.path / "instances"
        self.depth_dir = None
        self.assumptions: list[str] = []  # recorded in run.json by vo-run

    # --- masks live where the writers (vo-prep masks|import-masks) put them ------------------
    @property
    def has_masks(self) -> bool:
        return self.mask_dir.is_dir() and any(self.mask_dir.glob("*.png"))

    @property
    def class_map(self) -> dict[int, str]:
        return read_class_map(self.mask_dir / "classes.json")

    def __len__(self) -> int:
        return len(self.image_files)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.name!r}, {len(self)} frames, "
                f"{self.native_size[0]}x{self.native_size[1]})")

    def _index(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for sequence {self.name} ({len(self)} frames)")
        return i % len(self)

    def _crop(self, a: np.ndarray) -> np.ndarray:
        if self.box is None:
            return a
        x0, y0, x1, y1 = self.box
        return a[y0:y1, x0:x1]

    def read_image(self, i: int, keep_gray: bool = False) -> np.ndarray:
        """Frame i as uint8 (H, W, 3) RGB at ``native_size`` (cropped when ``box`` is set;
        ``keep_gray``: the interface's flag, ignored: gray files come back repeated)."""
        p = self.image_files[self._index(i)]
        img = to_rgb(read_image_file(p, cv2.IMREAD_UNCHANGED), p)
        if (img.shape[1], img.shape[0]) != self.file_size:
            raise SequenceError(f"{p}: size {img.shape[1]}x{img.shape[0]} differs from the "
                                f"sequence's {self.file_size[0]}x{self.file_size[1]}")
        return np.ascontiguousarray(self._crop(img))

    def mask_path(self, i: int) -> Path:
        return self.mask_dir / f"{self.frame_names[self._index(i)]}.png"

    def read_mask(self, i: int) -> np.ndarray | None:
        """Instance ids of frame i, uint16 (H, W) at ``native_size``; None without masks."""
        if not self.has_masks:
            return None
        p = self.mask_path(i)
        if not p.is_file():
            raise SequenceError(f"{p}: instance mask missing (the sequence has {self.mask_dir})")
        mask = read_image_file(p, cv2.IMREAD_UNCHANGED)
        if mask.ndim != 2:
            raise SequenceError(f"{p}: instance mask must be a single-channel 16-bit PNG")
        size = (mask.shape[1], mask.shape[0])
        if self.box is not None and size == self.file_size:
            mask = self._crop(mask)
        elif size != self.native_size:
            raise SequenceError(f"{p}: mask size {size[0]}x{size[1]} differs from the "
                                f"images' {self.native_size[0]}x{self.native_size[1]}")
        return np.ascontiguousarray(mask).astype(np.uint16)

    @property
    def has_depth(self) -> bool:
        return False

    def stereo_partner(self) -> tuple | None:
        """No stereo partner for these sources (:class:`vo.data.kitti_raw.RawSequence` has)."""
        return None

    def read_depth(self, i: int) -> np.ndarray | None:
        """No per-frame depth for these sources (KITTI raw depth: ``vo-prep eigen-gt``)."""
        return None

    def objects(self):
        return None


# --- the folder format ---------------------------------------------------------------------

def parse_K(text: str) -> np.ndarray:
    """'fx,fy,cx,cy' (commas or spaces) or 9 numbers of a row-major 3x3 -> 3x3 float64."""
    try:
        v = [float(x) for x in re.split(r"[,\s]+", str(text).strip()) if x]
    except ValueError:
        raise ValueError(f"intrinsics must be numbers 'fx,fy,cx,cy', got {text!r}") from None
    if len(v) == 4:
        fx, fy, cx, cy = v
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if len(v) == 9:
        return np.array(v, dtype=np.float64).reshape(3, 3)
    raise ValueError(f"intrinsics need 4 numbers (fx,fy,cx,cy) or 9 (3x3), got {len(v)}: {text!r}")


def open_image_folder(path: str | os.PathLike, K: np.ndarray | str | None = None,
                      calib: str | os.PathLike | None = None, fps: float | None = None,
                      name: str | None = None, fov: float | None = None) -> ImageListSequence:
    """A folder of frames of one video as a sequence.

    Intrinsics (:func:`vo.data.intrinsics.resolve_intrinsics`), first found: ``K`` (3x3, 4 or 9
    numbers, or 'fx,fy,cx,cy'), ``calib`` file, ``fov`` (degrees, horizontal),
    ``FOLDER/calib.txt``, ``FOLDER/K.txt``, else an assumed field of view with a warning;
    ``seq.K_source`` says which. Times: ``FOLDER/times.txt`` or ``arange(N) / fps`` (10 Hz).
    """
    from vo.data.intrinsics import resolve_intrinsics

    folder = Path(path).expanduser()
    files = list_images(folder)
    K_file, K_source = resolve_intrinsics(*image_size(files[0]), K=K, calib=calib, fov=fov,
                                          candidates=(folder / "calib.txt", folder / "K.txt"),
                                          what=str(folder))
    times_file = folder / "times.txt"
    if times_file.is_file() and fps is None:
        try:
            times = np.loadtxt(times_file, dtype=np.float64, ndmin=1)
        except ValueError as exc:
            raise SequenceError(f"{times_file}: malformed timestamps ({exc})") from None
        if len(times) != len(files):
            raise SequenceError(f"{times_file}: {len(times)} timestamps but {len(files)} frames")
    else:
        rate = float(fps) if fps else DEFAULT_FPS
        if rate <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        times = np.arange(len(files), dtype=np.float64) / rate
    seq = ImageListSequence(name or folder.name, folder, files, K_file, times,
                            FrameExtras(camera=0, mask_dir=folder / "instances"))
    seq.K_source = K_source.to_dict()
    if not fps and not times_file.is_file():
        note = (f"{times_file} not found and no frame rate given (--fps): assuming {DEFAULT_FPS:g} Hz "
                f"timestamps")
        seq.assumptions.append(note)
        warnings.warn(note, stacklevel=2)
    return seq
