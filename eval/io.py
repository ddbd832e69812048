"""File formats eval reads beyond :mod:`rundir`: TUM / EuRoC trajectories (through evo),
time association, SfMLearner snippets; KITTI pose files, run directories and the atomic
write are :mod:`rundir`'s, re-exported here.

Readers raise :class:`~eval.errors.EvalInputError` naming the file and what was expected.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from eval.errors import EvalFileNotFoundError, EvalInputError
from rundir import (  # noqa: F401  (re-exported: eval.io's names before rundir)
    RIGID_TOL,
    Run,
    check_rigid,
    find_gt_poses,
    format_poses,
    read_kitti_pose_file,
    read_manifest,
    select_frames,
    write_bytes_atomic,
    write_poses,
    write_text_atomic,
)
from rundir import read_run as _read_run
from rundir.format import natural_key

PathLike = str | os.PathLike


def write_output(path: PathLike, data: bytes, by: str) -> Path:
    """Write an output file atomically (``by``: the flag that named it) and record it in its
    folder's ledger (:func:`rundir.outputs.write_owned`): a later run may replace it, and
    ``vo-run --overwrite`` may remove it with a run, while its bytes are unchanged."""
    from rundir.outputs import write_owned

    return write_owned(path, data, by)


# ---------------------------------------------------------------------------
# pose files
# ---------------------------------------------------------------------------

def pose_file_format(path: PathLike) -> str:
    """``kitti``, ``tum`` (8 columns ``t tx ty tz qx qy qz qw``) or ``euroc`` (CSV, timestamp in
    ns then position and quaternion w x y z) from the first data line of a pose file."""
    path = Path(path)
    if not path.is_file():
        raise EvalFileNotFoundError(f"{path}: pose file not found")
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            if "," in text:
                return "euroc"
            return "tum" if len(text.split()) == 8 else "kitti"
    return "kitti"


def check_stamped_lines(path: PathLike, fmt: str) -> None:
    """Refuse, naming ``path:line``, what evo's readers drop or score without a word: a
    timestamp or value that is not a finite number, a timestamp not after the previous one
    (unsorted or duplicate), a quaternion of (near) zero norm. ``fmt``: ``tum`` (``t tx ty tz
    qx qy qz qw``) or ``euroc`` (``t_ns,px,py,pz,qw,qx,qy,qz[,...]``)."""
    path = Path(path)
    previous = None
    try:
        with open(path, encoding="utf-8-sig") as fh:
            for n, line in enumerate(fh, 1):
                text = line.strip()
                if not text or text.startswith("#"):
                    continue
                fields = text.split(",") if fmt == "euroc" else text.split()
                if len(fields) < 8 or (fmt == "tum" and len(fields) != 8):
                    raise EvalInputError(f"{path}:{n}: expected {'8' if fmt == 'tum' else '8 or more'} "
                                         f"numbers, got {len(fields)}")
                try:
                    values = np.array([float(v) for v in fields[:8]])
                except ValueError:
                    raise EvalInputError(f"{path}:{n}: not a number in {text[:60]!r}") from None
                if not np.isfinite(values).all():
                    raise EvalInputError(f"{path}:{n}: NaN or inf")
                if previous is not None and values[0] <= previous:
                    what = "the same timestamp as" if values[0] == previous else "a timestamp before"
                    raise EvalInputError(f"{path}:{n}: {what} the line above ({values[0]!r} after "
                                         f"{previous!r}); timestamps must increase")
                previous = values[0]
                if np.linalg.norm(values[4:8]) < 1e-6:
                    raise EvalInputError(f"{path}:{n}: the quaternion has zero norm (not a rotation)")
    except UnicodeDecodeError:
        raise EvalInputError(f"{path}: not UTF-8 text") from None


def read_evo_trajectory(path: PathLike, fmt: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A TUM or EuRoC trajectory through evo's ``file_interface``: ``(stamps (N,) s, poses
    (N, 4, 4) T_w_k)``."""
    from evo.tools import file_interface

    path = Path(path)
    fmt = fmt or pose_file_format(path)
    readers = {"tum": file_interface.read_tum_trajectory_file,
               "euroc": file_interface.read_euroc_csv_trajectory}
    if fmt not in readers:
        raise EvalInputError(f"{path}: not a TUM or EuRoC trajectory")
    check_stamped_lines(path, fmt)
    try:
        traj = readers[fmt](str(path))
    except (file_interface.FileInterfaceException, ValueError) as exc:
        raise EvalInputError(f"{path}: not a valid {fmt.upper()} trajectory ({exc})") from None
    if traj.num_poses == 0:
        raise EvalInputError(f"{path}: empty pose file")
    poses = np.asarray(traj.poses_se3, dtype=np.float64)
    if not np.isfinite(poses).all():
        raise EvalInputError(f"{path}: NaN or inf")
    return np.asarray(traj.timestamps, dtype=np.float64), poses


