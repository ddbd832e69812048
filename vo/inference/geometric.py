"""Geometry on learned depth: each pair's ego-motion from correspondences (``vo-run --pose
geometric``), in the depth's unit by construction.

The paper's pose network is the weak link of the learned chain on real video; its depth is not.
The strongest learned monocular VO systems (DF-VO, Zhan et al. ICRA 2020 / 2021; D3VO, Yang et
al. CVPR 2020) keep the network for per-pixel depth and recover the pose by multi-view geometry.
This module does that with OpenCV, torch-free (numpy arrays in, 4x4 ``T_k_k+1`` out):

1. :func:`track_corners`: corners of frame k (:func:`detect_corners`: FAST bucketed over a grid,
   or Shi-Tomasi) tracked into frame k+1 by pyramidal Lucas-Kanade (frames wider than
   ``track_width``, 640 px, resized to it: KITTI at about half size), plus the previous pair's inliers carried on; no corner on the (dilated) instance
   masks of possibly-moving objects (the paper's semantics, used for geometry).
2. :func:`sample_depth`: the network's depth of frame k at each corner (bilinear on the network
   image's pixel grid; pixel centres on integers as :mod:`vo.method.geometry`).
3. :func:`essential_motion`: the 5-point essential matrix (Nister 2004) in MAGSAC++ (Barath et
   al. CVPR 2020), cheirality-checked, polished on its inliers by least squares of their Sampson
   distances (:func:`refine_essential`): rotation and the translation's direction from the
   correspondences alone, free of depth noise; each inlier triangulated at unit baseline.
4. The translation's length (:class:`GeometricPose`): the network's depth against the
   unit-baseline depths (DF-VO's scale recovery), fused with the 3-view relative scale of the
   corners the previous pair triangulated (classical monocular VO's scale propagation), so the
   depth fixes the unit and the tracks keep it steady from pair to pair.
5. :func:`pose_pnp`: where the parallax is too small for the essential matrix (a stopped car, a
   turn on the spot), PnP + RANSAC on the depth-back-projected corners, the network's motion its
   initial guess; where that fails too, the network's motion itself, counted as a fallback.

:class:`PoseInfo` says how each pair was obtained; :class:`PoseStats` sums them for
``run.json``'s ``pose`` section. Every default was chosen on KITTI 04, raw drive 0005 and
synthetic streets, never on a scored or held-out clip (``bench/bench_pose.py``,
docs/pose.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from vo.data.preprocess import scale_intrinsics
from vo.inference.road_scale import RoadInput, RoadScaleConfig, road_length
from vo.inference.scale import ground_plane
from vo.inference.tracking import (
    FrameCache,
    backproject_points,
    sample_depth,
    track_corners,
)
from vo.inference.two_view import (
    derotated_parallax,
    essential_motion,
    invert_T,
    pose_pnp,
    to_T,
)

__all__ = [
    "GeometricConfig",
    "GeometricPose",
    "PoseInfo",
    "PoseStats",
    "SolverCounts",
]

METHODS = ("auto", "pnp", "essential")


@dataclass(frozen=True)
class GeometricConfig:
    """Knobs of the geometric back-end; every default chosen on KITTI 04, raw drive 0005 and
    synthetic sequences (bench/bench_pose.py), never on a scored or held-out clip."""

    method: str = "auto"
    detector: str = "fast"        # corners of frame k: fast (bucketed) or gftt (Shi-Tomasi)
    fast_threshold: int = 20      # FAST's intensity threshold
    max_corners: int = 1000       # corners of frame k at most
    quality: float = 0.005        # corner quality relative to the strongest
    min_distance: int = 4         # pixels between corners (of the tracked size)
    lk_window: int = 11           # Lucas-Kanade window (pixels of the tracked size)
    lk_levels: int = 2            # pyramid levels above the tracked size
    track_width: int = 640        # frames wider than this are tracked resized to this width
    #                               (0: at native size). KITTI's 1226-1242 px at about half
    #                               size: on 04 / raw 0005 the same 5-frame ATE as native for a
    #                               third of the tracking cost; smaller frames stay as they are.
    #                               Native size was tried again: 04's rotation and direction
    #                               spread fall, but on raw 0005 the first pair's depth ratio
    #                               comes out 2.6x (path 1.89 of the truth against 1.09)
    fb_max_px: float = 0.0        # forward-backward track disagreement kept (0: no check;
    #                               RANSAC rejects the bad tracks as well at half the cost)
    redetect: str = "all"         # new corners over the whole frame ("all"), or only in the
    #                               grid cells no carried track occupies ("empty": the
    #                               windowed adjustment's track manager, long tracks first)
    ransac_px: float = 1.0        # RANSAC inlier threshold, native pixels
    min_inliers: int = 30         # fewer: the solver failed
    predict_tracks: bool = True   # Lucas-Kanade starts where the network's motion and depth
    #                               put each corner (else where it was)
    seed: int = 0                 # OpenCV's RNG for each RANSAC (else a pair's pose would
    #                               depend on every RANSAC the process ran before it)
    min_parallax_px: float = 2.0  # median de-rotated displacement the essential matrix needs
    mask_dilate_px: int = 7       # margin around possibly-moving objects' masks
    min_depth: float = 1e-3       # depth (run unit) below which a corner is not back-projected
    robust: str = "magsac"        # essential matrix estimator: magsac (OpenCV USAC) or ransac
    depth_scale_weight: float = 0.02 # the depth's weight in each pair's log scale: low, so
    #                               the tracks give the trajectory's shape and the depth its
    #                               unit over tens of pairs (04 / raw 0005 full trajectory,
    #                               SE(3) in metres: 0.53 / 1.04 m at 0.05, 0.31 / 0.33 m here;
    #                               5-frame ATE unchanged; 0.01: 0.39 / 0.60 m)
    min_carried: int = 20         # tracks carried from the previous pair that s_track needs
    max_carried: int = 500        # tracks carried at most (an even subset)
    min_triangulation_deg: float = 0.0  # rays meeting at less: the point gives no scale
    refine_essential: bool = True  # polish R, t on the inliers (Sampson distance)
    max_rotation_gap_deg: float = 2.0  # an essential matrix's rotation further than this
    #                                    from the network's and PnP's is not used (0: off)
    speed_gain: float = 0.3       # each pair's change of length (log) pulled towards the
    #                               predicted change (1: not at all): a prior on the speed
    speed_rate_gain: float = 0.5  # how fast the predicted change follows the measured ones
    #                               (an alpha-beta filter on the log length; 0: the prediction
    #                               is "no change", a constant-velocity prior, which holds back
    #                               70 % of every real speed change for good: the tracks carry
    #                               the run's unit on. Synthetic stop-and-go streets train1 /
    #                               train2 Sim(3) 6.5 / 7.1 -> 4.8 / 1.5 m; constant-speed 04 /
    #                               raw 0005 0.29 / 0.33 -> 0.32 / 0.50 m)

    ground_scale_weight: float = 0.1  # the road plane's weight in each pair's log length
    #                                   (vo.inference.road_scale; needs the camera's height in
    #                                   the run's unit: the ground-anchored scale chain's; 0:
    #                                   off). --camera-height 1.65, 04 / raw 0005: path / GT
    #                                   1.008 / 1.158 -> 0.994 / 1.041, Sim(3) 0.32 / 0.50 ->
    #                                   0.25 / 0.31 m; 04's 5-frame 0.0070 -> 0.0072 (the
    #                                   road's per-pair noise, 3 % on 04, 11 % on 0005's parked
    #                                   cars; 0.2-0.5: 5-frame 0.0077-0.0092)
    road_depth_weight: float = 0.005  # the depth's weight (depth_scale_weight's) in a pair
    #                                   whose road was measured: the road gives the unit, the
    #                                   depth only where the road is not seen (04 / 0005,
    #                                   with road_prior 1: SE(3) 0.31 / 0.44 -> 0.14 / 0.36 m,
    #                                   path 0.996 / 1.029 -> 0.999 / 1.014, 5-frame unchanged;
    #                                   0: 0.12 / 0.42 m; 0.01: 0.20 / 0.40 m; figures of the
    #                                   road over the whole bottom of the frame. The held-out
    #                                   07, scored once after: path 0.947 -> 0.922, its road
    #                                   short; with the road along the car's path, RoadScaleConfig
    #                                   .corridor: 0.990: docs/pose.md)
    road_prior: float = 1.0       # the unit a chain starts with (the depth's) is worth this
    #                               many road measurements: the road's gain is
    #                               max(ground_scale_weight, 1 / (1 + road_prior + n)) after n
    #                               along an unbroken chain (a running mean at first, then the
    #                               fixed weight), so a wrong starting unit is corrected in a
    #                               few pairs instead of ~1/weight (04 / 0005 Sim(3) 0.21 / 0.37
    #                               -> 0.12 / 0.36 m; 0: 0.12 / 0.37, 2: 0.14 / 0.35, 5: 0.18 /
    #                               0.37)
    road: RoadScaleConfig = field(default_factory=RoadScaleConfig)

    def __post_init__(self) -> None:
        for name in ("ground_scale_weight", "depth_scale_weight", "road_depth_weight"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if not self.road_prior >= 0.0:
            raise ValueError(f"road_prior must be >= 0, got {self.road_prior!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.redetect not in ("all", "empty"):
            raise ValueError(f"redetect must be all or empty, got {self.redetect!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class PoseInfo:
    """How one pair's motion was obtained."""

    source: str          # "essential", "pnp" or "network" (the fallback)
    tracked: int = 0     # correspondences after the forward-backward check
    inliers: int = 0     # RANSAC inliers of the solver used
    parallax_px: float = 0.0
    reason: str = ""     # why the network's motion was used, where it was
    scale_depth: float | None = None  # translation length from the network's depth
    scale_track: float | None = None  # from the previous pair's triangulated tracks
    scale_road: float | None = None   # from the road plane (vo.inference.road_scale)
    road_points: int = 0              # road corners on that plane


