"""Each object's 3D motion from its own masked correspondences and the network's depth
(``vo-run --mode motion --object-motion geometric``), torch-free, the way :mod:`vo.inference.geometric`
gets the ego-motion:

1. corners inside the object's instance mask of frame k (native resolution; the mask shrunk by
   ``cfg.erode_px`` so that corners on the silhouette, half background, are not taken), tracked
   into frame k+1 by :func:`vo.inference.tracking.track_corners` (pyramidal Lucas-Kanade with the
   forward-backward check);
2. back-projected with frame k's depth (:func:`vo.inference.tracking.sample_depth`,
   :func:`vo.inference.tracking.backproject_points`): points ``X_k`` of the object in camera k;
3. PnP + RANSAC (:func:`vo.inference.two_view.pose_pnp`) on their pixels in k+1: the rigid transform
   ``P`` that takes the object's points at time k, in camera k, to the same points at time
   k+1 in camera k+1 (``X_k+1 = P X_k``; for a static object ``P = T_k+1_k``);
4. with the run's ego-motion ``T_k_k+1`` (camera k+1 -> camera k), the object's motion in
   camera-k coordinates (docs/run-directory.md; :func:`vo.method.model.object_motions_in_camera_frames`)
   is ``M_k = T_k_k+1 @ P``: it moves a point of the object at time k to its position at k+1,
   both in camera k (identity for a static object).

The network's object motion is the initial guess (``P_init = inv(T_net_k_k+1) @ M_net``, the
network's own ego-motion ``T_net``) and the fallback where geometry cannot tell (too few
corners or inliers: small, far or untextured objects; or the network's motion reprojects the
fit's inliers within ``cfg.agree_px`` already, as it does for most static objects, where it is
the more precise), counted in :class:`ObjectStats`.

All poses are 4x4 float64 arrays in the depth's unit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import cv2
import numpy as np

from vo.inference.geometric import GeometricConfig, SolverCounts
from vo.inference.tracking import backproject_points, sample_depth, track_corners
from vo.inference.two_view import invert_T, pose_pnp

__all__ = [
    "ObjectFrames",
    "ObjectInfo",
    "ObjectMotionConfig",
    "ObjectStats",
    "native_mask",
    "object_motion",
    "object_point_motion",
]


@dataclass(frozen=True)
class ObjectMotionConfig:
    """Knobs of the per-object solver; defaults chosen on a generated sequence
    (``python -m vo.synth ... --seed 7 --scenario mixed``), never on the scored test1/test2."""

    max_corners: int = 400        # Shi-Tomasi corners inside the mask
    quality: float = 0.001        # corner quality relative to the object's strongest
    min_distance: int = 2         # native pixels between corners
    erode_px: int = 1             # corners at least this far inside the mask
    lk_window: int = 7            # Lucas-Kanade window (native pixels): small, so that a
    #                               corner near the silhouette tracks the object, not the road
    lk_levels: int = 3
    fb_max_px: float = 1.0        # forward-backward track disagreement kept
    ransac_px: float = 1.0        # PnP RANSAC inlier threshold, native pixels
    min_inliers: int = 12         # fewer: the network's motion (a counted fallback)
    min_inlier_ratio: float = 0.8  # inliers / tracked below this: the fallback
    min_depth: float = 1e-3       # depth (run unit) below which a corner is not back-projected
    agree_px: float = 0.5         # the network's motion kept where it reprojects the inliers
    #                               this well (median, native px): geometry cannot tell it
    #                               wrong, and the network is the more precise on static objects

    def tracking(self) -> GeometricConfig:
        """The :class:`vo.inference.geometric.GeometricConfig` that :func:`track_corners` and
        :func:`pose_pnp` read (the exclusion's dilation is the mask's erosion)."""
        return replace(GeometricConfig(method="pnp"), detector="gftt", track_width=0,
                       max_corners=self.max_corners,
                       quality=self.quality, min_distance=self.min_distance,
                       lk_window=self.lk_window, lk_levels=self.lk_levels,
                       fb_max_px=self.fb_max_px, ransac_px=self.ransac_px,
                       min_inliers=self.min_inliers, mask_dilate_px=self.erode_px,
                       min_depth=self.min_depth)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ObjectInfo:
    """How one object's motion of one pair was obtained."""

    source: str            # "geometric" or "network" (the fallback)
    tracked: int = 0       # corners tracked (forward-backward check passed)
    inliers: int = 0       # PnP RANSAC inliers
    reason: str = ""       # why the network's motion was used, where it was
    init_px: float | None = None  # median reprojection of the network's motion (inliers)


@dataclass
class ObjectStats(SolverCounts):
    """run.json's ``object_motion`` counts: records from geometry and fallbacks, and why."""

    records: int = 0
    geometric: int = 0

    def add(self, info: ObjectInfo) -> None:
        self.records += 1
        if info.source == "geometric":
            self.geometric += 1
        self._count(info, info.source != "geometric")


