"""One unit per run (issue 11, item 1): how each --scale-chain does on full trajectories.

    python3 -m bench.bench_scale_chain [CKPT] [--sequences 04:kitti,test1:synth,test2:synth]
                                      [--frames 150] [--threads 2] [--anchor 0.2]

Runs ``vo-run`` (in process, :func:`vo.inference.engine.run_sequence`, plain mode at the checkpoint's size)
with ``--scale-chain none``, ``depth`` (the depth-warp ratio chain alone) and ``ground`` (that
chain anchored to the camera height) and prints each run's full-trajectory Sim(3) ATE, RPE and
how far the chain moved the unit; on synthetic sequences (exact depth) also the chain's bias:
the mean log error of its per-pair ratio against the true unit ratio (the ground-truth depth
over the predicted one, per frame), with the predicted motion and with the ground-truth
motion, which shows whether the drift comes from the motion or from the depth maps.

The defaults are the sequences no trajectory figure is scored on (the training clip 04, the
held-out synthetic test1/test2 of scripts/train_shipped.sh): the anchor's weight was chosen
there. ``--sequences 06:kitti,01:kitti`` gives the scored clips' figures. ``--anchor A`` runs
the ground chain with weight A instead of :data:`vo.inference.engine.GROUND_ANCHOR` (the alternatives in
its comment). Asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from bench.common import KITTI_MINI, SHIPPED_CHECKPOINT, markdown_table
from rundir import read_manifest

CHAINS = ("none", "depth", "ground")


def chain_bias(run_dir: Path, seq, size) -> dict:
    """Mean log error of the ratio chain's per-pair ratio against the true unit ratio, with the
    run's predicted motion and with the ground truth's (a run with --scale-chain none
    --pair-motion forward: its depth files hold each frame's own unit, its motions the
    triplet centred at k's estimate of the pair (k, k+1), in frame k's unit)."""
    import cv2

    from vo.data import read_kitti_poses
    from vo.data.preprocess import Preprocess
    from vo.inference.scale import pair_scale_ratio

    pre = Preprocess(tuple(size), seq.native_size)
    K = np.asarray(pre.K(seq.K_native), dtype=np.float64)
    motions = read_kitti_poses(run_dir / "motions.txt")
    n = len(motions) + 1
    depth = [np.load(run_dir / "depth" / f"{k:06d}.npy").astype(np.float64) for k in range(n)]
    units = []
    for k in range(n):
        gt = cv2.resize(np.asarray(seq.read_depth(k), dtype=np.float32), tuple(size),
                        interpolation=cv2.INTER_NEAREST)
        ok = gt > 0
        units.append(float(np.median(gt[ok] / depth[k][ok])))  # metres per unit of frame k
    pred_err, gt_err = [], []
    for k in range(n - 1):
        true = units[k + 1] / units[k]  # u_k+1 / u_k, what the chain's ratio estimates
        T = motions[k]  # T_k_k+1 in frame k's unit (--pair-motion forward; pair 0: frame 1's)
        r = pair_scale_ratio(depth[k], depth[k + 1], K, T, None)
        T_gt = np.linalg.inv(seq.poses[k]) @ seq.poses[k + 1]
        T_gt[:3, 3] /= units[k]
        r_gt = pair_scale_ratio(depth[k], depth[k + 1], K, T_gt, None)
        if r is not None:
            pred_err.append(math.log(r / true))
        if r_gt is not None:
            gt_err.append(math.log(r_gt / true))
    return {"bias_per_pair_pred_motion": float(np.mean(pred_err)),
            "bias_per_pair_gt_motion": float(np.mean(gt_err)), "pairs": n - 1}


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", nargs="?",
                   default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--sequences", default="04:kitti,test1:synth,test2:synth",
                   help="NAME:kitti|synth, comma-separated (never 07)")
    p.add_argument("--kitti", default=str(KITTI_MINI))
    p.add_argument("--synth", default="/tmp/struct2depth-synth",
                   help="vo-synth root holding test1/test2 (scripts/train_shipped.sh)")
    p.add_argument("--frames", type=int, default=150, help="at most this many frames each")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--anchor", type=float, default=None,
                   help="the ground chain's anchor weight (default vo.inference.engine.GROUND_ANCHOR)")
    return p.parse_args()


def _score_sequence(spec: str, args, model, size, tmp: str) -> list[dict]:
    """``NAME:kind`` run with each chain: Sim(3) ATE, RPE, ATE5, how far the unit moved and,
    on synthetic sequences, the ratio chain's bias (:func:`chain_bias`); one row per chain."""
    from eval.summary import evaluate_run
    from vo.data import open_sequence
    from vo.inference.engine import run_sequence
    from vo.inference.options import (
        InferenceOptions,
        OutputOptions,
        PoseOptions,
        RunOptions,
        ScaleOptions,
    )

    name, kind = spec.split(":")
    if name == "07":
        raise SystemExit("07 is held out")
    seq = open_sequence(name, args.kitti if kind == "kitti" else args.synth)
    frames = (0, min(len(seq), args.frames))
    rows = []
    for chain in CHAINS:
        out = run_sequence(seq, model, Path(tmp) / f"{name}-{chain}",
                           RunOptions(inference=InferenceOptions(size=size, frames=frames),
                                      scale=ScaleOptions(chain=chain),
                                      output=OutputOptions(progress=False)))
        res = evaluate_run(out)
        man = read_manifest(out)
        row = {"sequence": name, "frames": frames[1], "chain": chain,
               "ate_sim3": res["ate"], "rpe_trans": res["rpe_trans"],
               "ate5": res["ate5_mean"],
               "unit_range": man["scale_chain"].get("scale_range"),
               "ground_heights_found": man["scale_chain"].get("ground_heights_found")}
        if chain == "none" and kind == "synth":
            fwd = run_sequence(seq, model, Path(tmp) / f"{name}-fwd",
                               RunOptions(inference=InferenceOptions(size=size, frames=frames),
                                          scale=ScaleOptions(chain="none"),
                                          pose=PoseOptions(pair_motion="forward"),
                                          output=OutputOptions(progress=False)))
            row.update(chain_bias(Path(fwd), seq, size))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def _print_table(rows: list[dict]) -> None:
    print()
    markdown_table(
        ["sequence", "frames", "--scale-chain", "Sim(3) ATE (m)", "RPE (m)", "5-frame ATE",
         "unit moved (max/min)", "ground found"],
        [[r["sequence"], r["frames"], r["chain"], f"{r['ate_sim3']:.3f}", f"{r['rpe_trans']:.4f}",
          f"{r['ate5']:.4f}", "—" if r["unit_range"] is None else f"{r['unit_range']:.2f}x",
          r["ground_heights_found"] if r["chain"] == "ground" else "—"] for r in rows])
    for r in rows:
        if "bias_per_pair_pred_motion" in r:
            print(f"{r['sequence']}: ratio chain bias per pair {100 * r['bias_per_pair_pred_motion']:+.2f} % "
                  f"(predicted motion), {100 * r['bias_per_pair_gt_motion']:+.2f} % (ground-truth "
                  f"motion) over {r['pairs']} pairs")


def main() -> int:
    args = _parse_args()
    if args.anchor is not None:
        if not 0 <= args.anchor <= 1:
            print(f"error: --anchor {args.anchor:g}: expected a value in [0, 1]", file=sys.stderr)
            return 2
        import vo.inference.engine

        vo.inference.engine.GROUND_ANCHOR = args.anchor  # read by run_sequence at each run
    if args.threads:
        torch.set_num_threads(args.threads)

    from vo.method.checkpoint import load_model

    model, cfg, _ = load_model(args.checkpoint)
    model.eval()
    size = tuple(cfg["data"]["size"])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spec in args.sequences.split(","):
            rows += _score_sequence(spec, args, model, size, tmp)
    _print_table(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
