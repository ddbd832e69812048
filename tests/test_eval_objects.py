"""Object-motion errors on a synthetic scene with known object poses."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.cli import main
from eval.errors import EvalInputError
from eval.io import write_poses
from eval.objects import evaluate_objects, read_gt_objects

N = 12
UNITS = 0.5          # network units per metre: the ego scale to recover is 2


def pose(xyz, yaw):
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec([0, yaw, 0]).as_matrix()
    out[:3, 3] = xyz
    return out


def scene():
    cams = np.stack([pose([0.1 * np.sin(k), 0, 1.2 * k], 0.01 * k) for k in range(N)])
    objs = {3: ("car", [pose([2 + 0.5 * k, 0, 10 + 0.8 * k], 0.02 * k) for k in range(N)]),
            5: ("car", [pose([-3, 0, 15], 0.4)] * N)}
    return cams, objs


def write_scene(tmp_path, t_offset=0.0, tracks=True):
    cams, objs = scene()
    gt_poses = tmp_path / "poses.txt"
    write_poses(gt_poses, cams)
    lines = []
    for k in range(N):
        for oid, (cls, poses) in objs.items():
            nums = " ".join(f"{v:.12g}" for v in poses[k][:3].reshape(-1))
            lines.append(f"{k} {oid} {cls} {nums}")
    (tmp_path / "objects.txt").write_text("\n".join(lines) + "\n")
    run = tmp_path / "run"
    run.mkdir()
    pred = np.linalg.inv(cams[:1]) @ cams
    pred[:, :3, 3] *= UNITS
    write_poses(run / "poses.txt", pred)
    recs = []
    for k in range(N - 1):
        for oid, (cls, poses) in objs.items():
            m = np.linalg.inv(cams[k]) @ poses[k + 1] @ np.linalg.inv(poses[k]) @ cams[k]
            c = (np.linalg.inv(cams[k]) @ poses[k])[:3, 3] * UNITS
            recs.append({"frame": k, "id": oid, "class": cls,
                         "t": (m[:3, 3] * UNITS + [t_offset, 0, 0]).tolist(),
                         "r": Rotation.from_matrix(m[:3, :3]).as_rotvec().tolist(),
                         "centroid_cam": c.tolist(), "pixels": 100})
        recs.append({"frame": k, "id": 9, "class": "person", "t": [0, 0, 0], "r": [0, 0, 0]})
    (run / "objects.jsonl").write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    if tracks:
        base = np.linalg.inv(cams[0])
        positions = [((base @ objs[3][1][k])[:3, 3] * UNITS).tolist() for k in range(N)]
        (run / "object_tracks.json").write_text(json.dumps(
            {"tracks": [{"id": 3, "class": "car", "frames": list(range(N)), "positions": positions}]}))
    (run / "run.json").write_text(json.dumps({"format": "vo-run", "version": 1, "sequence": "s0",
                                              "first_frame": 0, "frame_count": N, "gt_poses": str(gt_poses),
                                              "has_objects": True}))
    return run, tmp_path / "objects.txt", cams, objs


def test_exact_prediction_scores_zero_and_static_baseline(tmp_path):
    run, gt_objects, cams, objs = write_scene(tmp_path)
    res = evaluate_objects(run, gt_objects)
    assert res["ego_scale"] == pytest.approx(1 / UNITS)
    assert res["obj_count"] == 2 * (N - 1) and res["obj_unmatched"] == N - 1
    assert res["obj_trans_err"] < 1e-9 and res["obj_rot_err"] < 1e-6 and res["obj_centroid_err"] < 1e-9
    # Static baseline: object 5 does not move (error 0), object 3 moves by M_k.
    moving = [np.linalg.inv(cams[k]) @ objs[3][1][k + 1] @ np.linalg.inv(objs[3][1][k]) @ cams[k]
              for k in range(N - 1)]
    expected_t = np.mean([np.linalg.norm(m[:3, 3]) for m in moving] + [0.0] * (N - 1))
    assert res["static_trans_err"] == pytest.approx(expected_t, rel=1e-9)
    assert res["static_rot_err"] == pytest.approx(np.degrees(0.02) / 2, rel=1e-6)
    # Tracks: exact, against the static baseline (displacement from the first frame).
    assert res["track_count"] == 1 and res["track_err"] < 1e-9
    disp = [np.linalg.norm(objs[3][1][k][:3, 3] - objs[3][1][0][:3, 3]) for k in range(1, N)]
    assert res["static_track_err"] == pytest.approx(np.sqrt(np.mean(np.square(disp))), rel=1e-6)


def test_translation_offset_is_scaled_by_ego_scale(tmp_path):
    run, gt_objects, _, _ = write_scene(tmp_path, t_offset=0.1, tracks=False)
    res = evaluate_objects(run, gt_objects)
    assert res["obj_trans_err"] == pytest.approx(0.1 / UNITS, rel=1e-9)     # 0.2 m
    assert res["obj_rot_err"] < 1e-6
    assert "track_count" not in res
    assert res["per_class"]["car"]["count"] == 2 * (N - 1)


def test_cli_objects_json(tmp_path, capsys):
    run, gt_objects, _, _ = write_scene(tmp_path)
    assert main(["objects", str(run), "--gt-objects", str(gt_objects), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("obj_trans_err", "obj_rot_err", "static_trans_err", "static_rot_err", "track_err", "ego_scale"):
        assert key in out


def test_bad_objects_files(tmp_path):
    run, gt_objects, _, _ = write_scene(tmp_path)
    bad = tmp_path / "bad.txt"
    bad.write_text("0 3 car 1 0 0\n")
    with pytest.raises(EvalInputError, match="12 numbers"):
        read_gt_objects(bad)
    bad.write_text("0 3 car 2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(EvalInputError, match="line 1"):
        read_gt_objects(bad)
    other = tmp_path / "other.txt"
    other.write_text("0 42 car 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(EvalInputError, match="matched by id"):
        evaluate_objects(run, other)
    (run / "objects.jsonl").write_text('{"frame": 0, "id": 3}\n')
    with pytest.raises(EvalInputError, match="objects.jsonl:1"):
        evaluate_objects(run, gt_objects)
    (run / "objects.jsonl").write_text('{"frame": 0, "id": 3, "t": [NaN, 0, 0], "r": [0, 0, 0]}\n')
    with pytest.raises(EvalInputError, match=r"objects\.jsonl: record 1 \(frame 0, id 3\).*finite"):
        evaluate_objects(run, gt_objects)


def test_track_breaks_score_each_piece_from_its_start(tmp_path):
    run, gt_objects, _cams, _objs = write_scene(tmp_path)
    tracks = json.loads((run / "object_tracks.json").read_text())
    tr = tracks["tracks"][0]
    # Second piece restarts 1 network unit off (a new mask centroid): harmless with breaks,
    # an error of 1 / UNITS metres without.
    tr["positions"] = [p if i < 6 else [p[0] + 1.0, p[1], p[2]] for i, p in enumerate(tr["positions"])]
    tr["breaks"] = [6]
    (run / "object_tracks.json").write_text(json.dumps(tracks))
    res = evaluate_objects(run, gt_objects)
    assert res["track_count"] == 2 and res["track_err"] < 1e-9
    tr["breaks"] = []
    (run / "object_tracks.json").write_text(json.dumps(tracks))
    assert evaluate_objects(run, gt_objects)["track_final_err"] == pytest.approx(1 / UNITS, rel=1e-9)
