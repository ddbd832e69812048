"""Readers for sequences in the KITTI odometry layout (torch-free).

A data root follows KITTI's ``dataset/`` folder::

    ROOT/sequences/NN/image_0|image_1|image_2|image_3/NNNNNN.png
    ROOT/sequences/NN/calib.txt          labelled lines ``P0: ...`` .. ``P3: ...`` (any subset)
    ROOT/sequences/NN/times.txt          one timestamp per frame (absent: 10 Hz, with a warning)
    ROOT/poses/NN.txt                    ground truth T_w_c, 12 numbers a line (or
    ROOT/sequences/NN/poses.txt)         the same, kept beside the sequence)
    ROOT/sequences/NN/instances_C/NNNNNN.png   optional uint16 instance ids, + classes.json
    ROOT/sequences/NN/depth_C/NNNNNN.png       optional uint16 depth, metres * 256, 0 = none
    ROOT/sequences/NN/objects.txt        optional ground-truth object poses (synthetic data)

Frames are read lazily, one at a time, so a 4,500-frame sequence never sits in memory.
"""

from __future__ import annotations

import json
import os
import struct
import warnings
from pathlib import Path

import cv2
import numpy as np

from rundir import write_poses as write_kitti_poses  # noqa: F401  (vo.data's name)
from rundir import write_text_atomic as atomic_write_text  # noqa: F401  (vo.data's name)
from rundir.errors import SequenceError
from rundir.format import natural_key
from rundir.kitti import (
    ObjectPose,
    parse_calib,
    read_kitti_pose_file,
    read_text_file,
    read_times_file,
)
from rundir.kitti import finite_numbers as _finite_numbers  # noqa: F401
from rundir.kitti import read_objects_txt as read_objects
from vo.common.paths import resolve_data_root

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_RATE_HZ = 10.0
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_header(path: Path) -> tuple[int, int, int] | None:
    """(W, H, colour type) from a PNG header, or None when the file is not a PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except OSError as exc:
        raise SequenceError(f"{path}: cannot read image ({exc.strerror or exc})") from None
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", head[16:24])
    return int(width), int(height), head[25]


def _png_size(path: Path) -> tuple[int, int] | None:
    """(W, H) from a PNG header, or None when the file is not a PNG."""
    header = _png_header(path)
    return None if header is None else header[:2]


def list_frame_files(folder: Path, suffixes=IMAGE_SUFFIXES) -> list[Path]:
    """Sorted image files of ``folder``; an entry named like a frame that is not a regular
    file (a FIFO, a directory, a dangling symlink) is refused by name rather than read (a
    FIFO would block) or silently skipped (the frame numbering would shift)."""
    folder = Path(folder)
    try:
        entries = sorted((p for p in folder.iterdir() if p.suffix.lower() in suffixes),
                         key=natural_key)  # img2 before img10
    except OSError as exc:
        raise SequenceError(f"{folder}: cannot list ({exc.strerror or exc})") from None
    for p in entries:
        if not p.is_file():
            kind = ("a dangling symlink" if p.is_symlink() and not p.exists()
                    else "a directory" if p.is_dir() else "not a regular file (FIFO, socket "
                    "or device)")
            raise SequenceError(f"{p}: named like a frame but is {kind}; remove it or rename it")
    return entries


def _check_png_complete(path: Path) -> None:
    """Raise SequenceError if a PNG file is truncated (no IEND chunk at its end)."""
    if not path.is_file():
        raise SequenceError(f"{path}: not a regular file")
    size = path.stat().st_size
    if size < 45:
        raise SequenceError(f"{path}: file too small to be a PNG image ({size} bytes)")
    with open(path, "rb") as f:
        f.seek(-12, os.SEEK_END)
        tail = f.read(12)
    if tail[4:8] != b"IEND":
        raise SequenceError(f"{path}: truncated or corrupt PNG (no IEND chunk at the end)")


def read_image_file(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Read one image file with a clear error when it is unreadable or truncated."""
    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: image file not found")
    try:
        if path.suffix.lower() == ".png":
            _check_png_complete(path)
    except OSError as exc:
        raise SequenceError(f"{path}: cannot read image ({exc.strerror or exc})") from None
    image = cv2.imread(str(path), flags)
    if image is None:
        raise SequenceError(f"{path}: unreadable image (corrupt file or unknown format)")
    return image


