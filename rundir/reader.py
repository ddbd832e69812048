"""Reading a run directory (docs/run-directory.md) into one typed :class:`Run`.

The one reader ``eval`` and ``viz`` use: the manifest with its format and version checked,
``poses.txt`` / ``motions.txt`` (either may be derived from the other), ``times.txt``,
``objects.jsonl``, ``object_tracks.json``, and what lives beside the run in its sequence
folder (images, instance masks, ``objects.txt``) and the ground-truth poses of its frames.
Errors are :class:`~rundir.errors.RunDirError` / ``RunDirNotFoundError`` naming the file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rundir.errors import FormatError, RunDirError, RunDirNotFoundError
from rundir.format import read_manifest
from rundir.kitti import RIGID_TOL, ObjectPose, read_kitti_pose_file, read_objects_txt

PathLike = str | os.PathLike

#: ``cls`` of an object record or track whose line names no class.
UNKNOWN_CLASS = "object"


@dataclass
class ObjectRecord:
    """One line of ``objects.jsonl``: an instance's rigid motion from frame k to k+1.

    ``t`` (3,) and ``r`` (3,, axis-angle) form ``M_k`` in camera-k coordinates (network
    units); ``centroid_cam`` (3,) is the mask centroid's 3D point in camera k (NaN when the
    line has none).
    """

    frame: int
    id: int
    cls: str
    t: np.ndarray
    r: np.ndarray
    centroid_cam: np.ndarray
    centroid_px: np.ndarray
    pixels: int


@dataclass
class ObjectTrack:
    """One entry of ``object_tracks.json``: world-frame positions (N, 3) of an instance."""

    id: int
    cls: str
    frames: np.ndarray
    positions: np.ndarray


@dataclass
class Run:
    """A run directory as read by :func:`read_run`.

    Poses are ``T_w_k`` (N, 4, 4), camera-to-world, frame 0 of the run = identity;
    ``motions`` (N-1, 4, 4) ``T_k_k+1``; ``frames`` (N,) absolute frame indices of the
    sequence. ``gt_poses`` (N, 4, 4) is the ground truth of those frames (not re-based), and
    ``gt_frames_all`` / ``gt_poses_all`` the whole ground-truth file (KITTI segment errors).
    """

    path: Path
    manifest: dict
    frames: np.ndarray
    poses: np.ndarray
    motions: np.ndarray
    times: np.ndarray | None = None
    intrinsics: np.ndarray | None = None  # (3, 3) at image_size
    image_size: tuple[int, int] | None = None  # W, H
    objects: list[ObjectRecord] = field(default_factory=list)
    tracks: list[ObjectTrack] = field(default_factory=list)
    image_dir: Path | None = None
    image_video: Path | None = None  # a video run's source file (frames by source_frame())
    mask_dir: Path | None = None
    class_map: dict[int, str] = field(default_factory=dict)
    gt_poses: np.ndarray | None = None
    gt_pose_file: Path | None = None
    gt_frames_all: np.ndarray | None = None
    gt_poses_all: np.ndarray | None = None
    gt_objects: list[ObjectPose] | None = None

    def depth_path(self, frame: int) -> Path:
        return self.path / "depth" / f"{frame:06d}.npy"

    def _file_name(self, frame: int) -> str | None:
        """run.json ``image_files``' name of run frame ``frame`` (None: ``NNNNNN.ext``)."""
        names = self.manifest.get("image_files")
        k = frame - int(self.manifest.get("first_frame", 0))
        if isinstance(names, list) and 0 <= k < len(names) and isinstance(names[k], str):
            name = Path(names[k]).name  # a bare file name, never a path out of image_dir
            return name or None
        return None

    def image_path(self, frame: int) -> Path | None:
        if self.image_dir is None:
            return None
        name = self._file_name(frame)
        if name is not None:
            p = self.image_dir / name
            return p if p.is_file() else None
        for ext in (".png", ".jpg"):
            p = self.image_dir / f"{frame:06d}{ext}"
            if p.is_file():
                return p
        return None

    def source_frame(self, frame: int) -> int:
        """The source (video or raw drive) frame number of run frame ``frame`` (run.json
        ``source_frames``)."""
        src = self.manifest.get("source_frames")
        k = frame - int(self.manifest.get("first_frame", 0))
        if isinstance(src, list) and 0 <= k < len(src):
            return int(src[k])
        return frame

    def mask_path(self, frame: int) -> Path | None:
        if self.mask_dir is None:
            return None
        name = self._file_name(frame)
        p = self.mask_dir / (f"{Path(name).stem}.png" if name is not None else f"{frame:06d}.png")
        return p if p.is_file() else None


