"""The distilled student against the teacher under ``--pose geometric``: the gate figures of
:data:`vo.inference.lite.LITE_GEOMETRIC_GATE`.

    python3 -m bench.bench_lite_geometric [--student CKPT] [--teacher CKPT] [--clips 04,06,01]
        [--configs onnx/int8,onnx/fp32] [--frames 51] [--height 1.65] [--threads N]
        [--pose geometric] [--json OUT]

Each run is one ``vo-run`` (a child process, the CLI's own calibration frames and choices) of
the clip's first ``--frames`` frames with ``--pose geometric --camera-height 1.65`` and
``--checkpoint`` the student or the teacher, on each ``--configs`` backend/precision (the
paths a default run of the student can take on a CPU without AMX: ONNX Runtime with the
encoder in int8 where the CPU has VNNI, ONNX Runtime fp32 where it has not). ``--pose net``
measures the same figures for the ego-motion network with ``--camera-height`` (metric runs,
which :data:`vo.inference.lite.LITE_GATE` does not measure). Figures per
clip and path: the 5-frame ATE (m, each snippet Sim(3)-aligned) and the estimated path length
(m: the road plane gives the scale), the student's relative to the teacher's. The gate: every
student 5-frame ATE within +3 % of the teacher's, every path length within +-1 %.

Printed (and ``--json``): the rows, then the gate record's figures (the worst over the paths)
in the form :data:`vo.inference.lite.LITE_GEOMETRIC_GATE` holds them, with the student file's
SHA-256; and each model's int8 figures against its own fp32 run (those of
:data:`vo.inference.backends.INT8_GEOMETRIC_GATES`). Asserts nothing; 07 is never used.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

from bench.common import (
    KITTI_MINI,
    REPO,
    SHIPPED_CHECKPOINT,
    check_results_path,
    vo_run,
    write_results,
)

CKPTS = REPO / "vo" / "checkpoints"


def _run(ckpt: str, clip: str, config: str, args, out: Path) -> dict:
    """One vo-run and its figures: 5-frame ATE (m) and path length (m)."""
    from eval.kitti_odom import path_distances
    from eval.summary import evaluate_run
    from vo.data import read_kitti_poses

    backend, precision = config.split("/")
    argv = [clip, "--data-root", args.data_root, "--frames", f"0:{args.frames}", "--pose",
            args.pose, "--camera-height", str(args.height), "--checkpoint", ckpt,
            "--backend", backend, "--precision", precision]
    if args.threads:
        argv += ["--threads", str(args.threads)]
    try:
        vo_run(argv, out)
    except RuntimeError as exc:
        raise SystemExit(str(exc)) from None
    res = evaluate_run(out)
    length = float(path_distances(read_kitti_poses(out / "poses.txt"))[-1])
    return {"ate5": float(res["ate5_mean"]), "path_m": length}


def measure(args) -> dict:
    models = {"teacher": args.teacher, "student": args.student}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for clip in args.clips.split(","):
            if clip == "07":
                raise SystemExit("07 is held out: not used for gates")
            for config in args.configs.split(","):
                got = {label: _run(ckpt, clip, config, args, Path(tmp) / f"{clip}-{label}")
                       for label, ckpt in models.items()}
                t, s = got["teacher"], got["student"]
                row = {"clip": clip, "config": config, "teacher": t, "student": s,
                       "ate5_rel": s["ate5"] / t["ate5"] - 1,
                       "path_rel": s["path_m"] / t["path_m"] - 1}
                rows.append(row)
                print(json.dumps(row), flush=True)
    return {"rows": rows}


def gate_figures(rows: list[dict]) -> dict:
    """The gate record's figures: per clip, the worst over the measured paths (the largest
    5-frame ATE ratio, the path length ratio farthest from 1)."""
    figs: dict = {}
    for r in rows:
        a, p = f"{r['clip']} 5-frame ATE", f"{r['clip']} path length"
        figs[a] = max(figs.get(a, -1.0), r["ate5_rel"])
        figs[p] = max(figs.get(p, 0.0), r["path_rel"], key=abs)
    return {k: round(v, 4) for k, v in figs.items()}


def int8_figures(rows: list[dict]) -> dict:
    """Where both ONNX Runtime paths were measured: each model's int8 figures relative to its
    own fp32 run, per clip (the figures of ``INT8_GEOMETRIC_GATES``)."""
    by = {(r["clip"], r["config"]): r for r in rows}
    out: dict = {}
    for (clip, config), r in by.items():
        fp32 = by.get((clip, "onnx/fp32"))
        if config != "onnx/int8" or fp32 is None:
            continue
        for who in ("teacher", "student"):
            i, f = r[who], fp32[who]
            out.setdefault(who, {})[f"{clip} 5-frame ATE"] = round(i["ate5"] / f["ate5"] - 1, 4)
            out[who][f"{clip} path length"] = round(i["path_m"] / f["path_m"] - 1, 4)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--student", default=str(CKPTS / "struct2depth_synth_lite.safetensors"))
    p.add_argument("--teacher", default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--data-root", default=str(KITTI_MINI))
    p.add_argument("--clips", default="04,06,01")
    p.add_argument("--configs", default="onnx/int8,onnx/fp32")
    p.add_argument("--frames", type=int, default=51)
    p.add_argument("--height", type=float, default=1.65)
    p.add_argument("--threads", type=int)
    p.add_argument("--pose", default="geometric", choices=("geometric", "net"))
    p.add_argument("--json")
    args = p.parse_args()
    check_results_path(args.json)
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    from rundir.outputs import sha256_file
    from vo.inference.backends import INT8_GEOMETRIC_THRESHOLDS
    from vo.inference.gates import Gate
    from vo.inference.lite import LITE_GEOMETRIC_THRESHOLDS, LITE_METRIC_THRESHOLDS

    out = measure(args)
    print("\n| clip | path | teacher ATE5 (m) | student ATE5 (m) | ratio | teacher path (m) | "
          "student path (m) | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for r in out["rows"]:
        t, s = r["teacher"], r["student"]
        print(f"| {r['clip']} | {r['config']} | {t['ate5']:.4f} | {s['ate5']:.4f} | "
              f"{r['ate5_rel']:+.2%} | {t['path_m']:.2f} | {s['path_m']:.2f} | "
              f"{r['path_rel']:+.2%} |")
    figs = gate_figures(out["rows"])
    thresholds = LITE_GEOMETRIC_THRESHOLDS if args.pose == "geometric" else \
        LITE_METRIC_THRESHOLDS
    gate = Gate(figures=figs, thresholds=thresholds,
                sha256=sha256_file(Path(args.student)), measured_with=args.configs)
    out["gate"] = {"figures": figs, "sha256": gate.sha256, "passed": gate.passed,
                   "failing": gate.failing()}
    print(f"\nthe student against the teacher: {figs}\nsha256: {gate.sha256}\n"
          f"gate ({gate.thresholds_text()}): "
          f"{'PASS' if gate.passed else 'FAIL: ' + ', '.join(gate.failing())}")
    out["int8"] = int8_figures(out["rows"])
    for who, f in out["int8"].items():
        g = Gate(figures=f, thresholds=INT8_GEOMETRIC_THRESHOLDS)
        verdict = "PASS" if g.passed else "FAIL: " + ", ".join(g.failing())
        print(f"int8 against fp32, the {who}: {f}" + (
            f"; INT8_GEOMETRIC_THRESHOLDS: {verdict}" if args.pose == "geometric" else ""))
    write_results(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