#: The other camera of each rectified pair (KITTI numbering: 0/1 gray, 2/3 colour).
STEREO_PARTNER = {0: 1, 1: 0, 2: 3, 3: 2}


def stereo_transform(P_this: np.ndarray, P_partner: np.ndarray, where: str) -> np.ndarray:
    """``T_partner_this`` (4x4, metres) of two rectified cameras from their 3x4 projections
    ``P_C = K [I | t_C]`` (KITTI's ``P_rect_0C`` / odometry ``PC``: camera-0 points into camera
    C's image, so ``t_C = K^-1 P_C[:, 3]`` and ``X_C = X_0 + t_C``):
    ``T_partner_this = [I | t_partner - t_this]``. For KITTI's 2 -> 3 that is about
    ``(-0.54, 0, 0)``: camera 3 sits 0.54 m right of camera 2. A rectified pair shares its
    intrinsics; SequenceError (naming ``where``) when the two ``K`` differ."""
    P_this, P_partner = np.asarray(P_this, np.float64), np.asarray(P_partner, np.float64)
    K = P_this[:, :3]
    if not np.allclose(K, P_partner[:, :3], rtol=1e-6, atol=1e-9):
        raise SequenceError(f"{where}: the two cameras' intrinsics differ, so they are not a "
                            f"rectified stereo pair")
    T = np.eye(4)
    T[:3, 3] = np.linalg.solve(K, P_partner[:, 3]) - np.linalg.solve(K, P_this[:, 3])
    return T


def read_kitti_poses(path: Path) -> np.ndarray:
    """Read a KITTI pose file (12 numbers a line, row-major 3x4 ``T_w_c``) -> (N, 4, 4).

    rundir's reader (:func:`rundir.read_kitti_pose_file`): blank and ``#`` lines skipped,
    NaN / inf refused, errors are SequenceError naming ``path:line``; the rotation is not
    checked for rigidity. Line i is frame i, so the 13-column form (frame index first) is
    refused.
    """
    path = Path(path)
    frames, poses = read_kitti_pose_file(path, rigid_tol=None, error=SequenceError)
    if frames is not None:
        raise SequenceError(f"{path}: expected 12 numbers per line, got 13 (a frame index "
                            f"first); a sequence's pose file has one pose a frame, in order")
    return poses


def available_sequences(data_root: str | os.PathLike | None = None) -> list[str]:
    """Names of the sequences under ``ROOT/sequences`` (folders holding an image folder)."""
    root = resolve_data_root(data_root) / "sequences"
    if not root.is_dir():
        return []
    return sorted(
        p.name
        for p in root.iterdir()
        if p.is_dir() and any((p / f"image_{c}").is_dir() for c in range(4))
    )


