"""The sliding-window bundle adjustment (vo.inference.window, vo-run --window): its normal
equations those of the residuals' Jacobian, poses exact on exact tracks, within a stated
tolerance with 0.5 px noise and 20 % outliers, the priors and the keyframe rule doing what they
say, and never worse than the pair-by-pair estimate on a rendered street."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_geometric import _T

from vo.inference.window import (
    SlidingWindow,
    WindowConfig,
    WindowProblem,
    _Residuals,
    adjust_window,
    is_keyframe,
)

K = np.array([[700.0, 0.0, 600.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]])
W, H = 1200, 360


def _drive(n: int, step=None) -> list[np.ndarray]:
    step = _T([0.0, 0.01, 0.0], [0.02, 0.0, 1.0]) if step is None else step
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    return poses


def _world(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-15, 15, n), rng.uniform(-3, 1.6, n), rng.uniform(3, 60, n)]


def _project(T_w_c: np.ndarray, X: np.ndarray):
    T = np.linalg.inv(T_w_c)
    Xc = X @ T[:3, :3].T + T[:3, 3]
    uv = Xc @ K.T
    return uv[:, :2] / uv[:, 2:], Xc[:, 2]


def _visible(uv, z):
    return (z > 0.5) & (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H)


def _run(cfg: WindowConfig, poses, X, *, noise_px=0.0, outliers=0.0, pair_noise=0.005,
         length_scale=1.0, depth_scale=1.0, seed=1):
    """(window trajectory, pair-by-pair trajectory) over ``poses`` from exact or noisy tracks
    of the world points ``X``; each pair estimate's rotation and direction perturbed by
    ``pair_noise`` (rad), its length times ``length_scale``."""
    rng = np.random.default_rng(seed)
    win = SlidingWindow(cfg, K)
    out, chain = [], [np.eye(4)]
    for k in range(len(poses) - 1):
        uv0, z0 = _project(poses[k], X)
        uv1, z1 = _project(poses[k + 1], X)
        ids = np.flatnonzero(_visible(uv0, z0) & _visible(uv1, z1))[:400]
        a = uv0[ids] + rng.normal(0, noise_px, (len(ids), 2))
        b = uv1[ids] + rng.normal(0, noise_px, (len(ids), 2))
        bad = rng.random(len(ids)) < outliers
        b[bad] += rng.uniform(-25, 25, (bad.sum(), 2))
        T_true = np.linalg.inv(poses[k]) @ poses[k + 1]
        T_pair = T_true @ _T(rng.normal(0, pair_noise, 3), rng.normal(0, pair_noise, 3))
        length = np.linalg.norm(T_true[:3, 3])
        T_pair[:3, 3] *= length_scale * length / max(np.linalg.norm(T_pair[:3, 3]), 1e-12)
        chain.append(chain[-1] @ T_pair)
        out += win.add(T_pair, (ids, a, b, depth_scale * z0[ids]))
    out += win.finish()
    traj = [np.eye(4)]
    for T in out:
        traj.append(traj[-1] @ T)
    assert len(traj) == len(poses)  # every motion released once
    return traj, chain, win


def _errors(traj, poses) -> np.ndarray:
    return np.array([np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(traj, poses)])


def _rot_err_deg(A, B) -> float:
    dR = A[:3, :3].T @ B[:3, :3]
    return math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))


def test_normal_equations_are_those_of_the_residuals_jacobian():
    rng = np.random.default_rng(3)
    poses = np.stack([_T(rng.normal(0, 0.02, 3), [0.1 * i, 0.0, 1.0 * i]) for i in range(4)])
    P = 30
    pb = WindowProblem(poses, np.repeat(np.arange(P), 4), np.tile(np.arange(4), P),
                       rng.uniform(0, 1000, (4 * P, 2)), rng.integers(0, 4, P),
                       np.c_[rng.uniform(-0.5, 0.5, (P, 2)), np.ones(P)],
                       rng.uniform(5, 30, P), np.array([1.0, 1.1, 0.9]), K)
    res = _Residuals(pb, WindowConfig())
    x = res.x0() + rng.normal(0, 0.05, len(res.x0()))  # away from the linearisation point
    r = res.residuals(x)
    J = np.zeros((len(r), len(x)))
    for i in range(len(x)):  # central differences
        e = np.zeros(len(x))
        e[i] = 1e-6
        J[:, i] = (res.residuals(x + e) - res.residuals(x - e)) / 2e-6
    a = np.abs(r)
    w = np.where(a <= 1.0, 1.0, 1.0 / a)
    H = J.T @ (J * w[:, None])
    g = J.T @ (w * r)
    Hcc, Hcp, hpp, g_an = res.normal_equations(x, r)
    nc = 6 * 3  # the first keyframe fixed
    scale = np.abs(H).max()
    np.testing.assert_allclose(Hcc, H[:nc, :nc], atol=1e-6 * scale)
    np.testing.assert_allclose(Hcp, H[:nc, nc:], atol=1e-6 * scale)
    np.testing.assert_allclose(hpp, np.diag(H)[nc:], atol=1e-6 * scale)
    np.testing.assert_allclose(np.diag(H)[nc:], np.diag(H[nc:, nc:]))  # depths decoupled
    assert np.abs(H[nc:, nc:] - np.diag(np.diag(H[nc:, nc:]))).max() < 1e-9 * scale
    np.testing.assert_allclose(g_an, g, atol=1e-6 * np.abs(g).max())


def test_poses_are_exact_on_exact_tracks():
    poses, X = _drive(12), _world(3000)
    traj, chain, win = _run(WindowConfig(size=5), poses, X)
    assert _errors(chain, poses).max() > 0.02  # the perturbed pairs drift
    assert _errors(traj, poses).max() < 1e-6
    for a, b in zip(traj, poses):
        assert _rot_err_deg(a, b) < 1e-4  # acos's resolution near 0
    assert win.stats.solves == 11 and win.stats.failed == 0


def test_noise_and_outliers_stay_within_tolerance():
    """0.5 px noise on every track and 20 % of the tracks 25 px off: every position within
    2 cm over the 11 m drive (the pair-by-pair chain drifts 4 cm), every rotation within
    0.05 deg."""
    poses, X = _drive(12), _world(3000)
    traj, chain, _ = _run(WindowConfig(size=5), poses, X, noise_px=0.5, outliers=0.2)
    err = _errors(traj, poses)
    assert err.max() < 0.02, err
    assert err.max() < 0.5 * _errors(chain, poses).max()
    assert max(_rot_err_deg(a, b) for a, b in zip(traj, poses)) < 0.05


def test_the_length_prior_sets_the_unit_and_the_depth_prior_follows_with_it():
    poses, X = _drive(10), _world(3000)
    # the pairs' lengths say 1.1x the truth, the depth agrees: the window's unit is 1.1x
    traj, _, _ = _run(WindowConfig(size=4), poses, X, pair_noise=0.0, length_scale=1.1,
                      depth_scale=1.1)
    ratio = np.linalg.norm(traj[-1][:3, 3]) / np.linalg.norm(poses[-1][:3, 3])
    assert ratio == pytest.approx(1.1, rel=1e-4)
    # the depth alone (a length prior too weak to matter) still gives the unit
    weak = WindowConfig(size=4, length_sigma=1e3, depth_sigma=0.05)
    traj, _, _ = _run(weak, poses, X, pair_noise=0.0, length_scale=0.8)
    ratio = np.linalg.norm(traj[-1][:3, 3]) / np.linalg.norm(poses[-1][:3, 3])
    assert ratio == pytest.approx(1.0, abs=0.02)  # not the pairs' 0.8


def test_the_keyframe_rule():
    cfg = WindowConfig(keyframe_parallax_px=2.0, keyframe_tracked_share=0.5)
    assert is_keyframe(2.5, 0.9, cfg)
    assert not is_keyframe(1.0, 0.9, cfg)
    assert is_keyframe(0.1, 0.4, cfg)  # too few tracks left
    # a car that stops: frames with no motion are not keyframes, yet every motion is released
    step = _T([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    still = np.eye(4)
    poses = [np.eye(4)]
    for T in [step, step, still, still, still, step, step]:
        poses.append(poses[-1] @ T)
    traj, _, win = _run(WindowConfig(size=3), poses, _world(3000), pair_noise=0.0)
    assert win.stats.keyframes == 4  # the 4 moving frames; the 3 stopped ones not
    assert _errors(traj, poses).max() < 1e-6


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="window size"):
        WindowConfig(size=1)
    with pytest.raises(ValueError, match="depth_sigma"):
        WindowConfig(depth_sigma=0.0)


def test_a_failed_solve_keeps_the_given_poses():
    poses = np.stack([np.eye(4), _T([0, 0, 0], [0, 0, 1])])
    pb = WindowProblem(poses, np.array([0, 0]), np.array([0, 1]), np.array([[1.0, 1], [2, 2]]),
                       np.array([0]), np.array([[0.0, 0, 1]]), np.array([np.nan]),
                       np.array([1.0]), K)
    out, _z, ok = adjust_window(pb, WindowConfig())
    assert not ok
    np.testing.assert_array_equal(out, poses)


# ------------------------------------------------------------------ on a rendered street

def _street_run(window: bool):
    """The geometric back-end over a rendered street (tests/test_geometric.py's world) with a
    noisy network motion, pair by pair or through the window: the positions' errors."""
    from tests.test_geometric import K as K_s
    from tests.test_geometric import _render
    from vo.inference.geometric import GeometricConfig, GeometricPose
    from vo.inference.window import SlidingWindow

    n = 10
    step = _T([0.0, 0.015, 0.0], [0.05, 0.0, 0.8])
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    frames = [_render(T)[:2] for T in poses]
    be = GeometricPose(GeometricConfig(redetect="empty" if window else "all"))
    win = SlidingWindow(WindowConfig(size=5), K_s) if window else None
    rng = np.random.default_rng(0)
    out = []
    for k in range(n - 1):
        T_net = step @ _T(rng.normal(0, 0.01, 3), rng.normal(0, 0.05, 3))
        T, _info = be.estimate(frames[k][0], frames[k + 1][0], frames[k][1], K_s, T_net)
        out += win.add(T, be.last_tracks) if window else [T]
    if window:
        out += win.finish()
    traj = [np.eye(4)]
    for T in out:
        traj.append(traj[-1] @ T)
    return _errors(traj, poses), max(_rot_err_deg(a, b) for a, b in zip(traj, poses))


def test_never_worse_than_pair_by_pair_on_a_rendered_street():
    pair_err, pair_rot = _street_run(window=False)
    win_err, win_rot = _street_run(window=True)
    assert win_err.max() <= pair_err.max() * 1.05 + 1e-3, (win_err, pair_err)
    assert win_err.mean() <= pair_err.mean() * 1.05 + 1e-3
    assert win_rot <= pair_rot * 1.05 + 0.01
