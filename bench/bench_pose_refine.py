"""Direct pose refinement on learned depth (issue 22, part 3): 5-frame ATE and ms per pair.

    python3 -m bench.bench_pose_refine [--clips 04,raw0005,06,01] [--steps 5] [--frames 0:51]
                                      [--rounds 1] [--online-frames 0:8] [--threads 1]

For each clip, in one process and interleaved round by round (the machine is shared: its
load moves from minute to minute), ``vo-run`` (in process, :func:`vo.inference.engine.run_sequence`, the
networks wrapped as vo-run wraps them) with ``--pose net``, ``--pose net --pose-refine N``,
``--pose geometric``, ``--pose geometric --pose-refine N``. Prints the 5-frame ATE
(``ate5_mean``) and the full-trajectory Sim(3) ATE (``ate``) of
:func:`eval.summary.evaluate_run`, the run's own loop time per pair, and the refinement's
own time per pair (run.json ``pose.refine.ms_per_pair``) with the pairs it improved / kept.
With ``--online-frames``, also the cost per frame of the paper's online refinement
(``--mode refine --refine-continuous``, vo-run's defaults) on the first clip given, for the
comparison of cost. 04 and raw drive 0005 are tuning clips, 06 and 01 scored ones; 07 is held
out and refused. Asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import torch

from bench.common import SHARED_DATA
from rundir import read_manifest

RAW_DRIVE = "2011_09_26_drive_0005_sync_02"


def open_clip(name: str):
    from vo.data import open_sequence
    from vo.data.formats import open_sequences

    if name == "raw0005":
        return open_sequences("kitti-raw", SHARED_DATA / "kitti-raw-train", [RAW_DRIVE])[0]
    return open_sequence(name, SHARED_DATA / "kitti-odometry-mini")


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", default="04,raw0005,06,01")
    p.add_argument("--steps", default="3", help="comma-separated --pose-refine values")
    p.add_argument("--dofs", default="se3,so3",
                   help="refined parameters: se3 (all six), so3 (rotation only)")
    p.add_argument("--frames", default="0:51")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--poses", default="net,geometric")
    p.add_argument("--online-frames", default=None, metavar="A:B",
                   help="also time --mode refine --refine-continuous on these frames")
    p.add_argument("--threads", type=int, default=1)
    return p.parse_args()


def _run_variants(clip: str, args, run_model, size, variants: list, tmp: str, rows: dict) -> None:
    """Into ``rows`` keyed (clip, pose, n, dof): ATE5 and full ATE (m), the run's ms per pair
    of each round and the refinement's record and ms per pair."""
    from eval.summary import evaluate_run
    from vo.inference.engine import run_sequence
    from vo.inference.options import (
        InferenceOptions,
        OutputOptions,
        PoseOptions,
        PoseRefineOptions,
        RunOptions,
    )

    seq = open_clip(clip)
    a, b = (int(v) for v in args.frames.split(":"))
    b = min(b, len(seq))
    for r in range(args.rounds):
        for pose, n, dof in variants:
            out = Path(tmp) / f"{clip}-{pose}-{n}-{dof}-{r}"
            run_sequence(seq, run_model, out,
                         RunOptions(inference=InferenceOptions(size=size, frames=(a, b), batch=4),
                                    pose=PoseOptions(source=pose, refine_steps=n,
                                                     refine_options=PoseRefineOptions(
                                                         dof=dof or "se3")),
                                    output=OutputOptions(progress=False, data_root=SHARED_DATA)))
            man = read_manifest(out)
            ev = evaluate_run(out)
            ms = 1000 * man["timings"]["total_s"] / (b - a - 1)
            ref = man["pose"].get("refine") or {}
            key = (clip, pose, n, dof)
            row = rows.setdefault(key, {"ms_pair": [], "ate5": ev["ate5_mean"],
                                        "ate": ev["ate"], "refine": ref})
            row["ms_pair"].append(ms)
            row.setdefault("refine_ms", []).append(ref.get("ms_per_pair"))
            print(clip, pose, n, dof, f"ate5 {ev['ate5_mean']:.4f} ate {ev['ate']:.3f} "
                  f"{ms:.0f} ms/pair", json.dumps(ref), flush=True)


def _online_cost(clip: str, frames: str, model, size, tmp: str) -> float:
    """ms per pair of the paper's online refinement (vo-run's continuous defaults)."""
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions
    from vo.inference.refine import RefineConfig

    seq = open_clip(clip)
    a, b = (int(v) for v in frames.split(":"))
    out = Path(tmp) / "online"
    rc = RefineConfig(continuous=True, continuous_steps=5, loss_scales=2)
    run_sequence(seq, model, out,
                 RunOptions(inference=InferenceOptions(mode="refine", size=size, frames=(a, b),
                                                       refine=rc),
                            output=OutputOptions(progress=False, data_root=SHARED_DATA)))
    man = read_manifest(out)
    online = 1000 * man["timings"]["total_s"] / (b - a - 1)
    print(f"online refinement (--mode refine --refine-continuous) on {clip} "
          f"{a}:{b}: {online:.0f} ms/pair", flush=True)
    return online


def _print_table(rows: dict) -> None:
    print("\n| clip | pose | --pose-refine | dof | ATE5 (m) | ATE full (m) | run ms/pair (min) | "
          "refinement ms/pair | improved/kept |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (clip, pose, n, dof), row in rows.items():
        ref = row["refine"]
        rms = [v for v in row["refine_ms"] if v is not None]
        print(f"| {clip} | {pose} | {n} | {dof or '—'} | {row['ate5']:.4f} | {row['ate']:.3f} | "
              f"{min(row['ms_pair']):.0f} | {min(rms):.1f} |" if rms else
              f"| {clip} | {pose} | {n} | {dof or '—'} | {row['ate5']:.4f} | {row['ate']:.3f} | "
              f"{min(row['ms_pair']):.0f} | — |", end="")
        print(f" {ref.get('improved')}/{ref.get('kept')} |" if ref else " — |")


def main() -> int:
    args = _parse_args()
    clips = args.clips.split(",")
    if "07" in clips:
        raise SystemExit("07 is held out")
    torch.set_num_threads(args.threads)

    from vo.cli.run import SHIPPED_CHECKPOINT
    from vo.inference.backends import inference_model
    from vo.method.checkpoint import load_model

    model, cfg, _ = load_model(SHIPPED_CHECKPOINT)
    model.eval()
    size = tuple(cfg["data"]["size"])
    run_model = inference_model(model, "torch", "fp32", device="cpu", size=size)
    steps = [int(s) for s in args.steps.split(",")]
    variants = [(pose, n, dof) for pose in args.poses.split(",")
                for n, dof in [(0, None)] + [(n, d) for n in steps for d in args.dofs.split(",")]]
    print(f"load average {os.getloadavg()}, threads {args.threads}, size {size}, frames "
          f"{args.frames}", flush=True)
    rows: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for clip in clips:
            _run_variants(clip, args, run_model, size, variants, tmp, rows)
        online = None
        if args.online_frames:
            online = _online_cost(clips[0], args.online_frames, model, size, tmp)
    _print_table(rows)
    if online is not None:
        print(f"\nonline refinement: {online:.0f} ms/pair ({clips[0]} {args.online_frames})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
