"""Images at the network size and depth back-projected to coloured point clouds (open3d)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from .runreader import RunDirError


def preprocess(img: np.ndarray, preprocess_spec: dict | None, size: tuple[int, int],
               nearest: bool = False) -> np.ndarray:
    """Bring an image on disk to the network size the way ``run.json`` ``preprocess`` says.

    ``{"kind": "resize"}``: resize to ``size`` (W, H); ``{"kind": "crop", "box":
    [x0, y0, x1, y1]}``: crop, then resize. ``nearest`` for label images
    (instance ids must not be interpolated); area interpolation otherwise.
    """
    spec = preprocess_spec or {"kind": "resize"}
    kind = spec.get("kind", "resize")
    if kind == "crop":
        x0, y0, x1, y1 = (int(v) for v in spec["box"])
        img = img[y0:y1, x0:x1]
    elif kind != "resize":
        raise ValueError(f"unknown preprocess kind {kind!r} (expected 'resize' or 'crop')")
    W, H = size
    if img.shape[1] == W and img.shape[0] == H:
        return img
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(img, (W, H), interpolation=interp)


def read_image_rgb(path: Path, spec: dict | None, size: tuple[int, int]) -> np.ndarray:
    """An input frame as (H, W, 3) uint8 RGB at the network size; gray is repeated to 3 channels."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RunDirError(f"{path}: not a readable image")
    if img.dtype != np.uint8:
        img = (img.astype(np.float32) / max(float(img.max()), 1.0) * 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(preprocess(img, spec, size))


def read_mask(path: Path, spec: dict | None, size: tuple[int, int]) -> np.ndarray:
    """Instance ids (H, W) uint16 at the network size (0 = background)."""
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None or m.ndim != 2:
        raise RunDirError(f"{path}: expected a single-channel (16-bit) instance-id PNG")
    return np.ascontiguousarray(preprocess(m.astype(np.uint16), spec, size, nearest=True))


def depth_colours(depth: np.ndarray, max_depth: float) -> np.ndarray:
    """Colour a depth map (H, W) for clouds without an input image: (H, W, 3) uint8 (turbo)."""
    d = np.clip(np.nan_to_num(depth, nan=0.0) / max(max_depth, 1e-6), 0, 1)
    return cv2.cvtColor(cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_TURBO),
                        cv2.COLOR_BGR2RGB)


def backproject(depth: np.ndarray, K: np.ndarray, T_w_c: np.ndarray, rgb: np.ndarray,
                voxel: float, max_depth: float) -> o3d.geometry.PointCloud:
    """Back-project depth (H, W) with intrinsics K (3, 3) to a coloured world-frame cloud.

    ``X_w = T_w_c @ (d * K^-1 [u, v, 1])`` for every pixel with a finite depth in
    ``(0, max_depth]`` (open3d drops zero and truncated depths), then a voxel
    down-sample (``voxel`` in the depth's units, 0 = off) that averages colours.
    """
    H, W = depth.shape
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, float(K[0, 0]), float(K[1, 1]),
                                             float(K[0, 2]), float(K[1, 2]))
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(rgb, dtype=np.uint8)),
        o3d.geometry.Image(np.ascontiguousarray(d)),
        depth_scale=1.0, depth_trunc=float(max_depth), convert_rgb_to_intensity=False)
    pcd = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr, extrinsic=np.linalg.inv(T_w_c))
    if voxel > 0 and len(pcd.points):
        pcd = pcd.voxel_down_sample(voxel)
    return pcd


class MapAccumulator:
    """Fuses per-frame clouds into one down-sampled map without holding every point.

    Re-down-samples every ``flush_every`` added clouds so memory stays bounded
    by the map's surface, not the run's length.
    """

    def __init__(self, voxel: float, flush_every: int = 25) -> None:
        self.voxel = voxel
        self.flush_every = flush_every
        self._pcd = o3d.geometry.PointCloud()
        self._pending = 0

    def add(self, pcd: o3d.geometry.PointCloud) -> None:
        self._pcd += pcd
        self._pending += 1
        if self._pending >= self.flush_every:
            self._flush()

    def _flush(self) -> None:
        if self.voxel > 0 and len(self._pcd.points):
            self._pcd = self._pcd.voxel_down_sample(self.voxel)
        self._pending = 0

    def result(self) -> o3d.geometry.PointCloud:
        self._flush()
        return self._pcd


def write_ply(pcd: o3d.geometry.PointCloud, path: str | Path) -> Path:
    """Write a cloud as binary .ply atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.ply")
    if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
        tmp.unlink(missing_ok=True)
        raise OSError(f"{path}: open3d could not write the point cloud")
    os.replace(tmp, path)
    return path
