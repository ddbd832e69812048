"""What a user sees in a vo-viz recording: alignment without invented roll, errors that are 0
where they must be, bounded labels, clouds without sky. Checked on the .rrd itself."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")
pytest.importorskip("open3d")
from scipy.spatial.transform import Rotation

from eval.align import choose_alignment, fit_alignment, rebase
from tests.test_viz import read_rrd, rows_at
from tests.viz_fixture import FAR_Z, make_run_dir
from viz.recording import write_recording

N = 12


def _roll_deg(R_gt: np.ndarray, R_pred: np.ndarray) -> float:
    """Rotation of R_gt^T R_pred about the camera's forward axis (z), degrees."""
    return abs(float(np.degrees(Rotation.from_matrix(R_gt.T @ R_pred).as_rotvec()[2])))


@pytest.fixture(scope="module")
def straight_noisy(tmp_path_factory) -> Path:
    """A near-straight drive whose prediction has centimetre noise off the line: Sim(3) on it
    picks a roll from the noise (what tilted the demo by 13 degrees)."""
    run = make_run_dir(tmp_path_factory.mktemp("straight"), n_frames=N, net_scale=4.0)
    poses = np.loadtxt(run / "poses.txt").reshape(-1, 3, 4)
    rng = np.random.default_rng(0)
    poses[1:, :2, 3] += rng.normal(0, 0.03, (N - 1, 2))  # lateral and vertical jitter (net units)
    np.savetxt(run / "poses.txt", poses.reshape(-1, 12), fmt="%.9e")
    return run


def _camera_rotations(ents: dict) -> dict[int, np.ndarray]:
    e = ents["/world/camera"]
    out = {}
    for rb in e["batches"]:
        if "frame" in rb.schema.names and "Transform3D:mat3x3" in rb.schema.names:
            for f, m in zip(rb.column("frame").to_pylist(), rb.column("Transform3D:mat3x3").to_pylist()):
                out[f] = np.asarray(m[0]).reshape(3, 3).T  # rerun stores column-major
    return out


def test_straight_drive_alignment_has_no_roll(straight_noisy, tmp_path):
    from viz.runreader import read_run

    run = read_run(straight_noisy)
    gt, pred = rebase(run.gt_poses), rebase(run.poses)
    R_sim3, _, _ = fit_alignment(gt, pred, "sim3")
    assert abs(np.degrees(Rotation.from_matrix(R_sim3).as_rotvec()[2])) > 2.0  # the invented roll
    choice = choose_alignment(gt, pred, "sim3")
    assert choice.method == "scale" and "roll" in choice.reason
    ents = read_rrd(write_recording(straight_noisy, out=tmp_path / "s.rrd"))
    rots = _camera_rotations(ents)
    assert sorted(rots) == list(range(N))
    for k, f in enumerate(sorted(rots)):
        assert _roll_deg(gt[k, :3, :3], rots[f]) < 0.05, f
    summary = rows_at(ents["/run"], "TextDocument:text")[0][0]
    assert "scale (sim3 undetermined" in summary and "ATE" in summary and "checkpoint" in summary


def test_frame0_errors_are_zero_and_steps_measure_the_drift(tmp_path):
    run = make_run_dir(tmp_path, n_frames=N, yaw_drift=0.002)
    ents = read_rrd(write_recording(run, out=tmp_path / "d.rrd", align="scale"))
    series = {name: [rows_at(ents["/errors/" + name], "Scalars:scalars", f)[0][0] for f in range(N)]
              for name in ("position_m", "relative_translation_m", "relative_rotation_deg")}
    assert all(v[0] == 0.0 for v in series.values())
    # a yaw drift of 0.002 rad a frame is 0.1146 deg in every step's rotation error
    np.testing.assert_allclose(series["relative_rotation_deg"][1:], np.degrees(0.002), rtol=1e-3)
    assert series["position_m"][-1] > series["position_m"][1] > 0
    names = {name: rows_at(ents["/errors/" + name], "SeriesLines:names")[0][0] for name in series}
    assert names == {"position_m": "position (m)", "relative_translation_m": "relative translation (m)",
                     "relative_rotation_deg": "relative rotation (deg)"}


