"""Cheaper online refinement (issue 12): seconds per frame and 5-frame ATE of each option.

    python3 -m bench.bench_refine [--data-root ROOT] [--sequences 06,01] [--size 208x64]
                                 [--frames 0:51] [--continuous | --per-triplet] [--threads 1]

Runs ``vo-run --mode refine`` (in process, :func:`vo.inference.engine.run_sequence`) on the real clips with
the :class:`vo.inference.refine.RefineConfig` options one at a time and together: ``adapt_scale`` (the
adaptation steps on a downscaled triplet), ``loss_scales`` (fewer disparity scales in the
adaptation loss), ``adapt_precision="bf16"`` (bf16 autocast forward). Prints the cost per frame
(the run's own loop time over its frames) and, for the ratio to the default's, the cost of one
triplet's refinement with the variants interleaved (min over rounds: the shared machine's load
moves), and the ATE with its change against the default's; plus the unrefined run's ATE for reference.
Asserts nothing. The machine is shared: timings are min-of-N and say the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch

from bench.common import KITTI_MINI, SHIPPED_CHECKPOINT
from rundir import read_manifest

VARIANTS = {
    "default": {},
    "loss_scales=1": {"loss_scales": 1},
    "adapt_scale=0.5": {"adapt_scale": 0.5},
    "bf16": {"adapt_precision": "bf16"},
    "loss_scales=2+bf16": {"loss_scales": 2, "adapt_precision": "bf16"},
    "loss_scales=1+bf16": {"loss_scales": 1, "adapt_precision": "bf16"},
    "adapt_scale=0.5+bf16": {"adapt_scale": 0.5, "adapt_precision": "bf16"},
    "loss_scales=2": {"loss_scales": 2},
    "freeze_encoder": {"freeze_depth_encoder": True},
    "freeze_encoder+loss_scales=2": {"freeze_depth_encoder": True, "loss_scales": 2},
    "steps=3": {"continuous_steps": 3},
    "steps=3+lr=2e-4": {"continuous_steps": 3, "lr": 2e-4},
    "steps=2+lr=2.5e-4": {"continuous_steps": 2, "lr": 2.5e-4},
    "adapt_scale=0.5+loss_scales=1+bf16": {"adapt_scale": 0.5, "loss_scales": 1,
                                           "adapt_precision": "bf16"},
}


def interleaved_cost(model, seq, size, variants, steps, continuous, rounds) -> dict:
    """Seconds of one ``refine_and_predict`` per variant on a real triplet, the variants
    interleaved round by round (min over rounds): the load of a shared machine changes from
    minute to minute, so the runs' own times are not comparable across variants."""
    import time

    from vo.data.preprocess import Preprocess
    from vo.inference.frames import TripletPredictor
    from vo.inference.refine import RefineConfig, Refiner

    pre = Preprocess(tuple(size), seq.native_size)
    imgs = torch.stack([torch.from_numpy(pre.image(seq.read_image(j))).permute(2, 0, 1).float()
                        / 255.0 for j in (0, 1, 2)])[None]
    W, H = size
    batch = {"images": imgs, "K": torch.tensor(pre.K(seq.K_native), dtype=torch.float32)[None],
             "masks": torch.zeros(1, 3, H, W, dtype=torch.int64),
             "instance_classes": torch.full((1, 8), -1, dtype=torch.int64)}
    # an interior triplet of vo-run: the refined weights' depth of the middle frame only
    pred = TripletPredictor(use_masks=False).slots((1,))
    best = {k: float("inf") for k in variants}
    for _ in range(rounds):
        for name, opts in variants.items():
            refiner = Refiner(model, RefineConfig(**{"steps": steps, "continuous": continuous,
                                                     "continuous_steps": steps, **opts}))
            t = time.perf_counter()
            refiner.refine_and_predict(batch, pred)
            best[name] = min(best[name], time.perf_counter() - t)
            refiner.restore()
    return best


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--data-root", default=str(KITTI_MINI))
    p.add_argument("--sequences", default="06,01")
    p.add_argument("--size", default=None, help="WxH (default: the checkpoint's)")
    p.add_argument("--frames", default="0:51")
    p.add_argument("--per-triplet", action="store_true",
                   help="per-triplet refinement (20 steps) instead of continuous (5 steps)")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--variants", default="all")
    p.add_argument("--cost-only", action="store_true", help="only the interleaved cost")
    return p.parse_args()


def _chosen_variants(names: str) -> dict:
    """``VARIANTS`` named in ``names`` (``all``: every one), without bf16 on a CPU lacking it."""
    from vo.inference.backends import cpu_supports_bf16

    variants = {k: v for k, v in VARIANTS.items() if names == "all" or k in names.split(",")}
    if not cpu_supports_bf16():
        variants = {k: v for k, v in variants.items() if v.get("adapt_precision") != "bf16"}
    return variants


