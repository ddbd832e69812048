"""Read a ``vo-run`` run directory (format version 1, docs/run-directory.md).

The run directory is the only contract between ``vo`` and ``viz``: nothing here
imports ``vo`` or torch. Input images, instance masks, ground-truth poses and
ground-truth object poses live outside the run directory (in the sequence
folder named by ``run.json``) and are optional: a run replays without them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

RUN_FORMAT = "vo-run"
RUN_VERSION = 1


class RunDirError(ValueError):
    """A run directory (or a file it refers to) is malformed; the message names the file."""


class RunDirNotFoundError(FileNotFoundError):
    """A run directory, or a file that must be in it, does not exist."""


@dataclass
class ObjectRecord:
    """One line of ``objects.jsonl``: an instance's rigid motion from frame k to k+1.

    ``t`` (3,) and ``r`` (3,, axis-angle) form ``M_k`` in camera-k coordinates
    (network units); ``centroid_cam`` (3,) is the mask centroid's 3D point in
    camera k.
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
class GtObjectPose:
    """One line of ``objects.txt``: ``T_w_o`` (4, 4) of object ``id`` at ``frame``."""

    frame: int
    id: int
    cls: str
    T_w_o: np.ndarray


@dataclass
class Run:
    """Everything ``viz`` reads from a run directory and its sequence folder.

    Poses are ``T_w_k`` (N, 4, 4), camera-to-world, frame 0 of the run = identity.
    ``frames`` (N,) are absolute frame indices of the sequence.
    """

    path: Path
    manifest: dict
    frames: np.ndarray
    poses: np.ndarray
    times: np.ndarray | None
    intrinsics: np.ndarray
    image_size: tuple[int, int]  # W, H
    objects: list[ObjectRecord] = field(default_factory=list)
    tracks: list[ObjectTrack] = field(default_factory=list)
    image_dir: Path | None = None
    mask_dir: Path | None = None
    class_map: dict[int, str] = field(default_factory=dict)
    gt_poses: np.ndarray | None = None  # (N, 4, 4) sliced to the run, not yet re-based
    gt_pose_file: Path | None = None
    gt_objects: list[GtObjectPose] | None = None

    def depth_path(self, frame: int) -> Path:
        return self.path / "depth" / f"{frame:06d}.npy"

    def image_path(self, frame: int) -> Path | None:
        if self.image_dir is None:
            return None
        for ext in (".png", ".jpg"):
            p = self.image_dir / f"{frame:06d}{ext}"
            if p.is_file():
                return p
        return None

    def mask_path(self, frame: int) -> Path | None:
        if self.mask_dir is None:
            return None
        p = self.mask_dir / f"{frame:06d}.png"
        return p if p.is_file() else None


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise RunDirNotFoundError(f"{path}: missing ({what})")
    return path


def read_pose_lines(path: Path, expect: int | None = None) -> np.ndarray:
    """Read a KITTI pose file: 12 numbers a line (row-major 3x4) -> (N, 4, 4).

    A 13-column file (frame index first) is accepted and the index dropped.
    """
    rows = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (12, 13):
            raise RunDirError(f"{path}:{lineno}: expected 12 numbers (3x4 pose), got {len(parts)}")
        try:
            vals = [float(v) for v in parts[-12:]]
        except ValueError:
            raise RunDirError(f"{path}:{lineno}: non-numeric value in pose line") from None
        if not all(math.isfinite(v) for v in vals):
            raise RunDirError(f"{path}:{lineno}: non-finite value in pose line")
        rows.append(vals)
    if not rows:
        raise RunDirError(f"{path}: no poses (expected 12 numbers a line)")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = np.asarray(rows).reshape(-1, 3, 4)
    if expect is not None and len(poses) != expect:
        raise RunDirError(f"{path}: {len(poses)} poses but run.json frame_count is {expect}")
    return poses


def _read_gt_poses(path: Path) -> tuple[np.ndarray | None, np.ndarray]:
    """GT poses via ``eval.io.read_poses`` (eval ships beside viz and is torch-free)."""
    from eval.io import read_poses

    idx, poses = read_poses(path)
    return (None if idx is None else np.asarray(idx, dtype=int)), np.asarray(poses, dtype=float)


