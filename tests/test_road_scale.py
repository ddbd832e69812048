"""Issue 22: a pair's translation length from the road plane (vo.inference.road_scale) and its
use by the geometric pose back-end."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from vo.inference.geometric import GeometricConfig, GeometricPose
from vo.inference.road_scale import (
    RoadInput,
    RoadScaleConfig,
    corridor_mask,
    fit_road_plane,
    heading_change,
    path_curvature,
    predicted_road_homography,
    road_length,
)

W, H = 640, 192
K = np.array([[300.0, 0.0, 319.5], [0.0, 300.0, 95.5], [0.0, 0.0, 1.0]])
CELL = 0.02  # metres a texel of the road's texture


def _texture(seed: int = 0) -> np.ndarray:
    """Asphalt-like grain: blurred noise at two scales, 20 m wide x 60 m long."""
    rng = np.random.default_rng(seed)
    fine = cv2.GaussianBlur(rng.uniform(0, 255, (3000, 1000)).astype(np.float32), (0, 0), 1.5)
    coarse = cv2.resize(rng.uniform(0, 255, (300, 100)).astype(np.float32), (1000, 3000))
    return np.clip(0.6 * fine + 0.4 * coarse, 0, 255).astype(np.float32)


def _sample(tex: np.ndarray, x: np.ndarray, z: np.ndarray, x0: float) -> np.ndarray:
    """``tex`` at the surface coordinates ``(x - x0, z)`` metres."""
    with np.errstate(invalid="ignore"):
        tu, tv = ((x - x0) / CELL).astype(np.float32), (z / CELL).astype(np.float32)
    return cv2.remap(tex, tu, tv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _render(tex: np.ndarray, R_w: np.ndarray, C_w: np.ndarray, height: float,
            ss: int = 3, kerb: tuple[float, float, np.ndarray] | None = None) -> np.ndarray:
    """The road ``y = height`` (frame-k coordinates, y down) seen by a camera at ``C_w`` with
    orientation ``R_w`` (camera -> frame k); above the horizon a flat gray. Rendered at ``ss``
    times the size and area-averaged down, as a lens and a sensor's pixels do (a point-sampled
    far road aliases, and its grain then moves between frames as no real road does).
    ``kerb`` ``(x, rise, texture)``: right of ``x`` a sidewalk ``rise`` above the road, its
    texture 2.5 times the road's contrast (tiles' edges outshine asphalt), and the kerb's face."""
    v, u = np.mgrid[0:H * ss, 0:W * ss].astype(np.float64)
    u, v = (u + 0.5) / ss - 0.5, (v + 0.5) / ss - 0.5
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R_w.T
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (height - C_w[1]) / rays[..., 1]
    X = C_w + lam[..., None] * rays
    hit = (lam > 0) & np.isfinite(lam)
    img = _sample(tex, X[..., 0], X[..., 2], -10.0)
    img[~hit] = 128
    if kerb is not None:
        kx, rise, side = kerb
        with np.errstate(divide="ignore", invalid="ignore"):
            ls = (height - rise - C_w[1]) / rays[..., 1]
            lf = (kx - C_w[0]) / rays[..., 0]
        S, F = C_w + ls[..., None] * rays, C_w + lf[..., None] * rays
        on_side = (ls > 0) & (S[..., 0] >= kx)
        on_face = ~on_side & hit & (X[..., 0] > kx) & (lf > 0)
        img[on_side] = (128 + 2.5 * (_sample(side, S[..., 0], S[..., 2], kx) - 128))[on_side]
        img[on_face] = 0.7 * _sample(side, F[..., 1], F[..., 2], -5.0)[on_face]
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return np.clip(img, 0, 255).astype(np.uint8)


def _rot_y(deg: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([0.0, math.radians(deg), 0.0]))[0]