def read_pose_stamps(path: PathLike) -> np.ndarray | None:
    """Timestamps (s) of a TUM/EuRoC trajectory file; ``None`` for KITTI pose files."""
    if pose_file_format(path) == "kitti":
        return None
    return read_evo_trajectory(path)[0]


def read_poses(path: PathLike, rigid_tol: float | None = RIGID_TOL
               ) -> tuple[np.ndarray | None, np.ndarray]:
    """Read a pose file: KITTI, or TUM / EuRoC through evo (:func:`read_evo_trajectory`).

    Each KITTI line holds 12 numbers (row-major 3x4 ``[R|t]`` of ``T_w_k``) or 13
    (an integer frame index first, as the kitti-odom-eval tool accepts; frames
    may then be missing). TUM and EuRoC files give one pose per line (frame indices
    ``None``; their timestamps: :func:`read_pose_stamps`).

    Args:
        path: the file.
        rigid_tol: tolerance of the rotation check (:func:`eval.geometry.check_rigid`);
            ``None`` skips it (NaN is still rejected).

    Returns:
        ``(frame_indices, poses)``: ``frame_indices`` is an ``int64 (N,)`` array
        sorted ascending for 13-column files and ``None`` for 12-column files
        (line i is frame i); ``poses`` is ``(N, 4, 4)`` float64 in the same order.
    """
    path = Path(path)
    fmt = pose_file_format(path)
    if fmt != "kitti":
        _, poses = read_evo_trajectory(path, fmt)
        if rigid_tol is not None:
            check_rigid(poses, what=str(path), tol=rigid_tol)
        return None, poses
    frames, poses = read_kitti_pose_file(path, rigid_tol)
    return frames, poses


