"""One unit for a whole run: chaining the per-frame scale of a monocular depth network.

A monocular network's depth is up to scale, and with ``depth_normalisation="mean"`` each depth
map is divided by its own mean: frame k's depth is in units ``u_k`` ("the mean depth of frame
k"), and the translations of the triplet centred at k are in the same ``u_k`` (the losses tie
them together). Chaining those translations as if they shared one unit bends the trajectory's
scale with every change of the scene's mean depth (a truck passing, a wall ending).

The ratio ``r_k = u_k+1 / u_k`` is measured from the geometry itself: back-project frame k's
depth, move it into camera k+1 with the pair's motion, and compare the depth it lands at with
frame k+1's own depth there (the median of the per-pixel ratios, robust to occlusions and
moving objects). With the motion predicted by the triplet centred at k (in ``u_k``) this warps
k into k+1 (the *forward* estimate); with the one of the triplet centred at k+1 (in ``u_k+1``)
it warps k+1 into k (*backward*); both, when present, are averaged in log. Then
``g_k+1 = g_k r_k`` with ``g_first = 1``: multiplying frame k's depth and the translations of
the triplet centred at k by ``g_k`` puts everything into the first frame's unit (its mean
depth). Numpy only; the run engine (:mod:`vo.cli.run`) streams frames through :class:`ScaleChain`.

The ratios are unbiased only if the network's depth maps are: measured against the ground
truth on the held-out synthetic streets, the shipped network's ratio is low by ~0.45 % a pair
*even with ground-truth motion* (its depth maps compress the depth range), so the product
drifts (x0.4-0.6 over 150 frames) and the chained trajectory's Sim(3) ATE is worse than not
chaining at all. ``ground_anchor`` adds a second, drift-free measurement of each frame's unit
for road footage: the camera's height above the ground plane (a RANSAC plane fit to the bottom
of the depth map, :func:`ground_height`), which does not change while driving. Each frame's
log scale is then ``(1 - a) (log g_k-1 + log r_k) + a log(h_ref / h_k)``: the chain for the
short term, the height as anchor (``h_ref``: the first height found, in the run's unit).
Frames without a plane (no road in view, a wall, handheld footage) take the chain's step alone.
"""

from __future__ import annotations

import math

import numpy as np

from vo.common.camera import backproject

#: fewer valid warped pixels than this fraction of the image: no ratio (fall back to 1)
MIN_VALID_FRACTION = 0.02


#: the ratio is a median: it is taken over a regular grid of at most about this many source
#: pixels (every ``s``-th row and column, ``s = ceil(sqrt(H W / MAX_SAMPLES))``; 1 up to
#: 128x128, 2 at 416x128), which leaves the median where it was (see tests/test_scale_chain.py)
#: and makes the chain a quarter of its cost at the paper's size
MAX_SAMPLES = 16384

_RAYS: dict = {}


def sample_stride(H: int, W: int) -> int:
    """The grid step of :func:`warped_depth_ratio`'s source pixels for an (H, W) depth map."""
    return max(1, math.ceil(math.sqrt(H * W / MAX_SAMPLES)))


def _rays(K: np.ndarray, H: int, W: int, s: int = 1) -> tuple[np.ndarray, tuple]:
    """``K^-1 [u v 1]^T`` of every ``s``-th pixel of every ``s``-th row (3, N) and the (rows,
    cols) index of those pixels, computed once per K, size and step (a run asks for the same
    rays twice a frame; the same arithmetic as computing them each time)."""
    key = (K.tobytes(), H, W, s)
    hit = _RAYS.get(key)
    if hit is None:
        v, u = np.mgrid[0:H:s, 0:W:s]
        pix = np.stack([u.reshape(-1), v.reshape(-1), np.ones(u.size)])
        rays = np.linalg.inv(K) @ pix
        rays.setflags(write=False)
        if len(_RAYS) > 8:
            _RAYS.clear()
        hit = _RAYS[key] = (rays, (slice(0, H, s), slice(0, W, s)))
    return hit