def _pair(length: float, yaw_deg: float = 0.5, height: float = 1.65,
          kerb_x: float | None = None):
    """Frames k, k+1 of the road (with a 0.15 m kerb ``kerb_x`` to the right) and the motion
    ``X_k+1 = R X_k + t`` between them."""
    tex = _texture()
    kerb = None if kerb_x is None else (kerb_x, 0.15, _texture(seed=7))
    R_c = _rot_y(yaw_deg)                       # camera k+1's orientation in frame k
    C = np.array([0.02, 0.0, length])           # its centre in frame k (mostly forward)
    C *= length / np.linalg.norm(C)
    img_k = _render(tex, np.eye(3), np.zeros(3), height, kerb=kerb)
    img_k1 = _render(tex, R_c, C, height, kerb=kerb)
    R = R_c.T
    t = -R @ C
    return img_k, img_k1, R, t


@pytest.mark.parametrize("length", [0.6, 1.2])
def test_road_length_is_the_true_length_on_a_rendered_road(length):
    """Start the warp 15 % off the length and 2 deg off the plane's pitch: the road's corners,
    triangulated at unit baseline, put the plane at a distance that gives the true length
    (within 1 %)."""
    img_k, img_k1, R, t = _pair(length)
    pitch = math.radians(2.0)
    guess_plane = (np.array([0.0, math.cos(pitch), math.sin(pitch)]), 1.5)
    got, n = road_length(RoadInput(img_k, img_k1, 1.15 * length, guess_plane), K, R,
                         t / np.linalg.norm(t), 1.65)
    assert n >= 50
    assert got == pytest.approx(length, rel=0.01)


@pytest.mark.parametrize("length", [0.6, 1.2])
def test_a_sidewalk_beside_the_road_does_not_shorten_the_length(length):
    """A 0.15 m kerb 4 m to the right and a sidewalk of sharper texture beyond it: measured in
    the corridor along the car's path the length is the true one (within 1 %); searched over
    the whole bottom of the frame, the sidewalk's corners tilt the plane and the length comes
    out short (what the corridor is for)."""
    img_k, img_k1, R, t = _pair(length, kerb_x=4.0)
    plane = (np.array([0.0, 1.0, 0.0]), 1.65)
    t_unit = t / np.linalg.norm(t)
    got, n = road_length(RoadInput(img_k, img_k1, 1.15 * length, plane), K, R, t_unit, 1.65)
    assert n >= 50
    assert got == pytest.approx(length, rel=0.01)
    wide, _ = road_length(RoadInput(img_k, img_k1, 1.15 * length, plane), K, R, t_unit, 1.65,
                          RoadScaleConfig(corridor=0))
    assert wide < 0.985 * length


def test_the_corridor_follows_the_turn():
    """Straight: the pixels whose road point is within the half width (in camera heights) of the
    camera's line, none above the horizon. Bent by a right turn: the near corridor's middle
    moves right, as the arc through the camera does (its lateral offset ``(1 - sqrt(1 - (k
    z)^2)) / k`` at distance z), and the heading change of a right turn is positive."""
    roi = (0, H, 0, W)
    n = np.array([0.0, 1.0, 0.0])
    straight = corridor_mask(K, n, 1.0, roi)
    assert not straight[: int(K[1, 2])].any()
    row = H - 1                                  # the road 1.65 * 300 / 96.5 = 5.1 m ahead
    z = 300.0 / (row - K[1, 2])                  # in camera heights
    cols = np.nonzero(straight[row])[0]
    lateral = (cols - K[0, 2]) / 300.0 * z       # camera heights
    assert lateral.min() == pytest.approx(-1.0, abs=0.02)
    assert lateral.max() == pytest.approx(1.0, abs=0.02)
    k = 0.15                                     # a 6.7-height radius to the right
    bent = np.nonzero(corridor_mask(K, n, 1.0, roi, curvature=k)[row])[0]
    middle = ((bent.min() + bent.max()) / 2 - K[0, 2]) / 300.0 * z
    assert middle == pytest.approx((1 - math.sqrt(1 - (k * z) ** 2)) / k, abs=0.05)
    right = _rot_y(3.0).T                        # camera k+1 turned 3 deg towards +x
    assert heading_change(right, n) == pytest.approx(math.radians(3.0), rel=1e-6)
    assert heading_change(right.T, n) == pytest.approx(-math.radians(3.0), rel=1e-6)
    cfg = RoadScaleConfig()
    # 3 deg over a baseline of half a plane distance (0.8 m at 1.65 m): the road 2 baselines
    # below, a radius of 9.5 plane distances; over 0.08 m (20 baselines below) the radius would
    # be 0.95: bounded to a car's tightest turn
    assert path_curvature(right, n, 2.0, cfg) == pytest.approx(2 * math.radians(3.0))
    assert path_curvature(right, n, 20.0, cfg) == pytest.approx(1 / cfg.min_turn_radius)
    assert path_curvature(right.T, n, 20.0, cfg) == pytest.approx(-1 / cfg.min_turn_radius)