#: containers a run's ``image_dir`` may name instead of a folder (vo-run on a video file)
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm")


# --------------------------------------------------------------------------- helpers

def chain(motions: np.ndarray) -> np.ndarray:
    """Chain ``(N-1, 4, 4)`` motions ``T_k_k+1`` into ``(N, 4, 4)`` poses, first = identity:
    ``T_w_k+1 = T_w_k @ T_k_k+1`` (DESIGN.md)."""
    out = np.empty((motions.shape[0] + 1, 4, 4))
    out[0] = np.eye(4)
    for k in range(motions.shape[0]):
        out[k + 1] = out[k] @ motions[k]
    return out


def motions_from_poses(poses: np.ndarray) -> np.ndarray:
    """``T_k_k+1 = inv(T_w_k) @ T_w_k+1`` for ``(N, 4, 4)`` poses; returns ``(N-1, 4, 4)``.
    A general inverse, as the KITTI tools use for KITTI's slightly non-orthonormal poses."""
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def select_frames(frames_all: np.ndarray, poses_all: np.ndarray, wanted: np.ndarray,
                  what: str, error: type[FormatError] = RunDirError) -> np.ndarray:
    """Rows of ``poses_all`` (indexed by ascending ``frames_all``) for the frame indices
    ``wanted``; raises ``error`` naming ``what`` and the first missing frame."""
    pos = np.searchsorted(frames_all, wanted)
    ok = (pos < frames_all.shape[0])
    ok[ok] = frames_all[pos[ok]] == wanted[ok]
    if not ok.all():
        missing = wanted[~ok]
        raise error(
            f"{what}: no ground truth for frame {int(missing[0])} "
            f"({missing.size} frames missing; it covers {int(frames_all[0])}..{int(frames_all[-1])})"
        )
    return poses_all[pos]


def _gt_where_allowed(gt: Path, run_dir: Path | None, roots: list, gt_dir) -> bool:
    """``run.json``'s ``gt_poses`` is read only from the run, a data root's ``poses/`` or
    ``sequences/`` or the ground-truth folder (it pointed at any file on the machine)."""
    def within(inner: Path, outer) -> bool:
        try:
            inner.resolve().relative_to(Path(outer).resolve())
            return True
        except (ValueError, OSError):
            return False

    places = [run_dir, gt_dir] + [Path(r) / sub for r in roots for sub in ("poses", "sequences")]
    if any(p is not None and within(gt, p) for p in places):
        return True
    real = gt.resolve()  # a KITTI-layout data root: ROOT/poses/SEQ.txt, ROOT/sequences/SEQ/...
    return real.parent.name == "poses" or real.parent.parent.name == "sequences"


def find_gt_poses(manifest: dict, data_root: PathLike | None = None,
                  gt_dir: PathLike | None = None, manifest_root: bool = True,
                  run_dir: PathLike | None = None) -> Path | None:
    """The ground-truth lookup: ``gt_poses`` of the manifest, then the KITTI layout
    (``poses/SEQ.txt``, ``sequences/SEQ/poses.txt``) under ``data_root``, the manifest's
    ``data_root`` (unless ``manifest_root`` is false: vo-viz shows no ground truth that
    ``run.json`` does not name) and ``gt_dir``. ``None`` if none exists. With ``run_dir``,
    a ``gt_poses`` outside the run, a KITTI layout and ``gt_dir`` is said on stderr, and a
    malformed one is refused without echoing its lines (it could be any file)."""
    cands: list[Path] = []
    seq = manifest.get("sequence")
    roots = [r for r in (data_root, manifest.get("data_root") if manifest_root else None,
                         gt_dir) if r]
    if manifest.get("gt_poses"):
        gt = Path(str(manifest["gt_poses"]))
        if gt.exists() and not gt.is_file():  # a device, FIFO or folder: refused, not replaced
            where = Path(run_dir) / "run.json" if run_dir is not None else "run.json"
            raise RunDirError(f"{where}: gt_poses {gt} is not a regular file (a device, FIFO "
                              "or folder); name the pose file, or no gt_poses")
        cands.append(gt)
    if seq is not None:
        for root in roots:
            cands += [Path(root) / "poses" / f"{seq}.txt",
                      Path(root) / "sequences" / str(seq) / "poses.txt"]
    for cand in cands:
        if cand.is_file():
            return cand
    return None