@dataclass(frozen=True)
class _Refinement:
    """The refinement each clip is run with: the variants by name (their
    :class:`vo.inference.refine.RefineConfig` overrides), the steps and whether continuous."""

    variants: dict
    steps: int
    continuous: bool


def _score_clip(name: str, args, model, size, frames: tuple[int, int], refinement: _Refinement,
                tmp: str, res: dict) -> None:
    """Into ``res``: the clip's unrefined ATE5 and, per variant, the best seconds per frame
    over ``args.rounds`` runs, the ATE5 (m) and the run's refinement record."""
    from eval.summary import evaluate_run
    from vo.data import open_sequence
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions
    from vo.inference.refine import RefineConfig

    variants, steps, continuous = refinement.variants, refinement.steps, refinement.continuous
    a, b = frames
    seq = open_sequence(name, args.data_root)
    out = Path(tmp) / f"{name}-plain"
    run_sequence(seq, model, out,
                 RunOptions(inference=InferenceOptions(size=size, frames=(a, b)),
                            output=OutputOptions(progress=False)))
    res[f"{name}/unrefined"] = {"ate5": evaluate_run(out)["ate5_mean"]}
    print(name, "unrefined", res[f"{name}/unrefined"], flush=True)
    for vname, opts in variants.items():
        best = None
        for r in range(args.rounds):
            rc = RefineConfig(**{"steps": steps, "continuous": continuous,
                                 "continuous_steps": steps, **opts})
            out = Path(tmp) / f"{name}-{len(res)}-{r}"
            run_sequence(seq, model, out,
                         RunOptions(inference=InferenceOptions(mode="refine", size=size,
                                                               frames=(a, b), refine=rc),
                                    output=OutputOptions(progress=False)))
            man = read_manifest(out)
            s_per_frame = man["timings"]["total_s"] / man["frame_count"]
            best = s_per_frame if best is None else min(best, s_per_frame)
        ate = evaluate_run(out)["ate5_mean"]
        res[f"{name}/{vname}"] = {"s_per_frame": best, "ate5": ate,
                                  "refinement": man.get("refinement")}
        print(name, vname, json.dumps(res[f"{name}/{vname}"]), flush=True)


def _print_table(res: dict, cost: dict) -> None:
    """The markdown table: cost and ATE5 of each variant against the default's."""
    print("\n| clip | variant | s/frame | cost vs default | ATE5 (m) | ATE vs default |")
    print("|---|---|---|---|---|---|")
    for key, row in res.items():
        name, vname = key.split("/", 1)
        if vname == "unrefined":
            print(f"| {name} | unrefined | — | — | {row['ate5']:.4f} | — |")
            continue
        base = res[f"{name}/default"]
        print(f"| {name} | {vname} | {row['s_per_frame']:.3f} | "
              f"{cost['default'] / cost[vname]:.2f}x cheaper | {row['ate5']:.4f} | "
              f"{100 * (row['ate5'] - base['ate5']) / base['ate5']:+.1f}% |")


def main() -> int:
    args = _parse_args()
    if "07" in args.sequences.split(","):
        raise SystemExit("07 is held out")
    torch.set_num_threads(args.threads)

    from vo.data import open_sequence
    from vo.data.preprocess import parse_size
    from vo.method.checkpoint import load_model

    model, cfg, _ = load_model(args.checkpoint)
    model.eval()
    size = tuple(parse_size(args.size)) if args.size else tuple(cfg["data"]["size"])
    a, b = (int(v) for v in args.frames.split(":"))
    continuous = not args.per_triplet
    steps = args.steps or (5 if continuous else 20)
    variants = _chosen_variants(args.variants)
    print(f"load average {os.getloadavg()}, threads {args.threads}, size {size}, frames {a}:{b}, "
          f"{'continuous' if continuous else 'per-triplet'} {steps} steps", flush=True)
    res: dict = {}
    cost = interleaved_cost(model, open_sequence(args.sequences.split(",")[0], args.data_root),
                            size, variants, steps, continuous, max(3, args.rounds))
    print("interleaved cost per triplet (s, min of rounds):", json.dumps(cost), flush=True)
    if args.cost_only:
        for k, v in cost.items():
            print(f"  {k:40s} {v:.3f} s  {cost['default'] / v:.2f}x cheaper than default")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.sequences.split(","):
            _score_clip(name, args, model, size, (a, b), _Refinement(variants, steps, continuous),
                        tmp, res)
    _print_table(res, cost)
    res["interleaved_cost_s"] = cost
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
