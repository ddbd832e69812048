"""A video file (``.mp4``, ``.avi``, ``.mov``, ...) as a sequence, decoded by OpenCV on demand.

Torch-free. :class:`VideoSequence` offers the interface of :class:`vo.data.kitti.Sequence`
(see :mod:`vo.data.image_folder`), so ``vo-run``, ``vo-train`` and ``vo-depth`` take it as they
take a folder of frames. Frames are streamed: reading frames in increasing order decodes the
file once (``grab`` skips the frames in between); only a jump backwards seeks. Nothing is held
in memory beyond the decoder.

Which frames: ``frames=(A, B)`` keeps source frames ``A <= i < B`` (``B`` may be None: the end);
then either ``every=N`` keeps every N-th of them, or ``fps=R`` subsamples to about R frames per
second of video time (the frame nearest each ``k / R``). Timestamps are the source frames'
(``index / video fps``), so a subsampled run keeps real time. ``frame_names`` are the source
frame numbers (``%06d``).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import cv2
import numpy as np

from rundir.reader import VIDEO_SUFFIXES  # one list for the readers and viz
from vo.data.image_folder import to_rgb
from vo.data.kitti import SequenceError

#: Frame rate assumed when the container does not store one.
FALLBACK_FPS = 30.0
_MAX_GRAB = 300  # beyond this many frames ahead, seeking is cheaper than decoding through


def is_video(path: str | os.PathLike) -> bool:
    """True for an existing file whose suffix is a video container's."""
    p = Path(path)
    return p.suffix.lower() in VIDEO_SUFFIXES and p.is_file()


def parse_frame_range(text: str | None, what: str = "--frames") -> tuple[int, int | None]:
    """``'A:B'`` (B exclusive, either side may be empty) -> (A, B or None)."""
    if not text:
        return 0, None
    try:
        left, right = str(text).split(":")
        a = int(left) if left else 0
        b = int(right) if right else None
    except ValueError:
        raise SequenceError(f"{what} must look like A:B (e.g. 0:100), got {text!r}") from None
    if a < 0 or (b is not None and b <= a):
        raise SequenceError(f"{what} {text}: need 0 <= A < B")
    return a, b


def select_frames(count: int, rate: float, frames: tuple[int, int | None] = (0, None),
                  every: int | None = None, fps: float | None = None,
                  what: str = "video") -> np.ndarray:
    """Source frame indices kept from ``count`` frames at ``rate`` fps (see module doc)."""
    a, b = frames
    b = count if b is None else b
    if a >= count or b > count:
        raise SequenceError(f"{what}: --frames {a}:{b} is out of bounds ({count} frames: valid "
                            f"is 0 <= A < B <= {count})")
    if every is not None and fps is not None:
        raise SequenceError(f"{what}: give --every N or --fps R to subsample, not both")
    if every is not None:
        if every < 1:
            raise SequenceError(f"--every must be a positive integer, got {every}")
        return np.arange(a, b, every, dtype=np.int64)
    if fps is not None:
        if not fps > 0:
            raise SequenceError(f"--fps must be positive, got {fps}")
        if fps >= rate:
            return np.arange(a, b, dtype=np.int64)
        t = np.arange(a / rate, b / rate, 1.0 / fps)
        idx = np.unique(np.clip(np.round(t * rate).astype(np.int64), a, b - 1))
        return idx
    return np.arange(a, b, dtype=np.int64)


