r"""vo-run in every mode on held-out synthetic sequences and real KITTI clips: the tables of the
closing notes of issues 4 and 5.

    python3 -m bench.bench_modes --checkpoint vo/checkpoints/struct2depth_synth.safetensors \
        --synth-root /tmp/struct2depth-synth --synth test1,test2 \
        --kitti-root ../shared/data/kitti-odometry-mini --kitti 06,01 \
        [--refine-frames 0:40] [--out /tmp/bench-modes] [--json FILE]

Per (sequence, mode): 5-frame ATE (mean ± std), full-trajectory ATE after sim3, and on synthetic
sequences the median-scaled depth Abs Rel over all pixels and over moving-object pixels, and the
object-motion errors against ``objects.txt`` with the static-objects baseline. Refinement modes
can be limited to a frame range (they cost 20 optimisation steps per frame on a CPU); the
non-refined modes are then scored on the same range as well, so rows compare like with like.
Printed, not asserted.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bench.common import (
    SHIPPED_CHECKPOINT,
    check_results_path,
    frame_depth_errors,
    write_results,
)
from rundir import read_manifest


def depth_errors(run_dir: Path, seq, cap: float = 80.0) -> dict:
    """Median-scaled Abs Rel of a run's depth against the sequence's GT depth."""
    manifest = read_manifest(run_dir)
    a, n = manifest["first_frame"], manifest["frame_count"]
    all_rel, mov_rel = [], []
    for i in range(a, a + n):
        gt = seq.read_depth(i)
        pred = np.load(run_dir / "depth" / f"{i:06d}.npy").astype(np.float32)
        rel, mov = frame_depth_errors(seq, i, gt, pred, cap)
        if rel is not None:
            all_rel.append(rel)
        if mov is not None:
            mov_rel.append(mov[0])
    return {"abs_rel": float(np.mean(all_rel)) if all_rel else None,
            "moving_abs_rel": float(np.mean(mov_rel)) if mov_rel else None}


def run_mode(seq_name, root, mode, ckpt, out, frames, extra=()):
    from vo.cli.run import main as run_main

    args = [seq_name, "--data-root", str(root), "--checkpoint", str(ckpt), "--mode", mode,
            "--out", str(out), "--overwrite", "--no-eval", *extra]
    if frames:
        args += ["--frames", frames]
    t = time.perf_counter()
    rc = run_main(args)
    if rc != 0:
        raise RuntimeError(f"vo-run {' '.join(args)} failed with {rc}")
    return time.perf_counter() - t


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--synth-root")
    p.add_argument("--synth", default="")
    p.add_argument("--kitti-root")
    p.add_argument("--kitti", default="")
    p.add_argument("--modes", default="baseline,motion,refine,motion+refine,refine-continuous")
    p.add_argument("--frames", help="frame range of every run (default: whole sequences)")
    p.add_argument("--refine-frames", help="frame range of the refinement runs (and then of all)")
    p.add_argument("--out", default="/tmp/bench-modes")
    p.add_argument("--json")
    return p.parse_args()


def _score_mode(args, name: str, root: Path, seq, mode: str, synthetic: bool) -> dict:
    """One vo-run of ``name`` in ``mode``: seconds, ATE-5 and Sim(3) ATE (m), the refinement
    record and, on synthetic sequences, depth and (motion modes) object-motion errors."""
    from eval.objects import evaluate_objects
    from eval.summary import evaluate_run

    extra = []
    real_mode = mode
    if mode == "refine-continuous":
        real_mode, extra = "refine", ["--refine-continuous"]
    frames = args.refine_frames or args.frames
    run_dir = Path(args.out) / f"{name}-{mode.replace('+', '_')}"
    secs = run_mode(name, root, real_mode, args.checkpoint, run_dir, frames, extra)
    res = evaluate_run(run_dir)
    row = {"sequence": name, "mode": mode, "seconds": secs,
           "s_per_frame": secs / res["frame_count"],
           "ate5_mean": res["ate5_mean"], "ate5_std": res["ate5_std"],
           "ate5_count": res["ate5_count"], "ate_sim3": res["ate"]}
    manifest = read_manifest(run_dir)
    if "refinement" in manifest:
        row["refinement"] = manifest["refinement"]
    if synthetic:
        row.update(depth_errors(run_dir, seq))
        if mode.startswith("motion"):
            obj = evaluate_objects(run_dir, seq.path / "objects.txt")
            row.update({k: obj.get(k) for k in ("obj_count", "obj_trans_err",
                        "static_trans_err", "obj_rot_err", "static_rot_err",
                        "track_err", "static_track_err")})
    return row


def _print_table(rows: list[dict]) -> None:
    def f(v, d=4):
        return "—" if v is None else f"{v:.{d}f}"

    print("\n| sequence | mode | ATE-5 (m) | ATE sim3 (m) | Abs Rel | Abs Rel moving | "
          "obj trans err (m) / static | s/frame |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        obj = (f"{f(r.get('obj_trans_err'))} / {f(r.get('static_trans_err'))}"
               if r.get("obj_trans_err") is not None else "—")
        print(f"| {r['sequence']} | {r['mode']} | {f(r['ate5_mean'])} ± {f(r['ate5_std'])} | "
              f"{f(r['ate_sim3'], 3)} | {f(r.get('abs_rel'))} | {f(r.get('moving_abs_rel'))} | "
              f"{obj} | {r['s_per_frame']:.2f} |")


def main() -> int:
    args = _parse_args()
    check_results_path(args.json)
    from vo.data import open_sequence

    rows = []
    jobs = [(s, Path(args.synth_root), True) for s in args.synth.split(",") if s]
    jobs += [(s, Path(args.kitti_root), False) for s in args.kitti.split(",") if s]
    for name, root, synthetic in jobs:
        seq = open_sequence(name, root)
        for mode in args.modes.split(","):
            if mode.startswith("motion") and not seq.has_masks:
                continue
            rows.append(_score_mode(args, name, root, seq, mode, synthetic))
            print(json.dumps(rows[-1]), flush=True)
    _print_table(rows)
    write_results(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
