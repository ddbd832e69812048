"""The distilled depth net (issue 25): speed beside monodepth2 and the teacher, with and without
native bf16, and its accuracy against the teacher's on the validation sets.

    python3 -m bench.bench_lite [--student CKPT] [--teacher CKPT] [--rounds 7] [--e2e-rounds 2]
                               [--sequence 04] [--isa AVX2,native] [--skip speed,accuracy]
                               [--speed-threads N] [--held-out] [--json OUT]

Speed (a child process per oneDNN ISA, ``ONEDNN_MAX_CPU_ISA=AVX2`` emulating a CPU without
native bf16, and ``native``; torch's default threads; ONNX Runtime's own kernels ignore the
cap): per frame at the checkpoints' 416x128, batch 1, the minimum over ``--rounds`` interleaved
rounds of monodepth2's networks (depth net on a frame plus its pose net on a pair,
``monodepth2_standin``), the teacher's and the student's depth net plus the ego-motion net once
(torch fp32 with batch norm folded, ONNX Runtime fp32); then ``vo-run`` end to end on
``--sequence`` (the loop of run.json's ``timings``: decode, resize, networks, scale chain,
writes) with its defaults and no ``--checkpoint`` (what it chooses for that CPU, printed from
run.json's ``config.inference``), and with the teacher given explicitly; then where the
default run's frame goes, ms per frame by stage (``bench.stage_times``: PNG decode, resize,
conversion, batching, each network, the scale chain, writes, the rest of the loop).

Accuracy (in this process, torch fp32): validation sets only unless ``--held-out``: depth Abs
Rel on the held-out synthetic test1 / test2 (every 3rd frame, ``bench.common.depth_abs_rel``), the
5-frame ATE of a baseline run on KITTI 04 (51 frames), drive 0005's velodyne Abs Rel (frames
0-4, Eigen protocol, ``bench.common.drive_depth``); the gate: student within +1 % (Abs Rel) and +2 % (ATE)
of the teacher's. ``--held-out`` adds 07's 5-frame ATE and drive 0009's Abs Rel: scored once,
at the end, never tuned on.

Printed (and ``--json``); asserts nothing. The machine may be shared: the load average is
printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.common import (
    REPO,
    SHARED_DATA,
    check_results_path,
    depth_abs_rel,
    drive_depth,
    interleaved,
    vo_run,
    write_results,
)

CKPTS = REPO / "vo" / "checkpoints"
#: this script's rows -> the figures of vo.inference.lite.LITE_GATE (the record holds the
#: thresholds: the student's figure relative to the teacher's)
GATE_NAMES = {"synth test1 abs_rel": "synthetic test1 Abs Rel", "synth test2 abs_rel":
              "test2 Abs Rel", "raw 0005 abs_rel": "drive 0005 Abs Rel",
              "kitti 04 ate5": "04 5-frame ATE"}


def _vo_run(args_list: list[str], out: Path) -> dict:
    man, _wall = vo_run(args_list, out)
    inf = man.get("config", {}).get("inference", {})
    return {"loop_s": man["timings"]["total_s"], "frames": man["frame_count"],
            "backend": inf.get("backend"), "precision": inf.get("precision"),
            "chosen": inf.get("chosen"), "model": inf.get("model"),
            "checkpoint": Path(man.get("checkpoint", {}).get("path", "?")).name}


def child(args) -> dict:
    """The speed figures of one ISA setting (run in its own process: the cap is read at
    oneDNN's start)."""
    import torch

    from vo.inference.backends import InferenceModel, cpu_supports_bf16
    from vo.method.checkpoint import load_model

    if args.speed_threads:
        torch.set_num_threads(args.speed_threads)
    res = {"isa": os.environ.get("ONEDNN_MAX_CPU_ISA", "native"), "threads":
           torch.get_num_threads(), "cpu_bf16": cpu_supports_bf16(),
           "load_average_start": os.getloadavg()}
    models = {"teacher": load_model(args.teacher)[0], "student": load_model(args.student)[0]}
    W, H = 416, 128
    frame, trip = torch.rand(1, 3, H, W), torch.rand(1, 3, 3, H, W)
    cands = {}
    for name, model in models.items():
        for backend in ("torch", "onnx"):
            m = InferenceModel(model, backend, "fp32", size=(W, H))
            cands[f"{name} {backend} fp32|depth"] = lambda m=m: m.predict_depth(frame)
            cands[f"{name} {backend} fp32|ego"] = lambda m=m: m.predict_ego_motion(trip)
    from bench.monodepth2_standin import monodepth2_nets

    (enc, dec, penc, pdec), _ = monodepth2_nets()
    pair = torch.rand(1, 6, H, W)
    cands["monodepth2|depth"] = lambda: dec(enc(frame))
    cands["monodepth2|ego"] = lambda: pdec([penc(pair)])
    best = interleaved(cands, args.rounds)  # candidates interleaved per round, min of each
    res["networks_ms"] = {k: 1e3 * v for k, v in best.items()}
    seq = [args.sequence, "--data-root", args.data_root]
    if args.speed_threads:
        seq += ["--threads", str(args.speed_threads)]
    e2e: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.e2e_rounds):
            for label, extra in (("vo-run default", []),
                                 ("vo-run --checkpoint teacher", ["--checkpoint",
                                                                  args.teacher]),
                                 ("vo-run --checkpoint student", ["--checkpoint",
                                                                  args.student])):
                r = _vo_run(seq + extra, Path(tmp) / "run")
                if label not in e2e or r["loop_s"] < e2e[label]["loop_s"]:
                    e2e[label] = r
        res["e2e"] = e2e
        res["stages"] = _default_stages(seq, Path(tmp) / "stages")
    res["load_average_end"] = os.getloadavg()
    return res


