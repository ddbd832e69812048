"""Scoring of per-object motions (``objects.jsonl``) against synthetic ground truth.

Ground truth (``objects.txt``, DESIGN.md): one line per object per frame,
``frame id class`` and the 12 numbers of ``T_w_o`` (row-major 3x4). With the
ground-truth camera poses ``T_w_k`` the true motion of object ``id`` from
frame k to k+1, in camera-k coordinates (docs/run-directory.md), is

    M_k = inv(T_w_k) @ T_w_o(k+1) @ inv(T_w_o(k)) @ T_w_k .

The predicted ``M_k = [R(r) | t]`` is in network units; its translation is
multiplied by the scale fitted on the ego trajectory (``--align scale`` of the
run's positions), the same per-sequence factor as the ego metrics. Instances
are matched by id. Reported: translation error ``||s t - t_gt||`` (m), rotation
error (deg), the error of the 3D motion of the object's centroid, each also
for the "static objects" baseline (M = identity), and, when
``object_tracks.json`` is present, the error of the world-frame tracks.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from eval.errors import EvalFileNotFoundError, EvalInputError
from eval.geometry import check_rigid, inverse, se3_from_rt
from eval.io import PathLike, read_run, select_frames
from eval.trajectory import align_to_gt
from rundir import ObjectRecord, read_objects_jsonl, read_objects_txt
from rundir.reader import UNKNOWN_CLASS


def read_gt_objects(path: PathLike) -> dict[tuple[int, int], tuple[str, np.ndarray]]:
    """Parse ``objects.txt`` (:func:`rundir.read_objects_txt`): ``{(frame, id): (class,
    T_w_o (4, 4))}``; an object twice in one frame or a non-rigid pose is refused."""
    path = Path(path)
    if not path.is_file():
        raise EvalFileNotFoundError(f"{path}: ground-truth objects file not found")
    out: dict[tuple[int, int], tuple[str, np.ndarray]] = {}
    objects = read_objects_txt(path)
    for obj in objects:
        if (obj.frame, obj.id) in out:
            raise EvalInputError(f"{path}:{obj.line}: object {obj.id} appears twice in frame "
                                 f"{obj.frame}")
        out[(obj.frame, obj.id)] = (obj.cls, obj.T_w_o)
    if not out:
        raise EvalInputError(f"{path}: no objects")
    check_rigid(np.stack([v[1] for v in out.values()]), what=str(path),
                lines=np.asarray([obj.line for obj in objects]))
    return out


def read_pred_objects(path: PathLike) -> list[ObjectRecord]:
    """Parse ``objects.jsonl`` with rundir's reader; t and r must be finite."""
    path = Path(path)
    if not path.is_file():
        raise EvalFileNotFoundError(f"{path}: not found (runs without instance masks have no object motions)")
    records = read_objects_jsonl(path)
    for i, rec in enumerate(records):
        if not (np.isfinite(rec.t).all() and np.isfinite(rec.r).all()):
            raise EvalInputError(f"{path}: record {i + 1} (frame {rec.frame}, id {rec.id}): "
                                 f"t and r must be 3 finite numbers")
    return records


def _angle_deg(rot: np.ndarray) -> float:
    """Rotation angle in degrees, through the quaternion: object rotations per frame are
    small, where ``arccos((trace - 1) / 2)`` loses half of the digits."""
    return float(np.degrees(Rotation.from_matrix(rot).magnitude()))


def _stats(values: list[float]) -> dict:
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return {"mean": None, "rmse": None, "median": None}
    return {"mean": float(arr.mean()), "rmse": float(np.sqrt(np.mean(arr ** 2))), "median": float(np.median(arr))}


def evaluate_objects(run_dir: PathLike, gt_objects: PathLike, gt_path: PathLike | None = None,
                     data_root: PathLike | None = None) -> dict:
    """Compare a run's object motions (and tracks) with synthetic ground truth.

    Returns keys ``obj_count``, ``obj_trans_err`` (m, mean), ``obj_rot_err``
    (deg, mean), ``obj_centroid_err`` (m, mean; needs ``centroid_cam``),
    ``static_trans_err``, ``static_rot_err``, ``static_centroid_err`` (the
    M = identity baseline on the same pairs), ``obj_unmatched`` (predicted
    pairs without ground truth), ``ego_scale``, ``per_class``, ``stats`` (mean,
    rmse, median of each error) and, with ``object_tracks.json``,
    ``track_count`` (track pieces scored), ``track_err`` (m, RMSE of displacement from the track's
    first frame), ``track_final_err`` (m, mean at the last frame) and
    ``static_track_err``.
    """
    run_dir = Path(run_dir)
    run = read_run(run_dir, gt_path=gt_path, data_root=data_root)
    if run.gt_poses is None:
        raise EvalInputError(f"{run_dir}: no ground-truth camera poses (give --gt POSES)")
    scale = align_to_gt(run.gt_frames_all, run.gt_poses_all, run.frames, run.poses,
                        "scale", str(run_dir / "poses.txt")).scale
    gt_obj = read_gt_objects(gt_objects)
    records = read_pred_objects(run_dir / "objects.jsonl")
    errs, per_class, unmatched = _score_records(records, gt_obj, run, scale,
                                                str(gt_path or run.gt_pose_file))
    if not errs["t"]:
        raise EvalInputError(
            f"{run_dir / 'objects.jsonl'}: none of {len(records)} predicted object motions has ground truth "
            f"in {gt_objects} (instances are matched by id and frame)"
        )
    stats = {name: _stats(errs[key]) for name, key in (
        ("obj_trans_err", "t"), ("obj_rot_err", "r"), ("obj_centroid_err", "c"),
        ("static_trans_err", "st"), ("static_rot_err", "sr"), ("static_centroid_err", "sc"))}
    out = {"obj_count": len(errs["t"]), "obj_unmatched": unmatched, "ego_scale": scale}
    out.update({name: s["mean"] for name, s in stats.items()})
    out["per_class"] = {c: {"count": len(v["t"]), "obj_trans_err": float(np.mean(v["t"])),
                            "obj_rot_err": float(np.mean(v["r"]))} for c, v in sorted(per_class.items())}
    tracks_path = run_dir / "object_tracks.json"
    if tracks_path.is_file():
        out.update(_track_errors(tracks_path, run, gt_obj, scale))
    out["stats"] = stats
    return out


