"""The KITTI text formats: pose files, ``calib.txt``, ``times.txt`` and ``objects.txt``.

Readers name ``path:line`` in their errors (:mod:`rundir.errors`); writers are atomic
(:mod:`rundir.atomic`). Pose files hold 12 numbers a line, the row-major 3x4 ``[R|t]`` of
``T_w_k`` (or 13, a frame index first, as the kitti-odom-eval tool accepts).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rundir.atomic import write_text_atomic
from rundir.errors import FormatError, FormatFileNotFoundError, SequenceError

PathLike = str | os.PathLike

#: Default tolerance of :func:`check_rigid`. KITTI's ground truth deviates from
#: orthonormality by about 2e-7 (printed with 7 digits); 1e-4 accepts that and
#: float32 output of any method, yet rejects a rotation scaled by 1.0001.
RIGID_TOL = 1e-4


def read_text_file(path: PathLike, what: str = "text file",
                   error: type[FormatError] = SequenceError) -> str:
    """A text file's contents as UTF-8, with ``error`` naming the file (and the line of a
    byte that is not UTF-8) instead of a bare OSError / UnicodeDecodeError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8-sig")  # a BOM (Windows editors) is not part of the text
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise error(f"{path}:{line}: {what} is not UTF-8 text (byte "
                    f"0x{data[exc.start]:02x} at offset {exc.start})") from None


def finite_numbers(values: list[str], path: PathLike, lineno: int, what: str,
                   error: type[FormatError] = SequenceError) -> np.ndarray:
    try:
        numbers = np.array([float(v) for v in values], dtype=np.float64)
    except ValueError:
        raise error(f"{path}:{lineno}: non-numeric value in {what}") from None
    if not np.all(np.isfinite(numbers)):
        raise error(f"{path}:{lineno}: {what} must be finite numbers, got "
                    f"{' '.join(values)[:80]!r}")
    return numbers


# --------------------------------------------------------------------------- poses

