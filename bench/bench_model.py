"""Every figure issue 11 asks of a checkpoint, with the baselines beside each.

    python3 -m bench.bench_model [CKPT ...] [--shared ../shared/data] [--synth ROOT]
        [--sizes 416x128,ckpt] [--refine continuous[,triplet]] [--json OUT.json]

1. Real KITTI odometry clips 06 and 01 (first 51 frames, gray, never trained on): 5-frame ATE
   and full-trajectory Sim(3) ATE of ``vo-run`` (plain and refined), beside zero motion, mean
   odometry (the mean 5-frame snippet of 00-08 without the clip) from ``vo-eval``'s table.
2. Real depth: KITTI raw 2011_09_26_drive_0005 frames 0-4 (validation: tune on it) and
   2011_09_26_drive_0009 (held out), frames 0, 5, ..., 50, against their velodyne (Eigen
   protocol: GT projected into camera 2, median scaling, 80 m cap, Garg crop), beside a
   constant depth map; with ``--refine ...,triplet`` also after the paper's online refinement
   on the triplet centred on each test frame of 0009 (its "M+R" depth row).
3. Held-out synthetic (test1 mixed traffic seed 101, test2 lead car seed 102 of
   scripts/train_shipped.sh; ``--synth`` root): depth Abs Rel on all pixels and on moving-object
   pixels (the lead car), trained vs the untrained network of the same config; object-motion
   translation error of a motion-mode run vs the "every object static" baseline.

Printed, never asserted. Held-out data (07, drive 0009) is scored, never tuned on.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import (
    SHARED_DATA,
    SHIPPED_CHECKPOINT,
    check_results_path,
    depth_abs_rel,
    drive_depth,
    write_results,
)

CLIPS = ("06", "01")


def _run(seq, model, out: Path, mode: str, size, refine_cfg=None) -> Path:
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions

    return run_sequence(seq, model, out,
                        RunOptions(inference=InferenceOptions(mode=mode, size=size,
                                                              refine=refine_cfg,
                                                              frames=(0, len(seq))),
                                   output=OutputOptions(progress=False)))


def kitti_clips(model, cfg, shared: Path, sizes, refine_modes, work: Path) -> list[dict]:
    from eval.summary import evaluate_run
    from eval.table import build_table
    from vo.cli.run import refine_cost_options
    from vo.data import open_sequence
    from vo.inference.refine import RefineConfig

    root = shared / "kitti-odometry-mini"
    rows = []
    for name in CLIPS:
        seq = open_sequence(name, root)
        base = None
        for size in sizes:
            variants = [("plain", "baseline", None)]
            if "continuous" in refine_modes:  # what vo-run --refine-continuous does
                scales, precision = refine_cost_options(argparse.Namespace(
                    refine_continuous=True, refine_loss_scales=None, refine_precision="auto"),
                    "cpu")
                variants.append(("refine-continuous", "refine",
                                 RefineConfig(continuous=True, continuous_steps=5,
                                              loss_scales=scales, adapt_precision=precision)))
            if "triplet" in refine_modes:
                variants.append(("refine-triplet", "refine", RefineConfig()))
            for label, mode, rc in variants:
                t0 = time.perf_counter()
                run = _run(seq, model, work / f"{name}-{label}-{size[0]}x{size[1]}", mode, size, rc)
                res = evaluate_run(run)
                rows.append({"clip": name, "size": f"{size[0]}x{size[1]}", "variant": label,
                             "ate5": res["ate5_mean"], "ate5_std": res["ate5_std"],
                             "ate_sim3": res["ate"], "s": time.perf_counter() - t0})
                print(json.dumps(rows[-1]), flush=True)
                if base is None:
                    base = run
        train = tuple(f"{i:02d}" for i in range(9) if f"{i:02d}" != name)
        table = build_table([base], baselines=True, gt_dir=shared / "kitti-odometry-gt",
                            train_sequences=train)
        for key, label in (("zero", "zero motion"), ("mean", "mean odometry")):
            cell = _baseline_cell(table, key, name)
            if cell is not None:
                rows.append({"clip": name, "size": "-", "variant": label, "ate5": cell,
                             "ate5_std": None, "ate_sim3": None, "s": 0.0})
                print(json.dumps(rows[-1]), flush=True)
    return rows


def _baseline_cell(table: dict, key: str, seq: str):
    """The 5-frame ATE of a baseline row of vo-eval's table (zero motion / mean odometry)."""
    for row in table["rows"]:
        if row.get("baseline") and key in row["method"].lower() and row["sequence"] == seq:
            return row["ate5_mean"]
    return None


#: real depth: (label, data folder under --shared, drive, frames with velodyne, refine too)
RAW_DRIVES = (
    ("0005 (validation)", "kitti-raw-train", "2011_09_26_drive_0005_sync", range(5), False),
    ("0009 (held out)", "kitti-raw-mini", "2011_09_26_drive_0009_sync", range(0, 51, 5), True),
)


def raw_depth(models: dict, shared: Path, sizes, work: Path, refine: bool = False
              ) -> list[dict]:
    rows = []
    for drive_label, folder, drive, frames, refinable in RAW_DRIVES:
        if (shared / folder / "2011_09_26" / drive).is_dir():
            rows += drive_depth(models, shared / folder, drive, list(frames), sizes,
                                work / drive, drive_label,
                                _refined_depths if refine and refinable else None)
    return rows


