"""Learning check of trained checkpoints: depth Abs Rel on held-out synthetic sequences,
untrained vs trained, all pixels and moving-object pixels.

    python3 -m bench.bench_checkpoints --data-root ROOT --sequences test1,test2 CKPT [CKPT ...]

The untrained network is rebuilt from each checkpoint's own configuration with the seed of its
training run (vo-train seeds torch before building the model), i.e. the weights it started from.
Printed, not asserted.
"""

from __future__ import annotations

import argparse
import json

import torch

from bench.common import depth_abs_rel


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--data-root", required=True)
    p.add_argument("--sequences", default="test1,test2")
    p.add_argument("--every", type=int, default=3)
    args = p.parse_args()

    from vo.data import open_sequence
    from vo.method.checkpoint import load_model
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    seqs = {n: open_sequence(n, args.data_root) for n in args.sequences.split(",")}
    rows = []
    for ck in args.checkpoints:
        model, cfg, info = load_model(ck)
        size = tuple(cfg["data"]["size"])
        torch.manual_seed(int(cfg["train"]["seed"]))
        untrained = Struct2Depth(ModelConfig.from_dict(cfg["model"])).eval()
        for name, seq in seqs.items():
            before = depth_abs_rel(untrained, seq, size, every=args.every)
            after = depth_abs_rel(model, seq, size, every=args.every)
            row = {"checkpoint": ck, "mode": cfg["model"]["mode"], "step": info.get("step"),
                   "sequence": name, "abs_rel_untrained": before["abs_rel"],
                   "abs_rel_trained": after["abs_rel"],
                   "moving_untrained": before["moving_abs_rel"],
                   "moving_trained": after["moving_abs_rel"]}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print("\n| mode | steps | sequence | Abs Rel untrained | trained | moving untrained | trained |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mode']} | {r['step']} | {r['sequence']} | {r['abs_rel_untrained']:.3f} | "
              f"{r['abs_rel_trained']:.3f} | {r['moving_untrained']:.3f} | {r['moving_trained']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
