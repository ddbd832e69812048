"""Where the geometric back-end's 5-frame ATE comes from (issue 22): rotation, the translation's
direction, or its length, measured pair by pair against the ground truth.

    python3 -m bench.bench_pose_bias [CKPT] [--shared ../shared/data] [--clips 04,06,01]
        [--frames 51] [--json OUT.json] [--reference-offset CLIP:AZ,EL ...]

For each clip: one plain ``vo-run`` (the network's depth and motion, as ``--pose geometric``
gets them), then ``vo.inference.geometric.GeometricPose`` with its defaults over the same
frames and depth, and pair by pair against the ground truth ``T_k_k+1``:

- the rotation's error (deg);
- the translation direction's error in camera k as azimuth (about y, + to the right) and
  elevation (about x, + down) in degrees: its mean over the clip (a constant offset) and its
  spread (standard deviation);
- the same direction, solved again with the ground truth's rotation and the back-end's own
  inlier tracks (the epipolar constraint is linear in t once R is known): whether the offset
  comes from the rotation estimate or from the tracks and the ground truth;
- 5-frame ATE (m) as estimated; with the ground truth's rotation; with the ground truth's
  translation direction; and with each clip's mean direction offset taken out (an oracle: what
  the clip would score if the only error were that one constant).

``--reference-offset 06:-0.34,0.12``: also the 5-frame ATE with an offset that an independent
reference measured (bench/bench_direction_reference.py) taken out, instead of the estimate's
own mean: what the clip would score against a ground truth whose direction that reference
corrects.

Printed, never asserted. The held-out 07 is not in the default clips.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from bench.common import (
    SHARED_DATA,
    SHIPPED_CHECKPOINT,
    check_results_path,
    markdown_table,
    write_results,
)
from rundir import read_manifest


def _angles(t: np.ndarray) -> np.ndarray:
    """Azimuth and elevation (deg) of a camera-frame direction (x right, y down, z forward)."""
    return np.degrees([np.arctan2(t[0], t[2]), np.arctan2(t[1], t[2])])


def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _direction_with_rotation(pts_k, pts_k1, K, R_k1_k) -> np.ndarray:
    """The unit direction of ``T_k_k+1``'s translation from correspondences once the rotation
    ``R_k1_k`` is known: ``t . (R x_k  x  x_k1) = 0`` for every pair, solved by SVD with two
    reweighting rounds (Huber at about a pixel); the sign that moves the camera forward."""
    Kinv = np.linalg.inv(K)
    x_k = np.c_[pts_k, np.ones(len(pts_k))] @ Kinv.T
    x_k1 = np.c_[pts_k1, np.ones(len(pts_k1))] @ Kinv.T
    A = np.cross(x_k @ R_k1_k.T, x_k1)
    norms = np.maximum(np.linalg.norm(A, axis=1), 1e-12)
    w = np.ones(len(A))
    for _ in range(3):
        t = np.linalg.svd(A * w[:, None])[2][-1]
        w = 1.0 / np.maximum(np.abs(A @ t) / norms * K[0, 0], 1.0)
    centre = -(R_k1_k.T @ t)  # camera k+1's centre in camera k
    return centre / np.linalg.norm(centre) * np.sign(centre[2] or 1.0)


def _recording_backend(cfg):
    """A ``GeometricPose`` that keeps each pair's correspondences (``.last``) for the analysis."""
    from vo.inference.geometric import GeometricPose

    class Recording(GeometricPose):
        def solve(self, pts_k, pts_k1, *args, **kwargs):  # whatever else solve takes
            self.last = (pts_k, pts_k1)
            return super().solve(pts_k, pts_k1, *args, **kwargs)

    return Recording(cfg)


def _ate5(motions: list[np.ndarray], gt_file: Path, n: int, key: str = "ate5_mean") -> float:
    """The 5-frame ATE of chained ``motions`` (``key="ate"``: the full trajectory's, Sim(3))."""
    from eval.summary import evaluate_run
    from vo.data import read_kitti_poses
    from vo.data.kitti import write_kitti_poses

    poses = [np.eye(4)]
    for T in motions:
        poses.append(poses[-1] @ T)
    with tempfile.TemporaryDirectory() as tmp:
        gt = Path(tmp) / "gt.txt"
        write_kitti_poses(gt, read_kitti_poses(gt_file)[:n])
        pred = Path(tmp) / "poses.txt"
        write_kitti_poses(pred, np.stack(poses))
        return float(evaluate_run(pred, gt_path=gt)[key])