def associate_stamps(stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float = 0.01
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ia, ib)`` pairing each stamp of ``a`` with the nearest of ``b`` within
    ``max_diff`` seconds (evo's ``associate_trajectories`` default), each ``b`` used once,
    ascending in both."""
    a, b = np.asarray(stamps_a, float), np.asarray(stamps_b, float)
    order = np.argsort(b, kind="stable")
    bs = b[order]
    pos = np.clip(np.searchsorted(bs, a), 1, max(1, len(bs) - 1))
    left, right = bs[pos - 1], bs[np.minimum(pos, len(bs) - 1)]
    nearest = np.where(np.abs(a - left) <= np.abs(a - right), pos - 1, np.minimum(pos, len(bs) - 1))
    ok = np.abs(bs[nearest] - a) <= max_diff
    ia, ib = np.flatnonzero(ok), order[nearest[ok]]
    _, first = np.unique(ib, return_index=True)
    first.sort()
    ia, ib = ia[first], ib[first]
    keep = np.concatenate([[True], np.diff(ib) > 0]) if len(ib) else np.zeros(0, bool)
    return ia[keep], ib[keep]


def read_poses_indexed(path: PathLike, rigid_tol: float | None = RIGID_TOL
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`read_poses` but always returns frame indices (``arange`` for 12 columns)."""
    frames, poses = read_poses(path, rigid_tol=rigid_tol)
    if frames is None:
        frames = np.arange(poses.shape[0], dtype=np.int64)
    return frames, poses


def read_times(path: PathLike, expected: int | None = None) -> np.ndarray:
    """Read a ``times.txt`` (one timestamp in seconds per line) as ``(N,)`` float64
    (:func:`rundir.reader.read_run_times`), with at least ``expected`` lines if given."""
    from rundir.reader import read_run_times

    times = read_run_times(path)
    if expected is not None and times.shape[0] < expected:
        raise EvalInputError(f"{path}: {times.shape[0]} timestamps, need at least {expected}")
    return times


def sibling_times(poses_path: PathLike) -> Path | None:
    """Where the KITTI layout keeps the timestamps of ``poses/NN.txt``: ``sequences/NN/times.txt``."""
    p = Path(poses_path)
    candidates = [p.parent.parent / "sequences" / p.stem / "times.txt", p.parent / "times.txt"]
    for cand in candidates:
        if cand.is_file():
            return cand
    return None


# ---------------------------------------------------------------------------
# run directories
# ---------------------------------------------------------------------------

def is_run_dir(path: PathLike) -> bool:
    """True for a directory holding ``run.json`` (docs/run-directory.md)."""
    p = Path(path)
    return p.is_dir() and (p / "run.json").is_file()


def read_run(run_dir: PathLike, gt_path: PathLike | None = None,
             data_root: PathLike | None = None, rigid_tol: float | None = RIGID_TOL) -> Run:
    """:func:`rundir.read_run` with ground truth in any pose format eval reads (KITTI, TUM,
    EuRoC): a typed :class:`rundir.Run` (``poses``, ``motions``, ``frames``, ``gt_poses``,
    ``gt_frames_all`` / ``gt_poses_all``, ``times``, ``manifest``, ...)."""
    return _read_run(run_dir, gt_path=gt_path, data_root=data_root, rigid_tol=rigid_tol,
                     gt_reader=lambda p: read_poses_indexed(p, rigid_tol=rigid_tol))


# ---------------------------------------------------------------------------
# TUM-style snippets (SfMLearner format)
# ---------------------------------------------------------------------------

def format_snippet(times: np.ndarray, positions: np.ndarray, quats_xyzw: np.ndarray) -> str:
    """Text of one snippet file: ``timestamp tx ty tz qx qy qz qw`` per line, ``%f``."""
    lines = []
    for t, p, q in zip(times, positions, quats_xyzw):
        lines.append(f"{t:f} {p[0]:f} {p[1]:f} {p[2]:f} {q[0]:f} {q[1]:f} {q[2]:f} {q[3]:f}")
    return "\n".join(lines) + "\n"


def read_snippet_dir(path: PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a folder of ``%06d.txt`` snippet files.

    Returns ``(first_frames (M,), positions (M, L, 3), quaternions (M, L, 4) xyzw)``,
    sorted by first frame. All snippets must have the same length L.
    """
    path = Path(path)
    if not path.is_dir():
        raise EvalFileNotFoundError(f"{path}: snippet folder not found")
    files = sorted((f for f in path.iterdir() if f.suffix == ".txt" and f.stem.isdigit()),
                   key=natural_key)
    if not files:
        raise EvalInputError(f"{path}: no NNNNNN.txt snippet files")
    starts, pos, quat = [], [], []
    length = None
    for f in files:
        try:
            arr = np.loadtxt(f, dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise EvalInputError(f"{f}: expected 'timestamp tx ty tz qx qy qz qw' lines ({exc})") from None
        if arr.shape[1] != 8:
            raise EvalInputError(f"{f}: expected 8 columns (timestamp tx ty tz qx qy qz qw), got {arr.shape[1]}")
        if length is None:
            length = arr.shape[0]
        elif arr.shape[0] != length:
            raise EvalInputError(f"{f}: {arr.shape[0]} lines, but {files[0].name} has {length}")
        if not np.isfinite(arr).all():
            raise EvalInputError(f"{f}: NaN or inf")
        starts.append(int(f.stem))
        pos.append(arr[:, 1:4])
        quat.append(arr[:, 4:8])
    return np.asarray(starts, dtype=np.int64), np.stack(pos), np.stack(quat)