def warped_depth_ratio(depth_src: np.ndarray, depth_dst: np.ndarray, T_dst_src: np.ndarray,
                       K: np.ndarray, stride: int | None = None) -> float | None:
    """``median(z_warped / depth_dst)`` over the pixels of ``depth_src`` that land in the image.

    depth_src, depth_dst (H, W) positive; T_dst_src (4, 4) maps points of the source camera
    (in the *source* depth's unit) into the destination camera; K (3, 3) of that image size.
    The ratio is ``u_dst / u_src`` (the destination's unit over the source's). None when fewer
    than :data:`MIN_VALID_FRACTION` of the pixels give a valid comparison. The source pixels
    are a grid of step ``stride`` (default :func:`sample_stride`; 1 = every pixel); the
    destination depth is read at full resolution.
    """
    depth_src, depth_dst = np.asarray(depth_src), np.asarray(depth_dst)
    if depth_src.ndim != 2 or depth_src.shape != depth_dst.shape:
        raise ValueError(f"depth maps must be (H, W) of one size, got {depth_src.shape} and "
                         f"{depth_dst.shape}")
    H, W = depth_src.shape
    s = sample_stride(H, W) if stride is None else int(stride)
    rays, grid = _rays(np.asarray(K, dtype=np.float64), H, W, s)
    z = depth_src[grid].reshape(-1).astype(np.float64)
    n = z.size
    X = rays * z
    Y = T_dst_src[:3, :3] @ X + T_dst_src[:3, 3:4]
    zd = Y[2]
    ok = np.isfinite(zd) & (zd > 1e-6) & np.isfinite(z) & (z > 0)
    proj = K @ Y[:, ok]
    uu = np.rint(proj[0] / proj[2]).astype(np.int64)
    vv = np.rint(proj[1] / proj[2]).astype(np.int64)
    inside = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
    if inside.sum() < MIN_VALID_FRACTION * n:
        return None
    d = depth_dst[vv[inside], uu[inside]].astype(np.float64)
    zw = zd[ok][inside]
    good = np.isfinite(d) & (d > 0)
    if good.sum() < MIN_VALID_FRACTION * n:
        return None
    ratio = float(np.exp(np.median(np.log(zw[good] / d[good]))))
    return ratio if math.isfinite(ratio) and ratio > 0 else None


#: ground_height: the bottom fraction of the image searched for the road
GROUND_FRACTION = 0.35
#: ... RANSAC hypotheses (a fixed seed: the same depth map gives the same height)
GROUND_ITERATIONS = 200
#: ... inlier distance, as a fraction of the plane's distance from the camera (its camera
#: height: a tiny plane through the nearest points of clutter cannot collect a consensus)
GROUND_TOLERANCE = 0.2
#: ... hypotheses are scored on at most about this many of the points (a regular subset; the
#: winner is refined on all of them): 25 ms -> ~2 ms a frame at 416x128
GROUND_SCORE_POINTS = 1024
#: ... a plane must hold at least this fraction of the searched points
GROUND_MIN_INLIERS = 0.2
#: ... and be within ~32 degrees of level (|n_y| >= 0.85, y pointing down in the camera)
GROUND_MIN_NORMAL_Y = 0.85


def ground_height(depth: np.ndarray, K: np.ndarray) -> float | None:
    """The camera's height above the ground plane, in ``depth``'s unit, or None
    (:func:`ground_plane`'s distance)."""
    plane = ground_plane(depth, K)
    return None if plane is None else plane[1]