def _with_translation(T: np.ndarray, direction: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, 3] = direction / np.linalg.norm(direction) * np.linalg.norm(T[:3, 3])
    return out


def _with_length(T: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """``T`` with the ground truth's translation length (its own direction)."""
    out = T.copy()
    out[:3, 3] *= np.linalg.norm(T_gt[:3, 3]) / max(np.linalg.norm(T[:3, 3]), 1e-12)
    return out


def _rotate_direction(T: np.ndarray, offset_deg: np.ndarray) -> np.ndarray:
    """``T`` with its translation turned by ``-offset`` (azimuth, elevation)."""
    az, el = _angles(T[:3, 3]) - offset_deg
    d = np.array([np.tan(np.radians(az)), np.tan(np.radians(el)), 1.0])
    return _with_translation(T, d * np.sign(T[2, 3] or 1.0))


def _pairs(seq, run: Path, n: int, K: np.ndarray):
    """Each pair's geometric estimate, the network's motion, the inliers, from a plain run."""
    from vo.data import read_kitti_poses
    from vo.inference.geometric import GeometricConfig
    from vo.inference.two_view import essential_motion

    net = read_kitti_poses(run / "poses.txt")
    be = _recording_backend(GeometricConfig())
    # the camera's height in the run's unit, as vo-run gives it (the road plane's length)
    height = read_manifest(run)["scale_chain"].get("ground_height")
    images = [seq.read_image(j, keep_gray=True) for j in range(n)]
    out = []
    for j in range(n - 1):
        depth = np.load(run / "depth" / f"{j:06d}.npy")
        T_net = np.linalg.inv(net[j]) @ net[j + 1]
        T, info = be.estimate(images[j], images[j + 1], depth, K, T_net, camera_height=height)
        pts_k, pts_k1 = be.last
        est = essential_motion(pts_k, pts_k1, K, be.cfg) if info.source == "essential" else None
        good = est[2] if est is not None else np.ones(len(pts_k), bool)
        out.append((T, pts_k[good], pts_k1[good]))
    return out


def bench_clip(model, size, shared: Path, name: str, n: int, work: Path,
               reference_offsets: list | None = None) -> dict:
    from vo.data import open_sequence
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions

    seq = open_sequence(name, shared / "kitti-odometry-mini")
    n = min(n, len(seq))
    gt_file = shared / "kitti-odometry-mini" / "poses" / f"{name}.txt"
    run = run_sequence(seq, model, work / name, RunOptions(
        inference=InferenceOptions(size=size, frames=(0, n)), output=OutputOptions(progress=False)))
    K = np.asarray(seq.K_native, dtype=np.float64)
    gt = seq.poses[:n]
    pairs = _pairs(seq, run, n, K)
    rows = []
    for j, (T, pk, pk1) in enumerate(pairs):
        T_gt = np.linalg.inv(gt[j]) @ gt[j + 1]
        if np.linalg.norm(T_gt[:3, 3]) < 0.2:  # a stopped car has no direction
            continue
        d_gt_R = _direction_with_rotation(pk, pk1, K, np.linalg.inv(T_gt)[:3, :3])
        rows.append((j, _rotation_deg(T[:3, :3].T @ T_gt[:3, :3]),
                     _angles(T[:3, 3]) - _angles(T_gt[:3, 3]),
                     _angles(d_gt_R) - _angles(T_gt[:3, 3]), d_gt_R))
    err = np.array([r[2] for r in rows])
    err_gtR = np.array([r[3] for r in rows])
    offset = err.mean(axis=0)
    motions = [p[0] for p in pairs]
    gt_motions = [np.linalg.inv(gt[j]) @ gt[j + 1] for j in range(n - 1)]
    with_gt_R = [np.r_[np.c_[g[:3, :3], T[:3, 3]], [[0, 0, 0, 1]]]
                 for T, g in zip(motions, gt_motions)]
    with_gt_dir = [_with_translation(T, g[:3, 3]) for T, g in zip(motions, gt_motions)]
    debiased = [_rotate_direction(T, offset) for T in motions]
    with_gt_len = [_with_length(T, g) for T, g in zip(motions, gt_motions)]
    sim3 = {f"sim3{tag}": _ate5(m, gt_file, n, "ate") for tag, m in (
        ("", motions), ("_gt_rotation", with_gt_R), ("_gt_direction", with_gt_dir),
        ("_gt_length", with_gt_len))}
    return {**sim3,
        "clip": name, "pairs": len(rows),
        "rotation_err_deg": float(np.mean([r[1] for r in rows])),
        "direction_offset_deg": offset.tolist(), "direction_sd_deg": err.std(axis=0).tolist(),
        "direction_offset_gt_rotation_deg": err_gtR.mean(axis=0).tolist(),
        "direction_sd_gt_rotation_deg": err_gtR.std(axis=0).tolist(),
        "ate5": _ate5(motions, gt_file, n), "ate5_gt_rotation": _ate5(with_gt_R, gt_file, n),
        "ate5_gt_direction": _ate5(with_gt_dir, gt_file, n),
        "ate5_offset_removed": _ate5(debiased, gt_file, n),
        "reference_offsets": [
            {"offset_deg": list(o), "ate5_removed": _ate5(
                [_rotate_direction(T, np.asarray(o)) for T in motions], gt_file, n)}
            for o in reference_offsets or []],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", nargs="?",
                    default=str(SHIPPED_CHECKPOINT))
    ap.add_argument("--shared", type=Path, default=SHARED_DATA)
    ap.add_argument("--clips", default="04,06,01")
    ap.add_argument("--frames", type=int, default=51)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--reference-offset", action="append", default=[], metavar="CLIP:AZ,EL",
                    help="the ground truth's direction offset (deg) that an independent "
                         "reference measured on CLIP (bench/bench_direction_reference.py): "
                         "also score the estimate with it taken out; repeatable")
    args = ap.parse_args()
    check_results_path(args.json)
    offsets = {}
    for item in args.reference_offset:
        clip, _, value = item.partition(":")
        try:
            o = [float(v) for v in value.split(",")]
        except ValueError:
            o = []
        offsets.setdefault(clip, []).append(o)
        if len(o) != 2:
            ap.exit(2, f"bench_pose_bias: --reference-offset {item!r}: expected CLIP:AZ,EL "
                       f"(degrees)\n")
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    import cv2

    from vo.method.checkpoint import load_model

    cv2.setNumThreads(1)
    model, cfg, _info = load_model(args.checkpoint)
    size = tuple(cfg["data"]["size"])
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.clips.split(","):
            results.append(bench_clip(model, size, args.shared, name, args.frames, Path(tmp),
                                      offsets.get(name)))
            print(json.dumps(results[-1]), flush=True)
    print("\n| clip | rotation err (deg/pair) | direction offset az / el (deg) | spread az / el "
          "| offset with GT rotation | 5-frame ATE | with GT rotation | with GT direction "
          "| offset removed |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        o, s, g = r["direction_offset_deg"], r["direction_sd_deg"], r[
            "direction_offset_gt_rotation_deg"]
        print(f"| {r['clip']} | {r['rotation_err_deg']:.3f} | {o[0]:+.2f} / {o[1]:+.2f} | "
              f"{s[0]:.2f} / {s[1]:.2f} | {g[0]:+.2f} / {g[1]:+.2f} | {r['ate5']:.4f} | "
              f"{r['ate5_gt_rotation']:.4f} | {r['ate5_gt_direction']:.4f} | "
              f"{r['ate5_offset_removed']:.4f} |")
        for ref in r["reference_offsets"]:
            o = ref["offset_deg"]
            print(f"| {r['clip']}: with the reference's offset {o[0]:+.2f} / {o[1]:+.2f} taken "
                  f"out | | | | | {ref['ate5_removed']:.4f} | | | |")
    print()
    markdown_table(
        ["clip", "full-trajectory Sim(3) ATE (m)", "with GT rotation", "with GT direction",
         "with GT length"],
        [[r["clip"], f"{r['sim3']:.3f}", f"{r['sim3_gt_rotation']:.3f}",
          f"{r['sim3_gt_direction']:.3f}", f"{r['sim3_gt_length']:.3f}"] for r in results])
    write_results(args.json, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
