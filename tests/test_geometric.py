"""The geometric pose back-end (vo.inference.geometric, vo-run --pose geometric): solvers exact on exact
correspondences, robust to depth noise and outliers, moving objects left out, fallbacks
counted, the run's unit carried by the depth."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from vo.inference.geometric import GeometricConfig, GeometricPose
from vo.inference.tracking import backproject_points, sample_depth, track_corners
from vo.inference.two_view import essential_motion, pose_pnp

K = np.array([[300.0, 0.0, 200.0], [0.0, 300.0, 75.0], [0.0, 0.0, 1.0]])
W, H = 400, 150


def _T(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rotvec, float))[0]
    T[:3, 3] = t
    return T


def _rot_err_deg(A: np.ndarray, B: np.ndarray) -> float:
    dR = A[:3, :3].T @ B[:3, :3]
    return math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))


def _project(X_cam: np.ndarray) -> np.ndarray:
    uv = (K @ X_cam.T).T
    return uv[:, :2] / uv[:, 2:]


# A street-like world: road (y = 1.5), two facades (x = -/+6) and a far wall (z = 60), each
# textured with random grey cells (corners everywhere); a box "car" that may move on its own.
def _texture(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    ia, ib = np.floor(a / 0.4).astype(np.int64), np.floor(b / 0.4).astype(np.int64)
    h = (ia * 73856093) ^ (ib * 19349663) ^ seed
    return (h % 251).astype(np.float64) / 250.0


def _render(T_w_c: np.ndarray, car: np.ndarray | None = None, ss: int = 2):
    """(image uint8 (H, W), depth (H, W), car mask (H, W) bool) of camera ``T_w_c``;
    ``car`` the box's corner-min position in the world (2 x 1.5 x 4 m), supersampled."""
    us, vs = np.meshgrid((np.arange(W * ss) + 0.5) / ss - 0.5, (np.arange(H * ss) + 0.5) / ss - 0.5)
    rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us)], -1)
    R, o = T_w_c[:3, :3], T_w_c[:3, 3]
    d = rays @ R.T  # world direction per unit of camera depth
    best = np.full(us.shape, np.inf)
    val = np.zeros(us.shape)
    hit_car = np.zeros(us.shape, bool)
    planes = [(1, 1.5, 0, 2, 1), (0, -6.0, 1, 2, 2), (0, 6.0, 1, 2, 3), (2, 60.0, 0, 1, 4)]
    for axis, c, ta, tb, seed in planes:
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (c - o[axis]) / d[..., axis]
        p = o + d * z[..., None]
        ok = (z > 0.1) & (z < best)
        best = np.where(ok, z, best)
        val = np.where(ok, _texture(p[..., ta], p[..., tb], seed), val)
    if car is not None:
        lo, hi = car, car + np.array([2.0, 1.5, 4.0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (lo - o) / d, (hi - o) / d
        tn = np.minimum(t0, t1).max(-1)
        tf = np.maximum(t0, t1).min(-1)
        ok = (tn <= tf) & (tn > 0.1) & (tn < best)
        p = o + d * tn[..., None]
        face = np.argmin(np.abs(np.stack([p - lo, p - hi], -1)).min(-1), -1)
        a = np.where(face == 0, p[..., 1], p[..., 0])
        b = np.where(face == 2, p[..., 1], p[..., 2])
        best = np.where(ok, tn, best)
        val = np.where(ok, _texture(a * 1.5, b * 1.5, 9), val)
        hit_car |= ok
    img = val.reshape(H, ss, W, ss).mean((1, 3))
    depth = best.reshape(H, ss, W, ss).max((1, 3))
    mask = hit_car.reshape(H, ss, W, ss).any((1, 3))
    return (img * 255).round().astype(np.uint8), depth, mask


# ------------------------------------------------------------------------- the solvers


def _scene_points(n: int, rng) -> np.ndarray:
    return np.c_[rng.uniform(-8, 8, n), rng.uniform(-2, 1.5, n), rng.uniform(5, 40, n)]


def test_pnp_and_essential_are_exact_on_exact_correspondences():
    rng = np.random.default_rng(0)
    X_k = _scene_points(400, rng)
    T_k_k1 = _T([0.01, -0.03, 0.005], [0.1, -0.02, 1.3])
    T_k1_k = np.linalg.inv(T_k_k1)
    X_k1 = X_k @ T_k1_k[:3, :3].T + T_k1_k[:3, 3]
    pts_k, pts_k1 = _project(X_k), _project(X_k1)
    cfg = GeometricConfig()
    T_pnp, inl = pose_pnp(X_k, pts_k1, K, np.eye(4), cfg)
    assert inl.all()
    np.testing.assert_allclose(T_pnp, T_k_k1, atol=1e-6)
    R, t, good, z_unit = essential_motion(pts_k, pts_k1, K, cfg)
    assert good.mean() > 0.95
    # exact up to the 5-point solver's polishing (a few 1e-6 on the unit direction)
    np.testing.assert_allclose(R, T_k1_k[:3, :3], atol=1e-5)
    np.testing.assert_allclose(t, T_k1_k[:3, 3] / np.linalg.norm(T_k1_k[:3, 3]), atol=2e-5)
    # the unit-baseline depth times the true baseline is the true depth
    np.testing.assert_allclose(z_unit[good] * np.linalg.norm(T_k1_k[:3, 3]), X_k[good, 2],
                               rtol=2e-4)


def test_solvers_hold_with_noisy_depth_and_30_percent_outliers():
    rng = np.random.default_rng(1)
    n = 600
    X_k = _scene_points(n, rng)
    T_k_k1 = _T([0.0, 0.02, 0.0], [0.05, 0.0, 1.2])
    T_k1_k = np.linalg.inv(T_k_k1)
    pts_k = _project(X_k) + rng.normal(0, 0.2, (n, 2))
    pts_k1 = _project(X_k @ T_k1_k[:3, :3].T + T_k1_k[:3, 3]) + rng.normal(0, 0.2, (n, 2))
    bad = rng.random(n) < 0.3
    pts_k1[bad] = np.c_[rng.uniform(0, W, bad.sum()), rng.uniform(0, H, bad.sum())]
    z_noisy = X_k[:, 2] * np.exp(rng.normal(0, 0.05, n))  # 5 % depth noise
    be = GeometricPose(GeometricConfig(method="essential", depth_scale_weight=1.0))
    T, info = be.solve(pts_k, pts_k1, z_noisy, K, np.eye(4))
    assert info.source == "essential"
    assert _rot_err_deg(T, T_k_k1) < 0.1  # 0.2 px noise; the exact case is tested above
    assert np.linalg.norm(T[:3, 3] - T_k_k1[:3, 3]) < 0.03 * np.linalg.norm(T_k_k1[:3, 3])
    ok = np.isfinite(z_noisy)
    T_pnp, inl = pose_pnp(backproject_points(pts_k[ok], z_noisy[ok], K), pts_k1[ok], K,
                          np.eye(4), GeometricConfig(ransac_px=2.0))
    assert T_pnp is not None and not inl[bad].any() or inl[bad].mean() < 0.02
    assert _rot_err_deg(T_pnp, T_k_k1) < 0.2
    assert np.linalg.norm(T_pnp[:3, 3] - T_k_k1[:3, 3]) < 0.05


def test_sample_depth_reads_the_network_pixel_grid():
    depth = np.arange(32 * 16, dtype=np.float32).reshape(16, 32)
    # native 128x64 squeezed to 32x16: native pixel centre (1.5, 1.5) is network pixel (0, 0)
    z = sample_depth(depth, np.array([[1.5, 1.5], [5.5, 9.5]]), (128, 64))
    np.testing.assert_allclose(z, [depth[0, 0], depth[2, 1]])


# ------------------------------------------------------------ the back-end on rendered frames


@pytest.fixture(scope="module")
def street():
    T_w_0 = np.eye(4)
    T_0_1 = _T([0.0, 0.01, 0.0], [0.0, 0.0, 1.0])
    car0 = np.array([-2.6, 0.0, 7.0])
    car1 = car0 + np.array([0.0, 0.0, 2.5])  # a fast car: 2.5 m a frame against our 1 m
    img0, d0, m0 = _render(T_w_0, car0)
    img1, d1, m1 = _render(T_w_0 @ T_0_1, car1)
    return {"img": (img0, img1), "depth": (d0, d1), "mask": (m0, m1), "T_0_1": T_0_1}


def test_backend_recovers_the_motion_with_ground_truth_depth(street):
    img0, img1 = street["img"]
    be = GeometricPose()
    T, info = be.estimate(img0, img1, street["depth"][0], K, np.eye(4), street["mask"][0])
    assert info.source == "essential"
    # the rendered frames' corners track to ~0.2 px (texture aliasing): a few % of scale
    assert _rot_err_deg(T, street["T_0_1"]) < 0.1
    np.testing.assert_allclose(T[:3, 3], street["T_0_1"][:3, 3], atol=0.04)


def test_moving_car_pixels_are_left_out(street, monkeypatch):
    img0, img1 = street["img"]
    mask = street["mask"][0]
    assert mask.mean() > 0.1  # the car is a large part of the frame
    pts0, _pts1, _ = track_corners(img0, img1, GeometricConfig(), mask)
    iu, iv = pts0[:, 0].round().astype(int), pts0[:, 1].round().astype(int)
    assert not mask[iv, iu].any()
    # with the mask no corner of the car is tracked and PnP keeps the ego-motion
    pts_all, _pts1_all, _ = track_corners(img0, img1, GeometricConfig())
    on_car = mask[pts_all[:, 1].round().astype(int), pts_all[:, 0].round().astype(int)]
    assert on_car.sum() >= 15  # without the mask the car would be tracked
    # What PnP is given: RANSAC rejects this car's few corners either way (unmasked the pose
    # is 0.006 m off, masked 0.010 m), so the pose cannot tell the two apart; its input can.
    from vo.inference import geometric

    seen: list[np.ndarray] = []

    def recording_pnp(points_k, pts_k1, K_, T_init, cfg):
        seen.append(points_k.copy())
        return real_pnp(points_k, pts_k1, K_, T_init, cfg)

    real_pnp = geometric.pose_pnp
    monkeypatch.setattr(geometric, "pose_pnp", recording_pnp)

    def car_points_given(exclude) -> int:
        seen.clear()
        GeometricPose(GeometricConfig(method="pnp")).estimate(
            img0, img1, street["depth"][0], K, np.eye(4), exclude)
        assert len(seen) == 1
        uv = _project(seen[0]).round().astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        return int(mask[uv[inside, 1], uv[inside, 0]].sum())

    assert car_points_given(mask) == 0
    assert car_points_given(None) >= 15
    T_masked, info = GeometricPose(GeometricConfig(method="pnp")).estimate(
        img0, img1, street["depth"][0], K, np.eye(4), mask)
    assert info.source == "pnp"
    assert np.linalg.norm(T_masked[:3, 3] - street["T_0_1"][:3, 3]) < 0.05


def test_depth_sets_the_unit_of_the_translation(street):
    img0, img1 = street["img"]
    T1, _ = GeometricPose().estimate(img0, img1, street["depth"][0], K, np.eye(4),
                                     street["mask"][0])
    T3, _ = GeometricPose().estimate(img0, img1, 3.0 * street["depth"][0], K, np.eye(4),
                                     street["mask"][0])
    np.testing.assert_allclose(T3[:3, 3], 3.0 * T1[:3, 3], rtol=1e-6)
    np.testing.assert_allclose(T3[:3, :3], T1[:3, :3], atol=1e-9)


def test_textureless_frames_fall_back_to_the_network_and_are_counted():
    flat = np.full((H, W), 128, np.uint8)
    T_net = _T([0, 0.01, 0], [0, 0, 0.7])
    be = GeometricPose()
    T, info = be.estimate(flat, flat, np.ones((H, W)), K, T_net)
    np.testing.assert_array_equal(T, T_net)
    assert info.source == "network" and info.reason
    stats = be.stats.to_dict()
    assert stats["pairs"] == 1 and stats["fallbacks"] == 1
    assert stats["fallback_reasons"] == {info.reason: 1}


def test_a_stopped_car_is_solved_by_pnp_not_the_essential_matrix(street):
    img0 = street["img"][0]
    be = GeometricPose()
    T, info = be.estimate(img0, img0, street["depth"][0], K, _T([0, 0, 0], [0, 0, 0.5]))
    assert info.source == "pnp"  # no parallax: the essential matrix is undetermined
    assert np.linalg.norm(T[:3, 3]) < 0.01 and _rot_err_deg(T, np.eye(4)) < 0.01


def _drive_lengths(cfg: GeometricConfig, lengths: list[float]) -> list[float]:
    """Translation lengths the back-end gives over a straight drive of these true step lengths,
    from exact correspondences of one far point cloud (each point tracked on where the
    back-end carries it); the first pair's depth is the truth, the later ones' 3x off
    (weight 0: the tracks carry the unit)."""
    rng = np.random.default_rng(4)
    X_w = np.c_[rng.uniform(-20, 20, 500), rng.uniform(-5, 1.5, 500), rng.uniform(35, 80, 500)]
    be = GeometricPose(cfg)
    out, z_prev, position = [], None, 0.0
    for j, step in enumerate(lengths):
        X_k, X_k1 = X_w - [0, 0, position], X_w - [0, 0, position + step]
        z_net = X_k[:, 2] * (1.0 if j == 0 else 3.0)
        pts_k1 = _project(X_k1)
        T, info = be.solve(_project(X_k), pts_k1, z_net, K, np.eye(4), z_prev)
        assert info.source == "essential"
        carried, z_carried = be._carry  # the inliers' pixels in k+1 and their depth there
        match = np.linalg.norm(pts_k1[:, None] - carried[None], axis=2) < 1e-9
        assert match.sum(axis=0).min() == 1 and match.sum() >= 50
        z_prev = np.full(len(X_w), np.nan)
        z_prev[match.argmax(axis=0)] = z_carried
        out.append(float(np.linalg.norm(T[:3, 3])))
        position += step
    return out


def test_the_speed_prior_keeps_the_unit_through_an_acceleration():
    # 1 m a pair, 6 pairs accelerating by 10 % each, then cruising: what the tracks measure
    # must end up in the run's unit (the constant-velocity prior of gain 0.3 alone held back
    # 70 % of every change for good: 0.67 of the true speed after this drive)
    true = [1.0] * 3 + [1.1 ** k for k in range(1, 7)] + [1.1 ** 6] * 10
    cfg = GeometricConfig(method="essential", depth_scale_weight=0.0)  # far: little parallax
    est = _drive_lengths(cfg, true)
    assert est[0] == pytest.approx(true[0], rel=1e-3)
    assert est[-1] == pytest.approx(true[-1], rel=0.03)
    assert sum(est) == pytest.approx(sum(true), rel=0.08)
    held = _drive_lengths(replace(cfg, speed_rate_gain=0.0), true)
    assert held[-1] < 0.75 * true[-1]
    # at constant speed the prior changes nothing
    steady = _drive_lengths(cfg, [1.3] * 6)
    np.testing.assert_allclose(steady, 1.3, rtol=1e-3)


def test_config_refuses_an_unknown_method():
    with pytest.raises(ValueError, match="method"):
        GeometricConfig(method="orb")


# ------------------------------------------------------------------------------- vo-run


class _RenderedModel:
    """Stands in for the networks on a rendered sequence: ground-truth depth (the frame found
    by its pixels), and an ego-motion that is wrong on purpose (0.5 m forward, no rotation)."""

    def __init__(self, images: list[np.ndarray], depths: list[np.ndarray]):
        import torch

        self.images = torch.stack([torch.from_numpy(i).float().permute(2, 0, 1) / 255
                                   for i in images])
        self.depths = torch.stack([torch.from_numpy(d).float() for d in depths])

    def _index(self, image):
        return int(((self.images - image) ** 2).flatten(1).mean(1).argmin())

    def predict_depth(self, images):
        return self.depths[[self._index(im) for im in images]][:, None]

    def predict_ego_motion(self, images, masks=None):
        import torch

        T = torch.eye(4).repeat(images.shape[0], 2, 1, 1)
        T[..., 2, 3] = 0.5
        return T


def write_kitti_meta(root: Path, name: str, K: np.ndarray, poses: list[np.ndarray],
                     cameras: tuple[str, ...] = ("P0",), fmt: str = "g") -> None:
    """A KITTI-layout sequence's calib.txt (``cameras``, ``K`` with ``fmt``), times.txt at
    10 Hz and its ground-truth poses/NAME.txt, beside the frames already written."""
    P = " ".join(f"{v:{fmt}}" for v in np.c_[K, np.zeros(3)].ravel())
    seq_dir = root / "sequences" / name
    (seq_dir / "calib.txt").write_text("".join(f"{c}: {P}\n" for c in cameras))
    (seq_dir / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(len(poses))))
    (root / "poses").mkdir()
    (root / "poses" / f"{name}.txt").write_text(
        "".join(" ".join(f"{v:.12e}" for v in p[:3].ravel()) + "\n" for p in poses))


def test_vo_run_pose_geometric_recovers_the_drive_and_counts_its_sources(tmp_path):
    from vo.data import open_sequence, read_kitti_poses
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, PoseOptions, RunOptions

    n = 6
    step = _T([0.0, 0.02, 0.0], [0.05, 0.0, 1.0])
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    seq_dir = tmp_path / "sequences" / "r"
    (seq_dir / "image_0").mkdir(parents=True)
    images, depths = [], []
    for i, T_w_c in enumerate(poses):
        img, depth, _ = _render(T_w_c)
        cv2.imwrite(str(seq_dir / "image_0" / f"{i:06d}.png"), img)
        images.append(cv2.resize(img, (W // 2, H // 2), interpolation=cv2.INTER_AREA))
        depths.append(cv2.resize(depth, (W // 2, H // 2), interpolation=cv2.INTER_AREA))
    write_kitti_meta(tmp_path, "r", K, poses)
    seq = open_sequence("r", tmp_path)
    model = _RenderedModel([np.repeat(i[:, :, None], 3, 2) for i in images], depths)
    runs = {pose: run_sequence(seq, model, tmp_path / pose,
                               RunOptions(inference=InferenceOptions(size=(W // 2, H // 2)),
                                          pose=PoseOptions(source=pose),
                                          output=OutputOptions(progress=False))) for pose in ("net", "geometric")}
    motions = {p: read_kitti_poses(r / "motions.txt") for p, r in runs.items()}
    np.testing.assert_allclose(motions["net"][:, 2, 3], 0.5, atol=1e-6)  # the network's
    for T in motions["geometric"]:  # the drive, in the depth's unit (metres here)
        assert _rot_err_deg(T, step) < 0.1
        np.testing.assert_allclose(T[:3, 3], step[:3, 3], atol=0.05)
    manifest = json.loads((runs["geometric"] / "run.json").read_text())
    assert manifest["pose"]["backend"] == "geometric"
    assert manifest["pose"]["pairs"] == n - 1 and manifest["pose"]["fallbacks"] == 0
    assert manifest["pose"]["sources"] == {"essential": n - 1}
    assert json.loads((runs["net"] / "run.json").read_text())["pose"]["backend"] == "net"


@pytest.mark.parametrize("track_width", [0, W // 2])
def test_tracks_are_in_the_frames_pixels_whatever_size_they_are_tracked_at(track_width):
    img, _, _ = _render(np.eye(4))
    shifted = np.zeros_like(img)
    shifted[2:, 3:] = img[:-2, :-3]  # the scene moved 3 px right, 2 px down
    cfg = GeometricConfig(track_width=track_width)
    p0, p1, _ = track_corners(img, shifted, cfg)
    inside = (p0[:, 0] > 10) & (p0[:, 1] > 10)
    assert inside.sum() > 50
    np.testing.assert_allclose(np.median(p1[inside] - p0[inside], axis=0), [3.0, 2.0],
                               atol=0.1)
    seeds = p0[inside][:20]  # carried points are tracked at the same scale and come back
    q0, _q1, idx = track_corners(img, shifted, cfg, seeds=seeds)
    kept = idx >= 0
    np.testing.assert_allclose(q0[kept], seeds[idx[kept]], atol=1e-3)


def test_an_essential_matrix_far_from_the_network_and_pnp_is_not_used(monkeypatch):
    """A wrong decomposition (or an unmasked moving object winning the consensus) gives a
    rotation degrees away from both the network's and PnP's: PnP's pose is used instead."""
    from vo.inference import geometric
    rng = np.random.default_rng(3)
    X_k = _scene_points(300, rng)
    T_k_k1 = _T([0.0, 0.01, 0.0], [0.0, 0.0, 1.0])
    T_k1_k = np.linalg.inv(T_k_k1)
    pts_k, pts_k1 = _project(X_k), _project(X_k @ T_k1_k[:3, :3].T + T_k1_k[:3, 3])
    real = geometric.essential_motion

    def wrong_rotation(*args, **kwargs):
        R, t, good, z_unit = real(*args, **kwargs)
        return cv2.Rodrigues(np.array([0.0, 0.08, 0.0]))[0] @ R, t, good, z_unit  # 4.6 deg

    monkeypatch.setattr(geometric, "essential_motion", wrong_rotation)
    T_net = _T([0.0, 0.012, 0.0], [0.0, 0.0, 0.9])  # the network: about right
    T, info = GeometricPose().solve(pts_k, pts_k1, X_k[:, 2], K, T_net)
    assert info.source == "pnp" and "disagreed" in info.reason
    np.testing.assert_allclose(T, T_k_k1, atol=1e-5)
    # with the guard off, the wrong rotation is used
    T_off, info_off = GeometricPose(GeometricConfig(max_rotation_gap_deg=0)).solve(
        pts_k, pts_k1, X_k[:, 2], K, T_net)
    assert info_off.source == "essential" and _rot_err_deg(T_off, T_k_k1) > 4


def test_a_predicted_position_lets_lucas_kanade_follow_fast_motion():
    img, _, _ = _render(np.eye(4))
    shift = 60  # px: beyond 2 pyramid levels of an 11 px window
    moved = np.zeros_like(img)
    moved[:, shift:] = img[:, :-shift]
    cfg = GeometricConfig(track_width=0)
    p0, p1, _ = track_corners(img, moved, cfg)
    plain = np.mean(np.abs(p1[:, 0] - p0[:, 0] - shift) < 0.5) if len(p0) else 0.0
    p0, p1, _ = track_corners(img, moved, cfg, predict=lambda p: p + [shift - 3.0, 1.0])
    guided = np.mean(np.abs(p1[:, 0] - p0[:, 0] - shift) < 0.5)
    assert plain < 0.5 < guided, (plain, guided)