def read_run_times(path: PathLike) -> np.ndarray:
    """A run's ``times.txt``: one finite number (s) a line -> ``(N,)`` float64."""
    path = Path(path)
    if not path.is_file():
        raise RunDirNotFoundError(f"{path}: timestamp file not found")
    try:
        times = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as exc:
        raise RunDirError(f"{path}: expected one number per line ({exc})") from None
    if times.ndim != 1:
        raise RunDirError(f"{path}: expected one number per line, got {times.shape[1]} columns")
    if not np.isfinite(times).all():
        raise RunDirError(f"{path}: NaN or inf in timestamps")
    return times


def read_objects_jsonl(path: PathLike) -> list[ObjectRecord]:
    """Parse ``objects.jsonl`` (docs/run-directory.md) into :class:`ObjectRecord` s."""
    path = Path(path)
    out = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            rec = ObjectRecord(
                frame=int(d["frame"]),
                id=int(d["id"]),
                cls=str(d.get("class", UNKNOWN_CLASS)),
                t=np.asarray(d["t"], dtype=float).reshape(3),
                r=np.asarray(d["r"], dtype=float).reshape(3),
                centroid_cam=np.asarray(d.get("centroid_cam", [np.nan] * 3), float).reshape(3),
                centroid_px=np.asarray(d.get("centroid_px", [np.nan, np.nan]), float).reshape(2),
                pixels=int(d.get("pixels", 0)),
            )
        except (ValueError, KeyError, TypeError) as exc:
            raise RunDirError(
                f"{path}:{lineno}: expected a JSON object with frame, id, class, t[3], r[3], "
                f"centroid_cam[3] ({type(exc).__name__}: {exc})"
            ) from None
        out.append(rec)
    return out


def read_object_tracks(path: PathLike) -> list[ObjectTrack]:
    """Parse ``object_tracks.json`` into :class:`ObjectTrack` s."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        tracks = []
        for t in raw["tracks"]:
            pos = np.asarray(t["positions"], dtype=float).reshape(-1, 3)
            frames = np.asarray(t["frames"], dtype=int).reshape(-1)
            if len(frames) != len(pos):
                raise ValueError(f"track {t['id']}: {len(frames)} frames, {len(pos)} positions")
            tracks.append(ObjectTrack(int(t["id"]), str(t.get("class", UNKNOWN_CLASS)), frames, pos))
    except (ValueError, KeyError, TypeError) as exc:
        raise RunDirError(
            f"{path}: expected {{\"tracks\": [{{id, class, frames, positions}}]}} "
            f"({type(exc).__name__}: {exc})"
        ) from None
    return tracks


def _camera(manifest: dict, mpath: Path) -> tuple[np.ndarray | None, tuple[int, int] | None]:
    try:
        K = (np.asarray(manifest["intrinsics"], dtype=float).reshape(3, 3)
             if manifest.get("intrinsics") is not None else None)
        size = (tuple(int(v) for v in manifest["image_size"])
                if manifest.get("image_size") is not None else None)
        if size is not None and len(size) != 2:
            raise ValueError(f"image_size has {len(size)} numbers")
    except (TypeError, ValueError) as exc:
        raise RunDirError(f"{mpath}: needs image_size [W, H] and a 3x3 intrinsics "
                          f"({type(exc).__name__}: {exc})") from None
    return K, size


def _sequence_side(run: Run, data_root: PathLike | None) -> None:
    """Images, masks, classes.json and objects.txt of the run's sequence folder, if present."""
    manifest = run.manifest
    seq = str(manifest.get("sequence", ""))
    cam = manifest.get("camera", 2)
    image_dir = Path(manifest["image_dir"]) if manifest.get("image_dir") else None
    if image_dir is not None and image_dir.is_file() and image_dir.suffix.lower() in VIDEO_SUFFIXES:
        run.image_video = image_dir
        return
    if data_root is not None and (image_dir is None or not image_dir.is_dir()):
        image_dir = Path(data_root) / "sequences" / seq / f"image_{cam}"
    if image_dir is None or not image_dir.is_dir():
        return
    run.image_dir = image_dir
    seq_dir = image_dir.parent
    mask_dir = seq_dir / f"instances_{cam}"
    if mask_dir.is_dir():
        run.mask_dir = mask_dir
        cpath = mask_dir / "classes.json"
        if cpath.is_file():
            try:
                run.class_map = {int(k): str(v)
                                 for k, v in json.loads(cpath.read_text()).items()}
            except (ValueError, AttributeError) as exc:
                raise RunDirError(f"{cpath}: expected a JSON object mapping instance ids to "
                                  f"class names ({exc})") from None
    if (seq_dir / "objects.txt").is_file():
        run.gt_objects = read_objects_txt(seq_dir / "objects.txt")