def _refined_depths(model, raw: Path, drive: str, frames: list[int], size, work: Path
                    ) -> list[np.ndarray]:
    """Each test frame's depth after the paper's online refinement (Sec. 3.4, its defaults:
    20 steps, lr 1e-4, per triplet) on the triplet centred on it (the drive's first and last
    frame: the triplet at that end), as ``vo-run --mode refine`` writes it."""
    from vo.data.formats import open_sequences
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions
    from vo.inference.refine import RefineConfig

    seq = open_sequences("kitti-raw", raw, [drive])[0]
    depths = []
    for f in frames:
        a = min(max(f - 1, 0), len(seq) - 3)
        run = run_sequence(seq, model, work / f"{f:04d}",
                           RunOptions(inference=InferenceOptions(mode="refine", size=size,
                                                                 refine=RefineConfig(),
                                                                 frames=(a, a + 3)),
                                      output=OutputOptions(progress=False)))
        depths.append(np.load(run / "depth" / f"{f:06d}.npy").astype(np.float32))
    return depths


def synthetic(model, cfg, synth_root: Path, work: Path) -> list[dict]:
    from eval.objects import evaluate_objects
    from vo.data import open_sequence
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    size = tuple(cfg["data"]["size"])
    torch.manual_seed(int(cfg["train"]["seed"]))
    untrained = Struct2Depth(ModelConfig.from_dict(cfg["model"])).eval()
    rows = []
    for name in ("test1", "test2"):
        seq = open_sequence(name, synth_root)
        before = depth_abs_rel(untrained, seq, size, every=3)
        after = depth_abs_rel(model, seq, size, every=3)
        row = {"sequence": name, "abs_rel_untrained": before["abs_rel"],
               "abs_rel": after["abs_rel"], "moving_untrained": before["moving_abs_rel"],
               "moving": after["moving_abs_rel"]}
        if cfg["model"]["mode"] == "motion" and seq.has_masks:
            run = _run(seq, model, work / f"{name}-motion", "motion", size)
            obj = evaluate_objects(run, seq.path / "objects.txt")
            row.update(obj_trans_err=obj["obj_trans_err"], static_trans_err=obj["static_trans_err"],
                       obj_count=obj["obj_count"])
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def _size(text: str, cfg) -> tuple[int, int]:
    if text == "ckpt":
        return tuple(cfg["data"]["size"])
    w, h = text.lower().split("x")
    return int(w), int(h)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="*",
                   default=[str(SHIPPED_CHECKPOINT)])
    p.add_argument("--shared", default=str(SHARED_DATA))
    p.add_argument("--synth", default="/tmp/struct2depth-synth",
                   help="root holding the held-out synthetic test1/test2")
    p.add_argument("--sizes", default="416x128,ckpt")
    p.add_argument("--refine", default="continuous", help="continuous,triplet or none")
    p.add_argument("--skip", default="", help="comma list of parts to skip: kitti,depth,synth")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", help="write every row to this file")
    args = p.parse_args()
    check_results_path(args.json)
    if args.threads:
        torch.set_num_threads(args.threads)
    os.environ.setdefault("HOME", tempfile.mkdtemp())

    from vo.method.checkpoint import load_model

    shared = Path(args.shared)
    skip = set(args.skip.split(",")) - {""}
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        models = {}
        for ck in args.checkpoints:
            model, cfg, info = load_model(ck)
            label = f"{Path(ck).stem}@{info.get('step')}"
            models[label] = model
            sizes = list(dict.fromkeys(_size(s, cfg) for s in args.sizes.split(",")))
            print(f"== {label} ({cfg['model']['mode']}, trained at {cfg['data']['size']})",
                  flush=True)
            if "kitti" not in skip:
                refine = [] if args.refine == "none" else args.refine.split(",")
                out.setdefault("kitti", {})[label] = kitti_clips(model, cfg, shared, sizes,
                                                                 refine, work / label)
            if "synth" not in skip and Path(args.synth, "sequences", "test1").is_dir():
                out.setdefault("synth", {})[label] = synthetic(model, cfg, Path(args.synth),
                                                               work / label)
        if "depth" not in skip:
            sizes = list(dict.fromkeys(_size(s, cfg) for s in args.sizes.split(",")))
            out["depth"] = raw_depth(models, shared, sizes, work,
                                     refine="triplet" in args.refine.split(","))
    _print_tables(out)
    write_results(args.json, out)
    return 0


def _print_tables(out: dict) -> None:
    for label, rows in out.get("kitti", {}).items():
        print(f"\n### KITTI clips, {label} (5-frame ATE m; full-trajectory Sim(3) ATE m)\n")
        print("| clip | size | variant | ATE-5 | ± | Sim(3) ATE | s |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            f = (lambda v: "—" if v is None else f"{v:.4f}")
            print(f"| {r['clip']} | {r['size']} | {r['variant']} | {f(r['ate5'])} | "
                  f"{f(r['ate5_std'])} | {f(r['ate_sim3'])} | {r['s']:.0f} |")
    if "depth" in out:
        print("\n### Raw drives vs velodyne (Eigen: median, 80 m, Garg): 0005 frames 0-4 "
              "(validation), 0009 frames 0,5..50 (held out)\n")
        print("| drive | prediction | Abs Rel | images |")
        print("|---|---|---|---|")
        for r in out["depth"]:
            print(f"| {r['drive']} | {r['what']} | {r['abs_rel']:.3f} | {r['images']} |")
    for label, rows in out.get("synth", {}).items():
        print(f"\n### Held-out synthetic, {label}\n")
        print("| seq | Abs Rel untrained | trained | moving untrained | moving trained | "
              "obj t err | static t err |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['sequence']} | {r['abs_rel_untrained']:.3f} | {r['abs_rel']:.3f} | "
                  f"{r['moving_untrained']:.3f} | {r['moving']:.3f} | "
                  f"{r.get('obj_trans_err', float('nan')):.3f} | "
                  f"{r.get('static_trans_err', float('nan')):.3f} |")


if __name__ == "__main__":
    raise SystemExit(main())
