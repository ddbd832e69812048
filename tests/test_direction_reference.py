"""bench/bench_direction_reference.py (issue 22): the references it measures the geometric
back-end's direction against are themselves exact where the data is, and the offsets it prints
are the offsets put in. Synthetic scenes of exact correspondences, no images, no data."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("bench_direction_reference",
                                              REPO / "bench" / "bench_direction_reference.py")
bdr = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bdr)

K = np.array([[707.0912, 0.0, 601.8873], [0.0, 707.0912, 183.1104], [0.0, 0.0, 1.0]])
SIZE = (1226, 370)


def _rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _scene(n: int = 600, seed: int = 0) -> np.ndarray:
    """Points of camera k in a street: road below, facades left and right, far field."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(4.0, 50.0, n)
    u = rng.uniform(20, SIZE[0] - 20, n)
    v = rng.uniform(20, SIZE[1] - 20, n)
    return np.c_[(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]


def _project(X: np.ndarray, T_k_k1: np.ndarray, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Pixels in camera k+1 (or, with ``shift``, in a camera displaced from it)."""
    T_k1_k = np.linalg.inv(T_k_k1)
    Y = X @ T_k1_k[:3, :3].T + T_k1_k[:3, 3] + np.asarray(shift)
    uv = Y @ K.T
    return uv[:, :2] / uv[:, 2:]


def _motion(az_deg: float, el_deg: float, yaw_deg: float = 0.3, length: float = 1.0):
    d = np.array([math.tan(math.radians(az_deg)), math.tan(math.radians(el_deg)), 1.0])
    return bdr._T(_rot_y(yaw_deg), d / np.linalg.norm(d) * length)


def test_mono_and_stereo_references_are_exact_on_exact_correspondences():
    X = _scene()
    T = _motion(-0.3, 0.2)
    pts_k, pts_k1 = _project(X, np.eye(4)), _project(X, T)
    mono = bdr.mono_motion(pts_k, pts_k1, K)
    baseline = 0.54
    right = _project(X, np.eye(4), shift=(-baseline, 0.0, 0.0))
    X_st = bdr.triangulate_rectified(pts_k, right, K, baseline)
    stereo = bdr.pnp_motion(X_st, pts_k1, K)
    truth = bdr.angles(T[:3, 3])
    assert np.allclose(bdr.angles(mono[:3, 3]), truth, atol=1e-3)
    assert np.allclose(bdr.angles(stereo[:3, 3]), truth, atol=1e-3)
    assert np.linalg.norm(stereo[:3, 3]) == pytest.approx(1.0, rel=1e-3)  # metric


def test_stereo_triangulation_refuses_rows_that_disagree_and_tiny_disparities():
    pl = np.array([[600.0, 100.0], [600.0, 100.0], [600.0, 100.0]])
    pr = np.array([[590.0, 100.0], [590.0, 101.0], [599.0, 100.0]])
    X = bdr.triangulate_rectified(pl, pr, K, 0.54)
    assert X[0, 2] == pytest.approx(707.0912 * 0.54 / 10.0)
    assert np.isnan(X[1]).all() and np.isnan(X[2]).all()


def test_a_principal_point_error_moves_the_direction_by_its_angle():
    """Why the resize convention cannot be the offset: a principal point off by the 640 px
    resize's half-pixel term (s - 1) / 2 = 0.46 px moves the direction by about 0.46 / f rad
    (0.04 deg), against 0.2-0.3 deg measured on KITTI 04 / 06."""
    X = _scene(seed=1)
    T = _motion(0.0, 0.0)
    pts_k, pts_k1 = _project(X, np.eye(4)), _project(X, T)
    hp = (SIZE[0] / 640 - 1) / 2
    K2 = K.copy()
    K2[0, 2] += hp
    moved = bdr.angles(bdr.mono_motion(pts_k, pts_k1, K2)[:3, 3])
    expected = -math.degrees(hp / K[0, 0])  # a point assumed right of where it is: left
    assert moved[0] == pytest.approx(expected, rel=0.15)
    assert abs(moved[1]) < 0.005


def test_chord_offsets_report_the_constant_offset_put_into_an_estimate():
    rng = np.random.default_rng(2)
    gt_motions = [_motion(rng.normal(0, 0.5), rng.normal(0, 0.2), rng.normal(0, 0.3),
                          rng.uniform(0.8, 1.2)) for _ in range(30)]
    gt = bdr.chain(gt_motions, [np.linalg.norm(T[:3, 3]) for T in gt_motions])
    shifted = []
    for T in gt_motions:  # the same motions, their directions turned by -0.25 / +0.15 deg
        az, el = bdr.angles(T[:3, 3]) + [-0.25, 0.15]
        d = np.array([math.tan(math.radians(az)), math.tan(math.radians(el)), 1.0])
        shifted.append(bdr._T(T[:3, :3], d / np.linalg.norm(d)))
    shifted[3] = None  # a failed pair takes the reference's motion
    rows = bdr.chord_offsets("x", {"mono": shifted}, gt, step=1)
    assert len(rows) == 1 and rows[0]["failed_pairs"] == 1
    assert rows[0]["n"] == 30
    assert np.allclose(rows[0]["median_deg"], [-0.25, 0.15], atol=1e-3)
    long = bdr.chord_offsets("x", {"mono": shifted}, gt, step=10)[0]
    assert np.allclose(long["median_deg"], [-0.25, 0.15], atol=0.02)  # chords keep it


def test_held_out_clips_are_refused_with_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        bdr.parse_args(["--clips", "04,07"])
    assert exc.value.code == 2
    assert "07 is held out" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        bdr.parse_args(["--raw-drive", "2011_09_26_drive_0009_sync"])
    assert exc.value.code == 2


def test_bad_synthetic_lengths_are_refused_with_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        bdr.parse_args(["--synth-lengths", "0.6"])
    assert exc.value.code == 2
    assert "--synth-lengths" in capsys.readouterr().err
    assert bdr.parse_args(["--synth-lengths", "0.2,0.6"]).synth_lengths == (0.2, 0.6)
