"""Images at the network size and depth back-projected to coloured point clouds (open3d)."""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from rundir import atomic_path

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
    return to_network_rgb(img, spec, size)


class VideoFrames:
    """The frames of a video run's source file, by source frame number (``Run.source_frame``).

    Decodes forward (a replay asks for increasing frames: one pass over the file) and seeks
    only to go back or far ahead."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._cap = None
        self._next = 0

    def read(self, index: int) -> np.ndarray:
        """Source frame ``index`` as OpenCV decodes it (BGR)."""
        if self._cap is None:
            self._cap = cv2.VideoCapture(str(self.path))
            if not self._cap.isOpened():
                raise RunDirError(f"{self.path}: OpenCV cannot open this video")
            self._next = 0
        if not 0 <= index - self._next <= 300:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            self._next = index
        while self._next < index and self._cap.grab():
            self._next += 1
        ok, img = self._cap.read()
        if not ok or img is None:
            raise RunDirError(f"{self.path}: cannot decode frame {index}")
        self._next = index + 1
        return img

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def to_network_rgb(img: np.ndarray, spec: dict | None, size: tuple[int, int]) -> np.ndarray:
    """A decoded frame (BGR, BGRA or gray, any depth) as (H, W, 3) uint8 RGB at the network
    size, through the run's preprocessing."""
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


#: Above the horizon, pixels at least this fraction of the frame's largest depth are sky
#: or far clutter: the depth network puts the sky at its cap, which would roof the street.
SKY_FRACTION = 0.6


def far_sky_mask(depth: np.ndarray, K: np.ndarray, fraction: float = SKY_FRACTION) -> np.ndarray:
    """Pixels (H, W) bool to drop as sky: above the horizon and near the frame's depth cap.

    The horizon of a camera looking along the road is the principal point's row
    ``K[1, 2]``; above it, a pixel whose depth is at least ``fraction`` of the
    frame's largest finite depth is taken for sky or far background. Below the
    horizon nothing is dropped (the road and cars).
    """
    H, _ = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros(depth.shape, bool)
    cap = float(depth[valid].max())
    above = np.arange(H)[:, None] < float(K[1, 2])
    return above & valid & (depth >= fraction * cap)


def backproject(depth: np.ndarray, K: np.ndarray, T_w_c: np.ndarray, rgb: np.ndarray,
                voxel: float, max_depth: float, drop: np.ndarray | None = None
                ) -> o3d.geometry.PointCloud:
    """Back-project depth (H, W) with intrinsics K (3, 3) to a coloured world-frame cloud.

    ``X_w = T_w_c @ (d * K^-1 [u, v, 1])`` for every pixel with a finite depth in
    ``(0, max_depth]`` (open3d drops zero and truncated depths) and not in
    ``drop`` (H, W bool, e.g. :func:`far_sky_mask`), then a voxel down-sample
    (``voxel`` in the depth's units, 0 = off) that averages colours.
    """
    H, W = depth.shape
    keep = np.isfinite(depth) & (depth > 0)
    if drop is not None:
        keep &= ~drop
    d = np.where(keep, depth, 0).astype(np.float32)
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, float(K[0, 0]), float(K[1, 1]),
                                             float(K[0, 2]), float(K[1, 2]))
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(rgb, dtype=np.uint8)),
        o3d.geometry.Image(np.ascontiguousarray(d)),
        depth_scale=1.0, depth_trunc=float(max_depth), convert_rgb_to_intensity=False)
    pcd = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr, extrinsic=np.linalg.inv(T_w_c))
    if voxel > 0 and len(pcd.points):
        try:
            pcd = pcd.voxel_down_sample(voxel)
        except RuntimeError as exc:  # open3d: "voxel_size is too small" for the cloud's extent
            raise ValueError(f"voxel {voxel:g} (vo-viz --voxel) is too fine for a cloud "
                             f"spanning {_extent(pcd):.3g}: {_first_line(exc)}") from None
    return pcd


def _extent(pcd: o3d.geometry.PointCloud) -> float:
    return float(np.max(pcd.get_max_bound() - pcd.get_min_bound()))


def _first_line(exc: BaseException) -> str:
    """open3d's message without its colour codes and source location."""
    text = str(exc).replace("\x1b[1;31m", "").replace("\x1b[0;m", "").strip()
    return text.rsplit(": ", 1)[-1] if text else type(exc).__name__


_KEY_BITS = 21  # per axis: +-2^20 voxels (+-262 km at 0.25 m)
_KEY_OFF = 1 << (_KEY_BITS - 1)


class _Block:
    """Voxels in sorted key order with their sums, so blocks merge exactly by count."""

    def __init__(self, keys, xyz, rgb, count):
        self.keys, self.xyz, self.rgb, self.count = keys, xyz, rgb, count

    @staticmethod
    def reduce(keys, xyz, rgb, count) -> _Block:
        uk, inv = np.unique(keys, return_inverse=True)
        n = len(uk)
        sx = np.stack([np.bincount(inv, xyz[:, i], n) for i in range(3)], 1)
        sc = np.stack([np.bincount(inv, rgb[:, i], n) for i in range(3)], 1)
        return _Block(uk, sx, sc, np.bincount(inv, count, n))

    def merge(self, other: _Block) -> _Block:
        return _Block.reduce(np.concatenate([self.keys, other.keys]),
                             np.concatenate([self.xyz, other.xyz]),
                             np.concatenate([self.rgb, other.rgb]),
                             np.concatenate([self.count, other.count]))


