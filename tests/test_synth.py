"""Synthetic street world: layout, determinism, conventions, and exact ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vo.synth import (
    SequenceExistsError,
    SynthError,
    ensure_demo,
    generate,
    kitti_intrinsics,
    main,
    parse_size,
)
from vo.synth.writer import sequence_complete

W, H = 256, 80  # small, but a lead car still covers a few hundred pixels
FRAMES = 6


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    generate("mix", root, frames=FRAMES, seed=3, size=(W, H), scenario="mixed")
    return root


def read_poses(path: Path) -> np.ndarray:
    rows = np.loadtxt(path).reshape(-1, 12)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :4] = rows.reshape(-1, 3, 4)
    return T


def read_objects(path: Path) -> dict[tuple[int, int], tuple[str, np.ndarray]]:
    out = {}
    for line in path.read_text().splitlines():
        f = line.split()
        T = np.eye(4)
        T[:3, :4] = np.array(f[3:], np.float64).reshape(3, 4)
        out[(int(f[0]), int(f[1]))] = (f[2], T)
    return out


def read_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        key, vals = line.split(":", 1)
        out[key] = np.array(vals.split(), np.float64).reshape(3, 4)
    return out


def load_frame(seq: Path, k: int):
    img = cv2.imread(str(seq / "image_2" / f"{k:06d}.png"), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32)
    depth = cv2.imread(str(seq / "depth_2" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
    inst = cv2.imread(str(seq / "instances_2" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
    return img, depth, inst


def test_layout_and_file_formats(root):
    seq = root / "sequences" / "mix"
    for sub in ("image_2", "depth_2", "instances_2"):
        names = sorted(p.name for p in (seq / sub).glob("*.png"))
        assert names == [f"{k:06d}.png" for k in range(FRAMES)], sub
    img, depth, inst = load_frame(seq, 0)
    assert img.shape == (H, W, 3)
    raw = cv2.imread(str(seq / "image_2" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint8 and raw.shape == (H, W, 3)
    assert depth.dtype == np.uint16 and depth.shape == (H, W)
    assert inst.dtype == np.uint16 and inst.shape == (H, W)
    times = (seq / "times.txt").read_text().split()
    assert np.allclose(np.array(times, float), 0.1 * np.arange(FRAMES))
    assert "e" in times[1]
    calib = read_calib(seq / "calib.txt")
    assert set(calib) == {"P0", "P2"}
    assert np.array_equal(calib["P0"], calib["P2"])
    K = kitti_intrinsics(W, H)
    assert np.allclose(calib["P2"][:, :3], K, atol=1e-9) and np.allclose(calib["P2"][:, 3], 0)
    meta = json.loads((seq / "meta.json").read_text())
    assert meta["frames"] == FRAMES and meta["seed"] == 3 and meta["size"] == [W, H]
    assert meta["scenario"] == "mixed" and len(meta["speeds_mps"]) == FRAMES
    assert sequence_complete(root, "mix")


def test_intrinsics_follow_the_kitti_resize():
    K = kitti_intrinsics(416, 128)
    assert K[0, 0] == pytest.approx(718.856 * 416 / 1241)
    assert K[1, 1] == pytest.approx(718.856 * 128 / 376)
    assert K[0, 2] == pytest.approx(607.1928 * 416 / 1241)
    K = kitti_intrinsics(1241, 376)
    assert K[0, 0] == pytest.approx(K[1, 1]) == pytest.approx(718.856)


def test_poses_start_at_identity_and_move_like_a_car(root):
    T = read_poses(root / "poses" / "mix.txt")
    assert T.shape == (FRAMES, 4, 4)
    assert np.array_equal(T[0], np.eye(4))
    for Ti in T:
        R = Ti[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert np.all(step > 0.5) and np.all(step < 1.5)  # ~1 m per frame at the start
    # forward is +z of the camera, the height stays near constant (y down)
    assert T[-1, 2, 3] > 3.0
    assert np.all(np.abs(T[:, 1, 3]) < 0.1)


def test_depth_png_convention(root):
    seq = root / "sequences" / "mix"
    _, depth, inst = load_frame(seq, 0)
    metres = depth / 256.0
    K = kitti_intrinsics(W, H)
    # the sky (top rows of a street view) has no surface: 0
    assert (depth == 0).any()
    assert metres.max() <= 255.0
    # the road below the horizon, straight ahead in the centre of the bottom row,
    # is at z = h * fy / (v - cy) for a camera at height h ~ 1.65 m
    v = H - 1
    z_road = 1.65 * K[1, 1] / (v - K[1, 2])
    cols = np.nonzero(inst[v] == 0)[0]
    assert len(cols) > 0
    centre = cols[np.argmin(np.abs(cols - W / 2))]
    assert metres[v, centre] == pytest.approx(z_road, rel=0.1)


def test_instances_and_classes(root):
    seq = root / "sequences" / "mix"
    classes = json.loads((seq / "instances_2" / "classes.json").read_text())
    assert classes and all(int(k) > 0 for k in classes)
    assert set(classes.values()) <= {"car", "truck", "bus", "person", "bicycle", "motorcycle"}
    assert "car" in classes.values()
    objects = read_objects(seq / "objects.txt")
    ids_in_file = {i for (_, i) in objects}
    assert ids_in_file == {int(k) for k in classes}
    for (f, i), (cls, T) in objects.items():
        assert classes[str(i)] == cls
        assert 0 <= f < FRAMES
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    seen = []
    for k in range(FRAMES):
        _, _, inst = load_frame(seq, k)
        ids = set(np.unique(inst).tolist()) - {0}
        assert ids <= ids_in_file
        seen.append(ids)
    # the lead car drives ahead the whole time: the same id in every frame
    common = set.intersection(*seen)
    assert common, "no instance is visible in all frames"
    lead = [i for i in common if classes[str(i)] == "car"]
    assert lead


def test_deterministic_for_seed(tmp_path, root):
    generate("again", tmp_path, frames=FRAMES, seed=3, size=(W, H), scenario="mixed")
    generate("other", tmp_path, frames=FRAMES, seed=4, size=(W, H), scenario="mixed")
    a, b, c = (root / "sequences" / "mix", tmp_path / "sequences" / "again", tmp_path / "sequences" / "other")
    for rel in ("image_2/000003.png", "depth_2/000003.png", "instances_2/000003.png", "objects.txt", "calib.txt"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (root / "poses" / "mix.txt").read_bytes() == (tmp_path / "poses" / "again.txt").read_bytes()
    assert (a / "image_2/000003.png").read_bytes() != (c / "image_2/000003.png").read_bytes()
    assert (root / "poses" / "mix.txt").read_bytes() != (tmp_path / "poses" / "other.txt").read_bytes()


def _project(X, K):
    z = X[..., 2]
    uv = (X @ K.T)[..., :2] / np.maximum(z, 1e-6)[..., None]
    return uv, z


def _photometric(seq: Path, k: int, K: np.ndarray, T_w_c: np.ndarray, objects, object_motion: bool):
    img_k, d_k, inst_k = load_frame(seq, k)
    img_n, d_n, inst_n = load_frame(seq, k + 1)
    depth = d_k / 256.0
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    X_k = (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T) * depth[..., None]
    T_n_k = np.linalg.inv(T_w_c[k + 1]) @ T_w_c[k]
    Xh = np.concatenate([X_k, np.ones((h, w, 1))], -1)
    X_n = Xh @ T_n_k.T
    if object_motion:
        for i in np.unique(inst_k):
            if i == 0 or (k, i) not in objects or (k + 1, i) not in objects:
                continue
            T_w_o_k, T_w_o_n = objects[(k, i)][1], objects[(k + 1, i)][1]
            # a point rigidly attached to object i: p_n = T_n_w T_w_o(k+1) T_o_w(k) T_w_k p_k
            T = np.linalg.inv(T_w_c[k + 1]) @ T_w_o_n @ np.linalg.inv(T_w_o_k) @ T_w_c[k]
            m = inst_k == i
            X_n[m] = Xh[m] @ T.T
    uv, z = _project(X_n[..., :3], K)
    warped = cv2.remap(img_n, uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1) & (depth > 0) & (z > 0)
    ui = np.clip(np.round(uv[..., 0]).astype(int), 0, w - 1)
    vi = np.clip(np.round(uv[..., 1]).astype(int), 0, h - 1)
    d_seen = d_n[vi, ui] / 256.0
    visible = inside & (np.abs(d_seen - z) < 0.03 * z + 0.05)
    # a pixel whose 3x3 neighbourhood spans a depth discontinuity mixes two
    # surfaces in its anti-aliased colour: no single motion can warp it exactly
    # (inverse depth is affine on a plane, so its second differences flag
    # discontinuities and creases)
    idepth = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-3), 0.0)
    pad = np.pad(idepth, 1, mode="edge")
    lap = np.maximum(
        np.abs(pad[1:-1, :-2] + pad[1:-1, 2:] - 2 * idepth), np.abs(pad[:-2, 1:-1] + pad[2:, 1:-1] - 2 * idepth)
    )
    edge = (lap > 0.02 * idepth + 1e-4).astype(np.uint8)
    smooth = cv2.dilate(edge, np.ones((3, 3), np.uint8)) == 0
    err = np.abs(warped - img_k).mean(-1)
    return err, visible & smooth, inst_k, inst_n[vi, ui]


def test_ground_truth_warp_is_photometrically_consistent(root):
    seq = root / "sequences" / "mix"
    K = read_calib(seq / "calib.txt")["P2"][:, :3]
    T_w_c = read_poses(root / "poses" / "mix.txt")
    objects = read_objects(seq / "objects.txt")
    pairs = []  # (error with the camera motion only, error with the object's motion too)
    for k in range(FRAMES - 1):
        err, visible, inst_k, inst_seen = _photometric(seq, k, K, T_w_c, objects, object_motion=False)
        static = visible & (inst_k == 0) & (inst_seen == 0)
        assert static.sum() > 0.15 * static.size  # sky, objects and edges excluded
        assert err[static].mean() < 3.0, (k, err[static].mean())
        err_obj, visible_obj, _, _ = _photometric(seq, k, K, T_w_c, objects, object_motion=True)
        for i in np.unique(inst_k):
            m = (inst_k == i) & (i > 0)
            if m.sum() < 150:
                continue
            moved = np.linalg.norm(objects[(k + 1, i)][1][:3, 3] - objects[(k, i)][1][:3, 3])
            if moved < 0.3:
                continue  # parked, or a pedestrian barely moving
            if (m & visible_obj).sum() < 50:
                continue  # leaving the view or hidden in frame k+1
            wrong = err[m].mean()
            right = err_obj[m & visible_obj].mean()
            # sharp lamps, plates and trim on a car a few dozen pixels wide keep
            # a few grey levels of interpolation error even when exact
            assert right < 0.5 * wrong, (k, i, wrong, right)
            pairs.append((wrong, right))
    assert pairs, "no moving object large enough in view"
    wrong, right = np.mean(pairs, axis=0)
    assert wrong > 15.0  # the static warp is wrong on a moving object
    assert right < 6.0 and right < wrong / 4  # and its ground-truth motion makes it right


def test_refuses_to_overwrite_without_force(root):
    with pytest.raises(SequenceExistsError, match="already exists"):
        generate("mix", root, frames=FRAMES, seed=3, size=(W, H))
    assert main(["mix", "--data-root", str(root), "--frames", "4", "--size", "64x32", "--quiet"]) == 2


def test_force_overwrites_atomically(tmp_path):
    generate("s", tmp_path, frames=3, seed=0, size=(64, 32), scenario="static")
    generate("s", tmp_path, frames=4, seed=1, size=(64, 32), scenario="static", force=True)
    seq = tmp_path / "sequences" / "s"
    assert len(list((seq / "image_2").glob("*.png"))) == 4
    assert len((tmp_path / "poses" / "s.txt").read_text().splitlines()) == 4
    leftovers = [p.name for p in (tmp_path / "sequences").iterdir() if p.name != "s"]
    assert leftovers == []
    # the static scenario has only parked (still) objects
    objs = read_objects(seq / "objects.txt")
    for (_f, i), (_, T) in objs.items():
        assert np.allclose(T, objs[(0, i)][1], atol=1e-6)


def test_bad_arguments():
    with pytest.raises(SynthError, match="WIDTHxHEIGHT"):
        parse_size("416by128")
    with pytest.raises(SynthError, match="at least 16"):
        parse_size("8x8")
    assert parse_size("1242x375") == (1242, 375)
    with pytest.raises(SynthError, match="at least 3 frames"):
        generate("x", "/nonexistent-root-never-written", frames=2)
    with pytest.raises(SynthError, match="scenario"):
        generate("x", "/nonexistent-root-never-written", frames=5, scenario="rush-hour")
    with pytest.raises(SystemExit):
        main(["--help"])


def test_cli_writes_a_sequence(tmp_path, capsys):
    rc = main(["cli", "--data-root", str(tmp_path), "--frames", "3", "--size", "64x32", "--scenario", "lead", "--seed", "5", "--quiet"])
    assert rc == 0
    assert sequence_complete(tmp_path, "cli")
    assert main(["x", "--data-root", str(tmp_path), "--size", "12x5", "--quiet"]) == 2
    assert "at least 16 pixels" in capsys.readouterr().err


def test_ensure_demo_is_idempotent(tmp_path, monkeypatch):
    from vo.synth import writer

    calls = []
    real = writer.generate

    def small(name, root, **kw):
        calls.append(name)
        kw.update(frames=3, size=(64, 32))
        return real(name, root, **kw)

    monkeypatch.setattr(writer, "generate", small)
    path = ensure_demo(tmp_path)
    assert path == tmp_path / "sequences" / "demo" and calls == ["demo"]
    meta = json.loads((path / "meta.json").read_text())
    assert meta["scenario"] == "mixed" and meta["seed"] == 0
    assert ensure_demo(tmp_path) == path and calls == ["demo"]  # complete: not regenerated
    (path / "image_2" / "000001.png").unlink()  # incomplete now
    ensure_demo(tmp_path)
    assert calls == ["demo", "demo"]


def test_drive_stops_turns_and_lead_car_keeps_its_distance():
    from vo.synth.writer import plan_scene

    scene = plan_scene(120, 0, (W, H), "mixed")
    T_w_c = scene.T_w_m @ scene.world.T_m_c
    steps = np.linalg.norm(np.diff(T_w_c[:, :3, 3], axis=0), axis=1)
    assert scene.stops, "the first intersection always has a stop"
    first, last = scene.stops[0]
    assert 4 <= last - first <= 10
    assert np.all(steps[first:last] < 0.01)  # standing (suspension settles by millimetres)
    assert 0.85 < steps[:5].mean() < 1.2  # KITTI-like cruising before braking
    yaw = np.unwrap(np.arctan2(T_w_c[:, 0, 2], T_w_c[:, 2, 2]))
    assert abs(yaw[-1] - yaw[0]) > np.deg2rad(60)  # it turned at the intersection
    pitch = np.arcsin(-T_w_c[:, 1, 2])
    assert 0 < np.abs(pitch).max() < np.deg2rad(3)
    lead = [ob for ob in scene.world.objects if ob.role == "lead"]
    assert len(lead) == 1 and lead[0].id == 1
    gap = np.linalg.norm(lead[0].poses[:, [0, 2], 3] - scene.world.T_m_c[:, [0, 2], 3], axis=1)
    straight = slice(0, first)  # before the turn the gap along the road is the distance
    assert gap[straight].std() < 0.2 and 8.0 < gap[straight].mean() < 15.0
    # the lead car moves exactly as fast as the camera along the route
    lead_steps = np.linalg.norm(np.diff(lead[0].poses[:, [0, 2], 3], axis=0), axis=1)
    assert np.allclose(lead_steps[:first], steps[:first], atol=0.06)
