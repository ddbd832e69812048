"""What a user gets from ``vo-run SEQ``: the default (the geometric back-end) against ``--pose
net`` on the real KITTI clips, each a ``vo-run`` child process exactly as a user types it.

    python3 -m bench.bench_default [--clips 04,06,01,07] [--rounds 1] [--json OUT.json]

Every run has ``--camera-height 1.65`` (KITTI's camera height), so it is written in metres;
the 5-frame and Sim(3) figures do not depend on the unit. Whatever model and inference path
vo-run's defaults pick on this CPU is what runs (run.json's ``config.inference`` says which).
Columns: 5-frame ATE (m), full-trajectory Sim(3) ATE (m), SE(3) ATE of the run as written (m),
path length over the ground truth's, milliseconds a frame (run.json's streaming time: reading,
networks, geometry, writing; a warm-up run of each first, then ``--rounds`` rounds with the two
interleaved, the median taken), and the default's cost over ``--pose net``'s; beside them zero
motion and mean odometry (vo-eval's baselines, 00-08 without the clip). The first 51 frames of
04, 06, 01 and all 160 of the held-out 07 (run last, never tuned on). Printed, never asserted.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
from pathlib import Path

from bench.common import (
    KITTI_MINI,
    SHARED_DATA,
    check_results_path,
    markdown_table,
    path_length,
    vo_run,
    write_results,
)
from rundir import read_manifest

FRAMES = {"04": 51, "06": 51, "01": 51, "07": 160}
VARIANTS = {"default (geometric)": [], "--pose net": ["--pose", "net"]}


def _scores(run: Path) -> dict:
    from eval.summary import evaluate_run
    from vo.data import read_kitti_poses

    sim3, se3 = evaluate_run(run), evaluate_run(run, align="se3")
    gt = read_kitti_poses(KITTI_MINI / "poses" / f"{sim3['sequence']}.txt")[:sim3["frame_count"]]
    return {"ate5": sim3["ate5_mean"], "ate_sim3": sim3["ate"], "ate_se3": se3["ate"],
            "path": path_length(read_kitti_poses(run / "poses.txt")) / path_length(gt)}


def _baselines(run: Path, name: str) -> dict:
    from eval.table import build_table

    train = tuple(f"{i:02d}" for i in range(9) if f"{i:02d}" != name)
    table = build_table([run], baselines=True, gt_dir=SHARED_DATA / "kitti-odometry-gt",
                        train_sequences=train)
    return {("zero motion" if "zero" in r["method"].lower() else "mean odometry"): r["ate5_mean"]
            for r in table["rows"] if r.get("baseline") and r["sequence"] == name}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", default="04,06,01,07")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    out = check_results_path(args.json)
    if args.rounds < 1:
        raise SystemExit("--rounds must be >= 1")
    work = Path(tempfile.mkdtemp(prefix="bench_default_"))
    os.environ.setdefault("VO_DATA_ROOT", str(KITTI_MINI))
    rows, warm = [], False
    for name in args.clips.split(","):
        n = FRAMES.get(name, 51)
        base = [name, "--data-root", str(KITTI_MINI), "--frames", f"0:{n}", "--camera-height",
                "1.65"]
        if not warm:  # one-off costs (ONNX export, int8 calibration) out of the timings
            for extra in VARIANTS.values():
                vo_run(base + extra, work / "warm")
            warm = True
        ms: dict[str, list[float]] = {label: [] for label in VARIANTS}
        for _ in range(args.rounds):
            for label, extra in VARIANTS.items():
                manifest, _wall = vo_run(base + extra, work / f"{name}-{len(extra)}")
                ms[label].append(manifest["timings"]["total_s"] / n * 1000)
        for label, extra in VARIANTS.items():
            run = work / f"{name}-{len(extra)}"
            manifest = read_manifest(run)
            rows.append({"clip": name, "variant": label, **_scores(run),
                         "ms_per_frame": statistics.median(ms[label]),
                         "model": manifest["config"]["inference"].get("model"),
                         "backend": manifest["config"]["inference"].get("backend"),
                         "precision": manifest["config"]["inference"].get("precision")})
        net_ms = rows[-1]["ms_per_frame"]
        rows[-2]["cost_vs_net"] = rows[-2]["ms_per_frame"] / net_ms
        for key, value in _baselines(work / f"{name}-0", name).items():
            rows.append({"clip": name, "variant": key, "ate5": value})
        for r in rows[-4:]:
            print(r, flush=True)
    markdown_table(["clip", "variant", "5-frame ATE", "Sim(3) ATE (m)", "SE(3) ATE (m)",
                    "path / GT", "ms / frame", "cost / net"],
                   [[r["clip"], r["variant"], fmt(r.get("ate5"), ".4f"),
                     fmt(r.get("ate_sim3"), ".3f"), fmt(r.get("ate_se3"), ".3f"),
                     fmt(r.get("path"), ".3f"), fmt(r.get("ms_per_frame"), ".1f"),
                     fmt(r.get("cost_vs_net"), ".2f")] for r in rows])
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; {os.cpu_count()} CPUs")
    write_results(out, rows)
    return 0


def fmt(v, spec: str) -> str:
    return "" if v is None else format(v, spec)


if __name__ == "__main__":
    raise SystemExit(main())
