"""Cheaper online refinement (issue 12): seconds per frame and 5-frame ATE of each option.

    python bench/bench_refine.py [--data-root ROOT] [--sequences 06,01] [--size 208x64]
                                 [--frames 0:51] [--continuous | --per-triplet] [--threads 1]

Runs ``vo-run --mode refine`` (in process, :func:`vo.run.run_sequence`) on the real clips with
the :class:`vo.refine.RefineConfig` options one at a time and together: ``adapt_scale`` (the
adaptation steps on a downscaled triplet), ``loss_scales`` (fewer disparity scales in the
adaptation loss), ``adapt_precision="bf16"`` (bf16 autocast forward). Prints the cost per frame
(the run's own loop time over its frames, min of --rounds), its ratio to the default's, and the
ATE with its change against the default's; plus the unrefined run's ATE for reference.
Asserts nothing. The machine is shared: timings are min-of-N and say the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VARIANTS = {
    "default": {},
    "loss_scales=1": {"loss_scales": 1},
    "adapt_scale=0.5": {"adapt_scale": 0.5},
    "bf16": {"adapt_precision": "bf16"},
    "adapt_scale=0.5+bf16": {"adapt_scale": 0.5, "adapt_precision": "bf16"},
    "adapt_scale=0.5+loss_scales=1+bf16": {"adapt_scale": 0.5, "loss_scales": 1,
                                           "adapt_precision": "bf16"},
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(REPO / "vo/checkpoints/struct2depth_synth.safetensors"))
    p.add_argument("--data-root", default=str(REPO.parent / "shared/data/kitti-odometry-mini"))
    p.add_argument("--sequences", default="06,01")
    p.add_argument("--size", default=None, help="WxH (default: the checkpoint's)")
    p.add_argument("--frames", default="0:51")
    p.add_argument("--per-triplet", action="store_true",
                   help="per-triplet refinement (20 steps) instead of continuous (5 steps)")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--variants", default="all")
    args = p.parse_args()
    if "07" in args.sequences.split(","):
        raise SystemExit("07 is held out")
    torch.set_num_threads(args.threads)

    from eval.summary import evaluate_run
    from vo.backends import cpu_supports_bf16
    from vo.checkpoint import load_model
    from vo.data import open_sequence
    from vo.data.preprocess import parse_size
    from vo.refine import RefineConfig
    from vo.run import run_sequence

    model, cfg, _ = load_model(args.checkpoint)
    model.eval()
    size = tuple(parse_size(args.size)) if args.size else tuple(cfg["data"]["size"])
    a, b = (int(v) for v in args.frames.split(":"))
    continuous = not args.per_triplet
    steps = args.steps or (5 if continuous else 20)
    variants = {k: v for k, v in VARIANTS.items()
                if args.variants == "all" or k in args.variants.split(",")}
    if not cpu_supports_bf16():
        variants = {k: v for k, v in variants.items() if v.get("adapt_precision") != "bf16"}
    print(f"load average {os.getloadavg()}, threads {args.threads}, size {size}, frames {a}:{b}, "
          f"{'continuous' if continuous else 'per-triplet'} {steps} steps", flush=True)
    res: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sequences.split(","):
            seq = open_sequence(name, args.data_root)
            out = Path(tmp) / f"{name}-plain"
            run_sequence(seq, model, out, size=size, frames=(a, b), progress=False)
            res[f"{name}/unrefined"] = {"ate5": evaluate_run(out)["ate5_mean"]}
            print(name, "unrefined", res[f"{name}/unrefined"], flush=True)
            for vname, opts in variants.items():
                best = None
                for r in range(args.rounds):
                    rc = RefineConfig(steps=steps, continuous=continuous, continuous_steps=steps,
                                      **opts)
                    out = Path(tmp) / f"{name}-{len(res)}-{r}"
                    run_sequence(seq, model, out, mode="refine", size=size, frames=(a, b),
                                 refine_cfg=rc, progress=False)
                    man = json.loads((out / "run.json").read_text())
                    s_per_frame = man["timings"]["total_s"] / man["frame_count"]
                    best = s_per_frame if best is None else min(best, s_per_frame)
                ate = evaluate_run(out)["ate5_mean"]
                res[f"{name}/{vname}"] = {"s_per_frame": best, "ate5": ate,
                                          "refinement": man.get("refinement")}
                print(name, vname, json.dumps(res[f"{name}/{vname}"]), flush=True)
    print("\n| clip | variant | s/frame | cost vs default | ATE5 (m) | ATE vs default |")
    print("|---|---|---|---|---|---|")
    for key, row in res.items():
        name, vname = key.split("/", 1)
        if vname == "unrefined":
            print(f"| {name} | unrefined | — | — | {row['ate5']:.4f} | — |")
            continue
        base = res[f"{name}/default"]
        print(f"| {name} | {vname} | {row['s_per_frame']:.3f} | "
              f"{base['s_per_frame'] / row['s_per_frame']:.2f}x cheaper | {row['ate5']:.4f} | "
              f"{100 * (row['ate5'] - base['ate5']) / base['ate5']:+.1f}% |")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