def test_labels_only_on_current_objects_and_colours_distinct(run_dir_small):
    ents = read_rrd(write_recording(run_dir_small, out=run_dir_small.parent / "l.rrd"))
    static_labels = [p for p, e in ents.items() if any(
        c.endswith(":labels") for c in e["components"]) and e["static"] and not e["frames"]
        and "legend" not in p]
    assert static_labels == []  # a static label sits on every frame, on top of the others
    on_image = "/world/camera/objects"  # the same arrows projected on the image, same labels
    for f in range(5):
        n_objects = sum(len(v) for v in rows_at(ents["/world/objects/pred"], "Arrows3D:vectors", f))
        for in_3d in (True, False):
            n_labels = sum(len(v) for p, e in ents.items()
                           if p.startswith("/world") and (p != on_image) == in_3d
                           for c in e["components"] if c.endswith(":labels")
                           for v in rows_at(e, c, f))
            assert n_labels <= n_objects
    pred = rows_at(ents["/world/trajectory/pred"], "LineStrips3D:colors")[0][0]
    gt = rows_at(ents["/world/trajectory/gt"], "LineStrips3D:colors")[0][0]
    car = rows_at(ents["/world/objects/pred"], "Arrows3D:colors", 0)[0][0]
    car_gt = rows_at(ents["/world/objects/gt"], "Arrows3D:colors", 0)[0][0]
    assert len({pred, gt, car, car_gt}) == 4
    rgb = [((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255) for c in (car, car_gt)]
    assert all(g >= c for c, g in zip(*rgb)) and sum(rgb[1]) > sum(rgb[0])  # GT: a lighter shade


@pytest.fixture(scope="module")
def run_dir_small(tmp_path_factory) -> Path:
    return make_run_dir(tmp_path_factory.mktemp("small"), n_frames=5)


def test_sky_dropped_from_clouds_by_default(run_dir_small):
    kept = read_rrd(write_recording(run_dir_small, out=run_dir_small.parent / "k.rrd",
                                    voxel=0.0, max_depth=80.0, keep_sky=True))
    dropped = read_rrd(write_recording(run_dir_small, out=run_dir_small.parent / "d.rrd",
                                       voxel=0.0, max_depth=80.0))
    p_all = np.asarray(rows_at(kept["/world/points"], "Points3D:positions", 0)[0])
    p_sky = np.asarray(rows_at(dropped["/world/points"], "Points3D:positions", 0)[0])
    assert len(p_sky) < len(p_all)
    # what went is the far wall above the horizon (y < 0: up in RDF), nothing on the ground
    far_up = (p_all[:, 2] > 0.6 * FAR_Z) & (p_all[:, 1] < 0)
    assert far_up.sum() > 0 and len(p_all) - len(p_sky) == far_up.sum()
    assert ((p_sky[:, 2] > 0.6 * FAR_Z) & (p_sky[:, 1] < 0)).sum() == 0


def test_choose_alignment_keeps_a_determined_fit():
    t = np.linspace(0, 3, 40)
    pred = np.tile(np.eye(4), (40, 1, 1))
    pred[:, :3, 3] = np.c_[10 * np.sin(t), 0.5 * np.sin(2 * t), 10 * (1 - np.cos(t))]
    for method, scale in (("sim3", 3.0), ("se3", 1.0)):  # se3 cannot explain a scale
        gt = pred.copy()
        gt[:, :3, 3] = scale * gt[:, :3, 3] + np.random.default_rng(1).normal(0, 0.05, (40, 3))
        c = choose_alignment(rebase(gt), rebase(pred), method)
        R, _, s = fit_alignment(rebase(gt), rebase(pred), method)
        assert c.method == method and not c.fell_back and c.reason == ""
        np.testing.assert_allclose(c.rotation, R)
        assert c.scale == pytest.approx(s)
        assert c.roll_uncertainty_deg < 2.0
    line = pred.copy()
    line[:, :3, 3] = np.c_[np.zeros(40), np.zeros(40), t]
    c = choose_alignment(line, line, "se3")
    assert c.method == "none" and "collinear" in c.reason
