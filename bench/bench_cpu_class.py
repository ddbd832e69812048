"""The inference paths vo-run can take on this CPU, end to end, and what its default picks here:
the figures behind :func:`vo.inference.backends.cpu_class`'s table.

    python3 -m bench.bench_cpu_class [--sequence 04] [--frames 51] [--rounds 2]
        [--configs torch/fp32,torch/bf16,onnx/fp32,onnx/int8] [--pose geometric,net]
        [--checkpoint CKPT] [--height 1.65|none] [--json OUT]

Prints the CPU's class (its flags: AMX, AVX-512 bf16 without AMX, VNNI, AVX2) and, for each
``--pose`` and each ``--configs`` path the CPU can run (bf16 only with native bf16, int8 with
ONNX Runtime), ``vo-run`` on the first ``--frames`` frames of ``--sequence`` with
``--checkpoint`` (default: the shipped model) and ``--camera-height`` ``--height``: the loop's
milliseconds a frame (run.json's ``timings``: decode, networks, geometry, writes), the minimum
over ``--rounds`` interleaved rounds; then a ``vo-run`` with no inference flags and what its
run.json says it chose (model, backend, precision, why). The machine may be shared: the load
average is printed with the figures. Asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from bench.common import (
    KITTI_MINI,
    SHIPPED_CHECKPOINT,
    check_results_path,
    markdown_table,
    vo_run,
    write_results,
)


def _argv(args, pose: str, extra: list[str]) -> list[str]:
    height = [] if args.height == "none" else ["--camera-height", args.height]
    return [args.sequence, "--data-root", args.data_root, "--frames", f"0:{args.frames}",
            "--pose", pose, *height, *extra]


def _runnable(configs: list[str]) -> list[str]:
    """The configs this CPU and install can run (no emulated bf16)."""
    from importlib.util import find_spec

    from vo.inference.backends import cpu_supports_bf16

    out = []
    for c in configs:
        backend, precision = c.split("/")
        if precision == "bf16" and not cpu_supports_bf16():
            continue
        if backend == "onnx" and find_spec("onnxruntime") is None:
            continue
        out.append(c)
    return out


def measure(args, work: Path) -> dict:
    configs = _runnable(args.configs.split(","))
    poses = args.pose.split(",")
    best: dict = {}
    for r in range(args.rounds):  # interleaved: each round runs every path once
        for pose in poses:
            for c in configs:
                backend, precision = c.split("/")
                man, _wall = vo_run(_argv(args, pose, ["--checkpoint", args.checkpoint,
                                                       "--backend", backend, "--precision",
                                                       precision]), work / "run")
                ms = 1e3 * man["timings"]["total_s"] / man["frame_count"]
                best[(pose, c)] = min(best.get((pose, c), ms), ms)
                print(f"round {r + 1} --pose {pose} {c}: {ms:.1f} ms a frame", flush=True)
    defaults = {}
    for pose in poses:
        man, _wall = vo_run(_argv(args, pose, []), work / "run")
        inf = man["config"]["inference"]
        defaults[pose] = {"checkpoint": Path(man["checkpoint"]["path"]).name,
                          "backend": inf["backend"], "precision": inf["precision"],
                          "cpu_class": inf.get("cpu_class"), "model": inf.get("model"),
                          "chosen": inf.get("chosen"),
                          "ms": 1e3 * man["timings"]["total_s"] / man["frame_count"]}
    return {"paths": {f"{p} {c}": v for (p, c), v in best.items()}, "defaults": defaults}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequence", default="04", help="never 07 (held out)")
    p.add_argument("--data-root", default=str(KITTI_MINI))
    p.add_argument("--frames", type=int, default=51)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--configs", default="torch/fp32,torch/bf16,onnx/fp32,onnx/int8")
    p.add_argument("--pose", default="geometric,net")
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--height", default="1.65", help="every run's --camera-height ('none': "
                   "runs without, not in metres)")
    p.add_argument("--json")
    args = p.parse_args()
    if args.sequence == "07":
        p.error("--sequence 07 is held out")
    check_results_path(args.json)
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    from vo.inference.backends import cpu_class

    cls = cpu_class()
    print(f"CPU class: {cls}; load average "
          f"{' '.join(f'{v:.1f}' for v in os.getloadavg())} on {os.cpu_count()} cores",
          flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        out = measure(args, Path(tmp))
    out["cpu_class"] = cls
    print(f"\n### vo-run on {args.sequence} (first {args.frames} frames), "
          f"{Path(args.checkpoint).name}, CPU class {cls}: ms a frame, min of {args.rounds}\n")
    markdown_table(["--pose / path", "ms a frame", "frames/s"],
                   [(k, f"{v:.1f}", f"{1e3 / v:.1f}") for k, v in out["paths"].items()])
    print("\n### the default (no inference flags)\n")
    markdown_table(["--pose", "checkpoint", "path", "ms a frame", "why"],
                   [(pose, d["checkpoint"], f"{d['backend']}/{d['precision']}",
                     f"{d['ms']:.1f}", f"{d['model']}; {d['chosen']}")
                    for pose, d in out["defaults"].items()])
    out["load_average_end"] = os.getloadavg()
    write_results(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
