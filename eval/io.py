"""File formats: KITTI pose files, timestamps, run directories, TUM snippets.

Writers are atomic (temporary file in the same folder, then ``os.replace``).
Readers raise :class:`~eval.errors.EvalInputError` naming the file and what
was expected.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from eval.errors import EvalFileNotFoundError, EvalInputError
from eval.geometry import RIGID_TOL, chain, check_rigid, motions_from_poses

PathLike = str | os.PathLike


# ---------------------------------------------------------------------------
# atomic writing
# ---------------------------------------------------------------------------

def write_text_atomic(path: PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; create the parent folder if needed."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_bytes_atomic(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; create the parent folder if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


# ---------------------------------------------------------------------------
# pose files
# ---------------------------------------------------------------------------

def _load_table(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        raise EvalFileNotFoundError(f"{path}: pose file not found")
    rows, line_numbers = [], []
    width = None
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            try:
                values = [float(v) for v in text.split()]
            except ValueError as exc:
                raise EvalInputError(f"{path}:{lineno}: not a number ({exc})") from None
            if width is None:
                width = len(values)
                if width not in (12, 13):
                    raise EvalInputError(
                        f"{path}:{lineno}: expected 12 numbers (row-major 3x4 pose) or 13 "
                        f"(frame index + 12), got {width}"
                    )
            elif len(values) != width:
                raise EvalInputError(
                    f"{path}:{lineno}: expected {width} numbers like the first line, got {len(values)}"
                )
            rows.append(values)
            line_numbers.append(lineno)
    if not rows:
        raise EvalInputError(f"{path}: empty pose file")
    return np.asarray(rows, dtype=np.float64), np.asarray(line_numbers)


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
    table, lines = _load_table(path)
    if not np.isfinite(table).all():
        line = lines[int(np.flatnonzero(~np.isfinite(table).all(axis=1))[0])]
        raise EvalInputError(f"{path}:{line}: NaN or inf")
    frames = None
    if table.shape[1] == 13:
        raw = table[:, 0]
        if np.any(raw != np.round(raw)) or np.any(raw < 0):
            raise EvalInputError(f"{path}: the first of 13 columns must be a non-negative integer frame index")
        frames = raw.astype(np.int64)
        order = np.argsort(frames, kind="stable")
        frames = frames[order]
        table = table[order]
        lines = lines[order]
        dup = np.flatnonzero(np.diff(frames) == 0)
        if dup.size:
            raise EvalInputError(f"{path}: frame index {frames[dup[0]]} appears more than once")
        table = table[:, 1:]
    poses = np.zeros((table.shape[0], 4, 4))
    poses[:, :3, :] = table.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    if rigid_tol is not None:
        check_rigid(poses, what=str(path), tol=rigid_tol, lines=lines)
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


def format_poses(poses: np.ndarray, frames: np.ndarray | None = None) -> str:
    """KITTI text of ``(N, 4, 4)`` poses, with a leading frame-index column if ``frames`` is given."""
    lines = []
    for i, pose in enumerate(np.asarray(poses)):
        numbers = " ".join(f"{v:.9e}" for v in pose[:3, :].reshape(-1))
        lines.append(f"{int(frames[i])} {numbers}" if frames is not None else numbers)
    return "\n".join(lines) + "\n"


def write_poses(path: PathLike, poses: np.ndarray, frames: np.ndarray | None = None) -> Path:
    """Write ``(N, 4, 4)`` poses in KITTI format (atomically)."""
    return write_text_atomic(path, format_poses(poses, frames))


def read_times(path: PathLike, expected: int | None = None) -> np.ndarray:
    """Read a ``times.txt`` (one timestamp in seconds per line) as ``(N,)`` float64."""
    path = Path(path)
    if not path.is_file():
        raise EvalFileNotFoundError(f"{path}: timestamp file not found")
    try:
        times = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as exc:
        raise EvalInputError(f"{path}: expected one number per line ({exc})") from None
    if times.ndim != 1:
        raise EvalInputError(f"{path}: expected one number per line, got {times.shape[1]} columns")
    if not np.isfinite(times).all():
        raise EvalInputError(f"{path}: NaN or inf in timestamps")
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


def read_manifest(run_dir: PathLike) -> dict:
    """Parse ``run.json`` of a run directory."""
    path = Path(run_dir) / "run.json"
    if not path.is_file():
        raise EvalFileNotFoundError(f"{path}: not found; {run_dir} is not a run directory")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise EvalInputError(f"{path}: invalid JSON ({exc})") from None
    if not isinstance(manifest, dict):
        raise EvalInputError(f"{path}: expected a JSON object")
    return manifest


def find_gt_poses(manifest: dict, data_root: PathLike | None = None,
                  gt_dir: PathLike | None = None) -> Path | None:
    """Locate the ground-truth pose file of a run: ``gt_poses`` in the manifest, then the
    KITTI layout under ``data_root`` (``poses/SEQ.txt``, ``sequences/SEQ/poses.txt``), then
    ``gt_dir/poses/SEQ.txt``. Returns ``None`` if none exists."""
    cands: list[Path] = []
    if manifest.get("gt_poses"):
        cands.append(Path(manifest["gt_poses"]))
    seq = manifest.get("sequence")
    roots = [r for r in (data_root, manifest.get("data_root"), gt_dir) if r]
    if seq is not None:
        for root in roots:
            cands += [Path(root) / "poses" / f"{seq}.txt", Path(root) / "sequences" / str(seq) / "poses.txt"]
    for cand in cands:
        if cand.is_file():
            return cand
    return None


def read_run(run_dir: PathLike, gt_path: PathLike | None = None,
             data_root: PathLike | None = None, rigid_tol: float | None = RIGID_TOL) -> dict:
    """Read a run directory (docs/run-directory.md, format version 1).

    Args:
        run_dir: the directory.
        gt_path: ground-truth pose file overriding the manifest's ``gt_poses``.
        data_root: KITTI-layout root searched for ``poses/SEQ.txt`` if needed.
        rigid_tol: rotation tolerance, ``None`` to skip the check.

    Returns:
        dict with ``manifest`` (run.json), ``poses`` ``(N, 4, 4)`` ``T_w_k``,
        ``motions`` ``(N-1, 4, 4)`` ``T_k_k+1``, ``frames`` ``(N,)`` absolute frame
        indices, ``gt_poses`` ``(N, 4, 4)`` ground truth of those frames or
        ``None``; also ``gt_path``, ``gt_frames_all``/``gt_poses_all`` (the whole
        ground-truth file, for the KITTI segment errors), ``times`` or ``None``,
        and ``run_dir``.
    """
    run_dir = Path(run_dir)
    manifest = read_manifest(run_dir)
    first = int(manifest.get("first_frame", 0))
    count = manifest.get("frame_count")
    poses_path, motions_path = run_dir / "poses.txt", run_dir / "motions.txt"
    poses = motions = None
    if poses_path.is_file():
        idx, poses = read_poses(poses_path, rigid_tol=rigid_tol)
        if idx is not None:
            raise EvalInputError(f"{poses_path}: run directories hold 12-column pose files")
    if motions_path.is_file():
        idx, motions = read_poses(motions_path, rigid_tol=rigid_tol)
        if idx is not None:
            raise EvalInputError(f"{motions_path}: run directories hold 12-column motion files")
    if poses is None and motions is None:
        raise EvalFileNotFoundError(f"{run_dir}: neither poses.txt nor motions.txt present")
    if poses is None:
        poses = chain(motions)
    if motions is None:
        motions = motions_from_poses(poses)
    if motions.shape[0] != poses.shape[0] - 1:
        raise EvalInputError(
            f"{motions_path}: {motions.shape[0]} motions for {poses.shape[0]} poses in "
            f"{poses_path}; expected {poses.shape[0] - 1}"
        )
    n = poses.shape[0]
    if count is not None and int(count) != n:
        raise EvalInputError(
            f"{run_dir / 'run.json'}: frame_count {count} but {poses_path.name} has {n} lines"
        )
    frames = np.arange(first, first + n, dtype=np.int64)
    times = None
    if (run_dir / "times.txt").is_file():
        times = read_times(run_dir / "times.txt")
        if times.shape[0] != n:
            raise EvalInputError(f"{run_dir / 'times.txt'}: {times.shape[0]} timestamps for {n} frames")
    gt_file = Path(gt_path) if gt_path else find_gt_poses(manifest, data_root)
    gt_poses = gt_frames_all = gt_poses_all = None
    if gt_file is not None:
        gt_frames_all, gt_poses_all = read_poses_indexed(gt_file, rigid_tol=rigid_tol)
        gt_poses = select_frames(gt_frames_all, gt_poses_all, frames, str(gt_file))
    return {
        "manifest": manifest, "poses": poses, "motions": motions, "frames": frames,
        "gt_poses": gt_poses, "gt_path": str(gt_file) if gt_file else None,
        "gt_frames_all": gt_frames_all, "gt_poses_all": gt_poses_all,
        "times": times, "run_dir": str(run_dir),
    }


def select_frames(frames_all: np.ndarray, poses_all: np.ndarray, wanted: np.ndarray,
                  what: str) -> np.ndarray:
    """Rows of ``poses_all`` (indexed by ``frames_all``) for the frame indices ``wanted``.

    Raises :class:`EvalInputError` naming ``what`` and the first missing frame.
    """
    pos = np.searchsorted(frames_all, wanted)
    ok = (pos < frames_all.shape[0])
    ok[ok] = frames_all[pos[ok]] == wanted[ok]
    if not ok.all():
        missing = wanted[~ok]
        raise EvalInputError(
            f"{what}: no ground truth for frame {int(missing[0])} "
            f"({missing.size} frames missing; it covers {int(frames_all[0])}..{int(frames_all[-1])})"
        )
    return poses_all[pos]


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
    files = sorted(f for f in path.iterdir() if f.suffix == ".txt" and f.stem.isdigit())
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
