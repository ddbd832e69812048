"""vo-run speed (issue 12): the real vo-run end to end, the networks alone, monodepth2 beside them.

    python3 -m bench.bench_run [--data-root ROOT] [--sequence 06] [--size 416x128] [--threads 1]
                              [--rounds 5] [--configs torch/fp32,torch/bf16,onnx/fp32,onnx/int8]
                              [--no-monodepth2] [--memory] [--refine] [--quick]

Prints (asserts nothing; the machine may be shared, so every figure is the minimum over
``--rounds`` interleaved rounds and the load average is printed with it):

* the machine: CPU model, the flags that matter (avx2, fma, avx512*, bf16, amx, vnni), its own
  fp32 (and, where native, bf16) matmul GFLOP/s on ``--threads`` threads;
* the networks alone, per frame at ``--size``, batch 1: our depth net on one frame plus the
  3-frame ego-motion net once (what vo-run computes per frame), per backend/precision, and
  monodepth2's ResNet-18 depth net plus its pose net on one frame pair, same process,
  interleaved; each with its GFLOP per frame, achieved GFLOP/s and that rate as a fraction of
  the fp32 matmul rate;
* ``vo-run`` end to end on a real clip (a subprocess per run: decode, resize, networks, scale
  chain, writes): frames/s of the run's loop (run.json ``timings``, i.e. after imports and
  model load) and of the whole process (start-up included), per configuration, and for the
  best one without the reader/writer threads (``--no-pipeline``);
* the targets: end to end with ``--pose net`` (the default here, the paper's mode) >= 3x
  monodepth2's networks per frame and >= 30 frames/s; with ``--pose geometric`` (vo-run's
  default back-end) >= 2x and >= 20 frames/s;
* ``--memory``: peak RSS of vo-run over 100 and 1,000 frames (flat), ``--refine``: seconds per
  frame of refinement (see bench_refine.py for its accuracy).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import KITTI_MINI, REPO, SHIPPED_CHECKPOINT, interleaved, vo_run

FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8",
         "avx_vnni")


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def matmul_gflops(dtype, rounds: int, n: int = 1024) -> float:
    import torch

    a, b = torch.rand(n, n).to(dtype), torch.rand(n, n).to(dtype)
    best = 1e9
    for _ in range(2):
        a @ b
    for _ in range(max(3, rounds)):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e9


def count_gflop(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        fn()
    return fc.get_total_flops() / 1e9


def run_vo(seq_args: list[str], out: Path, extra: list[str], threads: int) -> tuple[float, float, int]:
    """One vo-run subprocess: (loop seconds from run.json, process wall seconds, frames)."""
    man, wall = vo_run([*seq_args, "--threads", str(threads), *extra], out)
    return man["timings"]["total_s"], wall, man["frame_count"]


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
        "from vo.cli.run import main; t=time.perf_counter();"
        f"rc=main([{name!r}, '--data-root', {str(root)!r}, '--checkpoint', {ckpt!r},"
        f" '--size', {size!r}, '--out', {str(root / ('run-' + name))!r}, '--no-eval',"
        " '--batch', '4']);"
        "print('RESULT', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,"
        " time.perf_counter()-t)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                         check=False)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT")]
    if not line:
        raise RuntimeError(out.stderr[-2000:])
    _, rss, secs = line[0].split()
    return float(rss), float(secs)


def refine_cost(model, size, steps, continuous, triplets, **opts):
    import torch

    from vo.inference.frames import TripletPredictor
    from vo.inference.refine import RefineConfig, Refiner

    w, h = size
    refiner = Refiner(model, RefineConfig(steps=steps, continuous=continuous,
                                          continuous_steps=steps, **opts))
    pred = TripletPredictor(use_masks=False).slots((1,))  # an interior triplet of vo-run
    K = torch.tensor([[0.58 * w, 0, w / 2], [0, 1.92 * h, h / 2], [0, 0, 1.0]])[None]
    best = float("inf")
    for _ in range(triplets):
        batch = {"images": torch.rand(1, 3, 3, h, w), "K": K,
                 "masks": torch.zeros(1, 3, h, w, dtype=torch.int64),
                 "instance_classes": torch.full((1, 8), -1, dtype=torch.int64)}
        t = time.perf_counter()
        refiner.refine_and_predict(batch, pred)
        best = min(best, time.perf_counter() - t)
    return best


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--data-root", default=str(KITTI_MINI))
    p.add_argument("--sequence", default="06", help="real clip for the end-to-end runs (not 07)")
    p.add_argument("--size", default="416x128")
    p.add_argument("--threads", type=int, default=None, help="default: torch's")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--e2e-rounds", type=int, default=3)
    p.add_argument("--configs", default="torch/fp32,torch/bf16,onnx/fp32,onnx/int8")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-monodepth2", action="store_true")
    p.add_argument("--memory", action="store_true", help="peak RSS over 100 / 1,000 frames")
    p.add_argument("--refine", action="store_true", help="seconds per frame of refinement")
    p.add_argument("--quick", action="store_true", help="fewer rounds")
    p.add_argument("--pose", default="net", choices=("net", "geometric"),
                   help="the end-to-end runs' pose back-end (default net, as the speed tables "
                        "quote; geometric is vo-run's default)")
    return p.parse_args()


def _machine(args, threads: int, W: int, H: int) -> tuple[dict, float]:
    """Print and return the machine's record (CPU, flags, load, matmul GFLOP/s) and the fp32
    matmul rate (GFLOP/s)."""
    import torch

    from vo.inference.backends import cpu_flags, cpu_supports_bf16

    flags = cpu_flags()
    res: dict = {"cpu": cpu_model(), "flags": sorted(f for f in FLAGS if f in flags),
                 "threads": threads, "size": [W, H], "load_average": os.getloadavg(),
                 "torch": torch.__version__}
    print(f"CPU {res['cpu']}; flags {' '.join(res['flags'])}; {os.cpu_count()} cores; "
          f"torch {torch.__version__} on {threads} threads; load average "
          f"{' '.join(f'{v:.1f}' for v in res['load_average'])}", flush=True)
    peak = matmul_gflops(torch.float32, args.rounds)
    res["matmul_fp32_gflops"] = peak
    line = f"fp32 matmul (1024^3): {peak:.0f} GFLOP/s"
    if cpu_supports_bf16():
        res["matmul_bf16_gflops"] = matmul_gflops(torch.bfloat16, args.rounds)
        line += f"; bf16 matmul: {res['matmul_bf16_gflops']:.0f} GFLOP/s (native bf16)"
    print(line, flush=True)
    return res, peak


def _our_candidates(args, model, frame, trip, W: int, H: int, g_depth: float,
                    g_ego: float) -> tuple[dict, dict]:
    """Our depth net (one frame) and ego net (one triplet) per backend/precision and
    unwrapped: callables by name, and their GFLOP."""
    from vo.inference.backends import BackendError, InferenceModel

    cands, gflop = {}, {}
    for c in args.configs.split(","):
        backend, precision = c.split("/")
        try:
            m = InferenceModel(model, backend, precision, device=args.device, size=(W, H))
        except BackendError as exc:
            print(f"{c}: skipped ({exc})")
            continue
        cands[f"ours {c}: depth"] = lambda m=m: m.predict_depth(frame)
        cands[f"ours {c}: ego"] = lambda m=m: m.predict_ego_motion(trip)
        gflop[f"ours {c}: depth"], gflop[f"ours {c}: ego"] = g_depth, g_ego
    cands["ours unwrapped fp32: depth"] = lambda: model.predict_depth(frame)
    cands["ours unwrapped fp32: ego"] = lambda: model.predict_ego_motion(trip)
    gflop["ours unwrapped fp32: depth"], gflop["ours unwrapped fp32: ego"] = g_depth, g_ego
    return cands, gflop


def _add_monodepth2(args, frame, W: int, H: int, cands: dict, gflop: dict) -> str | None:
    """monodepth2's depth net (one frame) and pose net (one pair) into ``cands``/``gflop``;
    return which monodepth2 was used (None: not installed)."""
    import torch

    try:
        from bench.monodepth2_standin import monodepth2_nets

        nets, standin = monodepth2_nets()
        nets = tuple(n.to(args.device) for n in nets)
        pair = torch.rand(1, 6, H, W, device=args.device)
        enc, dec, penc, pdec = nets
        cands["monodepth2: depth"] = lambda: dec(enc(frame))
        cands["monodepth2: pose pair"] = lambda: pdec([penc(pair)])
        with torch.no_grad():
            gflop["monodepth2: depth"] = count_gflop(lambda: dec(enc(frame)))
            gflop["monodepth2: pose pair"] = count_gflop(lambda: pdec([penc(pair)]))
        return "torchvision stand-in" if standin else "torchvision"
    except ImportError as exc:
        print(f"monodepth2 not installed ({exc}): pip install --no-deps monodepth2")
    return None


def _print_networks(best: dict, gflop: dict, peak: float, args, W: int, H: int,
                    threads: int) -> dict:
    """Print each network's ms, GFLOP and rate; return ms per frame (depth + one motion) by
    network family (``ours torch/fp32``, ``monodepth2``, ...)."""
    print(f"\nnetworks alone, {W}x{H}, batch 1, min of {args.rounds} interleaved rounds, "
          f"{threads} threads (GFLOP/s as a fraction of the fp32 matmul rate):")
    nets_ms = {}
    for k, s in best.items():
        print(f"  {k:36s} {1e3 * s:7.1f} ms  {gflop[k]:6.2f} GFLOP  {gflop[k] / s:6.0f} GFLOP/s "
              f"({gflop[k] / s / peak:.2f} of fp32 matmul)")
    for k, s in best.items():
        name = k.split(":")[0]
        nets_ms[name] = nets_ms.get(name, 0.0) + 1e3 * s
    print("  per frame (depth + one motion):")
    for name, ms in nets_ms.items():
        g = sum(v for kk, v in gflop.items() if kk.startswith(name + ":"))
        print(f"    {name:32s} {ms:7.1f} ms = {1e3 / ms:5.1f} frames/s "
              f"({g * 1e3 / ms / peak:.2f} of fp32 matmul)")
    return nets_ms


def _end_to_end(args, cands: dict, W: int, H: int, threads: int) -> tuple[dict, str]:
    """vo-run subprocesses per configuration, then the best one with other batch/pipeline
    flags: (loop s, process s, frames) by name (min over rounds), and the best configuration."""
    seq_args = [args.sequence, "--data-root", args.data_root, "--size", f"{W}x{H}",
                "--checkpoint", args.checkpoint, "--device", args.device, "--pose", args.pose]
    e2e = {}
    runs = [(c, ["--backend", c.split("/")[0], "--precision", c.split("/")[1]])
            for c in args.configs.split(",") if f"ours {c}: depth" in cands]
    with tempfile.TemporaryDirectory() as tmp:
        for _r in range(args.e2e_rounds):
            for c, extra in runs:
                loop, wall, n = run_vo(seq_args, Path(tmp) / "run", extra, threads)
                old = e2e.get(c, (float("inf"), float("inf"), n))
                e2e[c] = (min(old[0], loop), min(old[1], wall), n)
        best_c = min(e2e, key=lambda c: e2e[c][0])
        # vo-run's defaults (batch 4, pipeline only with a free core) against the other choices
        for flags in (["--batch", "1"], ["--pipeline"], ["--no-pipeline"]):
            extra = dict(runs)[best_c] + flags
            name = f"{best_c} {' '.join(flags)}"
            for _r in range(args.e2e_rounds):
                loop, wall, n = run_vo(seq_args, Path(tmp) / "run", extra, threads)
                old = e2e.get(name, (float("inf"), float("inf"), n))
                e2e[name] = (min(old[0], loop), min(old[1], wall), n)
    return e2e, best_c


def _print_end_to_end(args, e2e: dict, best_c: str, W: int, H: int, threads: int,
                      g_ours: float, peak: float) -> None:
    print(f"\nvo-run end to end on {args.sequence} ({e2e[best_c][2]} frames, {W}x{H}, "
          f"{threads} threads, min of {args.e2e_rounds}; vo-run's defaults: --batch 4, reader/"
          "writer threads only with a free core): loop = decode + resize + networks + "
          "scale chain + writes; process = with imports, model load, export/calibration")
    for c, (loop, wall, n) in e2e.items():
        ms = 1e3 * loop / n
        print(f"  {c:28s} loop {n / loop:5.1f} frames/s ({ms:6.1f} ms/frame, "
              f"{g_ours / ms * 1e3 / peak:.2f} of fp32 matmul); process {n / wall:5.1f} frames/s "
              f"({wall:.1f} s)")


#: end-to-end targets by pose back-end: (x monodepth2's networks, frames/s)
TARGETS = {"net": (3.0, 30.0), "geometric": (2.0, 20.0)}


def _print_targets(res: dict, e2e: dict, best_c: str, nets_ms: dict, md2: str | None,
                   pose: str = "net") -> None:
    """Into ``res`` and printed: end to end against :data:`TARGETS` for ``pose``."""
    x_md2, min_fps = TARGETS[pose]
    ms_best = 1e3 * e2e[best_c][0] / e2e[best_c][2]
    print("\ntargets:")
    if "monodepth2" in nets_ms:
        ratio = nets_ms["monodepth2"] / ms_best
        res["target_vs_monodepth2"] = ratio
        print(f"  end to end ({best_c}) {ms_best:.1f} ms/frame vs monodepth2's networks "
              f"{nets_ms['monodepth2']:.1f} ms/frame ({md2}): {ratio:.2f}x (target >= {x_md2:g}x: "
              f"{'met' if ratio >= x_md2 else 'SHORT by ' + format(x_md2 / ratio, '.2f') + 'x'})")
    fps = 1e3 / ms_best
    res["target_fps"] = fps
    print(f"  end to end {fps:.1f} frames/s, --pose {pose} (target >= {min_fps:g}: "
          f"{'met' if fps >= min_fps else 'SHORT by ' + format(min_fps / fps, '.2f') + 'x'})")


def _memory(args, res: dict) -> None:
    """Peak RSS of vo-run over 100 (and 1,000) frames of a noise sequence, into ``res``."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for n in ((100,) if args.quick else (100, 1000)):
            write_noise_sequence(root, f"len{n}", n)
            rss, secs = peak_rss_of_run(root, f"len{n}", args.checkpoint, "208x64")
            res[f"peak_rss_mb_{n}"] = rss
            print(f"vo-run over {n} frames (208x64): peak RSS {rss:.0f} MB, "
                  f"{n / secs:.1f} frames/s", flush=True)


