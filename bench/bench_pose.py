"""Pose back-ends side by side on real KITTI clips (issue 22): the paper's network against
geometry on its depth, beside zero motion, mean odometry and a textbook feature tracker.

    python3 -m bench.bench_pose [CKPT] [--shared ../shared/data] [--clips 04,06,01,07]
        [--height 1.65] [--skip refine,pose_refine] [--json OUT.json]

For each clip (first 51 frames of 06, 01, 04; all 160 of the held-out 07, run last and never
tuned on), every variant is one ``vo-run`` of the checkpoint at its size with
``--camera-height 1.65`` (KITTI's camera height):

- ``net``: the paper's ego-motion network (vo-run's default);
- ``net + refine``: with online refinement, ``--mode refine --refine-continuous`` (vo-run's
  defaults for it);
- ``geometric``: ``--pose geometric`` (vo.inference.geometric);
- ``geometric + pose refine``: ``--pose geometric --pose-refine N`` where this checkout has it;
- ``classical``: this script's own textbook monocular VO, scale from nothing: Shi-Tomasi
  corners tracked by pyramidal Lucas-Kanade (forward-backward checked) at native resolution,
  the 5-point essential matrix in OpenCV's RANSAC, every translation of unit length; and the
  same with ``--pose geometric``'s own tracker and solver (what the depth's scale adds);
- ``zero motion`` and ``mean odometry`` (the mean 5-frame snippet of odometry 00-08 without the
  clip), from vo-eval's table.

Columns: 5-frame ATE (m, each snippet's first position matched and its scale fitted, no
rotation: the published protocol, so a constant direction offset costs), full-trajectory
ATE after Sim(3) alignment (m), full-trajectory ATE after SE(3) alignment of the run as written
in metres (m) and its path length over the ground truth's, and the run's wall milliseconds per
frame (``run.json`` timings: reading, networks, geometry, writing; the same machine and process
for every variant). The 5-frame and Sim(3) figures do not depend on the run's unit, so the
metric runs give them too. Printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import (
    SHARED_DATA,
    SHIPPED_CHECKPOINT,
    check_results_path,
    markdown_table,
    path_length,
    write_results,
)
from rundir import read_manifest

CLIPS = ("04", "06", "01", "07")  # 07 held out: last, untuned
FIRST_FRAMES = {"04": 51, "06": 51, "01": 51, "07": 160}


def _variants(skip: set[str]) -> list[tuple[str, dict]]:
    """(label, the variant's vo.inference.options groups: {group: {field: value}})."""
    from vo.inference.geometric import GeometricConfig

    out = [("net", {"inference": {"mode": "baseline"}})]
    if "refine" not in skip:
        from vo.cli.run import refine_cost_options
        from vo.inference.refine import RefineConfig

        scales, precision = refine_cost_options(argparse.Namespace(
            refine_continuous=True, refine_loss_scales=None, refine_precision="auto"), "cpu")
        out.append(("net + refine", {"inference": {"mode": "refine", "refine": RefineConfig(
            continuous=True, continuous_steps=5, loss_scales=scales,
            adapt_precision=precision)}}))
    out.append(("geometric", {"pose": {"source": "geometric", "geometric": GeometricConfig()}}))
    if "pose_refine" not in skip:
        out.append(("geometric + pose refine", {"pose": {"source": "geometric",
                                                         "geometric": GeometricConfig(),
                                                         "refine_steps": 3}}))
    return out


#: the scale-free baselines: the textbook one (Shi-Tomasi + forward-backward-checked KLT at
#: native size, OpenCV's RANSAC 5-point) and --pose geometric's own tracker and solver with
#: every translation of unit length (what the depth's scale adds, measured)
CLASSICAL = {
    "classical (KLT + 5-point RANSAC, unit steps)": {
        "method": "essential", "detector": "gftt", "max_corners": 2000, "lk_window": 21,
        "lk_levels": 3, "min_distance": 8, "track_width": 0, "fb_max_px": 1.0,
        "robust": "ransac", "refine_essential": False},
    "geometric's tracker and solver, unit steps": {"method": "essential"},
}


def classical(seq, n: int, work: Path, options: dict) -> tuple[Path, float]:
    """A scale-free baseline's pose file (unit translations) and its ms per frame."""
    from vo.data.kitti import write_kitti_poses
    from vo.inference.geometric import GeometricConfig, GeometricPose

    be = GeometricPose(GeometricConfig(depth_scale_weight=1.0, **options))
    forward = np.eye(4)
    forward[2, 3] = 1.0  # where tracking fails: drive on (it never did on these clips)
    t0 = time.perf_counter()
    images = [seq.read_image(0, keep_gray=True)]
    poses = [np.eye(4)]
    for j in range(n - 1):
        images.append(seq.read_image(j + 1, keep_gray=True))
        h, w = images[0].shape[:2]
        T, _ = be.estimate(images[0], images[1], np.ones((h // 4, w // 4)),
                           seq.K_native, forward)
        be.reset()  # no scale from tracks: every translation has unit length
        T = T.copy()
        T[:3, 3] /= max(np.linalg.norm(T[:3, 3]), 1e-12)
        poses.append(poses[-1] @ T)
        images.pop(0)
    ms = (time.perf_counter() - t0) / n * 1000
    out = work / "classical.txt"
    write_kitti_poses(out, np.stack(poses))
    return out, ms


def _baselines(run_dir: Path, shared: Path, name: str) -> dict:
    from eval.table import build_table

    train = tuple(f"{i:02d}" for i in range(9) if f"{i:02d}" != name)
    table = build_table([run_dir], baselines=True, gt_dir=shared / "kitti-odometry-gt",
                        train_sequences=train)
    out = {}
    for row in table["rows"]:
        if row.get("baseline") and row["sequence"] == name:
            key = "zero motion" if "zero" in row["method"].lower() else "mean odometry"
            out[key] = row["ate5_mean"]
    return out


def bench_clip(model, size, shared: Path, name: str, height: float, variants, work: Path):
    from eval.summary import evaluate_run
    from vo.data import open_sequence, read_kitti_poses
    from vo.inference.engine import run_sequence
    from vo.inference.options import (
        InferenceOptions,
        OutputOptions,
        PoseOptions,
        RunOptions,
        ScaleOptions,
    )

    seq = open_sequence(name, shared / "kitti-odometry-mini")
    n = min(FIRST_FRAMES.get(name, 51), len(seq))
    gt_len = path_length(seq.poses[:n])
    rows, first_run = [], None
    for label, kw in variants:
        opts = RunOptions(
            inference=InferenceOptions(size=size, frames=(0, n), **kw.get("inference", {})),
            scale=ScaleOptions(camera_height=height), pose=PoseOptions(**kw.get("pose", {})),
            output=OutputOptions(progress=False))
        run = run_sequence(seq, model, work / f"{name}-{label.replace(' ', '')}", opts)
        manifest = read_manifest(run)
        sim3, se3 = evaluate_run(run), evaluate_run(run, align="se3")
        rows.append({"clip": name, "variant": label, "ate5": sim3["ate5_mean"],
                     "ate_sim3": sim3["ate"], "ate_se3": se3["ate"],
                     "length_ratio": path_length(read_kitti_poses(run / "poses.txt")) / gt_len,
                     "ms_per_frame": manifest["timings"]["total_s"] / n * 1000,
                     "pose": manifest.get("pose")})
        print(json.dumps(rows[-1]), flush=True)
        first_run = first_run or run
    gt_file = shared / "kitti-odometry-mini" / "poses" / f"{name}.txt"
    for label, options in CLASSICAL.items():
        pose_file, ms = classical(seq, n, work, options)
        res = evaluate_run(pose_file, gt_path=gt_file)
        rows.append({"clip": name, "variant": label, "ate5": res["ate5_mean"],
                     "ate_sim3": res["ate"], "ate_se3": None, "length_ratio": None,
                     "ms_per_frame": ms})
        print(json.dumps(rows[-1]), flush=True)
    for key, value in _baselines(first_run, shared, name).items():
        rows.append({"clip": name, "variant": key, "ate5": value, "ate_sim3": None,
                     "ate_se3": None, "length_ratio": None, "ms_per_frame": None})
    return rows


def _fmt(v, spec):
    return "—" if v is None else format(v, spec)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", nargs="?",
                   default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--shared", default=str(SHARED_DATA))
    p.add_argument("--clips", default=",".join(CLIPS))
    p.add_argument("--height", type=float, default=1.65)
    p.add_argument("--skip", default="", help="comma-separated: refine, pose_refine")
    p.add_argument("--json", help="also write the rows here")
    args = p.parse_args()
    check_results_path(args.json)
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    import cv2
    import torch

    from vo.method.checkpoint import load_model

    cv2.setNumThreads(1)
    model, cfg, _info = load_model(args.checkpoint)
    size = tuple(cfg["data"]["size"])
    variants = _variants(set(filter(None, args.skip.split(","))))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.clips.split(","):
            rows += bench_clip(model, size, Path(args.shared), name, args.height, variants,
                               Path(tmp))
    print(f"\n### pose back-ends, {args.checkpoint} at {size[0]}x{size[1]}, "
          f"--camera-height {args.height:g}, torch threads {torch.get_num_threads()}\n")
    markdown_table(
        ["clip", "variant", "5-frame ATE (m)", "Sim(3) ATE (m)", "SE(3) ATE, metres (m)",
         "path / GT", "ms / frame"],
        [[r["clip"], r["variant"], _fmt(r["ate5"], ".4f"), _fmt(r["ate_sim3"], ".3f"),
          _fmt(r["ate_se3"], ".3f"), _fmt(r["length_ratio"], ".3f"),
          _fmt(r["ms_per_frame"], ".0f")] for r in rows])
    write_results(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
