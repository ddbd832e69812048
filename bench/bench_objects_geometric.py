"""Object motion from the object-motion network vs from each object's own masked corners and
the depth (``vo-run --mode motion --object-motion net|geometric``), beside the "every object
static" baseline (M = I), on held-out synthetic sequences with the shipped checkpoint:

    python bench/bench_objects_geometric.py --data-root /work/synth --seqs test1,test2 \
        [--checkpoint vo/checkpoints/struct2depth_synth.safetensors] [--pose geometric,net] \
        [--out /tmp/bench-objects-geometric] [--json FILE]

Each (sequence, --pose, --object-motion) is one vo-run; the errors are ``vo-eval objects``'
(translation ``obj_trans_err``, m, the ego scale applied; rotation, deg; centroid motion, m),
with the share of records geometry gave (run.json ``object_motion``). Printed, not asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def run_one(data_root: Path, seq: str, pose: str, objects: str, out: Path,
            checkpoint: str | None) -> dict:
    cmd = [sys.executable, "-m", "vo.run", seq, "--data-root", str(data_root), "--mode",
           "motion", "--pose", pose, "--object-motion", objects, "--out", str(out),
           "--overwrite", "--no-eval"]
    if checkpoint:
        cmd += ["--checkpoint", checkpoint]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    from eval.objects import evaluate_objects

    res = evaluate_objects(out, data_root / "sequences" / seq / "objects.txt")
    manifest = json.loads((out / "run.json").read_text())
    om = manifest.get("object_motion", {})
    return {"seq": seq, "pose": pose, "objects": objects, "count": res["obj_count"],
            "trans": res["obj_trans_err"], "trans_median": res["stats"]["obj_trans_err"]["median"],
            "rot": res["obj_rot_err"], "centroid": res["obj_centroid_err"],
            "static_trans": res["static_trans_err"], "static_rot": res["static_rot_err"],
            "static_centroid": res["static_centroid_err"],
            "geometric": om.get("geometric"), "records": om.get("records"),
            "fallback_reasons": om.get("fallback_reasons")}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-root", type=Path, default=Path("/work/synth"))
    p.add_argument("--seqs", default="test1,test2")
    p.add_argument("--pose", default="geometric,net", help="ego-motion back-ends to run under")
    p.add_argument("--checkpoint", help="default: vo-run's (the shipped synthetic checkpoint)")
    p.add_argument("--out", type=Path, default=Path("/tmp/bench-objects-geometric"))
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    rows = []
    for seq in args.seqs.split(","):
        for pose in args.pose.split(","):
            for objects in ("net", "geometric"):
                row = run_one(args.data_root, seq, pose, objects,
                              args.out / f"{seq}-{pose}-{objects}", args.checkpoint)
                rows.append(row)
                print(json.dumps(row), flush=True)
    print()
    print("| seq | --pose | --object-motion | records | from geometry | trans err m (mean) | "
          "trans median | rot deg | centroid m | static trans m | static centroid m |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        geo = "-" if r["geometric"] is None else f"{r['geometric']}"
        print(f"| {r['seq']} | {r['pose']} | {r['objects']} | {r['count']} | {geo} | "
              f"{r['trans']:.4f} | {r['trans_median']:.4f} | {r['rot']:.3f} | "
              f"{r['centroid']:.4f} | {r['static_trans']:.4f} | {r['static_centroid']:.4f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