def test_road_length_scales_with_the_camera_height_and_needs_the_road():
    """The answer is in the camera height's unit (twice the height, twice the length); a frame
    without texture in its bottom (no road corners) gives None."""
    img_k, img_k1, R, t = _pair(1.0)
    plane = (np.array([0.0, 1.0, 0.0]), 1.65)
    a, _ = road_length(RoadInput(img_k, img_k1, 1.0, plane), K, R, t, 1.65)
    b, _ = road_length(RoadInput(img_k, img_k1, 1.0, plane), K, R, t, 3.3)
    assert b == pytest.approx(2 * a, rel=1e-9)
    flat = np.full_like(img_k, 128)
    assert road_length(RoadInput(flat, flat, 1.0, plane), K, R, t, 1.65)[0] is None


def test_predicted_homography_maps_a_road_point():
    R, t = _rot_y(-1.0), np.array([0.05, 0.0, -1.0])
    n, h = np.array([0.0, 1.0, 0.0]), 1.65
    X = np.array([1.0, h, 8.0])                 # on the plane n . X = h
    Hm = predicted_road_homography(K, R, t, n, h)
    x = Hm @ (K @ X / X[2])
    Y = R @ X + t
    np.testing.assert_allclose(x[:2] / x[2], (K @ Y)[:2] / Y[2], atol=1e-9)


def test_fit_road_plane_ignores_a_car_and_refuses_a_wall():
    rng = np.random.default_rng(1)
    road = np.c_[rng.uniform(-4, 4, 120), np.full(120, 1.65), rng.uniform(4, 30, 120)]
    road[:, 1] += rng.normal(0, 0.005, 120)
    car = np.c_[rng.uniform(1, 3, 80), rng.uniform(0.3, 1.4, 80), rng.uniform(6, 9, 80)]
    cfg = RoadScaleConfig()
    h, inliers, normal = fit_road_plane(np.r_[road, car], cfg)
    assert h == pytest.approx(1.65, rel=0.01) and 110 <= inliers <= 125
    assert normal[1] > 0.999
    wall = np.c_[np.full(100, 3.0), rng.uniform(-2, 1.6, 100), rng.uniform(4, 30, 100)]
    assert fit_road_plane(wall, cfg) is None
    assert fit_road_plane(road[:10], cfg) is None


def test_the_refits_untilt_a_plane_a_kerb_leant_on():
    """Exact road points near the car and, farther out, a sidewalk 0.15 m up within the RANSAC's
    tolerance of a slightly tilted plane: the first least squares leans on the sidewalk, the
    refits at half the tolerance each time come back to the road."""
    rng = np.random.default_rng(2)
    road = np.c_[rng.uniform(-3, 3, 150), np.full(150, 1.65), rng.uniform(6, 14, 150)]
    side = np.c_[rng.uniform(4.5, 9, 40), np.full(40, 1.50), rng.uniform(12, 22, 40)]
    X = np.r_[road, side]
    h, _, _ = fit_road_plane(X, RoadScaleConfig())
    assert h == pytest.approx(1.65, rel=0.002)
    h0, _, _ = fit_road_plane(X, RoadScaleConfig(refits=0))
    assert abs(h0 / 1.65 - 1) > 0.005


