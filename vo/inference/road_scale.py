"""A pair's translation length from the road in front of the car (``vo-run --pose geometric``).

The geometric back-end (:mod:`vo.inference.geometric`) gets each pair's rotation and the
direction of its translation from the essential matrix; the length needs something metric. The
network's depth gives one, but in a unit that changes with the scene: its road is anchored to
the camera's height, its parked cars and façades are not, and the tracked corners sit mostly on
those. The road itself is a plane at a known distance below the camera, which does not change
while driving: triangulate corners of the road at unit baseline, fit the plane, and the
translation's length is ``camera_height / h_unit`` (classical monocular VO's ground-plane scale:
Kitt et al. IV 2011; Song & Chandraker CVPR 2014).

Road texture is fine-grained and the road's image motion is a strong homography (the near road
moves tens of pixels and shears), which plain Lucas-Kanade tracks badly. So :func:`road_length`
first warps frame k+1 into frame k's view of the road with the *predicted* road homography
``H = K (R + t n^T / h) K^-1`` (the essential matrix's rotation, its direction at the pair's
current length, the network depth's road plane ``n, h``), detects Shi-Tomasi corners in the
bottom of frame k along the car's path (a corridor a lane and a half wide, bent by the pair's
turn: the road the wheels roll over, not the kerbs and sidewalks beside it), tracks them into
the warped frame (a small residual motion, forward-backward checked), maps them back through
``H`` and triangulates them with the essential matrix's ``R, t``. A RANSAC plane, nearly level
and below the camera, collects the road's corners (parked cars, kerbs and the car ahead fall
out), and its distance is ``h_unit`` (fitted in inverse depth, where the triangulation's
noise grows with the depth instead of its cube: :func:`fit_road_plane`). Lucas-Kanade's
tracks lean towards the warp's guess (it models a shift, not the residual homography), so a
second pass warps with the plane the first fitted. Numpy and OpenCV only.

Chosen on KITTI 04, raw drive 0005 and KITTI-size synthetic streets (bench/bench_pose.py,
bench/bench_road_scale.py; docs/pose.md): on 04 the per-pair length is within 2 % (log spread)
of the ground truth's, on 0005's residential street 11 % (parked cars along the whole road, and
OXTS's own noise; the fusion weight in :class:`vo.inference.geometric.GeometricConfig` is what
makes that usable), on the synthetic streets' exact poses within 1 % on average.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from vo.data.preprocess import resize_gray, scale_intrinsics

__all__ = [
    "RoadInput",
    "RoadScaleConfig",
    "corridor_mask",
    "fit_road_plane",
    "heading_change",
    "path_curvature",
    "predicted_road_homography",
    "road_corners",
    "road_length",
]


@dataclass(frozen=True)
class RoadScaleConfig:
    """Knobs of :func:`road_length`; chosen on KITTI 04, raw drive 0005 and KITTI-size synthetic
    streets (1242x375, exact poses: ``vo-synth kNNN --size 1242x375``)."""

    track_width: int = 640        # frames wider than this are measured resized to it (0:
    #                               native size; KITTI at about half size: the same per-pair
    #                               spread on 04 / raw 0005 as native, for half the cost)
    fraction: float = 0.35        # the bottom fraction of the frame searched for road corners
    side_margin: float = 0.15     # ... without this fraction of the width on either side
    corridor: float = 2.0         # ... and only where the predicted road lies within this many
    #                               camera heights of the camera's path, left or right (+-3.3 m
    #                               at 1.65 m: the lane and half the next; 0 searches the whole
    #                               bottom). Kerbs, sidewalks and parked cars beside the road are
    #                               other planes (0.15 m up on the synthetic streets) whose far
    #                               points tilt the fit: without the corridor six synthetic
    #                               streets' paths came out 2.3 % short on average, with it 1.3 %
    #                               (straight ahead 2.5 %, +-2.5 m 1.6 %); 04 / 0005 0.999 / 1.014
    #                               without, 0.991 / 1.026 with
    follow_turn: bool = True      # ... the path an arc of the pair's turn (its heading change over
    #                               its length guess), not straight ahead: in a turn the road
    #                               straight ahead is the corner's sidewalk
    min_turn_radius: float = 3.0  # ... of no less than this many camera heights (5 m at 1.65 m,
    #                               a car's tightest turn: a crawling car's rotation noise over
    #                               its tiny length would bend the arc without bound)
    bottom_margin_px: int = 5     # ... and the last rows (the bonnet's edge, rectification)
    corners: int = 500            # Shi-Tomasi corners at most
    quality: float = 1e-4         # ... their quality relative to the strongest in the corridor
    #                               (a lane marking's corner outshines the asphalt's grain by
    #                               10^3-10^4; 10^-3 left 30-60 corners of a synthetic road)
    min_distance: int = 5         # ... pixels apart (of the measured size)
    window: int = 11              # Lucas-Kanade window (pixels of the measured size) on the
    #                               warped frame
    levels: int = 0               # ... pyramid levels above it: none, the warp leaves a small
    #                               motion (window 15 and one level: 04's per-pair spread 3.4 %
    #                               against 2.1 % here, raw 0005's 11 / 12 %, twice the cost)
    fb_max_px: float = 0.2        # forward-backward disagreement kept
    min_points: int = 30          # road corners the plane needs
    plane_tolerance: float = 0.05  # inlier distance, a fraction of the plane's distance
    min_normal_y: float = 0.95    # the plane within ~18 deg of level (y down in the camera)
    passes: int = 2               # track, fit, re-warp with the fitted plane, track again (the
    #                               tracks lean towards the warp's guess: 15 % off gives 3 %
    #                               off after one pass on a rendered road, < 1 % after two)
    iterations: int = 200         # RANSAC hypotheses (a fixed seed: the same input, the same
    #                               plane)
    refits: int = 3               # least squares repeated on the inliers of the last fit, the
    #                               tolerance halved each time (a kerb's points within the RANSAC's
    #                               tolerance tilt the first fit: 2.6 % too far on average on the
    #                               exact points of a synthetic street, 0.1 % after three refits)

    def to_dict(self) -> dict:
        return asdict(self)


def predicted_road_homography(K: np.ndarray, R: np.ndarray, t: np.ndarray, normal: np.ndarray,
                              height: float) -> np.ndarray:
    """``K (R + t n^T / h) K^-1``: pixels of frame k on the plane ``n . X = h`` (camera k) to
    frame k+1, for ``X_k+1 = R X_k + t``."""
    K = np.asarray(K, dtype=np.float64)
    return K @ (np.asarray(R, float) + np.outer(t, np.asarray(normal, float) / height)) @ \
        np.linalg.inv(K)


def _roi(shape: tuple[int, int], cfg: RoadScaleConfig) -> tuple[int, int, int, int]:
    H, W = shape
    v0 = int(H * (1 - cfg.fraction))
    v1 = H - cfg.bottom_margin_px
    u0, u1 = int(W * cfg.side_margin), int(W * (1 - cfg.side_margin))
    return v0, v1, u0, u1


def _plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plane's down normal and its lateral / forward axes (the camera's x / z along it)."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    e = np.array([1.0, 0.0, 0.0]) - n[0] * n
    e = e / np.linalg.norm(e)
    return n, e, np.cross(e, n)


def heading_change(R: np.ndarray, normal: np.ndarray) -> float:
    """The pair's turn about the plane's normal, radians, + to the right (the camera's x):
    ``X_k+1 = R X_k + t`` turns camera k's forward axis to ``R^T z``. Over a translation of
    length ``L`` the path's curvature is ``heading_change / L``."""
    _, e, f = _plane_axes(normal)
    heading = np.asarray(R, dtype=np.float64).T @ np.array([0.0, 0.0, 1.0])
    return float(math.atan2(heading @ e, heading @ f))


def path_curvature(R: np.ndarray, normal: np.ndarray, h_unit: float,
                   cfg: RoadScaleConfig) -> float:
    """The car's path's curvature in plane distances (+ to the right) for a pair of unit
    baseline whose road plane is ``h_unit`` away: the turn over the baseline, times ``h_unit``,
    at most ``1 / cfg.min_turn_radius``."""
    bound = 1.0 / cfg.min_turn_radius
    return float(np.clip(heading_change(R, normal) * h_unit, -bound, bound))


def corridor_mask(K: np.ndarray, normal: np.ndarray, half_width: float,
                  roi: tuple[int, int, int, int], curvature: float = 0.0) -> np.ndarray:
    """(v1 - v0, u1 - u0) bool over ``roi`` (v0, v1, u0, u1): the pixels whose ray meets the
    plane of ``normal`` (camera k, y down) below the horizon within ``half_width`` plane
    distances of the camera's path, an arc of ``curvature`` (per plane distance, + to the
    right; 0: straight ahead). The plane's distance cancels: a ray ``r`` meets the plane at
    ``h r / (n . r)``, lateral and forward offsets ``h (r . e) / (n . r)``, ``h (r . f) / (n .
    r)``; its signed distance from the arc through the camera is ``(k (a^2 + b^2) - 2 a) / (1 +
    sqrt((1 - k a)^2 + (k b)^2))`` (``a, b`` those offsets in plane distances; ``-a`` at k=0)."""
    v0, v1, u0, u1 = roi
    n, e, f = _plane_axes(normal)
    Ki = np.linalg.inv(np.asarray(K, dtype=np.float64))
    u = np.arange(u0, u1, dtype=np.float64)[None, :]
    v = np.arange(v0, v1, dtype=np.float64)[:, None]
    # elementwise, not an (N, 3) @ (3, 3) product: BLAS's threads would wake and spin against
    # torch's (vo.inference.scale.ground_plane says how much that costs)
    ray = [Ki[i, 0] * u + Ki[i, 1] * v + Ki[i, 2] for i in range(3)]

    def along(axis: np.ndarray) -> np.ndarray:
        return ray[0] * axis[0] + ray[1] * axis[1] + ray[2] * axis[2]

    down = along(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = along(e) / down, along(f) / down
        k = curvature
        off = (k * (a * a + b * b) - 2.0 * a) / (1.0 + np.sqrt((1.0 - k * a) ** 2 + (k * b) ** 2))
    return (down > 0) & (np.abs(off) < half_width)


def road_corners(gray_k: np.ndarray, gray_k1: np.ndarray, H_pred: np.ndarray,
                 cfg: RoadScaleConfig, exclude: np.ndarray | None = None,
                 corridor: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Corners of the bottom of ``gray_k`` and where they are in ``gray_k1`` (both (N, 2),
    native pixels), tracked on ``gray_k1`` warped by ``H_pred`` (frame k pixel -> frame k+1)
    into frame k's view; ``exclude`` (H, W) bool: no corner there (possibly-moving objects);
    ``corridor`` (the search region's shape, :func:`corridor_mask`): corners only there."""
    v0, v1, u0, u1 = _roi(gray_k.shape, cfg)
    empty = np.zeros((0, 2))
    if v1 - v0 < 8 or u1 - u0 < 8:
        return empty, empty
    crop = np.array([[1.0, 0, u0], [0, 1.0, v0], [0, 0, 1.0]])  # crop pixel -> frame pixel
    warped = cv2.warpPerspective(gray_k1, H_pred @ crop, (u1 - u0, v1 - v0),
                                 flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    a = np.ascontiguousarray(gray_k[v0:v1, u0:u1])
    keep = np.ones(a.shape, dtype=bool) if corridor is None else corridor.copy()
    if exclude is not None:
        keep &= ~exclude[v0:v1, u0:u1]
    mask = None if keep.all() else keep.astype(np.uint8) * 255
    c = cv2.goodFeaturesToTrack(a, cfg.corners, cfg.quality, cfg.min_distance, mask=mask)
    if c is None:
        return empty, empty
    p0 = c.reshape(-1, 1, 2).astype(np.float32)
    win = (cfg.window, cfg.window)
    flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a, warped, p0, p0.copy(), winSize=win,
                                         maxLevel=cfg.levels, flags=flags)
    pb, st2, _ = cv2.calcOpticalFlowPyrLK(warped, a, p1, p0.copy(), winSize=win,
                                          maxLevel=cfg.levels, flags=flags)
    fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
    ok = (st.ravel() > 0) & (st2.ravel() > 0) & (fb < cfg.fb_max_px)
    pk = p0.reshape(-1, 2)[ok].astype(np.float64) + [u0, v0]
    q = np.c_[p1.reshape(-1, 2)[ok].astype(np.float64) + [u0, v0], np.ones(int(ok.sum()))]
    q = q @ H_pred.T
    with np.errstate(divide="ignore", invalid="ignore"):
        pk1 = q[:, :2] / q[:, 2:]
    good = np.isfinite(pk1).all(axis=1)
    return pk[good], pk1[good]


def _triples(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    """``count`` triples (count, 3) of distinct indices below ``n`` (n >= 3)."""
    a = rng.integers(0, n, count)
    b = (a + rng.integers(1, n, count)) % n                 # != a
    c = rng.integers(0, n - 2, count)                       # the third: skip a and b
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    c = c + (c >= lo)
    c = c + (c >= hi)
    return np.stack([a, b, c], axis=1)


def fit_road_plane(X: np.ndarray, cfg: RoadScaleConfig
                   ) -> tuple[float, int, np.ndarray] | None:
    """``(h, inliers, normal)``: the distance from the camera of the nearly level plane below it
    that holds most of the points ``X`` (N, 3) in front of the camera, or None when it holds fewer
    than ``cfg.min_points``.

    Fitted in inverse depth, where triangulation's noise is far more even (driving forward, a
    road point's depth error grows like its depth cubed, its inverse depth's like its depth; a
    least-squares plane through the points themselves tilts towards
    the far ones and comes out 5 % too close on a rendered road): a point ``Z r`` on the plane
    ``n . X = h`` (``r`` its ray with ``r_z = 1``) has ``1 / Z = m . r`` with ``m = n / h``, a
    linear model; RANSAC over 3-point solutions (level and below the camera), inliers within
    ``cfg.plane_tolerance`` of each point's inverse depth, then least squares on them,
    ``cfg.refits`` times more on the last fit's inliers at half the tolerance each time (while
    ``cfg.min_points`` are left)."""
    X = np.asarray(X, dtype=np.float64)
    X = X[np.isfinite(X).all(axis=1) & (X[:, 2] > 0)]
    if len(X) < max(3, cfg.min_points):
        return None
    r, w = X / X[:, 2:], 1.0 / X[:, 2]
    rng = np.random.default_rng(0)
    picks = _triples(rng, len(X), cfg.iterations)
    A = r[picks]                                            # (iters, 3, 3)
    ok = np.abs(np.linalg.det(A)) > 1e-12
    if not ok.any():
        return None
    m = np.linalg.solve(A[ok], w[picks[ok]][..., None])[..., 0]  # (hyp, 3)
    norm = np.linalg.norm(m, axis=1)
    level = (m[:, 1] >= cfg.min_normal_y * norm) & (norm > 0)
    if not level.any():
        return None
    m = m[level]
    counts = (np.abs(r @ m.T - w[:, None]) < cfg.plane_tolerance * w[:, None]).sum(axis=0)
    best = m[int(np.argmax(counts))]
    inl = np.abs(r @ best - w) < cfg.plane_tolerance * w
    if inl.sum() < cfg.min_points:
        return None
    m = np.linalg.lstsq(r[inl], w[inl], rcond=None)[0]
    tolerance = cfg.plane_tolerance
    for _ in range(cfg.refits):
        tolerance *= 0.5
        tighter = np.abs(r @ m - w) < tolerance * w
        if tighter.sum() < cfg.min_points:
            break
        inl = tighter
        m = np.linalg.lstsq(r[inl], w[inl], rcond=None)[0]
    norm = float(np.linalg.norm(m))
    if not (math.isfinite(norm) and norm > 0 and m[1] >= cfg.min_normal_y * norm):
        return None
    return 1.0 / norm, int(inl.sum()), m / norm


def _resized(gray_k, gray_k1, K, exclude, width: int, resized=None):
    """The pair (``resized`` where the caller has it already), its K and mask at ``width``
    (pixel centres on integers: ``u' = (u + 0.5) s - 0.5``); the road's plane at unit baseline
    does not depend on the pixels' size."""
    small = resized or [resize_gray(g, width) for g in (gray_k, gray_k1)]
    size = (small[0].shape[1], small[0].shape[0])
    sx, sy = size[0] / gray_k.shape[1], size[1] / gray_k.shape[0]
    Ks = scale_intrinsics(K, sx, sy)
    if exclude is not None:
        exclude = cv2.resize(exclude.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    return small[0], small[1], Ks, exclude


@dataclass(frozen=True)
class RoadInput:
    """The pair :func:`road_length` measures: ``gray_k``, ``gray_k1`` native uint8 (H, W), and
    the warp's starting point, ``length_guess`` and ``plane`` (the road's normal and distance in
    the same unit as the camera height, e.g. the network depth's)."""

    gray_k: np.ndarray
    gray_k1: np.ndarray
    length_guess: float
    plane: tuple[np.ndarray, float]


def road_length(road: RoadInput, K: np.ndarray, R: np.ndarray, t_unit: np.ndarray,
                camera_height: float, cfg: RoadScaleConfig | None = None,
                exclude: np.ndarray | None = None, resized=None) -> tuple[float | None, int]:
    """``(length, road corners)``: the translation length of the pair (``X_k+1 = R X_k + t``,
    ``t = length * t_unit``) that puts the road ``camera_height`` below camera k, or ``(None,
    n)`` where the road's plane is not found. ``road``: the gray pair and the warp's starting
    point (:class:`RoadInput`); ``K`` native; ``resized``: the gray pair already at
    ``cfg.track_width``, where the caller has it."""
    gray_k, gray_k1 = road.gray_k, road.gray_k1
    length_guess, plane = road.length_guess, road.plane
    cfg = cfg or RoadScaleConfig()
    K = np.asarray(K, dtype=np.float64)
    if 0 < cfg.track_width < gray_k.shape[1]:
        gray_k, gray_k1, K, exclude = _resized(gray_k, gray_k1, K, exclude, cfg.track_width,
                                               resized)
    t_unit = np.asarray(t_unit, dtype=np.float64)
    t_unit = t_unit / np.linalg.norm(t_unit)
    normal, h = plane[0], plane[1] / length_guess  # the guess's plane at unit baseline
    fit, count = None, 0
    for _ in range(cfg.passes):
        H_pred = predicted_road_homography(K, R, t_unit, normal, h)
        corridor = None
        if cfg.corridor > 0:
            curvature = path_curvature(R, normal, h, cfg) if cfg.follow_turn else 0.0
            corridor = corridor_mask(K, normal, cfg.corridor, _roi(gray_k.shape, cfg), curvature)
        pk, pk1 = road_corners(gray_k, gray_k1, H_pred, cfg, exclude, corridor)
        count = len(pk)
        if count < cfg.min_points:
            return None, count
        X = cv2.triangulatePoints(K @ np.c_[np.eye(3), np.zeros(3)], K @ np.c_[R, t_unit],
                                  pk.T, pk1.T)
        with np.errstate(divide="ignore", invalid="ignore"):
            X = (X[:3] / X[3]).T
        fit = fit_road_plane(X[X[:, 1] > 0], cfg)
        if fit is None:
            return None, count
        h, _, normal = fit  # the next pass warps with the road as measured
    return camera_height / fit[0], fit[1]