@dataclass
class SolverCounts:
    """What a geometric solver's run.json section counts: the fallbacks and why, and the
    median correspondences tracked and kept (:class:`PoseStats`, and the objects' stats of
    :mod:`vo.inference.geometric_objects`)."""

    fallbacks: int = 0
    fallback_reasons: dict = field(default_factory=dict)
    tracked_median: float | None = None
    inliers_median: float | None = None
    _tracked: list = field(default_factory=list, repr=False)
    _inliers: list = field(default_factory=list, repr=False)

    def _count(self, info, fallback: bool) -> None:
        if fallback:
            self.fallbacks += 1
            self.fallback_reasons[info.reason] = self.fallback_reasons.get(info.reason, 0) + 1
        self._tracked.append(info.tracked)
        self._inliers.append(info.inliers)

    def to_dict(self) -> dict:
        out = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        if self._tracked:
            out["tracked_median"] = float(np.median(self._tracked))
            out["inliers_median"] = float(np.median(self._inliers))
        return out


@dataclass
class PoseStats(SolverCounts):
    """Counts for run.json's ``pose``: how many pairs each source gave, the fallbacks and why."""

    pairs: int = 0
    sources: dict = field(default_factory=dict)
    road_scales: int = 0  # pairs whose length the road plane measured

    def add(self, info: PoseInfo) -> None:
        self.pairs += 1
        self.road_scales += info.scale_road is not None
        self.sources[info.source] = self.sources.get(info.source, 0) + 1
        self._count(info, info.source == "network")