def _default_stages(seq: list[str], out: Path) -> dict:
    """Where the default run's loop goes, ms per frame by stage (``stage_times``: one more run
    of vo-run's defaults in this process, timers around each stage's functions)."""
    from bench.stage_times import stage_times

    stages, manifest = stage_times([*seq, "--no-eval", "--out", str(out), "--overwrite"])
    return {k: 1e3 * v / manifest["frame_count"] for k, v in stages.items()}


def speed(args) -> list[dict]:
    out = []
    for isa in args.isa.split(","):
        env = {k: v for k, v in os.environ.items() if k != "ONEDNN_MAX_CPU_ISA"}
        if isa != "native":
            env["ONEDNN_MAX_CPU_ISA"] = isa
        cmd = [sys.executable, "-m", "bench.bench_lite", "--child", "--student", args.student, "--teacher",
               args.teacher, "--rounds", str(args.rounds), "--e2e-rounds", str(args.e2e_rounds),
               "--sequence", args.sequence, "--data-root", args.data_root]
        if args.speed_threads:
            cmd += ["--speed-threads", str(args.speed_threads)]
        p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False,
                           env=env)
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("CHILD ")]
        if p.returncode != 0 or not lines:
            raise RuntimeError(f"speed child ({isa}) failed:\n{p.stderr[-3000:]}")
        out.append(json.loads(lines[-1][len("CHILD "):]))
    _print_speed(out)
    return out


