"""Eigen-split depth ground truth from KITTI raw velodyne scans (torch-free).

The standard protocol (Eigen et al. 2014, as exported by monodepth/monodepth2's
``export_gt_depth.py`` and ``kitti_utils.generate_depth_map``):

1. ``P_velo_to_img = P_rect_02 @ R_rect_00 (4x4) @ T_cam0_velo``.
2. Keep the points with velodyne ``x >= 0`` (in front of the sensor, an approximation of
   "in front of the image plane").
3. Project, ``u = p0 / p2``, ``v = p1 / p2``; the pixel is ``(round(u) - 1, round(v) - 1)``
   ("minus 1 to match the KITTI MATLAB code"), kept when inside the image.
4. The depth stored is the velodyne ``x`` of the point (``vel_depth=True``, which the
   standard export uses), not the projected camera depth ``p2``; they differ by the small
   lidar-to-camera offset (~0.27 m) and rotation.
5. Several points on one pixel: the nearest (smallest depth) wins.
6. The map has the full image size, ``S_rect_02`` (W, H) of the date's calibration.

Always camera 2 (left colour), whatever the split line's side letter says, as the standard
export does; every line of the 697-frame Eigen test split is ``l``.

One known quirk of the standard code is *not* reproduced: its ``sub2ind`` computes
``row * (W - 1) + col - 1``, so pixel (row, W-1) and (row+1, 0) share an index and the duplicate
pass may write the minimum of both into one of them. Those pixels lie in the first and last
columns, outside the Garg crop used for evaluation; here each pixel gets its own nearest point.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from rundir.atomic import atomic_path
from vo.common.paths import repository_root
from vo.data.kitti import SequenceError
from vo.data.kitti_raw import _need, parse_raw_calib, velo_to_cam

EIGEN_TEST_SPLIT = "monodepth2_eigen_test_files.txt"
ENV_SPLITS = "VO_SPLITS_DIR"
ENV_SHARED = "VO_SHARED_DATA"


def read_velodyne(path: Path) -> np.ndarray:
    """A velodyne scan ``NNNNNNNNNN.bin`` (float32 x y z reflectance) -> (N, 4) float32."""
    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: velodyne scan not found")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise SequenceError(f"{path}: {raw.size} floats, not a multiple of 4 (x y z r)")
    return raw.reshape(-1, 4)


def velo_to_image(date_dir: Path, camera: int = 2) -> tuple[np.ndarray, tuple[int, int]]:
    """(``P_rect_0C @ R_rect_00 @ T_cam0_velo`` 3x4, image size (W, H) from ``S_rect_0C``)."""
    date_dir = Path(date_dir)
    path = date_dir / "calib_cam_to_cam.txt"
    cam = parse_raw_calib(path)
    R_rect = np.eye(4)
    R_rect[:3, :3] = _need(cam, "R_rect_00", 9, path).reshape(3, 3)
    P_rect = _need(cam, f"P_rect_0{camera}", 12, path).reshape(3, 4)
    size = _need(cam, f"S_rect_0{camera}", 2, path)
    return P_rect @ R_rect @ velo_to_cam(date_dir), (round(size[0]), round(size[1]))


def project_depth(points: np.ndarray, P_velo_to_img: np.ndarray, size: tuple[int, int],
                  vel_depth: bool = True) -> np.ndarray:
    """Sparse depth map of a velodyne scan, the Eigen-split ground-truth protocol.

    Args:
        points: (N, 3+) velodyne x y z [r], metres.
        P_velo_to_img: 3x4 projection from velodyne coordinates to image pixels.
        size: (W, H) of the image.
        vel_depth: store velodyne x (the standard export) instead of the projected depth.
    Returns: float32 (H, W) metres, 0 = no point.
    """
    w, h = size
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+), got shape {pts.shape}")
    pts = pts[pts[:, 0] >= 0]
    homog = np.concatenate([pts[:, :3], np.ones((len(pts), 1))], axis=1)
    proj = homog @ np.asarray(P_velo_to_img, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        u = proj[:, 0] / proj[:, 2]
        v = proj[:, 1] / proj[:, 2]
    depth = pts[:, 0] if vel_depth else proj[:, 2]
    ok = np.isfinite(u) & np.isfinite(v)
    u, v, depth = u[ok], v[ok], depth[ok]
    # np.round rounds half to even, as the standard (numpy) code does.
    col = np.round(u) - 1
    row = np.round(v) - 1
    inside = (col >= 0) & (row >= 0) & (col < w) & (row < h)
    col, row, depth = col[inside].astype(np.int64), row[inside].astype(np.int64), depth[inside]
    out = np.full(h * w, np.inf)
    np.minimum.at(out, row * w + col, depth)  # nearest point wins on a shared pixel
    out[~np.isfinite(out)] = 0.0
    out[out < 0] = 0.0
    return out.reshape(h, w).astype(np.float32)


def parse_split(path: Path) -> list[tuple[str, int, str]]:
    """Split lines ``DATE/DRIVE FRAME [l|r]`` -> [(folder, frame, side)]."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: split file not found")
    out = []
    from rundir.kitti import read_text_file

    for lineno, line in enumerate(read_text_file(path, "split file").splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (2, 3) or not parts[1].isdigit():
            raise SequenceError(f"{path}:{lineno}: expected 'DATE/DRIVE FRAME l|r', got "
                                f"{line[:60]!r}")
        side = parts[2] if len(parts) == 3 else "l"
        if side not in ("l", "r"):
            raise SequenceError(f"{path}:{lineno}: side must be 'l' or 'r', got {side!r}")
        out.append((parts[0], int(parts[1]), side))
    if not out:
        raise SequenceError(f"{path}: empty split file")
    return out


def default_split_file(name: str = EIGEN_TEST_SPLIT) -> Path:
    """The split file ``name``: ``$VO_SPLITS_DIR/name``, ``$VO_SHARED_DATA/reference/splits``,
    or ``../shared/data/reference/splits`` beside the checkout. FileNotFoundError if absent."""
    candidates = []
    if os.environ.get(ENV_SPLITS):
        candidates.append(Path(os.environ[ENV_SPLITS]) / name)
    if os.environ.get(ENV_SHARED):
        candidates.append(Path(os.environ[ENV_SHARED]) / "reference" / "splits" / name)
    candidates.append(repository_root().parent / "shared" / "data" / "reference" / "splits" / name)
    for c in candidates:
        if c.is_file():
            return c
    raise FileNotFoundError(
        f"split file {name} not found (looked in {', '.join(str(c) for c in candidates)}); "
        f"pass --split FILE or set {ENV_SPLITS}")


def split_velodyne_files(raw_root: Path, split: list[tuple[str, int, str]]) -> list[Path]:
    """The velodyne scan of each split line; SequenceError listing how many are missing."""
    raw_root = Path(raw_root)
    files = [raw_root / folder / "velodyne_points" / "data" / f"{frame:010d}.bin"
             for folder, frame, _ in split]
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise SequenceError(f"{len(missing)} of {len(files)} velodyne scans of the split are "
                            f"missing under {raw_root}; first: {missing[0]}")
    return files


def eigen_ground_truth(raw_root: str | os.PathLike, split_file: str | os.PathLike | None = None,
                       vel_depth: bool = True, progress=None) -> tuple[list[str], list[np.ndarray]]:
    """Depth ground truth of every split line, in split order (Eigen protocol, see module doc).

    Returns (split lines as text, float32 (H, W) depth maps in metres, 0 = none).
    """
    raw_root = Path(raw_root).expanduser()
    split_path = Path(split_file) if split_file else default_split_file()
    split = parse_split(split_path)
    files = split_velodyne_files(raw_root, split)
    cache: dict[Path, tuple[np.ndarray, tuple[int, int]]] = {}
    names, depths = [], []
    for i, ((folder, frame, side), f) in enumerate(zip(split, files)):
        date_dir = raw_root / folder.split("/")[0]
        if date_dir not in cache:
            cache[date_dir] = velo_to_image(date_dir, camera=2)
        P, size = cache[date_dir]
        depths.append(project_depth(read_velodyne(f), P, size, vel_depth=vel_depth))
        names.append(f"{folder} {frame:010d} {side}")
        if progress is not None:
            progress(i + 1, len(split))
    return names, depths


def write_depth_npz(path: str | os.PathLike, names: list[str], depths: list[np.ndarray]) -> None:
    """Write ``names`` (str array) and ``depth_0000``, ... (float32 metres) atomically, without
    pickled objects (loadable with ``allow_pickle=False``)."""
    path = Path(path)
    if len(names) != len(depths):
        raise ValueError(f"{len(names)} names for {len(depths)} depth maps")
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"names": np.array(names, dtype=str)}
    width = max(4, len(str(len(depths) - 1)))
    for i, d in enumerate(depths):
        arrays[f"depth_{i:0{width}d}"] = np.asarray(d, dtype=np.float32)
    with atomic_path(path, suffix=".npz") as tmp:  # np.savez wants .npz
        np.savez_compressed(tmp, **arrays)
    from rundir.outputs import record_written

    record_written(path, "depth npz")  # the ledger: a rerun may replace it (rundir.outputs)


def read_depth_npz(path: str | os.PathLike) -> tuple[list[str], list[np.ndarray]]:
    """Read a file written by :func:`write_depth_npz` -> (names, depth maps in order)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: depth ground-truth file not found")
    with np.load(path, allow_pickle=False) as z:
        if "names" not in z.files:
            raise ValueError(f"{path}: no 'names' array (expected a vo-prep eigen-gt file)")
        keys = sorted((k for k in z.files if k.startswith("depth_")),
                      key=lambda k: int(k.split("_")[1]))
        names = [str(n) for n in z["names"]]
        if len(keys) != len(names):
            raise ValueError(f"{path}: {len(names)} names but {len(keys)} depth arrays")
        return names, [z[k] for k in keys]