def _median_ratio(num: np.ndarray, den: np.ndarray, min_count: int) -> float | None:
    """Median of ``num / den`` over the entries where both are finite and positive."""
    ok = np.isfinite(num) & np.isfinite(den) & (num > 0) & (den > 0)
    if ok.sum() < min_count:
        return None
    r = float(np.median(num[ok] / den[ok]))
    return r if np.isfinite(r) and r > 0 else None


# ------------------------------------------------------------------------------ the back-end


def _fuse(a: float | None, b: float | None, weight: float) -> float | None:
    """``a ** (1 - weight) * b ** weight`` (a weighted mean in log), or whichever is known."""
    if a is None or b is None:
        return b if a is None else a
    return math.exp((1 - weight) * math.log(a) + weight * math.log(b))


def _motion_prediction(depth_k: np.ndarray, native: tuple[int, int], K: np.ndarray,
                       T_k_k1: np.ndarray):
    """Where points of frame k land in k+1 under the motion ``T_k_k1`` and frame k's depth."""
    T_k1_k = invert_T(T_k_k1)

    def predict(pts: np.ndarray) -> np.ndarray:
        X = backproject_points(pts, sample_depth(depth_k, pts, native), K)
        X = X @ T_k1_k[:3, :3].T + T_k1_k[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = X @ K.T
            out = uv[:, :2] / uv[:, 2:]
        out[X[:, 2] <= 1e-6] = np.nan
        return out
    return predict


def _road_measure(frames: FrameCache, images: tuple, depth_k: np.ndarray, K: np.ndarray,
                  camera_height: float, cfg: RoadScaleConfig, exclude_k=None, plane=None):
    """The ``road`` function of :meth:`GeometricPose.solve` for ``images``, frames (k, k+1)
    (None where the network's depth shows no road plane to start the warp from); ``frames``
    gives their gray and resized versions; ``plane``: the depth's ground plane where the caller
    has it."""
    image_k, image_k1 = images
    h, w = depth_k.shape
    W, H = image_k.shape[1], image_k.shape[0]
    K = np.asarray(K, dtype=np.float64)
    if plane is None:
        # the depth map's pixels: u_net = (u + 0.5) w / W - 0.5, as sample_depth reads them
        plane = ground_plane(depth_k, scale_intrinsics(K, w / W, h / H))
    if plane is None:
        return None
    g0, g1 = frames.gray(image_k), frames.gray(image_k1)
    resized = None
    if 0 < cfg.track_width < W:
        resized = (frames.resized(image_k, cfg.track_width),
                   frames.resized(image_k1, cfg.track_width))

    def measure(R, t_unit, length_guess):
        return road_length(RoadInput(g0, g1, length_guess, plane), K, R, t_unit, camera_height,
                           cfg, exclude_k, resized)
    return measure


class _Lazy:
    """A value computed on first use (PnP, needed only where the essential matrix is not)."""

    def __init__(self, compute) -> None:
        self._compute, self._done, self._value = compute, False, None

    @property
    def value(self):
        if not self._done:
            self._value, self._done = self._compute(), True
        return self._value


def _rotation_gap_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle of ``R_a^T R_b`` in degrees."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


class GeometricPose:
    """The geometric pose back-end, streamed over a run's pairs in order.

    ``estimate(...)`` -> ``(T_k_k+1, PoseInfo)``, the pair's motion in the unit of the depth it
    is given. The translation's length is the product of two estimates, in log space
    ``(1 - a) log s_track + a log s_depth`` with ``a = cfg.depth_scale_weight``:

    - ``s_depth``: the network's depth of frame k against the depth triangulated at unit
      baseline (median ratio over the inliers): absolute, but as noisy as the network's
      per-frame unit (about 2 % a pair on KITTI 04);
    - ``s_track``: the depths the previous pair triangulated for the corners it tracked into
      frame k, against the unit-baseline depths of the same corners tracked on into k+1: the
      3-view relative scale of classical monocular VO, precise from pair to pair but drifting
      over many; the depth term pulls the drift back.

    Where the previous pair left no tracks (the first pair, after a fallback) ``s_depth``
    alone; where the essential matrix is ill posed (too little parallax: a stopped car, a turn
    on the spot) PnP on the depth-back-projected corners; where both fail, the network's
    motion (a counted fallback).
    """

    def __init__(self, cfg: GeometricConfig | None = None) -> None:
        self.cfg = cfg or GeometricConfig()
        self.stats = PoseStats()
        self._carry: tuple[np.ndarray, np.ndarray] | None = None  # (pts (M, 2), z (M,)) in k
        self._length: float | None = None  # the previous pair's translation length
        self._rate = 0.0  # the predicted change of log length from pair to pair
        self._frames = FrameCache()
        self._roads = 0  # road lengths fused along the current unbroken chain of tracks
        #: each carried track's id (a track keeps its id while it is tracked and an inlier)
        self._carry_ids: np.ndarray | None = None
        self._ids: np.ndarray | None = None  # the ids of the pair being solved
        self._next_id = 0
        #: the last pair's inlier tracks: (ids (N,), pixels in k (N, 2), in k+1 (N, 2), the
        #: network's depth in k (N,)), what a windowed adjustment reads; None: no inliers
        self.last_tracks: tuple | None = None

    def reset(self) -> None:
        """Forget the tracks carried into the next pair (a new, unrelated pair follows)."""
        self._carry = self._length = self._carry_ids = None
        self._roads = 0

    def estimate(self, image_k: np.ndarray, image_k1: np.ndarray, depth_k: np.ndarray,
                 K: np.ndarray, T_net_k_k1: np.ndarray, exclude_k: np.ndarray | None = None,
                 camera_height: float | None = None, ground=None) -> tuple[np.ndarray, PoseInfo]:
        """``image_k``, ``image_k1``: native uint8 frames (gray or RGB); ``depth_k`` (h, w):
        frame k's depth at the network's size, in the run's unit; ``K``: the native 3x3;
        ``T_net_k_k1``: the network's motion (PnP's initial guess and the fallback, same unit);
        ``exclude_k`` (H, W) bool: possibly-moving objects of frame k, left out;
        ``camera_height``: the camera's height above the road in the run's unit (the
        ground-anchored scale chain's), which the road plane's length needs
        (``cfg.ground_scale_weight > 0``); ``ground``: ``depth_k``'s ground plane ``(normal,
        h)`` where the caller has it (the scale chain's), else fitted here."""
        cfg = self.cfg
        carry, self._carry = self._carry, None
        carry_ids, self._carry_ids = self._carry_ids, None
        if carry is None:
            self._length = None
        seeds = carry[0] if carry is not None else None
        if seeds is not None and len(seeds) > cfg.max_carried:  # an even subset, in order
            keep = np.linspace(0, len(seeds) - 1, cfg.max_carried).round().astype(int)
            seeds, carry = seeds[keep], (seeds[keep], carry[1][keep])
            carry_ids = carry_ids[keep] if carry_ids is not None else None
        native = (image_k.shape[1], image_k.shape[0])
        predict = None
        if cfg.predict_tracks:
            predict = _motion_prediction(np.asarray(depth_k), native, np.asarray(K, float),
                                         np.asarray(T_net_k_k1, float))
        frames = self._frames
        resized = None
        if 0 < cfg.track_width < image_k.shape[1]:
            resized = (frames.resized(image_k, cfg.track_width),
                       frames.resized(image_k1, cfg.track_width))
        pts_k, pts_k1, seed_idx = track_corners(frames.gray(image_k), frames.gray(image_k1),
                                                cfg, exclude_k, seeds, predict, resized)
        z_net = sample_depth(depth_k, pts_k, native) if len(pts_k) else np.zeros(0)
        z_prev = np.full(len(pts_k), np.nan)
        if carry is not None and len(seed_idx):
            z_prev[seed_idx >= 0] = carry[1][seed_idx[seed_idx >= 0]]
        self._ids = self._new_ids(len(pts_k))
        if carry_ids is not None and len(seed_idx):
            self._ids[seed_idx >= 0] = carry_ids[seed_idx[seed_idx >= 0]]
        road = None
        if cfg.ground_scale_weight > 0 and camera_height is not None:
            road = _road_measure(frames, (image_k, image_k1), np.asarray(depth_k), K,
                                 camera_height, cfg.road, exclude_k, ground)
        return self.solve(pts_k, pts_k1, z_net, K, T_net_k_k1, z_prev, road)

    def solve(self, pts_k: np.ndarray, pts_k1: np.ndarray, z_k: np.ndarray, K: np.ndarray,
              T_net_k_k1: np.ndarray, z_prev: np.ndarray | None = None, road=None
              ) -> tuple[np.ndarray, PoseInfo]:
        """The pose of correspondences ``pts_k`` -> ``pts_k1`` (N, 2) with frame k's depth at
        them ``z_k`` (N,) (and, where known, their depth from the previous pair ``z_prev``,
        NaN elsewhere): what :meth:`estimate` does after tracking. ``road``: a function
        ``(R, t_unit, length_guess) -> (length or None, road corners)`` (the road plane's
        length, :func:`vo.inference.road_scale.road_length`), or None."""
        cfg = self.cfg
        K = np.asarray(K, dtype=np.float64)
        T_net = np.asarray(T_net_k_k1, dtype=np.float64)
        if z_prev is None:
            z_prev = np.full(len(pts_k), np.nan)
        info = PoseInfo(source="network", tracked=len(pts_k))
        if self._ids is None or len(self._ids) != len(pts_k):  # solve() called on its own
            self._ids = self._new_ids(len(pts_k))
        self.last_tracks = None
        T = None
        if len(pts_k) >= cfg.min_inliers:
            T = self._solve(pts_k, pts_k1, z_k, z_prev, K, T_net, info, road)
        else:
            info.reason = "too few tracked corners"
        if T is None:
            T, info.source = T_net.copy(), "network"
            info.reason = info.reason or "too few inliers"
        self.stats.add(info)
        self._ids = None
        return T, info

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        return ids

    def _keep_tracks(self, pts_k, pts_k1, z_net, inliers: np.ndarray) -> None:
        self.last_tracks = (self._ids[inliers], pts_k[inliers], pts_k1[inliers],
                            z_net[inliers])

    def _solve(self, pts_k, pts_k1, z_net, z_prev, K, T_net, info: PoseInfo, road=None):
        cfg = self.cfg
        pnp = _Lazy(lambda: self._pnp(pts_k, pts_k1, z_net, K, T_net))
        if cfg.method != "pnp":
            est = essential_motion(pts_k, pts_k1, K, cfg)
            if est is not None and self._implausible(est[0], T_net, pnp):
                info.reason = "essential matrix disagreed with the network and PnP"
                est = None
            if est is not None:
                R, t, good, z_unit = est
                info.parallax_px = derotated_parallax(pts_k[good], pts_k1[good], K, R)
                if cfg.method == "essential" or info.parallax_px >= cfg.min_parallax_px:
                    on_road = None if road is None else (lambda g, R=R, t=t: road(R, t, g))
                    scale = self._scale(z_net, z_prev, z_unit, info, on_road)
                    if scale is not None:
                        info.source, info.inliers = "essential", int(good.sum())
                        self._length = scale
                        self._carry_forward(pts_k1[good], z_unit[good] * scale, R, t * scale,
                                            K, pts_k[good], self._ids[good])
                        self._keep_tracks(pts_k, pts_k1, z_net, good)
                        return invert_T(to_T(R, scale * t))
        if cfg.method == "essential" or pnp.value is None:
            return None
        info.source, info.inliers = "pnp", int(pnp.value[1].sum())
        self._keep_tracks(pts_k, pts_k1, z_net, pnp.value[1])
        return pnp.value[0]

    def _pnp(self, pts_k, pts_k1, z_net, K, T_net):
        ok = np.isfinite(z_net) & (z_net > self.cfg.min_depth)
        T, inl = pose_pnp(backproject_points(pts_k[ok], z_net[ok], K), pts_k1[ok], K, T_net,
                          self.cfg)
        if T is None:
            return None
        inliers = np.zeros(len(pts_k), bool)
        inliers[np.flatnonzero(ok)[inl]] = True  # over every correspondence
        return T, inliers

    def _implausible(self, R_k1_k: np.ndarray, T_net: np.ndarray, pnp: _Lazy) -> bool:
        """An essential matrix whose rotation is further than ``cfg.max_rotation_gap_deg``
        from both the network's and PnP's (a wrong decomposition, or the corners of an
        unmasked moving object winning the consensus): PnP is used instead."""
        gap = self.cfg.max_rotation_gap_deg
        if gap <= 0 or _rotation_gap_deg(R_k1_k.T, T_net[:3, :3]) <= gap:
            return False
        return pnp.value is not None and _rotation_gap_deg(R_k1_k.T, pnp.value[0][:3, :3]) > gap

    def _scale(self, z_net, z_prev, z_unit, info: PoseInfo, road=None) -> float | None:
        cfg = self.cfg
        s_depth = _median_ratio(z_net, z_unit, cfg.min_inliers)
        s_track = _median_ratio(z_prev, z_unit, cfg.min_carried)
        info.scale_depth, info.scale_track = s_depth, s_track
        if s_track is None:
            self._roads = 0  # a new chain starts from the depth's unit
        scale = None
        if road is not None and (s_track is not None or s_depth is not None):
            guess = _fuse(s_track, s_depth, cfg.road_depth_weight)  # the road plane: absolute
            info.scale_road, info.road_points = road(guess)
            if info.scale_road is not None:
                w = max(cfg.ground_scale_weight, 1.0 / (1.0 + cfg.road_prior + self._roads))
                self._roads += 1
                scale = _fuse(guess, info.scale_road, w)
        if scale is None:
            scale = _fuse(s_track, s_depth, cfg.depth_scale_weight)
        if s_track is None or self._length is None:
            self._rate = 0.0  # only along unbroken tracks: a fallback resets the prior
        elif scale is not None:
            change = math.log(scale) - math.log(self._length)
            predicted = self._rate
            self._rate += cfg.speed_rate_gain * (change - predicted)
            scale = self._length * math.exp(predicted + cfg.speed_gain * (change - predicted))
        return scale

    def _carry_forward(self, pts_k1, z_k_scaled, R, t_scaled, K, pts_k, ids) -> None:
        """The inliers' depth in camera k+1 (``R X_k + t``), for the next pair's ``s_track``,
        and their track ids."""
        X_k = backproject_points(pts_k, z_k_scaled, K)
        z_k1 = (X_k @ R.T + t_scaled)[:, 2]
        ok = np.isfinite(z_k1) & (z_k1 > 0)
        self._carry = (pts_k1[ok], z_k1[ok])
        self._carry_ids = ids[ok]
