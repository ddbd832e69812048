r"""Object motion from the object-motion network vs from each object's own masked corners and
the depth (``vo-run --mode motion --object-motion net|geometric``), beside the "every object
static" baseline (M = I), on held-out synthetic sequences with the shipped checkpoint:

    python3 -m bench.bench_objects_geometric --data-root /work/synth --seqs test1,test2 \
        [--checkpoint vo/checkpoints/struct2depth_synth.safetensors] [--pose geometric,net] \
        [--out /tmp/bench-objects-geometric] [--json FILE]

Each (sequence, --pose, --object-motion) is one vo-run; the errors are ``vo-eval objects``'
(translation ``obj_trans_err``, m, the ego scale applied; rotation, deg; centroid motion, m),
with the share of records geometry gave (run.json ``object_motion``). Printed, not asserted.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.common import check_results_path, markdown_table, vo_run, write_results


def run_one(data_root: Path, seq: str, pose: str, objects: str, out: Path,
            checkpoint: str | None) -> dict:
    argv = [seq, "--data-root", str(data_root), "--mode", "motion", "--pose", pose,
            "--object-motion", objects]
    if checkpoint:
        argv += ["--checkpoint", checkpoint]
    manifest, _wall = vo_run(argv, out, capture=False)
    from eval.objects import evaluate_objects

    res = evaluate_objects(out, data_root / "sequences" / seq / "objects.txt")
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
    check_results_path(args.json)
    rows = []
    for seq in args.seqs.split(","):
        for pose in args.pose.split(","):
            for objects in ("net", "geometric"):
                row = run_one(args.data_root, seq, pose, objects,
                              args.out / f"{seq}-{pose}-{objects}", args.checkpoint)
                rows.append(row)
                print(json.dumps(row), flush=True)
    print()
    markdown_table(
        ["seq", "--pose", "--object-motion", "records", "from geometry", "trans err m (mean)",
         "trans median", "rot deg", "centroid m", "static trans m", "static centroid m"],
        [[r["seq"], r["pose"], r["objects"], r["count"],
          "-" if r["geometric"] is None else r["geometric"], f"{r['trans']:.4f}",
          f"{r['trans_median']:.4f}", f"{r['rot']:.3f}", f"{r['centroid']:.4f}",
          f"{r['static_trans']:.4f}", f"{r['static_centroid']:.4f}"] for r in rows])
    write_results(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