class MapAccumulator:
    """Fuses per-frame clouds into one voxel map: each voxel holds the mean of its points.

    Clouds are binned into voxels of ``voxel`` (same units as the points) in
    blocks of ``flush_every`` frames; blocks are merged like a binary counter
    (a block merges into its neighbour once it is at least half its size), so
    the total work is O(N log N) in the run length and memory stays near the
    map's size, instead of re-down-sampling the whole map every few frames.
    """

    def __init__(self, voxel: float, flush_every: int = 25) -> None:
        if voxel <= 0:
            raise ValueError(f"the fused map needs a voxel size > 0, got {voxel}")
        self.voxel = float(voxel)
        self.flush_every = flush_every
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._blocks: list[_Block] = []

    def _keys(self, pts: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):
            cell = np.floor(pts / self.voxel)
        if not (np.abs(cell) < _KEY_OFF).all():  # clipped keys would merge far points silently
            span = float(np.max(np.abs(pts))) if len(pts) else 0.0
            raise ValueError(f"voxel {self.voxel:g} (vo-viz --voxel) is too fine for the fused "
                             f"map: points {span:.3g} from the origin need more than 2^"
                             f"{_KEY_BITS - 1} voxels; use a voxel >= "
                             f"{span / (_KEY_OFF - 1):.2g}")
        ijk = cell.astype(np.int64) + _KEY_OFF
        return (ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2]

    def add(self, pcd: o3d.geometry.PointCloud) -> None:
        """Add a cloud (world frame); its colours, if any, are averaged per voxel."""
        pts = np.asarray(pcd.points, dtype=np.float64)
        if not len(pts):
            return
        cols = np.asarray(pcd.colors, dtype=np.float64) if pcd.has_colors() \
            else np.full_like(pts, 0.5)
        self._pending.append((pts, cols))
        if len(self._pending) >= self.flush_every:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        pts = np.concatenate([p for p, _ in self._pending])
        cols = np.concatenate([c for _, c in self._pending])
        self._pending = []
        self._blocks.append(_Block.reduce(self._keys(pts), pts, cols, np.ones(len(pts))))
        while len(self._blocks) >= 2 and 2 * len(self._blocks[-1].keys) >= len(self._blocks[-2].keys):
            last = self._blocks.pop()
            self._blocks[-1] = self._blocks[-1].merge(last)

    def result(self) -> o3d.geometry.PointCloud:
        """The fused map: one point per occupied voxel (mean position and colour)."""
        self._flush()
        while len(self._blocks) >= 2:
            last = self._blocks.pop()
            self._blocks[-1] = self._blocks[-1].merge(last)
        pcd = o3d.geometry.PointCloud()
        if self._blocks:
            b = self._blocks[0]
            pcd.points = o3d.utility.Vector3dVector(b.xyz / b.count[:, None])
            pcd.colors = o3d.utility.Vector3dVector(np.clip(b.rgb / b.count[:, None], 0, 1))
        return pcd


#: Bytes of one value of each PLY scalar type (the PLY 1.0 names and their aliases).
PLY_TYPE_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
                  "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
                  "float": 4, "float32": 4, "double": 8, "float64": 8}
PLY_HEADER_MAX = 1 << 16  # an open3d header is a few hundred bytes


def ply_complete(path: str | Path) -> bool:
    """Whether a binary .ply holds every byte its header promises (element counts times the
    bytes of their scalar properties). open3d reports success on a short write (a full disk),
    so its word is not enough. False for a header it cannot size (ASCII, list properties)."""
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(PLY_HEADER_MAX)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        return False
    size, count = end + len(b"end_header\n"), 0
    for line in head[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if words[:1] == ["format"] and words[1:2] == ["ascii"]:
            return False
        if words[:1] == ["element"] and len(words) == 3:
            count = int(words[2])
        elif words[:1] == ["property"] and len(words) == 3 and words[1] in PLY_TYPE_BYTES:
            size += count * PLY_TYPE_BYTES[words[1]]
        elif words[:1] == ["property"]:
            return False
    return path.stat().st_size == size


def _ply_error(path: Path, folder: Path, what: str, need: int = 1 << 20) -> OSError:
    """ENOSPC naming ``path`` where ``folder``'s disk has less than ``need`` bytes free, else
    an EIO saying ``what``."""
    while not folder.exists() and folder != folder.parent:  # the folder atomic_path would make
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    if free < need:
        return OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} (the map needs about {need} "
                       f"bytes, {free} free; nothing written)", str(path))
    return OSError(errno.EIO, f"{what} (nothing written)", str(path))


def write_ply(pcd: o3d.geometry.PointCloud, path: str | Path) -> Path:
    """Write a cloud as binary .ply atomically (temp file in the same folder, then rename);
    OSError naming ``path`` where it does not fit on its disk or comes out short."""
    path = Path(path)
    # x y z as double, r g b as uchar (and normals as double where the cloud has them)
    need = len(pcd.points) * (3 * 8 + 3 + (24 if pcd.has_normals() else 0)) + 1024
    err = _ply_error(path, path.parent, "", need)
    if err.errno == errno.ENOSPC:  # does not fit: say so before open3d fills the disk
        raise err
    with atomic_path(path, suffix=".ply") as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
            raise OSError(f"{path}: open3d could not write the point cloud")
        if not ply_complete(tmp):
            raise _ply_error(path, tmp.parent, "the file came out short", need)
    return path