def read_objects_txt(path: Path) -> list[GtObjectPose]:
    """Parse ``objects.txt``: ``frame id class`` + 12 numbers of ``T_w_o`` per line."""
    out = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 15:
            raise RunDirError(
                f"{path}:{lineno}: expected 'frame id class' + 12 numbers, got {len(parts)} fields"
            )
        try:
            T = np.eye(4)
            T[:3, :4] = np.array([float(v) for v in parts[3:]]).reshape(3, 4)
            out.append(GtObjectPose(int(parts[0]), int(parts[1]), parts[2], T))
        except ValueError:
            raise RunDirError(f"{path}:{lineno}: non-numeric field") from None
    return out


def _read_objects_jsonl(path: Path) -> list[ObjectRecord]:
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            rec = ObjectRecord(
                frame=int(d["frame"]),
                id=int(d["id"]),
                cls=str(d.get("class", "object")),
                t=np.asarray(d["t"], dtype=float).reshape(3),
                r=np.asarray(d["r"], dtype=float).reshape(3),
                centroid_cam=np.asarray(d["centroid_cam"], dtype=float).reshape(3),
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


def _read_tracks(path: Path) -> list[ObjectTrack]:
    try:
        raw = json.loads(path.read_text())
        tracks = []
        for t in raw["tracks"]:
            pos = np.asarray(t["positions"], dtype=float).reshape(-1, 3)
            frames = np.asarray(t["frames"], dtype=int).reshape(-1)
            if len(frames) != len(pos):
                raise ValueError(f"track {t['id']}: {len(frames)} frames, {len(pos)} positions")
            tracks.append(ObjectTrack(int(t["id"]), str(t.get("class", "object")), frames, pos))
    except (ValueError, KeyError, TypeError) as exc:
        raise RunDirError(
            f"{path}: expected {{\"tracks\": [{{id, class, frames, positions}}]}} "
            f"({type(exc).__name__}: {exc})"
        ) from None
    return tracks


def read_run(run_dir: str | Path, data_root: str | Path | None = None) -> Run:
    """Read and check a run directory; locate its images, masks and ground truth.

    Images come from ``run.json`` ``image_dir``; if that folder does not exist
    and ``data_root`` is given, from ``data_root/sequences/<sequence>/image_<camera>``.
    Masks from the sibling ``instances_<camera>/`` (with ``classes.json``), GT
    object poses from the sibling ``objects.txt``, GT camera poses from
    ``run.json`` ``gt_poses`` (or ``data_root/poses/<seq>.txt`` /
    ``sequences/<seq>/poses.txt`` when moved), sliced to the run's frames.

    Raises RunDirNotFoundError / RunDirError naming the offending file.
    """
    path = Path(run_dir)
    if not path.is_dir():
        raise RunDirNotFoundError(f"{path}: run directory not found")
    mpath = _require_file(path / "run.json", "the run manifest written by vo-run")
    try:
        manifest = json.loads(mpath.read_text())
    except ValueError as exc:
        raise RunDirError(f"{mpath}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != RUN_FORMAT:
        raise RunDirError(f"{mpath}: expected \"format\": \"{RUN_FORMAT}\"")
    if manifest.get("version") != RUN_VERSION:
        raise RunDirError(
            f"{mpath}: run-directory version {manifest.get('version')!r}, this viz reads "
            f"version {RUN_VERSION}"
        )
    try:
        first = int(manifest["first_frame"])
        count = int(manifest["frame_count"])
        W, H = (int(v) for v in manifest["image_size"])
        K = np.asarray(manifest["intrinsics"], dtype=float).reshape(3, 3)
    except (KeyError, TypeError, ValueError) as exc:
        raise RunDirError(
            f"{mpath}: needs first_frame, frame_count, image_size [W, H] and a 3x3 intrinsics "
            f"({type(exc).__name__}: {exc})"
        ) from None
    if count < 1:
        raise RunDirError(f"{mpath}: frame_count must be >= 1, got {count}")
    frames = np.arange(first, first + count)

    poses = read_pose_lines(_require_file(path / "poses.txt", "T_w_k per frame"), expect=count)
    times = None
    tpath = path / "times.txt"
    if tpath.is_file():
        try:
            times = np.array([float(v) for v in tpath.read_text().split()])
        except ValueError:
            raise RunDirError(f"{tpath}: expected one number (seconds) per line") from None
        if len(times) != count:
            raise RunDirError(f"{tpath}: {len(times)} timestamps but frame_count is {count}")
    depth_dir = path / "depth"
    if not depth_dir.is_dir():
        raise RunDirNotFoundError(f"{depth_dir}: missing (per-frame predicted depth NNNNNN.npy)")

    run = Run(path=path, manifest=manifest, frames=frames, poses=poses, times=times,
              intrinsics=K, image_size=(W, H))
    if (path / "objects.jsonl").is_file():
        run.objects = _read_objects_jsonl(path / "objects.jsonl")
    if (path / "object_tracks.json").is_file():
        run.tracks = _read_tracks(path / "object_tracks.json")

    seq = str(manifest.get("sequence", ""))
    cam = manifest.get("camera", 2)
    image_dir = Path(manifest["image_dir"]) if manifest.get("image_dir") else None
    if data_root is not None and (image_dir is None or not image_dir.is_dir()):
        image_dir = Path(data_root) / "sequences" / seq / f"image_{cam}"
    if image_dir is not None and image_dir.is_dir():
        run.image_dir = image_dir
        seq_dir = image_dir.parent
        mask_dir = seq_dir / f"instances_{cam}"
        if mask_dir.is_dir():
            run.mask_dir = mask_dir
            cpath = mask_dir / "classes.json"
            if cpath.is_file():
                try:
                    run.class_map = {int(k): str(v) for k, v in json.loads(cpath.read_text()).items()}
                except (ValueError, AttributeError) as exc:
                    raise RunDirError(
                        f"{cpath}: expected a JSON object mapping instance ids to class names "
                        f"({exc})"
                    ) from None
        if (seq_dir / "objects.txt").is_file():
            run.gt_objects = read_objects_txt(seq_dir / "objects.txt")
    else:
        seq_dir = None

    gt_candidates = []
    if manifest.get("gt_poses"):
        gt_candidates.append(Path(manifest["gt_poses"]))
    if data_root is not None:
        gt_candidates += [Path(data_root) / "poses" / f"{seq}.txt",
                          Path(data_root) / "sequences" / seq / "poses.txt"]
    for gpath in gt_candidates:
        if gpath.is_file():
            idx, gt = _read_gt_poses(gpath)
            if idx is not None:
                lookup = {int(i): k for k, i in enumerate(idx)}
                missing = [int(f) for f in frames if int(f) not in lookup]
                if missing:
                    raise RunDirError(f"{gpath}: no ground truth for frames {missing[:5]}...")
                gt = gt[[lookup[int(f)] for f in frames]]
            else:
                if len(gt) < first + count:
                    raise RunDirError(
                        f"{gpath}: {len(gt)} poses, the run needs frames {first}..{first + count - 1}"
                    )
                gt = gt[first:first + count]
            run.gt_poses, run.gt_pose_file = gt, gpath
            break
    return run


def load_depth(run: Run, frame: int) -> np.ndarray:
    """Predicted depth of ``frame`` (H, W) float32, network units; checked against image_size."""
    p = run.depth_path(frame)
    if not p.is_file():
        raise RunDirNotFoundError(f"{p}: missing (predicted depth of frame {frame})")
    try:
        d = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise RunDirError(f"{p}: not a readable .npy array ({exc})") from None
    W, H = run.image_size
    d = np.squeeze(d)
    if d.shape != (H, W):
        raise RunDirError(f"{p}: depth shape {d.shape}, expected (H, W) = ({H}, {W})")
    return d.astype(np.float32)