def ground_plane(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, float] | None:
    """``(normal, h)``: the ground plane ``normal . X = h`` of a depth map (``normal`` (3,) unit,
    pointing down, +y; ``h`` the camera's height above it in ``depth``'s unit), or None.

    Back-projects every 2nd pixel of the bottom :data:`GROUND_FRACTION` of the image, fits a
    plane by RANSAC (3-point hypotheses, nearly level, below the camera; the largest consensus
    refined by least squares on all the points) and returns its distance from the camera
    centre. None when no plane holds :data:`GROUND_MIN_INLIERS` of the points."""
    depth = np.asarray(depth)
    H, W = depth.shape
    K = np.asarray(K, dtype=np.float64)
    v, u = np.mgrid[int(H * (1 - GROUND_FRACTION)):H:2, 0:W:2]
    z = depth[v, u].reshape(-1).astype(np.float64)
    u, v = u.reshape(-1), v.reshape(-1)
    ok = np.isfinite(z) & (z > 0)
    if ok.sum() < 30:
        return None
    z, u, v = z[ok], u[ok], v[ok]
    X = backproject(u, v, z, K)
    rng = np.random.default_rng(0)
    picks = rng.integers(0, len(X), size=(GROUND_ITERATIONS, 3))
    P0, P1, P2 = X[picks[:, 0]], X[picks[:, 1]], X[picks[:, 2]]
    n = np.cross(P1 - P0, P2 - P0)
    norm = np.linalg.norm(n, axis=1)
    good = norm > 1e-12
    n[good] /= norm[good, None]
    n *= np.where(n[:, 1:2] < 0, -1.0, 1.0)  # normals pointing down (+y), towards the road
    level = good & (n[:, 1] >= GROUND_MIN_NORMAL_Y)
    offs = -np.einsum("ij,ij->i", n, P0)  # plane: n . x + d = 0
    level &= offs < 0  # the camera (origin) above the plane: n . 0 + d < 0 with n down
    if not level.any():
        return None
    tol = GROUND_TOLERANCE * np.abs(offs[level])
    S = X[::max(1, len(X) // GROUND_SCORE_POINTS)]
    nl = n[level]
    # elementwise, not ``S @ nl.T``: a BLAS matrix product here wakes the BLAS library's own
    # threads, which then spin against torch's for the cores (vo-run 27 -> 45 ms a frame)
    res = S[:, 0:1] * nl[:, 0] + S[:, 1:2] * nl[:, 1] + S[:, 2:3] * nl[:, 2] + offs[level]
    counts = (np.abs(res) < tol).sum(axis=0)
    best = int(np.argmax(counts))
    if counts[best] < GROUND_MIN_INLIERS * len(S):
        return None
    nb, db = nl[best], offs[level][best]
    Q = X[np.abs(X[:, 0] * nb[0] + X[:, 1] * nb[1] + X[:, 2] * nb[2] + db) < tol[best]]
    c = Q.mean(axis=0)
    D = Q - c
    cov = np.array([[float(np.dot(D[:, i], D[:, j])) for j in range(3)] for i in range(3)])
    normal = np.linalg.eigh(cov)[1][:, 0]  # the least-variance direction
    if abs(normal[1]) < GROUND_MIN_NORMAL_Y:
        return None
    normal = -normal if normal[1] < 0 else normal
    h = abs(float(normal @ c))
    return (normal, h) if math.isfinite(h) and h > 0 else None


def pair_scale_ratio(depth_k: np.ndarray, depth_k1: np.ndarray, K: np.ndarray,
                     T_k_k1_unit_k: np.ndarray | None = None,
                     T_k_k1_unit_k1: np.ndarray | None = None) -> float | None:
    """``u_k+1 / u_k`` from the two frames' depths and whichever estimates of ``T_k_k+1`` exist.

    ``T_k_k1_unit_k``: the pair's motion with its translation in frame k's unit (from the
    triplet centred at k); ``T_k_k1_unit_k1``: in frame k+1's unit (from the one centred at
    k+1). Returns the geometric mean of the available estimates, or None if none is valid.
    """
    logs = []
    if T_k_k1_unit_k is not None:
        r = warped_depth_ratio(depth_k, depth_k1, np.linalg.inv(T_k_k1_unit_k), K)
        if r is not None:
            logs.append(math.log(r))
    if T_k_k1_unit_k1 is not None:
        r = warped_depth_ratio(depth_k1, depth_k, T_k_k1_unit_k1, K)  # = u_k / u_k+1
        if r is not None:
            logs.append(-math.log(r))
    if not logs:
        return None
    return math.exp(sum(logs) / len(logs))


def scaled_translation(T: np.ndarray, scale: float) -> np.ndarray:
    """``T`` (..., 4, 4) with its translation multiplied by ``scale``."""
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, 3] *= scale
    return out


class ScaleChain:
    """Streams the frames of a run in order and returns each frame's scale ``g_k``.

    ``start(depth_first)`` gives ``g = 1``; then, for each next frame,
    ``step(depth, T_fwd, T_bwd)`` with the motion of the pair (previous, this frame) in the
    previous frame's unit (``T_fwd``) and/or this frame's unit (``T_bwd``), either may be None.
    Multiply frame k's depth and the translations predicted in its unit by ``g_k``.
    ``enabled=False`` returns 1 for every frame (models whose depth is in one unit already).
    ``ground_anchor`` in (0, 1]: the weight of the camera-height measurement in each frame's
    log scale (module docstring); 0: the ratio chain alone.
    ``camera_height`` (metres, with ``ground_anchor > 0``): the unit is the metre. The camera's
    height above the road is ``camera_height`` instead of the first frame's measured height:
    the first frame's scale is set by it (``g_0 = camera_height / h_0``) where the road is in
    view, and every frame is pulled towards it by the anchor; footage whose first frame shows
    no road starts in the first frame's unit and converges to metres as the anchor pulls
    (``first_plane_index`` in :meth:`summary`: the run index of the first frame with a plane).
    """

    def __init__(self, K: np.ndarray, enabled: bool = True, ground_anchor: float = 0.0,
                 camera_height: float | None = None):
        if not 0.0 <= ground_anchor <= 1.0:
            raise ValueError(f"ground_anchor must be in [0, 1], got {ground_anchor!r}")
        if camera_height is not None:
            if not (math.isfinite(camera_height) and camera_height > 0):
                raise ValueError(f"camera_height must be a positive number of metres, got "
                                 f"{camera_height!r}")
            if not (enabled and ground_anchor > 0):
                raise ValueError("camera_height needs the ground-anchored chain (enabled, "
                                 "ground_anchor > 0)")
        self.K = np.asarray(K, dtype=np.float64)
        self.enabled = enabled
        self.ground_anchor = ground_anchor
        self.camera_height = camera_height
        self.scale = 1.0
        self.ratios: list[float] = []  # each frame's g_k / g_k-1 (the chain's or anchored)
        self.fallbacks = 0
        self.heights_found = 0
        self.ref_height: float | None = camera_height  # camera height in the run's unit
        self.heights: list[float] = []  # each measured height, in the run's unit (scaled)
        self.first_height_frame: int | None = None
        #: each anchored frame's ground plane in the run's unit, until taken (take_plane);
        #: kept only where a reader asks for them (keep_planes)
        self.planes: dict[int, tuple[np.ndarray, float]] = {}
        self.keep_planes = False
        self._frame = -1
        self._depth: np.ndarray | None = None

    def _anchored(self, depth: np.ndarray, scale: float) -> float:
        """``scale`` pulled towards what the camera height says (ground_anchor > 0)."""
        if self.ground_anchor <= 0:
            return scale
        plane = ground_plane(depth, self.K)
        if plane is None:
            return scale
        h = plane[1]
        self.heights_found += 1
        if self.first_height_frame is None:
            self.first_height_frame = self._frame
        if self.ref_height is None:
            self.ref_height = h * scale
            new = scale
        elif self._frame == 0:  # a given camera height sets the first frame's unit
            new = self.ref_height / h
        else:
            a = self.ground_anchor
            new = math.exp((1 - a) * math.log(scale) + a * math.log(self.ref_height / h))
        self.heights.append(h * new)
        if self.keep_planes:
            self.planes[self._frame] = (plane[0], h * new)
        return new

    def take_plane(self, index: int) -> tuple[np.ndarray, float] | None:
        """The ground plane ``(normal, h)`` of the run's frame ``index`` (0: the first) in the
        run's unit, as the anchor measured it (h: the camera height in that frame's scaled
        depth), or None where none was measured; each is handed out once (the geometric back-end
        reads it instead of fitting the same plane again)."""
        return self.planes.pop(index, None)

    def start(self, depth_first: np.ndarray) -> float:
        self._depth = np.asarray(depth_first)
        self._frame = 0
        self.scale = 1.0
        if self.enabled:  # the reference height, if the road is in view (metres: g_0 from it)
            self.scale = self._anchored(self._depth, 1.0)
        return self.scale

    def step(self, depth: np.ndarray, T_fwd: np.ndarray | None = None,
             T_bwd: np.ndarray | None = None) -> float:
        if self._depth is None:
            raise RuntimeError("ScaleChain.step before start")
        self._frame += 1
        if self.enabled:
            r = pair_scale_ratio(self._depth, depth, self.K, T_fwd, T_bwd)
            if r is None:
                r = 1.0
                self.fallbacks += 1
            new = self._anchored(np.asarray(depth), self.scale * r)
            self.ratios.append(new / self.scale)
            self.scale = new
        self._depth = np.asarray(depth)
        return self.scale

    def summary(self) -> dict:
        """What run.json records about the chaining."""
        r = np.asarray(self.ratios) if self.ratios else np.ones(1)
        g = np.concatenate([[1.0], np.cumprod(r)])
        return {"enabled": self.enabled, "pairs": len(self.ratios),
                "fallbacks": self.fallbacks, "final_scale": self.scale,
                "ratio_min": float(r.min()), "ratio_max": float(r.max()),
                "scale_range": float(g.max() / g.min()),
                "ground_anchor": self.ground_anchor, "ground_heights_found": self.heights_found,
                "ground_height": self.ref_height,
                "ground_height_median": (float(np.median(self.heights)) if self.heights
                                         else None),
                "camera_height": self.camera_height,
                "first_plane_index": self.first_height_frame}