def _refine_costs(args, model, cfg: dict, res: dict) -> None:
    """Seconds per frame of per-triplet and continuous refinement, into ``res``."""
    from vo.inference.backends import cpu_supports_bf16

    size = tuple(cfg["data"]["size"])
    for name, steps, cont, opts in (
            ("per-triplet 20 steps", 20, False, {}),
            ("continuous 5 steps", 5, True, {}),
            ("continuous 5 steps, adapt_scale=0.5 + bf16", 5, True,
             {"adapt_scale": 0.5, "adapt_precision": "bf16"} if cpu_supports_bf16()
             else {"adapt_scale": 0.5})):
        s = refine_cost(model, size, steps, cont, 2 if args.quick else 3, **opts)
        res[f"refine_s_per_frame {name}"] = s
        print(f"refinement {name} at {size[0]}x{size[1]}: {s:.2f} s/frame", flush=True)


def main() -> None:
    args = _parse_args()
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    if args.quick:
        args.rounds, args.e2e_rounds = 2, 1
    from vo.data.preprocess import parse_size
    from vo.method.checkpoint import load_model

    W, H = parse_size(args.size)
    res, peak = _machine(args, threads, W, H)

    model, cfg, _ = load_model(args.checkpoint, device=args.device)
    model.eval()
    frame = torch.rand(1, 3, H, W, device=args.device)
    trip = torch.rand(1, 3, 3, H, W, device=args.device)
    with torch.no_grad():
        g_depth = count_gflop(lambda: model.predict_depth(frame))
        g_ego = count_gflop(lambda: model.predict_ego_motion(trip))
    g_ours = g_depth + g_ego
    res["gflop_per_frame"] = {"depth": g_depth, "ego": g_ego}

    cands, gflop = _our_candidates(args, model, frame, trip, W, H, g_depth, g_ego)
    md2 = None if args.no_monodepth2 else _add_monodepth2(args, frame, W, H, cands, gflop)
    best = interleaved(cands, args.rounds)
    nets_ms = _print_networks(best, gflop, peak, args, W, H, threads)
    res["networks_ms"] = {k: 1e3 * v for k, v in best.items()}
    res["networks_per_frame_ms"] = nets_ms

    e2e, best_c = _end_to_end(args, cands, W, H, threads)
    _print_end_to_end(args, e2e, best_c, W, H, threads, g_ours, peak)
    res["e2e"] = {c: {"loop_fps": v[2] / v[0], "process_fps": v[2] / v[1], "frames": v[2]}
                  for c, v in e2e.items()}
    _print_targets(res, e2e, best_c, nets_ms, md2, args.pose)
    if args.memory and args.device == "cpu":
        _memory(args, res)
    if args.refine and args.device == "cpu":
        _refine_costs(args, model, cfg, res)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