def _print_speed(results: list[dict]) -> None:
    heads = [f"{r['isa']} ({'native bf16' if r['cpu_bf16'] else 'no native bf16'})"
             for r in results]
    print(f"\n### Speed per frame at 416x128, {results[0]['threads']} threads (ms/frame, "
          "frames/s; networks: depth + one ego-motion, min of interleaved rounds)\n")
    print("| | " + " | ".join(heads) + " |")
    print("|---|" + "---|" * len(results))
    names = list(dict.fromkeys(k.split("|")[0] for k in results[0]["networks_ms"]))
    md2 = []
    for r in results:
        n = r["networks_ms"]
        md2.append(n["monodepth2|depth"] + n["monodepth2|ego"])
    for name in names:
        cells = []
        for r, m in zip(results, md2, strict=True):
            n = r["networks_ms"]
            d, e = n[f"{name}|depth"], n[f"{name}|ego"]
            cells.append(f"{d + e:.1f} ms ({d:.1f} + {e:.1f}), {1e3 / (d + e):.1f}/s, "
                         f"{m / (d + e):.2f}x md2")
        print(f"| {name} networks | " + " | ".join(cells) + " |")
    for label in results[0]["e2e"]:
        cells = []
        for r, m in zip(results, md2, strict=True):
            e = r["e2e"][label]
            ms = 1e3 * e["loop_s"] / e["frames"]
            cells.append(f"{ms:.1f} ms, {1e3 / ms:.1f}/s, {m / ms:.2f}x md2 "
                         f"[{e['checkpoint']}, {e['backend']} {e['precision']}]")
        print(f"| {label} (end to end) | " + " | ".join(cells) + " |")
    print("| load average (start, end) | " + " | ".join(
        f"{r['load_average_start'][0]:.1f}, {r['load_average_end'][0]:.1f}" for r in results)
        + " |")
    _print_stages(results, heads)
    for r in results:
        e = r["e2e"]["vo-run default"]
        print(f"\n{r['isa']}: vo-run default chose {e['checkpoint']}: model: {e['model']}; "
              f"inference: {e['chosen']}")
        ms = 1e3 * e["loop_s"] / e["frames"]
        m = r["networks_ms"]["monodepth2|depth"] + r["networks_ms"]["monodepth2|ego"]
        print(f"  targets: {m / ms:.2f}x monodepth2 (>= 2: {'met' if m / ms >= 2 else 'short'}),"
              f" {1e3 / ms:.1f} frames/s (>= 15: {'met' if 1e3 / ms >= 15 else 'short'})")


def _print_stages(results: list[dict], heads: list[str]) -> None:
    """The default run's loop by stage, one column per ISA (stages on the pipeline's reader or
    writer thread overlap the loop and are not in its sum)."""
    print("\n### Where the default run's frame goes (ms/frame; one more run, timers around each "
          "stage: bench/stage_times.py)\n")
    print("| stage | " + " | ".join(heads) + " |")
    print("|---|" + "---|" * len(results))
    names = sorted({k for r in results for k in r["stages"]},
                   key=lambda k: -max(r["stages"].get(k, 0.0) for r in results))
    for k in names:
        print(f"| {k} | " + " | ".join(f"{r['stages'].get(k, 0.0):.1f}" for r in results) + " |")
    print("| **loop** | " + " | ".join(
        f"**{sum(v for k, v in r['stages'].items() if 'thread)' not in k):.1f}**"
        for r in results) + " |")


def accuracy(args) -> dict:
    import torch

    from eval.summary import evaluate_run
    from vo.data import open_sequence
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions
    from vo.method.checkpoint import load_model

    if args.threads:
        torch.set_num_threads(args.threads)
    shared = Path(args.shared)
    models = {"teacher": load_model(args.teacher)[0], "student": load_model(args.student)[0]}
    rows: dict = {k: {} for k in models}
    size = (416, 128)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name in ("test1", "test2"):
            seq = open_sequence(name, args.synth)
            for label, model in models.items():
                rows[label][f"synth {name} abs_rel"] = depth_abs_rel(model, seq, size,
                                                                     every=3)["abs_rel"]
        clips = [("04", 51)] + ([("07", None)] if args.held_out else [])
        for clip, n in clips:
            seq = open_sequence(clip, shared / "kitti-odometry-mini")
            for label, model in models.items():
                run = run_sequence(seq, model, work / f"{clip}-{label}", RunOptions(
                    inference=InferenceOptions(mode="baseline", size=size,
                                               frames=(0, n or len(seq))),
                    output=OutputOptions(progress=False)))
                rows[label][f"kitti {clip} ate5"] = evaluate_run(run)["ate5_mean"]
        drives = [("0005", "kitti-raw-train", "2011_09_26_drive_0005_sync", range(5))]
        if args.held_out:
            drives.append(("0009", "kitti-raw-mini", "2011_09_26_drive_0009_sync",
                           range(0, 51, 5)))
        for label_d, folder, drive, frames in drives:
            got = drive_depth(models, shared / folder, drive, list(frames), [size],
                              work / drive, label_d)
            for r in got:
                for label in models:
                    if r["what"].startswith(label + " "):
                        rows[label][f"raw {label_d} abs_rel"] = r["abs_rel"]
    return student_gate(rows)


