"""How metric ``vo-run --camera-height 1.65`` is (KITTI's camera is 1.65 m above the road).

    python3 -m bench.bench_metric [CKPT] [--shared ../shared/data] [--height 1.65] [--threads N]
        [--refine] [--synth /tmp/struct2depth-synth]

1. Real KITTI odometry clips 06, 01 (scored, never trained on) and 04 (the training clip),
   first 51 frames, plain runs (and with ``--refine`` the same with vo-run
   --refine-continuous's defaults): the written trajectory's length against the ground truth's,
   the Sim(3) alignment scale vo-eval fits (1 for a metric run), ATE after SE(3) alignment
   (metres as written) beside the Sim(3) ATE, and the median camera height measured in the
   written unit. With ``--synth ROOT`` the same for the held-out synthetic streets test1 and
   test2 under ROOT (vo-synth'ed by scripts/train_shipped.sh, whose camera is 1.65 m high too).
2. Real depth: KITTI raw 2011_09_26_drive_0009 (held out), frames 0, 5, ..., 50 against their
   velodyne (Eigen protocol, 80 m, Garg crop), the run's depth as written (no scaling) beside
   the per-image median scaling the protocol uses for monocular depth.

Printed, never asserted; nothing here is tuned on.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from bench.common import SHARED_DATA, SHIPPED_CHECKPOINT, markdown_table, path_length
from rundir import read_manifest


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", nargs="?",
                   default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--shared", default=str(SHARED_DATA))
    p.add_argument("--height", type=float, default=1.65)
    p.add_argument("--threads", type=int)
    p.add_argument("--refine", action="store_true", help="also continuous refinement")
    p.add_argument("--synth", default=None,
                   help="vo-synth root holding test1/test2 (scripts/train_shipped.sh): score "
                        "them too")
    return p.parse_args()


def _variants(refine: bool) -> list[tuple]:
    """(label, mode, RefineConfig or None): plain, and with ``refine`` vo-run
    --refine-continuous's defaults."""
    from vo.cli.run import refine_cost_options
    from vo.inference.refine import RefineConfig

    variants = [("plain", "baseline", None)]
    if refine:
        scales, precision = refine_cost_options(argparse.Namespace(
            refine_continuous=True, refine_loss_scales=None, refine_precision="auto"), "cpu")
        variants.append(("continuous", "refine", RefineConfig(
            continuous=True, continuous_steps=5, loss_scales=scales,
            adapt_precision=precision)))
    return variants


def _clip_row(name: str, root: Path, variant: tuple, model, size, height: float,
              work: Path) -> dict:
    """First 51 frames of the clip: path length over the GT's, Sim(3) scale, ATE after SE(3)
    and Sim(3) (m) and the median camera height in the written unit."""
    from eval.summary import evaluate_run
    from vo.data import open_sequence, read_kitti_poses
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions, ScaleOptions

    label, mode, rc = variant
    seq = open_sequence(name, root)
    run = run_sequence(seq, model, work / f"{name}-{label}",
                       RunOptions(inference=InferenceOptions(mode=mode, size=size, refine=rc,
                                                             frames=(0, min(51, len(seq)))),
                                  scale=ScaleOptions(camera_height=height),
                                  output=OutputOptions(progress=False)))
    manifest = read_manifest(run)
    gt = seq.poses[:manifest["frame_count"]]
    sim3, se3 = evaluate_run(run), evaluate_run(run, align="se3")
    return {"clip": name, "variant": label, "metric": manifest["units"]["metric"],
            "length_ratio": path_length(read_kitti_poses(run / "poses.txt"))
            / path_length(gt),
            "sim3_scale": sim3["align_scale"], "ate_se3": se3["ate"],
            "ate_sim3": sim3["ate"],
            "height_median": manifest["scale_chain"]["ground_height_median"]}


def _raw_depth_row(shared: Path, model, size, height: float, work: Path) -> dict:
    """Raw drive 0009, frames 0, 5, ..., 50 against their velodyne: Abs Rel of the depth as
    written and median-scaled, and the GT / prediction median ratio."""
    from eval.depth import evaluate_depth
    from vo.data.formats import open_sequences
    from vo.data.velodyne import eigen_ground_truth
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions, ScaleOptions

    raw = shared / "kitti-raw-mini"
    split = work / "split.txt"
    split.write_text("".join(f"2011_09_26/2011_09_26_drive_0009_sync {f} l\n"
                             for f in range(0, 51, 5)))
    names, gts = eigen_ground_truth(raw, split, vel_depth=True)
    gt_file = work / "gt.npz"
    np.savez(gt_file, names=np.array(names), **{f"depth_{i:04d}": g for i, g in enumerate(gts)})
    seq = open_sequences("kitti-raw", raw, ["2011_09_26_drive_0009_sync_02"])[0]
    run = run_sequence(seq, model, work / "raw",
                       RunOptions(inference=InferenceOptions(size=size),
                                  scale=ScaleOptions(camera_height=height),
                                  output=OutputOptions(progress=False)))
    depth = {s: evaluate_depth(gt_file, run, scaling=s) for s in ("none", "median")}
    return {"drive": "0009", "abs_rel_as_written": depth["none"]["abs_rel"],
            "abs_rel_median_scaled": depth["median"]["abs_rel"],
            "median_ratio_gt_over_pred": depth["median"]["scale_median"]}


def _print_table(rows: list[dict], height: float) -> None:
    print(f"\n### vo-run --camera-height {height:g}, first 51 frames\n")
    markdown_table(
        ["clip", "variant", "metric", "path length / GT", "Sim(3) scale", "ATE SE(3) m",
         "ATE Sim(3) m", "height median m"],
        [[r["clip"], r["variant"], r["metric"], f"{r['length_ratio']:.3f}",
          f"{r['sim3_scale']:.3f}", f"{r['ate_se3']:.3f}", f"{r['ate_sim3']:.3f}",
          f"{r['height_median']:.3f}"] for r in rows[:-1]])
    r = rows[-1]
    print(f"\nraw drive 0009 depth Abs Rel: as written {r['abs_rel_as_written']:.3f}, "
          f"median-scaled {r['abs_rel_median_scaled']:.3f} (GT / prediction median ratio "
          f"{r['median_ratio_gt_over_pred']:.3f})")


def main() -> int:
    args = _parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    from vo.method.checkpoint import load_model

    model, cfg, _info = load_model(args.checkpoint)
    size = tuple(cfg["data"]["size"])
    shared = Path(args.shared)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        variants = _variants(args.refine)
        clips = [(n, shared / "kitti-odometry-mini") for n in ("06", "01", "04")]
        if args.synth:
            clips += [(n, Path(args.synth)) for n in ("test1", "test2")]
        for (name, root), variant in itertools.product(clips, variants):
            rows.append(_clip_row(name, root, variant, model, size, args.height, work))
            print(json.dumps(rows[-1]), flush=True)
        rows.append(_raw_depth_row(shared, model, size, args.height, work))
        print(json.dumps(rows[-1]), flush=True)
    _print_table(rows, args.height)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
