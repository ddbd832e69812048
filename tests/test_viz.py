"""viz: recordings of a fabricated run directory, read back with rerun's RrdReader."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
try:
    import open3d as o3d
except (ImportError, OSError) as exc:  # OSError: open3d's libusb-1.0 / GL libraries missing
    pytest.skip(f"open3d cannot load ({exc}); scripts/setup.sh installs what it needs",
                allow_module_level=True)
from rerun.chunk import RrdReader

from tests.viz_fixture import (
    CAMERA_HEIGHT,
    CAR_HALF,
    FAR_Z,
    STREET_CX,
    WALL_X,
    car_pose,
    gt_trajectory,
    make_run_dir,
)
from viz import cli
from viz.geometry import Similarity, gt_object_motion, object_motion_vector
from viz.pointcloud import preprocess
from viz.recording import align_run, write_recording
from viz.runreader import RunDirError, RunDirNotFoundError, read_run

N_FRAMES = 5
FIRST = 2
NET_SCALE = 4.0
REPO = Path(__file__).resolve().parents[1]


def read_rrd(path: Path) -> dict[str, dict]:
    """entity -> {"static": {component: rows}, "frames": [frame per temporal row],
    "components": set, "archetypes": set, "batches": [record batches]}."""
    out: dict[str, dict] = {}
    for ch in RrdReader(path).stream():
        rb = ch.to_record_batch()
        e = out.setdefault(ch.entity_path, {"static": 0, "frames": [], "components": set(),
                                            "archetypes": set(), "batches": []})
        for f in rb.schema:
            md = f.metadata or {}
            if md.get(b"rerun:kind") == b"data":
                e["components"].add(md[b"rerun:component"].decode())
                if b"rerun:archetype" in md:
                    e["archetypes"].add(md[b"rerun:archetype"].decode())
        if ch.is_static:
            e["static"] += ch.num_rows
        else:
            e["frames"] += rb.column("frame").to_pylist()
        e["batches"].append(rb)
    return out


def rows_at(entity: dict, component: str, frame: int | None = None) -> list:
    """Values of a component at one frame (or the static row when frame is None)."""
    vals = []
    for rb in entity["batches"]:
        if component not in rb.schema.names:
            continue
        col = rb.column(component).to_pylist()
        if frame is None:
            if "frame" not in rb.schema.names:
                vals += col
        elif "frame" in rb.schema.names:
            vals += [v for v, f in zip(col, rb.column("frame").to_pylist()) if f == frame]
    return vals


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return make_run_dir(tmp_path_factory.mktemp("viz"), n_frames=N_FRAMES, first_frame=FIRST,
                        net_scale=NET_SCALE)


@pytest.fixture(scope="module")
def recording(run_dir: Path) -> tuple[Path, Path, dict]:
    ply = run_dir.parent / "map.ply"
    # no sky mask, far cut beyond the far wall: every pixel is a point, checked against the scene
    out = write_recording(run_dir, voxel=0.0, ply=ply, keep_sky=True, max_depth=80.0)
    return out, ply, read_rrd(out)


FRAMES = list(range(FIRST, FIRST + N_FRAMES))


def test_default_output_and_verify(recording, run_dir):
    out, _, _ = recording
    assert out == run_dir / "recording.rrd" and out.stat().st_size > 0
    assert not list(run_dir.glob(".recording.rrd.tmp-*"))
    reader = RrdReader(out)
    assert [r.application_id for r in reader.recordings()] == ["vo-viz"]
    assert len(reader.blueprints()) == 1  # the default layout travels with the file
    rerun_cli = shutil.which("rerun")
    if rerun_cli is None:
        pytest.skip("the `rerun` CLI from rerun-sdk is not on PATH")
    res = subprocess.run([rerun_cli, "rrd", "verify", str(out)], check=False,
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def test_entities_archetypes_and_rows_per_frame(recording):
    _, _, ents = recording
    kinds = {  # entity -> (archetype, logged per frame or once, static)
        "world/camera": ("Transform3D", "frame"),
        "world/camera/image": ("EncodedImage", "frame"),
        "world/camera/depth": ("DepthImage", "frame"),
        "world/camera/segmentation": ("SegmentationImage", "frame"),
        "world/points": ("Points3D", "frame"),
        "errors/position_m": ("Scalars", "frame"),
        "errors/relative_translation_m": ("Scalars", "frame"),
        "errors/relative_rotation_deg": ("Scalars", "frame"),
        "world": ("ViewCoordinates", "static"),
        "world/map": ("Points3D", "static"),
        "world/trajectory/pred": ("LineStrips3D", "static"),
        "world/trajectory/gt": ("LineStrips3D", "static"),
        "world/objects/tracks": ("LineStrips3D", "static"),
        "world/objects/gt_tracks": ("LineStrips3D", "static"),
        "run": ("TextDocument", "static"),
    }
    per_frame = {p: f"rerun.archetypes.{a}" for p, (a, k) in kinds.items() if k == "frame"}
    static = {p: f"rerun.archetypes.{a}" for p, (a, k) in kinds.items() if k == "static"}
    for path, arch in per_frame.items():
        e = ents["/" + path]
        assert arch in e["archetypes"], (path, e["archetypes"])
        assert sorted(e["frames"]) == FRAMES, (path, e["frames"])  # one row per frame
    # object motion exists for the pairs (k, k+1) inside the run: all frames but the last,
    # which clears the arrows (latest-at would show the previous frame's)
    for path in ("world/objects/pred", "world/objects/gt"):
        e = ents["/" + path]
        assert "rerun.archetypes.Arrows3D" in e["archetypes"]
        assert sorted(e["frames"]) == FRAMES, path
        assert all(len(rows_at(e, "Arrows3D:vectors", f)) == 1 for f in FRAMES[:-1])
        assert rows_at(e, "Arrows3D:vectors", FRAMES[-1]) == []
    for path, arch in static.items():
        e = ents["/" + path]
        assert arch in e["archetypes"] and e["static"] >= 1 and not e["frames"], path
    cam = ents["/world/camera"]
    assert {"Pinhole:image_from_camera", "Pinhole:resolution", "Transform3D:translation",
            "Transform3D:mat3x3"} <= cam["components"]
    assert "rerun.archetypes.AnnotationContext" in ents["/world/camera/segmentation"]["archetypes"]
    # time timeline from times.txt (0.1 s a frame)
    tcol = [rb.column("time").to_pylist() for rb in cam["batches"] if "time" in rb.schema.names]
    secs = sorted(t.total_seconds() if hasattr(t, "total_seconds") else t / 1e9
                  for t in tcol[0])
    np.testing.assert_allclose(secs, [0.1 * f for f in FRAMES], atol=1e-6)


def test_annotation_labels_class_and_id(recording):
    _, _, ents = recording
    ctx = rows_at(ents["/world/camera/segmentation"], "AnnotationContext:context")[0][0]
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in ctx}
    assert labels[3] == "car 3" and labels[0] == "background"
    arrow_labels = rows_at(ents["/world/objects/pred"], "Arrows3D:labels", FRAMES[0])[0]
    assert len(arrow_labels) == 1 and arrow_labels[0].startswith("car 3: ")
    # the parked car 4 of objects.txt neither moves nor is predicted: no arrow, no track
    for f in FRAMES[:-1]:
        assert len(rows_at(ents["/world/objects/gt"], "Arrows3D:vectors", f)[0]) == 1
    assert len(rows_at(ents["/world/objects/gt_tracks"], "LineStrips3D:strips")[0]) == 1


def _inside_car(X_seq: np.ndarray, frame: int, margin: float = 0.15) -> np.ndarray:
    cam_z = gt_trajectory(frame + 1)[frame, 2, 3]
    c = car_pose(frame, cam_z)[:3, 3]
    return np.all(np.abs(X_seq - c) <= CAR_HALF + margin, axis=1)


def test_depth_and_clouds_scaled_onto_ground_truth(recording):
    """Points of every frame lie on the scene's surfaces in metres (scale 4 recovered)."""
    _, _, ents = recording
    gt = gt_trajectory(FIRST + N_FRAMES)
    for f in FRAMES:
        pts = np.asarray(rows_at(ents["/world/points"], "Points3D:positions", f)[0])
        assert len(pts) == 32 * 16  # voxel 0: every pixel, all depths valid and < max_depth
        # the display world is the GT re-based to the run's first frame: back to the sequence's
        X = (gt[FIRST] @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
        d = np.min(np.stack([np.abs(X[:, 1] - CAMERA_HEIGHT),
                             np.abs(np.abs(X[:, 0] - STREET_CX) - WALL_X),
                             np.abs(X[:, 2] - (gt[f, 2, 3] + FAR_Z))]), axis=0)
        on_car = _inside_car(X, f)
        assert 0 < on_car.sum() < 100
        assert np.max(d[~on_car]) < 0.1, (f, np.max(d[~on_car]))
    depth = rows_at(ents["/world/camera/depth"], "DepthImage:buffer", FRAMES[0])[0][0]
    fmt = rows_at(ents["/world/camera/depth"], "DepthImage:format", FRAMES[0])[0][0]
    assert fmt["width"] == 32 and fmt["height"] == 16
    d = np.frombuffer(bytes(depth), dtype=np.float16).reshape(16, 32)
    assert FAR_Z * 0.9 < d.max() <= FAR_Z * 1.01 and d.min() > 0  # metres, not network units


def test_object_arrows_match_ground_truth(recording):
    _, _, ents = recording
    gt = gt_trajectory(FIRST + N_FRAMES)
    for f in FRAMES[:-1]:
        po = np.asarray(rows_at(ents["/world/objects/pred"], "Arrows3D:origins", f)[0])
        pv = np.asarray(rows_at(ents["/world/objects/pred"], "Arrows3D:vectors", f)[0])
        gv = np.asarray(rows_at(ents["/world/objects/gt"], "Arrows3D:vectors", f)[0])
        go = np.asarray(rows_at(ents["/world/objects/gt"], "Arrows3D:origins", f)[0])
        # the car translates without turning: every point of it moves by the same vector
        # (both drawn as velocity x 1 s: 10x the per-frame motion at 0.1 s a frame)
        np.testing.assert_allclose(pv, gv, atol=2e-2)
        X = (gt[FIRST] @ np.append(po[0], 1.0))[:3]
        assert _inside_car(X[None], f)[0]  # mask centroid: on the car (its visible face)
        Xg = (gt[FIRST] @ np.append(go[0], 1.0))[:3]
        assert _inside_car(Xg[None], f, margin=1e-6)[0]  # GT arrow starts at the car's origin
    tr = np.asarray(rows_at(ents["/world/objects/tracks"], "LineStrips3D:strips")[0][0])
    gtr = np.asarray(rows_at(ents["/world/objects/gt_tracks"], "LineStrips3D:strips")[0][0])
    assert tr.shape == gtr.shape == (N_FRAMES, 3)
    assert np.ptp(tr - gtr, axis=0).max() < 2e-3  # same path, offset by centroid - origin


def test_alignment_and_errors(run_dir, recording):
    al = align_run(read_run(run_dir))
    assert al.sim3.s == pytest.approx(NET_SCALE, rel=1e-6)
    _, _, ents = recording
    for name in ("position_m", "relative_translation_m", "relative_rotation_deg"):
        errs = [rows_at(ents["/errors/" + name], "Scalars:scalars", f)[0][0] for f in FRAMES]
        assert max(errs) < 1e-3, name  # arccos of 9-digit pose files: ~1e-4 deg


def test_ply_written_and_matches_map(recording):
    _, ply, ents = recording
    pcd = o3d.io.read_point_cloud(str(ply))
    pts = np.asarray(rows_at(ents["/world/map"], "Points3D:positions")[0])
    assert len(pcd.points) == len(pts) > 100 and pcd.has_colors()
    np.testing.assert_allclose(np.asarray(pcd.points), pts, atol=1e-4)


def test_every_and_voxel(run_dir, tmp_path):
    out = write_recording(run_dir, out=tmp_path / "r.rrd", every=2, voxel=1.0)
    ents = read_rrd(out)
    assert sorted(ents["/world/camera"]["frames"]) == FRAMES
    assert sorted(ents["/world/points"]["frames"]) == FRAMES[::2]
    assert sorted(ents["/world/camera/image"]["frames"]) == FRAMES[::2]
    assert "/world/map" not in ents  # no --ply: no map
    n_vox = len(rows_at(ents["/world/points"], "Points3D:positions", FRAMES[0])[0])
    assert 0 < n_vox < 32 * 16  # a 1 m voxel grid merges near-ground pixels


def test_moved_images_found_through_data_root(run_dir, tmp_path):
    moved = tmp_path / "moved"
    shutil.copytree(run_dir.parent / "data", moved)
    run2 = tmp_path / "run"
    shutil.copytree(run_dir, run2)
    m = json.loads((run2 / "run.json").read_text())
    m["image_dir"] = str(tmp_path / "gone" / "image_2")
    m["gt_poses"] = str(tmp_path / "gone" / "09.txt")
    (run2 / "run.json").write_text(json.dumps(m))
    no_root = read_rrd(write_recording(run2, out=tmp_path / "a.rrd"))
    assert "/world/camera/image" not in no_root and "/world/trajectory/gt" not in no_root
    assert sorted(no_root["/world/points"]["frames"]) == FRAMES  # coloured by depth
    with_root = read_rrd(write_recording(run2, out=tmp_path / "b.rrd", data_root=moved))
    assert sorted(with_root["/world/camera/image"]["frames"]) == FRAMES
    assert "/world/trajectory/gt" in with_root


def test_bad_run_directories_name_the_file(run_dir, tmp_path):
    with pytest.raises(RunDirNotFoundError, match="nowhere"):
        read_run(tmp_path / "nowhere")
    bad = tmp_path / "bad"
    shutil.copytree(run_dir, bad)
    (bad / "run.json").write_text("{not json")
    with pytest.raises(RunDirError, match=r"run\.json.*not valid JSON"):
        read_run(bad)
    shutil.copy(run_dir / "run.json", bad / "run.json")
    (bad / "poses.txt").write_text("1 2 3\n")
    with pytest.raises(RunDirError, match=r"poses\.txt:1: expected 12 numbers"):
        read_run(bad)
    shutil.copy(run_dir / "poses.txt", bad / "poses.txt")
    np.save(bad / "depth" / f"{FIRST:06d}.npy", np.zeros((3, 3), np.float16))
    with pytest.raises(RunDirError, match=rf"{FIRST:06d}\.npy: depth shape \(3, 3\)"):
        write_recording(bad, out=tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists() and not list(tmp_path.glob(".x.rrd.tmp-*"))
    (bad / "depth" / f"{FIRST:06d}.npy").unlink()
    with pytest.raises(RunDirNotFoundError, match=rf"{FIRST:06d}\.npy: missing"):
        write_recording(bad, out=tmp_path / "x.rrd")
    (bad / "run.json").unlink()
    assert cli.main([str(bad), "--out", str(tmp_path / "y.rrd"), "-q"]) == 2


def test_cli_writes_recording(run_dir, tmp_path, capsys):
    out = tmp_path / "cli.rrd"
    assert cli.main([str(run_dir), "--out", str(out), "--every", "3", "--voxel", "0.5"]) == 0
    assert sorted(read_rrd(out)["/world/points"]["frames"]) == FRAMES[::3]
    assert "wrote" in capsys.readouterr().err


def test_module_help_and_no_torch_or_vo_import():
    code = ("import sys, viz.recording, viz.cli; "
            "bad = [m for m in sys.modules if m == 'torch' or m == 'vo' or m.startswith('vo.')]; "
            "assert not bad, bad")
    res = subprocess.run([sys.executable, "-c", code], check=False, cwd=REPO, capture_output=True, text=True,
                         env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stderr
    res = subprocess.run([sys.executable, "-m", "viz", "--help"], check=False, cwd=REPO, capture_output=True,
                         text=True, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0 and "--serve" in res.stdout and "RUN_DIR" in res.stdout


def test_geometry_helpers():
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation
    pred = np.tile(np.eye(4), (6, 1, 1))
    pred[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.2, (6, 3))).as_matrix()
    pred[:, :3, 3] = rng.normal(0, 1, (6, 3))
    sim = Similarity(2.5, Rotation.from_rotvec([0.1, -0.3, 0.2]).as_matrix(), np.array([1.0, 2, 3]))
    moved = sim.poses(pred)
    np.testing.assert_allclose(moved[:, :3, 3], sim.points(pred[:, :3, 3]), atol=1e-12)
    np.testing.assert_allclose(moved[:, :3, :3], sim.R @ pred[:, :3, :3], atol=1e-12)
    # GT object motion M_k of the object's origin is the world displacement, seen from camera k
    T_w_k, T_w_o0, T_w_o1 = pred[0], pred[1], pred[2]
    M_k = gt_object_motion(T_w_k, T_w_o0, T_w_o1)
    c = (np.linalg.inv(T_w_k) @ T_w_o0[:, 3])[:3]
    np.testing.assert_allclose(T_w_k[:3, :3] @ object_motion_vector(M_k, c),
                               T_w_o1[:3, 3] - T_w_o0[:3, 3], atol=1e-12)


def test_preprocess_crop_then_resize():
    img = np.arange(40 * 20, dtype=np.uint16).reshape(20, 40)
    out = preprocess(img, {"kind": "crop", "box": [10, 0, 30, 20]}, (10, 10), nearest=True)
    assert out.shape == (10, 10) and out.min() >= 10 and (out % 40).max() < 30
    with pytest.raises(ValueError, match="unknown preprocess"):
        preprocess(img, {"kind": "warp"}, (10, 10))


def test_serve_binds_localhost_only(recording, monkeypatch):
    from viz import recording as rec_mod

    calls = []

    class FakePopen:
        def __init__(self, cmd, **kw):
            calls.append(cmd)

        def wait(self, timeout=None):
            return 0

        def poll(self):
            return 0

    monkeypatch.setattr(rec_mod.subprocess, "Popen", FakePopen)
    rec_mod.serve_web(recording[0], web_port=19090, grpc_port=19876)
    cmd = calls[0]
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and "0.0.0.0" not in cmd
    assert "--serve-web" in cmd and cmd[-1] == str(recording[0])


def test_render_picture_from_recording(recording, tmp_path):
    import cv2

    from viz.render import render_recording

    png = render_recording(recording[0], tmp_path / "pic.png")
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 600
    assert img.std() > 10  # something was drawn


def test_map_accumulator_voxel_means_are_exact():
    from viz.pointcloud import MapAccumulator

    rng = np.random.default_rng(3)
    clouds = []
    for _ in range(7):
        pcd = o3d.geometry.PointCloud()
        pcd.points = o3d.utility.Vector3dVector(rng.uniform(-2, 2, (200, 3)))
        pcd.colors = o3d.utility.Vector3dVector(rng.uniform(0, 1, (200, 3)))
        clouds.append(pcd)
    pts = np.concatenate([np.asarray(c.points) for c in clouds])
    cols = np.concatenate([np.asarray(c.colors) for c in clouds])
    keys = [tuple(k) for k in np.floor(pts / 0.5).astype(int)]
    expect = {}
    for k, p, c in zip(keys, pts, cols):
        e = expect.setdefault(k, [np.zeros(3), np.zeros(3), 0])
        e[0] += p
        e[1] += c
        e[2] += 1
    for flush in (1, 2, 3, 100):  # merge order must not change the voxel means
        acc = MapAccumulator(0.5, flush_every=flush)
        for c in clouds:
            acc.add(c)
        out = acc.result()
        got_p, got_c = np.asarray(out.points), np.asarray(out.colors)
        assert len(got_p) == len(expect)
        for p, c in zip(got_p, got_c):
            e = expect[tuple(np.floor(p / 0.5).astype(int))]
            np.testing.assert_allclose(p, e[0] / e[2], atol=1e-9)
            np.testing.assert_allclose(c, e[1] / e[2], atol=1e-9)


def test_all_points_dropped_warns_and_skips_ply(run_dir, tmp_path, caplog):
    ply = tmp_path / "m.ply"
    with caplog.at_level("WARNING", logger="viz.recording"):
        out = write_recording(run_dir, out=tmp_path / "r.rrd", ply=ply, max_depth=0.01)
    assert out.is_file() and not ply.exists()
    assert "gives no points" in caplog.text and "not written" in caplog.text


def _summary_text(rrd: Path) -> str:
    e = read_rrd(rrd)["/run"]
    for rb in e["batches"]:
        for name in rb.schema.names:
            if name.endswith("TextDocument:text"):
                return str(rb.column(name).to_pylist())
    raise AssertionError("no run summary text")


def test_the_summary_says_when_a_run_is_in_metres(tmp_path):
    run = make_run_dir(tmp_path, n_frames=N_FRAMES)
    plain = _summary_text(write_recording(run, out=tmp_path / "plain.rrd"))
    assert "metres" not in plain.split("Legend")[0]
    manifest = json.loads((run / "run.json").read_text())
    manifest["units"] = {"length": "metres: ...", "metric": True, "camera_height": 1.65}
    (run / "run.json").write_text(json.dumps(manifest))
    metric = _summary_text(write_recording(run, out=tmp_path / "metric.rrd"))
    assert "written in metres" in metric and "1.65 m" in metric
    assert "SE(3), the default for a run written in metres" in metric and "Sim(3) ATE" in metric
    assert "SE(3)" not in plain and "Sim(3) ATE" not in plain  # not metric: vo-eval's sim3


def test_the_summary_says_which_pose_back_end_made_the_run(tmp_path):
    run = make_run_dir(tmp_path, n_frames=N_FRAMES)
    manifest = json.loads((run / "run.json").read_text())
    manifest["pose"] = {"backend": "net"}
    (run / "run.json").write_text(json.dumps(manifest))
    assert "`--pose net`, the paper's mode" in _summary_text(
        write_recording(run, out=tmp_path / "net.rrd"))
    manifest["pose"] = {"backend": "geometric", "sources": {"essential": 7, "pnp": 1},
                        "window": None}
    (run / "run.json").write_text(json.dumps(manifest))
    text = _summary_text(write_recording(run, out=tmp_path / "geo.rrd"))
    assert "geometric on the network's depth, pair by pair (essential 7, pnp 1)" in text
    manifest["pose"]["window"] = {"config": {"size": 4}}
    (run / "run.json").write_text(json.dumps(manifest))
    assert "bundle-adjusted over 4 keyframes" in _summary_text(
        write_recording(run, out=tmp_path / "win.rrd"))


def test_metric_runs_align_se3_by_default(tmp_path):
    from viz.recording import resolve_align

    run = read_run(make_run_dir(tmp_path, n_frames=N_FRAMES))
    assert resolve_align(run, "auto") == "sim3" and resolve_align(run, None) == "sim3"
    run.manifest["units"] = {"metric": True, "camera_height": 1.65}
    assert resolve_align(run, "auto") == "se3" and resolve_align(run, "sim3") == "sim3"


def test_chase_frame_follows_the_camera_level(recording):
    """world/chase: the camera's position and heading per frame, without pitch and roll."""
    from viz.recording import levelled

    _, _, ents = recording
    e = ents["/world/chase"]
    assert sorted(e["frames"]) == FRAMES
    cam = ents["/world/camera"]
    headings = []
    for f in FRAMES:
        t = np.asarray(rows_at(e, "Transform3D:translation", f)[0]).reshape(3)
        np.testing.assert_allclose(t, np.asarray(rows_at(cam, "Transform3D:translation", f)[0])
                                   .reshape(3), atol=1e-5)
        R = np.asarray(rows_at(e, "Transform3D:mat3x3", f)[0]).reshape(3, 3).T  # column-major
        np.testing.assert_allclose(R[:, 1], [0, 1, 0], atol=1e-6)  # y stays world y (up)
        # the heading: the camera's forward, its pitch taken out, is the chase frame's forward
        fwd = run_pose_aligned(ents, f)[:3, 2]
        level = np.array([fwd[0], 0.0, fwd[2]]) / np.hypot(fwd[0], fwd[2])
        np.testing.assert_allclose(R[:, 2], level, atol=1e-6)
        headings.append(np.arctan2(R[0, 2], R[2, 2]))
    assert np.ptp(headings) > 1e-3  # the street curves: a fixed chase frame would fail above

    def rot(axis: int, a: float) -> np.ndarray:
        i, j = [k for k in range(3) if k != axis]
        M = np.eye(3)
        M[i, i] = M[j, j] = np.cos(a)
        M[i, j], M[j, i] = (-np.sin(a), np.sin(a)) if axis != 1 else (np.sin(a), -np.sin(a))
        return M

    T = np.eye(4)
    T[:3, :3] = rot(1, 0.5) @ rot(0, 0.2) @ rot(2, 0.1)  # yaw 0.5 rad, then pitch and roll
    T[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(levelled(T)[:3, :3], rot(1, 0.5), atol=1e-12)
    np.testing.assert_allclose(levelled(T)[:3, 3], [1.0, 2.0, 3.0])


def test_object_arrows_drawn_on_the_image(run_dir, recording):
    """world/camera/objects: the predicted arrows projected into the image, same labels."""
    _, _, ents = recording
    run = read_run(run_dir)
    img, pred = ents["/world/camera/objects"], ents["/world/objects/pred"]
    assert "rerun.archetypes.Arrows2D" in img["archetypes"]
    K = np.asarray(run.intrinsics)
    for f in FRAMES[:-1]:
        assert rows_at(img, "Arrows2D:labels", f) == rows_at(pred, "Arrows3D:labels", f)
        o3 = np.asarray(rows_at(pred, "Arrows3D:origins", f)[0], float)
        T = run_pose_aligned(ents, f)
        c = (np.linalg.inv(T) @ np.append(o3[0], 1.0))[:3]
        uv = (K @ c)[:2] / c[2]
        np.testing.assert_allclose(np.asarray(rows_at(img, "Arrows2D:origins", f)[0])[0], uv,
                                   atol=1e-3)
    assert rows_at(img, "Arrows2D:vectors", FRAMES[-1]) == []  # cleared with the 3D arrows


def run_pose_aligned(ents: dict, frame: int) -> np.ndarray:
    cam = ents["/world/camera"]
    T = np.eye(4)
    T[:3, :3] = np.asarray(rows_at(cam, "Transform3D:mat3x3", frame)[0]).reshape(3, 3).T
    T[:3, 3] = np.asarray(rows_at(cam, "Transform3D:translation", frame)[0]).reshape(3)
    return T