def student_gate(rows: dict) -> dict:
    """The gate's table and verdict of ``rows`` (``{"teacher": {row: value}, "student": ...}``)
    against :data:`vo.inference.lite.LITE_GATE`'s thresholds; its figures in the record's
    names, to be recorded there."""
    from vo.inference.gates import Gate
    from vo.inference.lite import LITE_GATE

    figures = {GATE_NAMES[k]: round(rows["student"][k] / t - 1, 4)
               for k, t in rows["teacher"].items() if k in GATE_NAMES}
    gate = Gate(figures=figures, thresholds=LITE_GATE.thresholds)
    print(f"\n### Accuracy, torch fp32 at 416x128 (student gate: {gate.thresholds_text()} of "
          "the teacher's; held-out rows are not gated)\n")
    print("| | teacher | student | student / teacher | gate |")
    print("|---|---|---|---|---|")
    for key, t in rows["teacher"].items():
        s = rows["student"][key]
        name = GATE_NAMES.get(key)
        verdict = "held out" if name is None else (
            "FAIL" if any(f.startswith(name + " ") for f in gate.failing()) else "pass")
        print(f"| {key} | {t:.4f} | {s:.4f} | {s / t - 1:+.1%} | {verdict} |")
    print(f"\nstudent gate: {'PASS' if gate.passed else 'FAIL: ' + ', '.join(gate.failing())}"
          f"\nLITE_GATE figures: {figures}")
    return {"rows": rows, "figures": figures, "passed": gate.passed}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--student", default=str(CKPTS / "struct2depth_synth_lite.safetensors"))
    p.add_argument("--teacher", default=str(CKPTS / "struct2depth_synth.safetensors"))
    p.add_argument("--shared", default=str(SHARED_DATA))
    p.add_argument("--data-root", default=None, help="KITTI root of --sequence (default: "
                   "SHARED/kitti-odometry-mini)")
    p.add_argument("--synth", default=None,
                   help="root of the synthetic test1 / test2 the accuracy part scores (vo-synth "
                        "test1 --data-root ROOT ...)")
    p.add_argument("--sequence", default="04", help="clip of the end-to-end runs (never 07)")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--e2e-rounds", type=int, default=2)
    p.add_argument("--isa", default="AVX2,native")
    p.add_argument("--threads", type=int, help="accuracy part only")
    p.add_argument("--speed-threads", type=int, help="speed part (default: torch's, 2 on 2 "
                   "cores; 1 is steadier on a loaded machine)")
    p.add_argument("--skip", default="", help="speed and/or accuracy")
    p.add_argument("--held-out", action="store_true", help="also score 07 and drive 0009")
    p.add_argument("--json")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.data_root is None:
        args.data_root = str(Path(args.shared) / "kitti-odometry-mini")
    if args.child:
        print("CHILD " + json.dumps(child(args)), flush=True)
        return 0
    check_results_path(args.json)
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    skip = set(args.skip.split(",")) - {""}
    if "accuracy" not in skip and args.synth is None:
        raise SystemExit("bench_lite: the accuracy part scores synthetic test1 / test2: give "
                         "--synth ROOT, or --skip accuracy")
    out = {}
    print(f"load average {' '.join(f'{v:.1f}' for v in os.getloadavg())} on "
          f"{os.cpu_count()} cores", flush=True)
    if "speed" not in skip:
        out["speed"] = speed(args)
    if "accuracy" not in skip:
        out["accuracy"] = accuracy(args)
    write_results(args.json, out)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