class Sequence:
    """One sequence in the KITTI odometry layout, read lazily.

    Attributes: ``name``, ``path``, ``camera`` (0..3), ``image_dir``, ``frame_names`` (file stems),
    ``native_size`` (W, H), ``K_native`` (3x3, pixels of the images on disk), ``times`` (N,),
    ``poses`` ((N, 4, 4) ``T_w_c`` or None), ``has_masks``, ``class_map`` ({id: class}).
    """

    def __init__(self, path: Path, camera: int | None = None, pose_file: Path | None = None):
        self.path = Path(path)
        self.name = self.path.name
        if not self.path.is_dir():
            raise SequenceError(f"{self.path}: sequence folder not found")
        if camera is None:
            camera = next((c for c in (2, 0, 3, 1) if (self.path / f"image_{c}").is_dir()), None)
            if camera is None:
                raise SequenceError(
                    f"{self.path}: no image folder (expected image_0, image_1, image_2 or image_3)"
                )
        self.camera = int(camera)
        self.image_dir = self.path / f"image_{self.camera}"
        if not self.image_dir.is_dir():
            raise SequenceError(f"{self.image_dir}: image folder not found")
        files = list_frame_files(self.image_dir)
        self.assumptions: list[str] = []  # recorded in run.json by vo-run
        if not files:
            raise SequenceError(f"{self.image_dir}: no images (*.png, *.jpg)")
        self.image_files = files
        self.frame_names = [p.stem for p in files]
        self.native_size = self._check_sizes(files)

        calib = parse_calib(self.path / "calib.txt")
        key = f"P{self.camera}"
        if key not in calib:
            raise SequenceError(
                f"{self.path / 'calib.txt'}: camera {self.camera} needs {key}, "
                f"found only {sorted(k for k in calib if k.startswith('P'))}"
            )
        self.P = calib[key]
        self.K_native = self.P[:, :3].copy()

        self.times = self._read_times()
        self.pose_file = pose_file or self._find_pose_file()
        self.poses = None
        if self.pose_file is not None:
            poses = read_kitti_poses(self.pose_file)
            if len(poses) != len(self):
                raise SequenceError(
                    f"{self.pose_file}: {len(poses)} poses but {len(self)} frames in "
                    f"{self.image_dir}"
                )
            self.poses = poses

        self.mask_dir = self.path / f"instances_{self.camera}"
        self.has_masks = self.mask_dir.is_dir()
        self.class_map: dict[int, str] = {}
        if self.has_masks:
            cls_file = self.mask_dir / "classes.json"
            if cls_file.is_file():
                try:
                    raw = json.loads(read_text_file(cls_file, "class map"))
                    self.class_map = {int(k): str(v) for k, v in raw.items()}
                except (ValueError, AttributeError) as exc:
                    raise SequenceError(
                        f"{cls_file}: expected a JSON object mapping instance ids to class "
                        f"names ({exc})"
                    ) from None
        self.depth_dir = self.path / f"depth_{self.camera}"

    # --- layout checks -------------------------------------------------------------------
    def _check_sizes(self, files: list[Path]) -> tuple[int, int]:
        first = None
        gray, colour = [], 0
        for p in files:
            header = _png_header(p) if p.suffix.lower() == ".png" else None
            size = header[:2] if header else None
            if header:
                if header[2] in (0, 4):  # PNG colour types gray, gray + alpha
                    gray.append(p)
                else:
                    colour += 1
            if size is None:
                if p.suffix.lower() == ".png":
                    raise SequenceError(f"{p}: not a PNG file (bad header)")
                img = read_image_file(p)
                size = (img.shape[1], img.shape[0])
            if first is None:
                first = size
            elif size != first:
                raise SequenceError(
                    f"{p}: image size {size[0]}x{size[1]} differs from the sequence's "
                    f"{first[0]}x{first[1]} ({files[0].name}); all frames must share one size"
                )
        assert first is not None
        if gray and colour:
            note = (f"{len(gray)} gray image(s) in the colour sequence {self.image_dir} "
                    f"(first: {gray[0].name}): each is repeated to 3 channels")
            self.assumptions.append(note)
            warnings.warn(note, stacklevel=3)
        return first

    def _read_times(self) -> np.ndarray:
        f = self.path / "times.txt"
        if not f.is_file():
            note = f"{f} not found: assuming {DEFAULT_RATE_HZ:g} Hz timestamps"
            self.assumptions.append(note)
            warnings.warn(note, stacklevel=3)
            return np.arange(len(self), dtype=np.float64) / DEFAULT_RATE_HZ
        return read_times_file(f, len(self))

    def _find_pose_file(self) -> Path | None:
        for candidate in (self.path.parent.parent / "poses" / f"{self.name}.txt",
                          self.path / "poses.txt"):
            if candidate.is_file():
                return candidate
        return None

    # --- frames --------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.image_files)

    def _index(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for sequence {self.name} ({len(self)} frames)")
        return i % len(self)

    def read_image(self, i: int, keep_gray: bool = False) -> np.ndarray:
        """Frame i as uint8 (H, W, 3) RGB at the native size; gray is repeated to 3 channels,
        or with ``keep_gray`` comes back (H, W) (:meth:`Preprocess.image` repeats it after
        resizing, a third of the work)."""
        p = self.image_files[self._index(i)]
        img = read_image_file(p, cv2.IMREAD_UNCHANGED)
        if img.dtype != np.uint8:
            if img.dtype == np.uint16:
                img = (img / 257.0).round().astype(np.uint8)
            else:
                raise SequenceError(f"{p}: unsupported image type {img.dtype}")
        if img.ndim == 2:
            if not keep_gray:
                img = np.repeat(img[:, :, None], 3, axis=2)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        else:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if (img.shape[1], img.shape[0]) != self.native_size:
            raise SequenceError(f"{p}: size {img.shape[1]}x{img.shape[0]} differs from "
                                f"{self.native_size[0]}x{self.native_size[1]}")
        return img

    def read_mask(self, i: int) -> np.ndarray | None:
        """Instance ids of frame i, uint16 (H, W) (0 = background), or None without masks."""
        if not self.has_masks:
            return None
        p = self.mask_dir / f"{self.frame_names[self._index(i)]}.png"
        if not p.is_file():
            raise SequenceError(f"{p}: instance mask missing (the sequence has {self.mask_dir})")
        mask = read_image_file(p, cv2.IMREAD_UNCHANGED)
        if mask.ndim != 2:
            raise SequenceError(f"{p}: instance mask must be a single-channel 16-bit PNG")
        if (mask.shape[1], mask.shape[0]) != self.native_size:
            raise SequenceError(f"{p}: mask size {mask.shape[1]}x{mask.shape[0]} differs from "
                                f"the images' {self.native_size[0]}x{self.native_size[1]}")
        return mask.astype(np.uint16)

    @property
    def has_depth(self) -> bool:
        return self.depth_dir.is_dir()

    def stereo_partner(self) -> tuple[Sequence, np.ndarray] | None:
        """The other camera of this camera's rectified pair (``image_1`` for 0, ``image_3`` for
        2, ...) as a Sequence, and ``T_partner_this`` (4x4, metres; :func:`stereo_transform`);
        None when its image folder or ``P`` row is absent. The partner's frame i is taken at
        the same time as this one's (KITTI's cameras are triggered together)."""
        other = STEREO_PARTNER.get(self.camera)
        if other is None or not (self.path / f"image_{other}").is_dir():
            return None
        calib = parse_calib(self.path / "calib.txt")
        if f"P{other}" not in calib:
            return None
        partner = Sequence(self.path, camera=other, pose_file=self.pose_file)
        if len(partner) != len(self) or partner.native_size != self.native_size:
            raise SequenceError(f"{partner.image_dir}: {len(partner)} frames of "
                                f"{partner.native_size[0]}x{partner.native_size[1]}, the stereo "
                                f"partner of {self.image_dir} ({len(self)} of "
                                f"{self.native_size[0]}x{self.native_size[1]}) must match")
        return partner, stereo_transform(self.P, partner.P, str(self.path / "calib.txt"))

    def read_depth(self, i: int) -> np.ndarray | None:
        """Ground-truth depth of frame i in metres, float32 (H, W), 0 = none; None if absent."""
        if not self.has_depth:
            return None
        p = self.depth_dir / f"{self.frame_names[self._index(i)]}.png"
        raw = read_image_file(p, cv2.IMREAD_UNCHANGED)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise SequenceError(f"{p}: depth must be a 16-bit single-channel PNG (KITTI convention)")
        return raw.astype(np.float32) / 256.0

    def objects(self) -> list[ObjectPose] | None:
        """Ground-truth object poses from ``objects.txt`` (synthetic sequences), or None."""
        p = self.path / "objects.txt"
        if not p.is_file():
            return None
        return read_objects(p)


def open_sequence(name: str, data_root: str | os.PathLike | None = None,
                  camera: int | None = None) -> Sequence:
    """Open sequence ``name`` under ``data_root`` (default: :func:`vo.common.paths.default_data_root`).

    Raises SequenceError naming the path and listing the sequences that do exist.
    """
    root = resolve_data_root(data_root)
    path = root / "sequences" / str(name)
    if not path.is_dir():
        avail = available_sequences(root)
        listing = ", ".join(avail) if avail else "none"
        raise SequenceError(
            f"sequence {name!r} not found at {path} (available under {root}: {listing})"
        )
    return Sequence(path, camera=camera)