class VideoSequence:
    """One video file as a sequence (interface of :class:`vo.data.kitti.Sequence`).

    Args:
        path: the video file.
        K, calib, fov: intrinsics (:func:`vo.data.intrinsics.resolve_intrinsics`; beside the video,
            ``NAME.calib.txt`` / ``NAME.K.txt`` / ``calib.txt`` are looked for too).
        fps: subsample to this rate (frames per second of video time).
        frames: ``'A:B'`` or ``(A, B)`` source frame range.
        every: keep every N-th frame.
        name: sequence name (default: the file's stem).
    """

    def __init__(self, path: str | os.PathLike, K=None, calib=None, fov: float | None = None,
                 fps: float | None = None, frames=None, every: int | None = None,
                 name: str | None = None):
        from vo.data.intrinsics import resolve_intrinsics

        self.video_path = Path(path).expanduser()
        if not self.video_path.is_file():
            raise SequenceError(f"{self.video_path}: video file not found")
        cap = self._open()
        try:
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            rate = float(cap.get(cv2.CAP_PROP_FPS))
            ok, first = cap.read()
            if count <= 0:  # some containers do not store it: count by decoding
                count = int(ok)
                while cap.grab():
                    count += 1
        finally:
            cap.release()
        if not ok or first is None:
            raise SequenceError(f"{self.video_path}: OpenCV decoded no frame (unsupported codec "
                                f"or empty file)")
        self.source_rate = rate if rate > 0 else FALLBACK_FPS
        self.assumptions: list[str] = []  # recorded in run.json by vo-run
        if not rate > 0:
            note = (f"{self.video_path} stores no frame rate: assuming {FALLBACK_FPS:g} fps "
                    f"for its timestamps (and for --fps subsampling)")
            self.assumptions.append(note)
            warnings.warn(note, stacklevel=2)
        self.source_count = count
        if isinstance(frames, str) or frames is None:
            frames = parse_frame_range(frames)
        self.indices = select_frames(count, self.source_rate, tuple(frames), every=every,
                                     fps=fps, what=str(self.video_path))
        if len(self.indices) == 0:
            raise SequenceError(f"{self.video_path}: no frames selected")
        self.name = str(name or self.video_path.stem)
        self.path = self.video_path.parent
        self.camera = 0
        self.image_dir = self.video_path  # the manifest's image source
        self.image_files: list[Path] = []
        self.frame_names = [f"{int(i):06d}" for i in self.indices]
        self.native_size = (int(first.shape[1]), int(first.shape[0]))
        stem = self.video_path.with_suffix("")
        self.K_native, source = resolve_intrinsics(
            *self.native_size, K=K, calib=calib, fov=fov,
            candidates=(Path(f"{stem}.calib.txt"), Path(f"{stem}.K.txt"),
                        self.path / "calib.txt"),
            what=str(self.video_path))
        self.K_source = source.to_dict()
        self.times = self.indices.astype(np.float64) / self.source_rate
        self.poses = None
        self.pose_file = None
        self.depth_dir = None
        self._cap = None
        self._next = 0  # the source frame the open decoder returns next

    def _open(self):
        cap = cv2.VideoCapture(str(self.video_path))
        if not cap.isOpened():
            raise SequenceError(f"{self.video_path}: OpenCV cannot open this video")
        return cap

    def __getstate__(self):  # DataLoader workers: each opens its own decoder
        state = dict(self.__dict__)
        state["_cap"] = None
        state["_next"] = 0
        return state

    def close(self) -> None:
        if getattr(self, "_cap", None) is not None:
            self._cap.release()
            self._cap = None

    def __del__(self):
        self.close()

    def __len__(self) -> int:
        return len(self.indices)

    def __repr__(self) -> str:
        return (f"VideoSequence({self.name!r}, {len(self)} of {self.source_count} frames, "
                f"{self.native_size[0]}x{self.native_size[1]} at {self.source_rate:g} fps)")

    @property
    def has_masks(self) -> bool:
        return False

    @property
    def class_map(self) -> dict[int, str]:
        return {}

    @property
    def has_depth(self) -> bool:
        return False

    def read_mask(self, i: int):
        return None

    def read_depth(self, i: int):
        return None

    def objects(self):
        return None

    def read_image(self, i: int, keep_gray: bool = False) -> np.ndarray:
        """Frame i (of the selection) as uint8 (H, W, 3) RGB (``keep_gray``: the interface's
        flag; a decoded video frame has 3 channels)."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for sequence {self.name} ({len(self)} frames)")
        src = int(self.indices[i % len(self)])
        if self._cap is None:
            self._cap = self._open()
            self._next = 0
        if not 0 <= src - self._next <= _MAX_GRAB:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, src)
            self._next = src
        while self._next < src:
            if not self._cap.grab():
                break
            self._next += 1
        ok, img = self._cap.read()
        if not ok or img is None:
            self.close()
            raise SequenceError(f"{self.video_path}: cannot decode frame {src} (the file has "
                                f"{self.source_count} by its header)")
        self._next = src + 1
        if (img.shape[1], img.shape[0]) != self.native_size:
            raise SequenceError(f"{self.video_path}: frame {src} is {img.shape[1]}x"
                                f"{img.shape[0]}, the first frame "
                                f"{self.native_size[0]}x{self.native_size[1]}")
        return to_rgb(img, self.video_path)


def open_videos(root: str | os.PathLike, names: list[str] | None = None, **kwargs) -> list:
    """Videos as sequences: ``root`` itself when it is a video file, else ``root/NAME`` (or the
    path ``NAME``) for each name, else every video in the folder ``root``."""
    root = Path(root).expanduser()
    if root.is_file():
        if names:
            raise SequenceError(f"{root} is a video file; sequence names {names} do not apply")
        return [VideoSequence(root, **kwargs)]
    if names:
        out = []
        for n in names:
            p = root / n if (root / n).is_file() else Path(n)
            if not p.is_file():
                raise SequenceError(f"{root / n}: video file not found")
            out.append(VideoSequence(p, **kwargs))
        return out
    if not root.is_dir():
        raise SequenceError(f"{root}: neither a video file nor a folder of videos")
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file())
    if not files:
        raise SequenceError(f"{root}: no video files ({', '.join(VIDEO_SUFFIXES)})")
    return [VideoSequence(p, **kwargs) for p in files]


def subsample(seq, frames=None, every: int | None = None):
    """An image-folder sequence cut to ``frames`` ('A:B', source numbering) and every N-th frame;
    the same sequence when neither is given."""
    from vo.data.image_folder import FrameExtras, ImageListSequence

    if frames is None and every is None:
        return seq
    a, b = parse_frame_range(frames) if isinstance(frames, str) or frames is None else frames
    idx = select_frames(len(seq), 1.0, (a, b), every=every, what=str(seq.path))
    files = [seq.image_files[i] for i in idx]
    out = ImageListSequence(seq.name, seq.path, files, seq.K_file, seq.times[idx], FrameExtras(
        camera=seq.camera, poses=None if seq.poses is None else seq.poses[idx],
        mask_dir=seq.mask_dir, box=seq.box))
    out.K_source = getattr(seq, "K_source", None)
    out.assumptions = list(getattr(seq, "assumptions", None) or [])
    return out