def object_point_motion(image_k: np.ndarray, image_k1: np.ndarray, depth_k: np.ndarray,
                        mask_k: np.ndarray, K: np.ndarray, P_init: np.ndarray | None,
                        cfg: ObjectMotionConfig | None = None
                        ) -> tuple[np.ndarray | None, ObjectInfo]:
    """The object's point transform ``P`` (4, 4): ``X_k+1 = P X_k``, its points at time k in
    camera k to the same points at time k+1 in camera k+1; None where geometry fails.

    ``image_k``, ``image_k1``: native frames, (H, W) or (H, W, 3) uint8; ``depth_k`` (h, w):
    frame k's depth at the network's size (any size; :func:`sample_depth` maps native pixels to
    it); ``mask_k`` (H, W) bool: the object in frame k at native resolution; ``K`` the native
    3x3; ``P_init``: PnP's initial guess (or None). Returns ``(P or None, ObjectInfo)``.
    """
    cfg = cfg or ObjectMotionConfig()
    g = cfg.tracking()
    K = np.asarray(K, dtype=np.float64)
    mask_k = np.asarray(mask_k, dtype=bool)
    if mask_k.shape != image_k.shape[:2]:
        raise ValueError(f"mask_k must be {image_k.shape[:2]}, got {mask_k.shape}")
    info = ObjectInfo(source="network")
    if not mask_k.any():
        info.reason = "empty mask"
        return None, info
    pts_k, pts_k1, _ = track_corners(image_k, image_k1, g, exclude=~mask_k)
    native = (image_k.shape[1], image_k.shape[0])
    z = sample_depth(depth_k, pts_k, native) if len(pts_k) else np.zeros(0)
    ok = np.isfinite(z) & (z > cfg.min_depth)
    info.tracked = int(ok.sum())
    if info.tracked < cfg.min_inliers:
        info.reason = "too few tracked corners"
        return None, info
    guess = None if P_init is None else invert_T(np.asarray(P_init, dtype=np.float64))
    # pose_pnp solves for the transform of camera-k points into k+1 and returns its inverse
    T, inl = pose_pnp(backproject_points(pts_k[ok], z[ok], K), pts_k1[ok], K, guess, g)
    info.inliers = int(inl.sum())
    if T is None:
        info.reason = "too few inliers"
        return None, info
    if info.inliers < cfg.min_inlier_ratio * info.tracked:
        info.reason = "inlier ratio too low"
        return None, info
    P = invert_T(T)
    if P_init is not None and cfg.agree_px > 0:
        X = backproject_points(pts_k[ok][inl], z[ok][inl], K)
        info.init_px = _median_reprojection(np.asarray(P_init, dtype=np.float64), X,
                                            pts_k1[ok][inl], K)
        if info.init_px <= cfg.agree_px:
            info.reason = "network's motion fits the corners"
            return None, info
    info.source = "geometric"
    return P, info


def _median_reprojection(P: np.ndarray, X: np.ndarray, pts: np.ndarray, K: np.ndarray) -> float:
    """Median pixel distance between the projections of ``P X`` (X (N, 3)) and ``pts`` (N, 2)."""
    Y = X @ P[:3, :3].T + P[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Y @ K.T)[:, :2] / Y[:, 2:]
    d = np.linalg.norm(uv - pts, axis=1)
    d[~np.isfinite(d) | (Y[:, 2] <= 0)] = np.inf
    return float(np.median(d))


@dataclass(frozen=True)
class ObjectFrames:
    """One object's pair: the images of frames k and k+1, frame k's depth and the object's
    instance mask in frame k (shapes as :func:`object_point_motion`)."""

    image_k: np.ndarray
    image_k1: np.ndarray
    depth_k: np.ndarray
    mask_k: np.ndarray


def object_motion(frames: ObjectFrames, K: np.ndarray, T_k_k1: np.ndarray, M_net: np.ndarray,
                  T_net_k_k1: np.ndarray | None = None, cfg: ObjectMotionConfig | None = None
                  ) -> tuple[np.ndarray, ObjectInfo]:
    """The object's motion ``M_k`` (4, 4) in camera-k coordinates, ``T_k_k1 @ P`` with ``P`` of
    :func:`object_point_motion`, or ``M_net`` (the network's, same convention) where geometry
    fails. ``T_k_k1``: the run's ego-motion (camera k+1 -> camera k); ``T_net_k_k1``: the
    network's ego-motion, which with ``M_net`` gives the initial guess (default ``T_k_k1``).
    ``frames`` and the other arguments as :func:`object_point_motion`."""
    T_k_k1 = np.asarray(T_k_k1, dtype=np.float64)
    T_net = T_k_k1 if T_net_k_k1 is None else np.asarray(T_net_k_k1, dtype=np.float64)
    P_init = invert_T(T_net) @ np.asarray(M_net, dtype=np.float64)
    P, info = object_point_motion(frames.image_k, frames.image_k1, frames.depth_k, frames.mask_k,
                                  K, P_init, cfg)
    if P is None:
        return np.asarray(M_net, dtype=np.float64).copy(), info
    return T_k_k1 @ P, info


def native_mask(mask_net: np.ndarray, native_size: tuple[int, int]) -> np.ndarray:
    """A boolean mask (h, w) of the network's image at the native size (W, H) (nearest)."""
    W, H = native_size
    if mask_net.shape == (H, W):
        return mask_net.astype(bool)
    return cv2.resize(mask_net.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