def _score_records(records: list, gt_obj: dict, run, scale: float, gt_name: str
                   ) -> tuple[dict[str, list[float]], dict[str, dict[str, list[float]]], int]:
    """Errors of each predicted motion with ground truth at frames k and k+1.

    Returns the error lists (``t``, ``c``, ``st``, ``sc`` in m after ``scale``, ``r``, ``sr``
    in deg; ``s*`` the M = identity baseline), the ``t``/``r`` lists per class and the
    count of records without ground truth.
    """
    gt_frames, gt_cams = run.gt_frames_all, run.gt_poses_all
    errs = {k: [] for k in ("t", "r", "c", "st", "sr", "sc")}
    per_class: dict[str, dict[str, list[float]]] = {}
    unmatched = 0
    for rec in records:
        k, oid = rec.frame, rec.id
        a, b = gt_obj.get((k, oid)), gt_obj.get((k + 1, oid))
        if a is None or b is None or not np.isin([k], gt_frames).all():
            unmatched += 1
            continue
        cam = select_frames(gt_frames, gt_cams, np.array([k]), gt_name)[0]
        m_gt = inverse(cam[None])[0] @ b[1] @ inverse(a[1][None])[0] @ cam
        m_pred = se3_from_rt(rec.r, rec.t * scale)[0]
        t_err = float(np.linalg.norm(m_pred[:3, 3] - m_gt[:3, 3]))
        r_err = _angle_deg(m_gt[:3, :3].T @ m_pred[:3, :3])
        errs["t"].append(t_err)
        errs["r"].append(r_err)
        errs["st"].append(float(np.linalg.norm(m_gt[:3, 3])))
        errs["sr"].append(_angle_deg(m_gt[:3, :3]))
        cls = per_class.setdefault(rec.cls if rec.cls != UNKNOWN_CLASS else a[0],
                                   {"t": [], "r": []})
        cls["t"].append(t_err)
        cls["r"].append(r_err)
        if np.isfinite(rec.centroid_cam).all():  # NaN: the line has no centroid_cam
            c = rec.centroid_cam * scale
            disp_pred = m_pred[:3, :3] @ c + m_pred[:3, 3] - c
            disp_gt = m_gt[:3, :3] @ c + m_gt[:3, 3] - c
            errs["c"].append(float(np.linalg.norm(disp_pred - disp_gt)))
            errs["sc"].append(float(np.linalg.norm(disp_gt)))
    return errs, per_class, unmatched


def _track_errors(path: Path, run: dict, gt_obj: dict, scale: float) -> dict:
    """Track displacements from each track's first frame, predicted (scaled, re-based
    world of poses.txt) vs ground truth (re-based on the run's first frame).

    Displacements, not absolute positions: a track starts at the centroid of the
    visible mask, which is not the object's origin in ``objects.txt``.
    """
    try:
        tracks = json.loads(path.read_text(encoding="utf-8"))["tracks"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise EvalInputError(f"{path}: expected {{'tracks': [...]}} ({exc})") from None
    base_pred = inverse(run.poses[:1])[0]
    base_gt = inverse(run.gt_poses[:1])[0]
    sq, final, static_sq, used = [], [], [], 0
    for tr in tracks:
        try:
            oid = int(tr["id"])
            frames = [int(f) for f in tr["frames"]]
            pos = np.asarray(tr["positions"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise EvalInputError(f"{path}: track without id/frames/positions ({exc})") from None
        if pos.shape != (len(frames), 3):
            raise EvalInputError(f"{path}: track {oid}: {len(frames)} frames but positions of shape {pos.shape}")
        # vo-run restarts a track at a fresh mask centroid after a gap ("breaks": indices
        # where a new piece starts); each piece is scored from its own first frame.
        cuts = [0] + sorted(int(b) for b in tr.get("breaks", []) if 0 < int(b) < len(frames)) + [len(frames)]
        for lo, hi in itertools.pairwise(cuts):
            keep = [i for i in range(lo, hi) if (frames[i], oid) in gt_obj]
            if len(keep) < 2:
                continue
            used += 1
            pred_w = (base_pred[:3, :3] @ pos[keep].T).T + base_pred[:3, 3]
            gt_w = np.stack([(base_gt @ gt_obj[(frames[i], oid)][1])[:3, 3] for i in keep])
            d_pred = scale * (pred_w - pred_w[0])
            d_gt = gt_w - gt_w[0]
            e = np.linalg.norm(d_pred - d_gt, axis=1)
            sq.extend((e[1:] ** 2).tolist())
            static_sq.extend((np.linalg.norm(d_gt[1:], axis=1) ** 2).tolist())
            final.append(float(e[-1]))
    if not used:
        return {"track_count": 0, "track_err": None, "track_final_err": None, "static_track_err": None}
    return {"track_count": used, "track_err": float(np.sqrt(np.mean(sq))),
            "track_final_err": float(np.mean(final)), "static_track_err": float(np.sqrt(np.mean(static_sq)))}