def check_rigid(poses: np.ndarray, what: str = "poses", tol: float = RIGID_TOL,
                lines: np.ndarray | None = None, error: type[FormatError] = FormatError) -> None:
    """Raise ``error`` unless every pose of ``(N, 4, 4)`` is a finite rigid transform.

    ``tol``: allowed ``max |R^T R - I|`` and ``|det R - 1|``; ``lines``: file line of each
    pose for the message (default ``i + 1``); ``what``: usually the file.
    """
    arr = np.asarray(poses)
    lines = np.arange(1, arr.shape[0] + 1) if lines is None else np.asarray(lines)
    bad = ~np.isfinite(arr).all(axis=(1, 2))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise error(f"{what}: pose {i} (line {lines[i]}) contains NaN or inf")
    rot = arr[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    bad = (ortho > tol) | (np.abs(det - 1.0) > tol)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise error(
            f"{what}: pose {i} (line {lines[i]}) is not a rigid transform: "
            f"max|R^T R - I| = {ortho[i]:.3g}, det R = {det[i]:.6g} (tolerance {tol:g})"
        )
    if np.abs(arr[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0) > 1e-9:
        raise error(f"{what}: the last row of a pose must be [0 0 0 1]")


def _load_table(path: Path, error: type[FormatError]) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        raise FormatFileNotFoundError(f"{path}: pose file not found")
    rows, line_numbers = [], []
    width = None
    for lineno, line in enumerate(read_text_file(path, "pose file", error).splitlines(),
                                  start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        try:
            values = [float(v) for v in text.split()]
        except ValueError as exc:
            raise error(f"{path}:{lineno}: not a number ({exc})") from None
        if width is None:
            width = len(values)
            if width not in (12, 13):
                raise error(
                    f"{path}:{lineno}: expected 12 numbers (row-major 3x4 pose) or 13 "
                    f"(frame index + 12), got {width}"
                )
        elif len(values) != width:
            raise error(
                f"{path}:{lineno}: expected {width} numbers like the first line, got {len(values)}"
            )
        rows.append(values)
        line_numbers.append(lineno)
    if not rows:
        raise error(f"{path}: empty pose file")
    return np.asarray(rows, dtype=np.float64), np.asarray(line_numbers)


def read_kitti_pose_file(path: PathLike, rigid_tol: float | None = RIGID_TOL,
                         error: type[FormatError] = FormatError
                         ) -> tuple[np.ndarray | None, np.ndarray]:
    """Read a KITTI pose file -> ``(frame_indices, poses (N, 4, 4) float64)``.

    ``frame_indices`` is ``None`` for 12-column files (line i is frame i) and an ``int64
    (N,)`` array sorted ascending for 13-column files (frames may be missing; duplicates are
    refused). Blank lines and ``#`` comments are skipped. ``rigid_tol``: tolerance of
    :func:`check_rigid`, ``None`` to skip it (NaN is still refused).
    """
    path = Path(path)
    table, lines = _load_table(path, error)
    if not np.isfinite(table).all():
        line = lines[int(np.flatnonzero(~np.isfinite(table).all(axis=1))[0])]
        raise error(f"{path}:{line}: NaN or inf")
    frames = None
    if table.shape[1] == 13:
        raw = table[:, 0]
        if np.any(raw != np.round(raw)) or np.any(raw < 0):
            raise error(f"{path}: the first of 13 columns must be a non-negative integer "
                        f"frame index")
        frames = raw.astype(np.int64)
        order = np.argsort(frames, kind="stable")
        frames = frames[order]
        table = table[order]
        lines = lines[order]
        dup = np.flatnonzero(np.diff(frames) == 0)
        if dup.size:
            raise error(f"{path}: frame index {frames[dup[0]]} appears more than once")
        table = table[:, 1:]
    poses = np.zeros((table.shape[0], 4, 4))
    poses[:, :3, :] = table.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    if rigid_tol is not None:
        check_rigid(poses, what=str(path), tol=rigid_tol, lines=lines, error=error)
    return frames, poses


def pose_line(T: np.ndarray) -> str:
    """One KITTI pose line: the 12 numbers of ``T[:3, :4]``, row-major, ``%.9e``."""
    return " ".join(f"{v:.9e}" for v in np.asarray(T, dtype=np.float64)[:3, :4].reshape(-1))


def format_poses(poses: np.ndarray, frames: np.ndarray | None = None) -> str:
    """KITTI text of ``(N, 4, 4)`` poses, with a leading frame-index column if ``frames`` is given."""
    lines = []
    for i, pose in enumerate(np.asarray(poses)):
        numbers = pose_line(pose)
        lines.append(f"{int(frames[i])} {numbers}" if frames is not None else numbers)
    return "\n".join(lines) + "\n"


def write_poses(path: PathLike, poses: np.ndarray, frames: np.ndarray | None = None) -> Path:
    """Write ``(N, 4, 4)`` poses in KITTI format (atomically)."""
    return write_text_atomic(path, format_poses(poses, frames))


# --------------------------------------------------------------------------- calib, times

def parse_calib(path: PathLike) -> dict[str, np.ndarray]:
    """Parse a KITTI ``calib.txt``: ``LABEL: numbers`` lines -> {label: array}.

    Projection matrices (``P0``..``P3``) come back as 3x4 arrays, ``Tr`` as 3x4, anything
    else as a flat array.
    """
    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: calibration file not found (expected lines 'P0: ...')")
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(read_text_file(path, "calibration").splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        if ":" not in line:
            raise SequenceError(f"{path}:{lineno}: expected 'LABEL: numbers', got {line[:60]!r}")
        label, values = line.split(":", 1)
        numbers = finite_numbers(values.split(), path, lineno, repr(label))
        if label.startswith("P") or label == "Tr":
            if numbers.size != 12:
                raise SequenceError(
                    f"{path}:{lineno}: {label} must have 12 numbers (3x4), got {numbers.size}"
                )
            numbers = numbers.reshape(3, 4)
            if label.startswith("P") and not (numbers[0, 0] > 0 and numbers[1, 1] > 0):
                raise SequenceError(
                    f"{path}:{lineno}: {label} focal lengths must be > 0 pixels, got "
                    f"fx={numbers[0, 0]:g} fy={numbers[1, 1]:g}"
                )
        out[label.strip()] = numbers
    if not any(k.startswith("P") for k in out):
        raise SequenceError(f"{path}: no projection matrix (P0..P3) found")
    return out


def read_times_file(path: PathLike, n_frames: int) -> np.ndarray:
    """A sequence's ``times.txt`` (one timestamp in seconds a line) for ``n_frames`` frames.

    Timestamps match frames by index: a file with more lines than frames (the first N frames
    of a sequence copied with its full ``times.txt``) is fine, one with fewer is refused. Every
    value must be finite and the times non-decreasing; errors name the file and the line.
    """
    path = Path(path)
    times, lines = [], []
    for lineno, line in enumerate(read_text_file(path, "timestamps").splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 1:
            raise SequenceError(f"{path}:{lineno}: expected one timestamp a line, got "
                                f"{len(parts)} fields")
        times.append(float(finite_numbers(parts, path, lineno, "a timestamp")[0]))
        lines.append(lineno)
    if len(times) < n_frames:
        raise SequenceError(f"{path}: {len(times)} timestamps but {n_frames} frames (one a "
                            f"frame, matched by index)")
    times_arr = np.asarray(times[:n_frames], dtype=np.float64)
    back = np.nonzero(np.diff(times_arr) < 0)[0]
    if back.size:
        k = int(back[0]) + 1
        raise SequenceError(f"{path}:{lines[k]}: timestamps must not decrease "
                            f"({times_arr[k]!r} after {times_arr[k - 1]!r})")
    return times_arr


def format_times(times: np.ndarray) -> str:
    """``times.txt`` text: one timestamp (s) a line, ``%.6e``."""
    return "".join(f"{t:.6e}\n" for t in times)


# --------------------------------------------------------------------------- objects.txt

@dataclass
class ObjectPose:
    """One line of ``objects.txt``: ``T_w_o`` (4, 4) of object ``id`` at ``frame``."""

    frame: int
    id: int
    cls: str
    T_w_o: np.ndarray
    line: int = 0  # line of objects.txt, for messages


def read_objects_txt(path: PathLike) -> list[ObjectPose]:
    """Parse ``objects.txt``: ``frame id class`` then the 12 numbers of ``T_w_o`` a line
    (DESIGN.md); ``#`` lines and blank lines are skipped. Raises SequenceError naming
    ``path:line``."""
    path = Path(path)
    out = []
    for lineno, line in enumerate(read_text_file(path, "object poses").splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 15:
            raise SequenceError(f"{path}:{lineno}: expected 'frame id class' + 12 numbers, "
                                f"got {len(parts)} fields")
        try:
            T = np.eye(4)
            T[:3, :4] = np.array([float(v) for v in parts[3:]]).reshape(3, 4)
            out.append(ObjectPose(int(parts[0]), int(parts[1]), parts[2], T, lineno))
        except ValueError:
            raise SequenceError(f"{path}:{lineno}: non-numeric field") from None
    return out


def format_objects_txt(objects: list[ObjectPose]) -> str:
    """``objects.txt`` text of object poses, ``%.9e`` as the pose files."""
    return "".join(f"{o.frame} {o.id} {o.cls} {pose_line(o.T_w_o)}\n" for o in objects)
