"""vo-run benchmarks: inference frames/s, refinement cost, memory vs sequence length.

    python bench/bench_run.py [--checkpoint CKPT] [--device cpu|cuda] [--quick]

Prints (does not assert):
  * frames/s of depth + ego-motion inference at 416x128, batch 1 and batch 4 (the depth net
    once per frame, the 3-frame motion net once per triplet: what vo-run does per frame);
  * seconds per frame of per-triplet refinement (20 steps) and of the continuous variant;
  * peak resident memory of vo-run over a 100-frame and a 1,000-frame sequence (separate
    processes), which must stay flat.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def inference_fps(model, size, batch, device, iters):
    import torch

    w, h = size
    images = torch.rand(batch, 3, 3, h, w, device=device)
    with torch.no_grad():
        for _ in range(2):
            model.predict_depth(images[:, 1])
            model.predict_ego_motion(images)
        if device == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        for _ in range(iters):
            model.predict_depth(images[:, 1])
            model.predict_ego_motion(images)
        if device == "cuda":
            torch.cuda.synchronize()
    return batch * iters / (time.perf_counter() - t)


def refine_cost(model, size, steps, continuous, triplets):
    import torch

    from vo.refine import RefineConfig, Refiner
    from vo.run import TripletPredictor

    w, h = size
    refiner = Refiner(model, RefineConfig(steps=steps, continuous=continuous,
                                          continuous_steps=steps))
    pred = TripletPredictor(model, use_masks=False)
    K = torch.tensor([[0.58 * w, 0, w / 2], [0, 1.92 * h, h / 2], [0, 0, 1.0]])[None]
    t = time.perf_counter()
    for _ in range(triplets):
        batch = {"images": torch.rand(1, 3, 3, h, w), "K": K,
                 "masks": torch.zeros(1, 3, h, w, dtype=torch.int64),
                 "instance_classes": torch.full((1, 8), -1, dtype=torch.int64)}
        refiner.refine_and_predict(batch, pred)
    return (time.perf_counter() - t) / triplets


def write_noise_sequence(root: Path, name: str, n: int, size=(416, 128)):
    import cv2

    seq = root / "sequences" / name
    (seq / "image_2").mkdir(parents=True)
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (size[1], size[0] * 2, 3), dtype=np.uint8)
    for i in range(n):
        x = i % size[0]
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), base[:, x:x + size[0]])
    P = f"{0.58 * size[0]} 0 {size[0] / 2} 0 0 {1.92 * size[1]} {size[1] / 2} 0 0 0 1 0"
    (seq / "calib.txt").write_text(f"P2: {P}\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(n)))


def peak_rss_of_run(root: Path, name: str, ckpt: str, size: str) -> tuple[float, float]:
    code = (
        "import resource, sys, time; sys.argv=['vo-run'];"
        "from vo.run import main; t=time.perf_counter();"
        f"rc=main([{name!r}, '--data-root', {str(root)!r}, '--checkpoint', {ckpt!r},"
        f" '--size', {size!r}, '--out', {str(root / ('run-' + name))!r}, '--no-eval',"
        " '--batch', '4']);"
        "print('RESULT', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,"
        " time.perf_counter()-t)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                         env={**__import__("os").environ, "PYTHONPATH": str(REPO)})
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT")]
    if not line:
        raise RuntimeError(out.stderr[-2000:])
    _, rss, secs = line[0].split()
    return float(rss), float(secs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(REPO / "vo/checkpoints/struct2depth_synth.safetensors"))
    p.add_argument("--device", default="cpu")
    p.add_argument("--quick", action="store_true", help="fewer iterations, skip the 1,000 frames")
    p.add_argument("--memory-size", default="208x64",
                   help="network size of the memory runs (memory flatness does not depend on it)")
    args = p.parse_args()
    import torch

    from vo.checkpoint import load_model

    model, cfg, _ = load_model(args.checkpoint, device=args.device)
    size = (416, 128)
    res = {"device": args.device, "threads": torch.get_num_threads()}
    for b in (1, 4):
        res[f"fps_batch{b}"] = inference_fps(model, size, b, args.device, 3 if args.quick else 10)
        print(f"depth + ego-motion inference, 416x128, batch {b}: {res[f'fps_batch{b}']:.1f} frames/s",
              flush=True)
    if args.device == "cpu":
        n = 2 if args.quick else 3
        res["refine_s_per_frame"] = refine_cost(model, size, 20, False, n)
        print(f"per-triplet refinement (20 steps): {res['refine_s_per_frame']:.2f} s/frame", flush=True)
        res["refine_continuous_s_per_frame"] = refine_cost(model, size, 5, True, n)
        print(f"continuous refinement (5 steps): {res['refine_continuous_s_per_frame']:.2f} s/frame",
              flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            lengths = (100,) if args.quick else (100, 1000)
            for n in lengths:
                write_noise_sequence(root, f"len{n}", n)
                rss, secs = peak_rss_of_run(root, f"len{n}", args.checkpoint, args.memory_size)
                res[f"peak_rss_mb_{n}"] = rss
                print(f"vo-run over {n} frames ({args.memory_size}): peak RSS {rss:.0f} MB, "
                      f"{n / secs:.1f} frames/s", flush=True)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
