"""Issue 22: a pair's translation length from the road plane (vo.inference.road_scale) and its
use by the geometric pose back-end."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from vo.inference.geometric import GeometricConfig, GeometricPose
from vo.inference.road_scale import (
    RoadScaleConfig,
    fit_road_plane,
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


def _render(tex: np.ndarray, R_w: np.ndarray, C_w: np.ndarray, height: float,
            ss: int = 3) -> np.ndarray:
    """The road ``y = height`` (frame-k coordinates, y down) seen by a camera at ``C_w`` with
    orientation ``R_w`` (camera -> frame k); above the horizon a flat gray. Rendered at ``ss``
    times the size and area-averaged down, as a lens and a sensor's pixels do (a point-sampled
    far road aliases, and its grain then moves between frames as no real road does)."""
    v, u = np.mgrid[0:H * ss, 0:W * ss].astype(np.float64)
    u, v = (u + 0.5) / ss - 0.5, (v + 0.5) / ss - 0.5
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R_w.T
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (height - C_w[1]) / rays[..., 1]
    X = C_w + lam[..., None] * rays
    hit = (lam > 0) & np.isfinite(lam)
    tu = ((X[..., 0] + 10.0) / CELL).astype(np.float32)
    tv = (X[..., 2] / CELL).astype(np.float32)
    img = cv2.remap(tex, tu, tv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=128)
    img[~hit] = 128
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return np.clip(img, 0, 255).astype(np.uint8)


def _rot_y(deg: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([0.0, math.radians(deg), 0.0]))[0]


def _pair(length: float, yaw_deg: float = 0.5, height: float = 1.65):
    """Frames k, k+1 of the road and the motion ``X_k+1 = R X_k + t`` between them."""
    tex = _texture()
    R_c = _rot_y(yaw_deg)                       # camera k+1's orientation in frame k
    C = np.array([0.02, 0.0, length])           # its centre in frame k (mostly forward)
    C *= length / np.linalg.norm(C)
    img_k = _render(tex, np.eye(3), np.zeros(3), height)
    img_k1 = _render(tex, R_c, C, height)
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
    got, n = road_length(img_k, img_k1, K, R, t / np.linalg.norm(t), 1.15 * length,
                         guess_plane, 1.65)
    assert n >= 50
    assert got == pytest.approx(length, rel=0.01)


def test_road_length_scales_with_the_camera_height_and_needs_the_road():
    """The answer is in the camera height's unit (twice the height, twice the length); a frame
    without texture in its bottom (no road corners) gives None."""
    img_k, img_k1, R, t = _pair(1.0)
    plane = (np.array([0.0, 1.0, 0.0]), 1.65)
    a, _ = road_length(img_k, img_k1, K, R, t, 1.0, plane, 1.65)
    b, _ = road_length(img_k, img_k1, K, R, t, 1.0, plane, 3.3)
    assert b == pytest.approx(2 * a, rel=1e-9)
    flat = np.full_like(img_k, 128)
    assert road_length(flat, flat, K, R, t, 1.0, plane, 1.65)[0] is None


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


def test_geometric_pose_uses_the_road_only_with_a_camera_height_and_a_weight():
    """With ``ground_scale_weight`` and the camera's height, each pair's length is pulled to the
    road's: on a rendered road with a network depth 30 % off in unit, the length comes out
    between the depth's and the truth's, the closer to the truth the larger the weight; the
    road's length is recorded and counted. Without the height (or at weight 0) nothing runs."""
    length = 1.0
    img_k, img_k1, R, t = _pair(length)
    T_true = np.eye(4)
    T_true[:3, :3], T_true[:3, 3] = R.T, -R.T @ t   # T_k_k+1
    v = np.mgrid[0:48, 0:160][0].astype(np.float64)
    Kd = K.copy()
    Kd[0] *= 160 / W
    Kd[1] *= 48 / H
    Kd[0, 2] = (K[0, 2] + 0.5) * 160 / W - 0.5
    Kd[1, 2] = (K[1, 2] + 0.5) * 48 / H - 0.5
    with np.errstate(divide="ignore"):
        depth = np.where(v > Kd[1, 2] + 1, 1.65 * Kd[1, 1] / (v - Kd[1, 2]), 80.0)
    depth = np.minimum(depth, 80.0) * 1.3  # the network's unit 30 % off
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
