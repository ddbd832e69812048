"""Rendering speed of the synthetic street world: prints frames/s.

Usage: python3 -m bench.bench_synth [--size 416x128] [--frames 40] [--scenario mixed]
Measures planning, rendering and writing all files of a sequence (generate()),
and rendering alone, in a temporary data root. Prints wall-clock and CPU-time
rates: on a shared machine the CPU-time rate is what one free core achieves.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from vo.synth.render import Renderer
from vo.synth.writer import generate, parse_size, plan_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="416x128")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--scenario", default="mixed")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    size = parse_size(args.size)
    t0 = time.perf_counter()
    scene = plan_scene(args.frames, args.seed, size, args.scenario)
    t_plan = time.perf_counter() - t0
    renderer = Renderer(scene.world, scene.K, *size)
    t0, c0 = time.perf_counter(), time.process_time()
    for f in range(args.frames):
        renderer.render(f)
    t_render, c_render = time.perf_counter() - t0, time.process_time() - c0
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        generate("bench", tmp, frames=args.frames, seed=args.seed, size=size, scenario=args.scenario)
        t_all, c_all = time.perf_counter() - t0, time.process_time() - c0
    print(f"size {size[0]}x{size[1]}, {args.frames} frames, scenario {args.scenario}, "
          f"{len(scene.world.static)} static primitives, {len(scene.world.objects)} objects")
    print(f"plan: {t_plan:.2f} s")
    print(f"render only: {args.frames / t_render:.2f} frames/s wall ({1000 * t_render / args.frames:.0f} ms/frame), "
          f"{args.frames / c_render:.2f} frames/s of CPU time")
    print(f"generate (plan + render + write): {args.frames / t_all:.2f} frames/s wall, "
          f"{args.frames / c_all:.2f} frames/s of CPU time")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average (1 min) {load:.1f} on {os.cpu_count()} CPUs: wall-clock figures drop when the machine is shared")


if __name__ == "__main__":
    main()
