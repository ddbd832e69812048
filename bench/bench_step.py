"""Seconds per training step (forward, backward, Adam) of Struct2Depth, baseline vs motion mode.

    python3 -m bench.bench_step [--size 416x128] [--batch 4] [--instances 2]
        [--steps 5] [--warmup 1] [--device cpu|cuda] [--modes baseline,motion]

Inputs are synthetic (random frames, rectangular instances moving a few pixels per frame), which
is all a timing needs. Steps of the modes alternate; the minimum (least disturbed) and median are reported. Prints one line per mode and the motion/baseline ratio (target <= 1.5).
Timings, not assertions: the machine may be shared, so read them as indicative.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch


def make_batch(batch: int, width: int, height: int, instances: int, device: str,
               seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, 3, 3, height, width, generator=gen)
    masks = torch.zeros(batch, 3, height, width, dtype=torch.long)
    classes = torch.full((batch, 8), -1, dtype=torch.long)
    for b in range(batch):
        for j in range(instances):
            h = height // 4
            w = width // 8
            y0 = height // 2 - h // 2 + (j % 2) * (height // 8)
            x0 = (j + 1) * width // (instances + 1) - w // 2
            for f in range(3):
                dx = (f - 1) * 3 * (1 if j % 2 == 0 else -1)
                masks[b, f, y0:y0 + h, max(0, x0 + dx):x0 + dx + w] = j + 1
            classes[b, j] = j % 4
    K = torch.tensor([[0.58 * width, 0.0, width / 2 - 0.5], [0.0, 1.92 * height, height / 2 - 0.5],
                      [0.0, 0.0, 1.0]]).expand(batch, 3, 3).clone()
    out = {"images": images, "K": K, "masks": masks, "instance_classes": classes}
    return {k: v.to(device) for k, v in out.items()}


def make_stepper(mode: str, batch: dict, device: str):
    """A closure taking one full training step of a fresh model in ``mode``."""
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    torch.manual_seed(8964)
    model = Struct2Depth(ModelConfig(mode=mode)).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=2e-4, betas=(0.9, 0.999))

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        loss, _ = model(batch)
        loss.backward()
        opt.step()

    return step


def time_modes(modes: list[str], batch: dict, steps: int, warmup: int,
               device: str) -> dict[str, list[float]]:
    """Seconds of each timed step of each mode. Steps of the modes alternate, so that load from
    other processes on a shared machine hits all modes alike."""
    steppers = {m: make_stepper(m, batch, device) for m in modes}
    times: dict[str, list[float]] = {m: [] for m in modes}
    for i in range(warmup + steps):
        for m in modes:
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            steppers[m]()
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            if i >= warmup:
                times[m].append(time.perf_counter() - t0)
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", default="416x128", help="WxH (default 416x128)")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--instances", type=int, default=2, help="instances per sample (motion mode)")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--modes", default="baseline,motion")
    p.add_argument("--json", action="store_true", help="also print one JSON line of results")
    args = p.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        p.error(f"--size must be WxH, e.g. 416x128, got {args.size!r}")
    batch = make_batch(args.batch, width, height, args.instances, args.device)
    device_name = (torch.cuda.get_device_name() if args.device.startswith("cuda")
                   else f"{platform.processor() or platform.machine()}, "
                        f"{torch.get_num_threads()} threads")
    print(f"device: {args.device} ({device_name}); size {width}x{height}, batch {args.batch}, "
          f"{args.instances} instances/sample, {args.steps} timed steps after {args.warmup} "
          f"warm-up")
    times = time_modes(args.modes.split(","), batch, args.steps, args.warmup, args.device)
    # On a shared machine the fastest step is the least disturbed one (as timeit reports).
    best = {m: min(t) for m, t in times.items()}
    median = {m: statistics.median(t) for m, t in times.items()}
    for mode in times:
        print(f"{mode:9s} {best[mode]:.3f} s/step (min), {median[mode]:.3f} (median)")
    if "baseline" in times and "motion" in times:
        print(f"motion / baseline = {best['motion'] / best['baseline']:.2f} (min), "
              f"{median['motion'] / median['baseline']:.2f} (median); target <= 1.5")
    if args.json:
        print(json.dumps({"device": args.device, "size": [width, height], "batch": args.batch,
                          "instances": args.instances, "s_per_step_min": best,
                          "s_per_step_median": median, "steps": times}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