def test_geometric_pose_uses_the_road_only_with_a_camera_height_and_a_weight():
    """With ``ground_scale_weight`` and the camera's height, each pair's length is pulled to the
    road's: on a rendered road with a network depth 30 % off in unit, the length comes out
    between the depth's and the truth's, the closer to the truth the larger the weight; the
    road's length is recorded and counted. Without the height (or at weight 0) nothing runs."""
    length = 1.0
    img_k, img_k1, R, t = _pair(length)
    T_true = np.eye(4)
    T_true[:3, :3], T_true[:3, 3] = R.T, -R.T @ t   # T_k_k+1
    depth, _ = _road_depth(1.3)  # the network's unit 30 % off
    lengths = {}
    for w in (0.0, 0.5, 1.0):
        be = GeometricPose(GeometricConfig(method="essential", ground_scale_weight=w,
                                           min_parallax_px=0.0))
        T, info = be.estimate(img_k, img_k1, depth, K, T_true, camera_height=1.65)
        assert info.source == "essential"
        lengths[w] = np.linalg.norm(T[:3, 3])
        if w == 0.0:
            assert info.scale_road is None and be.stats.road_scales == 0
        else:
            assert info.scale_road == pytest.approx(length, rel=0.02)
            assert be.stats.to_dict()["road_scales"] == 1
    assert lengths[0.0] > 1.2 * length
    assert abs(lengths[1.0] - length) < 0.02 * length
    assert lengths[1.0] < lengths[0.5] < lengths[0.0]
    be = GeometricPose(GeometricConfig(method="essential", ground_scale_weight=1.0))
    _, info = be.estimate(img_k, img_k1, depth, K, T_true)  # no camera height: no road
    assert info.scale_road is None


def _road_depth(scale: float = 1.3):
    """The rendered road's depth at 160x48 (the network's size) in a unit ``scale`` off, and
    that size's intrinsics."""
    v = np.mgrid[0:48, 0:160][0].astype(np.float64)
    Kd = K.copy()
    Kd[0] *= 160 / W
    Kd[1] *= 48 / H
    Kd[0, 2] = (K[0, 2] + 0.5) * 160 / W - 0.5
    Kd[1, 2] = (K[1, 2] + 0.5) * 48 / H - 0.5
    with np.errstate(divide="ignore"):
        depth = np.where(v > Kd[1, 2] + 1, 1.65 * Kd[1, 1] / (v - Kd[1, 2]), 80.0)
    return np.minimum(depth, 80.0) * scale, Kd


def test_the_road_starts_from_the_scale_chains_plane_not_a_second_fit(monkeypatch):
    """The anchored scale chain fits each frame's ground plane; with ``keep_planes`` it hands
    that plane over once, in the run's unit (the camera height in the scaled depth), and the
    back-end's road then fits none of its own: the same length as fitting it itself."""
    from vo.inference import geometric
    from vo.inference.scale import ScaleChain, ground_plane

    depth, Kd = _road_depth()
    chain = ScaleChain(Kd, enabled=True, ground_anchor=0.1, camera_height=1.65)
    chain.keep_planes = True
    g = chain.start(depth)
    normal, h = chain.take_plane(0)
    own = ground_plane((depth * g).astype(np.float32), Kd)
    np.testing.assert_allclose(normal, own[0], atol=1e-6)
    assert h == pytest.approx(own[1], rel=1e-6) and h == pytest.approx(1.65, rel=1e-6)
    assert chain.take_plane(0) is None                  # handed out once
    quiet = ScaleChain(Kd, enabled=True, ground_anchor=0.1, camera_height=1.65)
    quiet.start(depth)
    assert quiet.take_plane(0) is None                  # nobody asked: nothing kept

    img_k, img_k1, R, t = _pair(1.0)
    T_true = np.eye(4)
    T_true[:3, :3], T_true[:3, 3] = R.T, -R.T @ t
    cfg = GeometricConfig(method="essential", ground_scale_weight=1.0, min_parallax_px=0.0)
    _, fitted = GeometricPose(cfg).estimate(img_k, img_k1, depth * g, K, T_true,
                                            camera_height=1.65)

    def refuse(*_args, **_kwargs):
        raise AssertionError("the road fitted the depth's ground plane a second time")

    monkeypatch.setattr(geometric, "ground_plane", refuse)
    _, shared = GeometricPose(cfg).estimate(img_k, img_k1, depth * g, K, T_true,
                                            camera_height=1.65, ground=(normal, h))
    assert shared.scale_road == pytest.approx(fitted.scale_road, rel=1e-3)