# --------------------------------------------------------------------------- the reader

def read_run(run_dir: PathLike, gt_path: PathLike | None = None,
             data_root: PathLike | None = None, gt_dir: PathLike | None = None,
             rigid_tol: float | None = RIGID_TOL, gt_reader=None,
             manifest_root: bool = True) -> Run:
    """Read and check a run directory (docs/run-directory.md, format version 1).

    Args:
        run_dir: the directory.
        gt_path: ground-truth pose file overriding the lookup (:func:`find_gt_poses`).
        data_root: KITTI-layout root searched for the images (when ``image_dir`` of the
            manifest has moved) and for ``poses/SEQ.txt``.
        gt_dir: a further KITTI-layout root searched for ground truth.
        rigid_tol: rotation tolerance of the pose checks, ``None`` to skip them.
        gt_reader: ``path -> (frame indices or None, poses)`` for ground truth in other
            formats (eval passes its TUM/EuRoC-aware reader); default: KITTI pose files.

    Raises RunDirNotFoundError / RunDirError naming the offending file.
    """
    path = Path(run_dir)
    manifest = read_manifest(path)
    mpath = path / "run.json"
    first, count = _frame_range(manifest, mpath)
    K, size = _camera(manifest, mpath)
    poses, motions = _read_trajectory(path, rigid_tol)
    n = poses.shape[0]
    if count is not None and count != n:
        raise RunDirError(f"{mpath}: frame_count {count} but poses.txt has {n} lines")
    frames = np.arange(first, first + n, dtype=np.int64)
    run = Run(path=path, manifest=manifest, frames=frames, poses=poses, motions=motions,
              times=_read_times(path, n), intrinsics=K, image_size=size)
    if (path / "objects.jsonl").is_file():
        run.objects = read_objects_jsonl(path / "objects.jsonl")
    if (path / "object_tracks.json").is_file():
        run.tracks = read_object_tracks(path / "object_tracks.json")
    _sequence_side(run, data_root)
    _ground_truth(run, gt_path, data_root, gt_dir, rigid_tol, gt_reader, manifest_root)
    return run


def _frame_range(manifest: dict, mpath: Path) -> tuple[int, int | None]:
    """``first_frame`` (default 0) and ``frame_count`` (None when absent, else >= 1)."""
    try:
        first = int(manifest.get("first_frame", 0))
        count = manifest.get("frame_count")
        count = None if count is None else int(count)
    except (TypeError, ValueError) as exc:
        raise RunDirError(f"{mpath}: first_frame and frame_count must be integers "
                          f"({exc})") from None
    if count is not None and count < 1:
        raise RunDirError(f"{mpath}: frame_count must be >= 1, got {count}")
    return first, count