def test_ground_scale_weight_is_checked():
    with pytest.raises(ValueError, match="ground_scale_weight"):
        GeometricConfig(ground_scale_weight=1.5)


def _chain_units(cfg: GeometricConfig, pairs: int, break_at: int | None = None) -> list[float]:
    """The unit (length / true length) of each pair of a straight drive of exact
    correspondences, the network's depth 30 % long, the road measuring the true length: the
    tracks carried into each pair hold the depth in the unit the previous pair left (as
    ``estimate`` carries them), except after ``break_at`` (no tracks: a new chain)."""
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-12, 12, 400), rng.uniform(-2.0, 1.5, 400),
                         rng.uniform(6, 40, 400)])
    R, t = _rot_y(0.3).T, np.array([0.0, 0.0, -1.0])  # X_k+1 = R X_k + t: 1 m forward
    T_net = np.eye(4)
    T_net[:3, :3], T_net[:3, 3] = R.T, -R.T @ t

    def project(P):
        p = P @ K.T
        return p[:, :2] / p[:, 2:]

    be = GeometricPose(cfg)
    road = lambda R_, t_, guess: (1.0, 50)
    units, unit = [], None
    for j in range(pairs):
        z_prev = np.full(len(X), np.nan) if unit is None or j == break_at else X[:, 2] * unit
        T, info = be.solve(project(X), project(X @ R.T + t), 1.3 * X[:, 2], K, T_net, z_prev,
                           road)
        assert info.source == "essential" and info.scale_road == 1.0
        unit = float(np.linalg.norm(T[:3, 3]))
        units.append(unit)
    return units


def test_the_road_corrects_a_chain_s_starting_unit_within_a_few_pairs():
    """A chain starts in the depth's unit (here 30 % long); the road's gain starts as a running
    mean (``road_prior`` measurements' worth for the starting unit), so the unit is within 8 %
    of the truth after 6 pairs, where a fixed gain of 0.1 leaves it > 15 % long; a chain that
    breaks (no tracks) starts its running mean again."""
    cfg = {"method": "essential", "min_parallax_px": 0.0, "ground_scale_weight": 0.1}
    warm = _chain_units(GeometricConfig(**cfg, road_prior=1.0), 12)
    fixed = _chain_units(GeometricConfig(**cfg, road_prior=1e9), 12)
    assert warm[0] == pytest.approx(math.sqrt(1.3), rel=0.01)   # gain 1/2 on the first
    assert fixed[0] == pytest.approx(1.3 ** 0.9, rel=0.01)      # gain 0.1
    assert abs(warm[5] - 1.0) < 0.08 and fixed[5] > 1.15
    assert abs(warm[-1] - 1.0) < abs(fixed[-1] - 1.0)
    broken = _chain_units(GeometricConfig(**cfg, road_prior=1.0), 12, break_at=6)
    assert broken[6] == pytest.approx(math.sqrt(1.3), rel=0.01)  # the depth's unit, gain 1/2
    assert abs(broken[-1] - 1.0) < 0.08


def test_road_weights_are_checked():
    for bad in ({"road_depth_weight": -0.1}, {"depth_scale_weight": 2.0},
                {"road_prior": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            GeometricConfig(**bad)