def _read_trajectory(path: Path, rigid_tol: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Poses T_w_k (n, 4, 4) and motions M_k (n - 1, 4, 4) of the run, each from its file or,
    when one of poses.txt / motions.txt is absent, derived from the other."""
    poses_path, motions_path = path / "poses.txt", path / "motions.txt"
    poses = motions = None
    if poses_path.is_file():
        idx, poses = read_kitti_pose_file(poses_path, rigid_tol, RunDirError)
        if idx is not None:
            raise RunDirError(f"{poses_path}: run directories hold 12-column pose files")
    if motions_path.is_file():
        idx, motions = read_kitti_pose_file(motions_path, rigid_tol, RunDirError)
        if idx is not None:
            raise RunDirError(f"{motions_path}: run directories hold 12-column motion files")
    if poses is None and motions is None:
        raise RunDirNotFoundError(f"{path}: neither poses.txt nor motions.txt present")
    if poses is None:
        poses = chain(motions)
    if motions is None:
        motions = motions_from_poses(poses)
    if motions.shape[0] != poses.shape[0] - 1:
        raise RunDirError(
            f"{motions_path}: {motions.shape[0]} motions for {poses.shape[0]} poses in "
            f"{poses_path}; expected {poses.shape[0] - 1}"
        )
    return poses, motions


def _read_times(path: Path, n: int) -> np.ndarray | None:
    """times.txt (n,) seconds, or None when the run has none."""
    if not (path / "times.txt").is_file():
        return None
    times = read_run_times(path / "times.txt")
    if times.shape[0] != n:
        raise RunDirError(f"{path / 'times.txt'}: {times.shape[0]} timestamps for {n} frames")
    return times


def _ground_truth(run: Run, gt_path: PathLike | None, data_root: PathLike | None,
                  gt_dir: PathLike | None, rigid_tol: float | None, gt_reader,
                  manifest_root: bool) -> None:
    """Find and read the run's ground truth (if any) into ``run.gt_*`` (read_run's args)."""
    path, manifest = run.path, run.manifest
    gt_file = Path(gt_path) if gt_path else find_gt_poses(manifest, data_root, gt_dir,
                                                          manifest_root, run_dir=path)
    foreign = (gt_path is None and gt_file is not None and manifest.get("gt_poses")
               and Path(str(manifest["gt_poses"])) == gt_file
               and not _gt_where_allowed(gt_file, path, [r for r in (
                   data_root, manifest.get("data_root") if manifest_root else None, gt_dir)
                   if r], gt_dir))
    if foreign:  # run.json may name any file on the machine: say whose file is read
        import sys

        print(f"note: {path / 'run.json'} names {gt_file} as its ground truth (gt_poses), "
              f"outside the run and any data root; reading it as KITTI poses", file=sys.stderr)
    if gt_file is None:
        return
    try:
        idx, gt_all = (gt_reader(gt_file) if gt_reader is not None
                       else read_kitti_pose_file(gt_file, rigid_tol, RunDirError))
    except FormatError:
        if not foreign:
            raise
        raise RunDirError(f"{path / 'run.json'}: gt_poses {gt_file} is not a KITTI pose "
                          f"file (its lines are not shown: the file is not the run's); pass "
                          f"--gt FILE") from None
    run.gt_frames_all = np.arange(gt_all.shape[0], dtype=np.int64) if idx is None else idx
    run.gt_poses_all = gt_all
    run.gt_poses = select_frames(run.gt_frames_all, gt_all, run.frames, str(gt_file))
    run.gt_pose_file = gt_file


def load_depth(run: Run, frame: int) -> np.ndarray:
    """Predicted depth of ``frame`` (H, W) float32, network units; checked against image_size."""
    p = run.depth_path(frame)
    if not p.is_file():
        raise RunDirNotFoundError(f"{p}: missing (predicted depth of frame {frame})")
    try:
        d = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise RunDirError(f"{p}: not a readable .npy array ({exc})") from None
    d = np.squeeze(d)
    if run.image_size is not None:
        W, H = run.image_size
        if d.shape != (H, W):
            raise RunDirError(f"{p}: depth shape {d.shape}, expected (H, W) = ({H}, {W})")
    return d.astype(np.float32)
