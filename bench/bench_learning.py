"""Learning check of issue 4: does a bounded CPU budget of vo-train teach depth?

Renders synthetic street sequences with ``vo.synth.generate`` (training:
``mixed`` scenario; held out, other seeds: a ``mixed`` and a ``lead``
sequence, the latter with a car driving ahead at the camera's speed), trains
baseline and motion mode for the same wall-clock budget from the same
initial weights, and prints median-scaled depth Abs Rel (Eigen protocol of
``eval.depth``: per-image median scaling, clamp to [1e-3, cap], no crop) on the
held-out sequences, for the untrained and the trained networks:

* ``all``: every pixel with ground truth (< cap);
* ``moving``: pixels of objects whose world pose changes between frames
  (from ``objects.txt``), scaled with the whole image's median ratio;
* ``lead car``: the moving-object pixels of the ``lead`` sequence.

Printed, not asserted. Example (about 25 minutes on 2 cores)::

    python3 -m bench.bench_learning --minutes 10 --threads 2

A short smoke run: ``--minutes 0.5 --frames 24 --size 128x48``.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

from bench.common import REPO, check_results_path, depth_abs_rel, write_results


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(REPO / "configs" / "shipped.json"),
                   help="training recipe (its data size, mode and run sections are overridden; "
                        "default: the shipped checkpoint's from-scratch recipe)")
    p.add_argument("--minutes", type=float, default=10.0, help="training budget per mode")
    p.add_argument("--steps", type=int, default=None,
                   help="train this many steps per mode instead of a wall-clock budget")
    p.add_argument("--modes", default="baseline,motion")
    p.add_argument("--size", default="208x64", help="render and network size WxH")
    p.add_argument("--frames", type=int, default=120, help="frames per training sequence")
    p.add_argument("--train-seqs", type=int, default=2)
    p.add_argument("--test-frames", type=int, default=30)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--lr", type=float, default=None, help="default: the config's")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu", choices=("auto", "cpu", "cuda"))
    p.add_argument("--workdir", default=None, help="keep data and runs here (default: temp)")
    p.add_argument("--json", default=None, help="also write the results to this file")
    return p.parse_args(argv)


def _render_data(a: argparse.Namespace, root: Path, size: tuple[int, int], t0: float
                 ) -> tuple[list[str], dict]:
    """The training and held-out synthetic sequences under ``root`` (rendered once); return
    the training names and the held-out sequences by kind (``mixed``, ``lead``)."""
    from vo.data import open_sequence
    from vo.synth import generate

    train_names = [f"train{i}" for i in range(a.train_seqs)]
    specs = [(n, a.frames, 100 + i, "mixed") for i, n in enumerate(train_names)]
    specs += [("held_mixed", a.test_frames, 900, "mixed"), ("held_lead", a.test_frames, 901, "lead")]
    for name, frames, seed, scenario in specs:
        if not (root / "sequences" / name).is_dir():
            generate(name, root, frames=frames, seed=seed, size=size, scenario=scenario)
    print(f"data: {len(train_names)} x {a.frames} training frames, held out "
          f"{a.test_frames} + {a.test_frames}, {size[0]}x{size[1]} "
          f"({time.monotonic() - t0:.0f} s to render) in {root}", flush=True)
    held = {"mixed": open_sequence("held_mixed", root), "lead": open_sequence("held_lead", root)}
    return train_names, held


def _train_and_score(a: argparse.Namespace, mode: str, work: Path, root: Path,
                     train_names: list[str], held: dict, size: tuple[int, int]) -> dict:
    """Train ``mode`` for the budget; held-out Abs Rel before and after, steps, seconds and the
    first and last photometric loss."""
    from vo.cli.train import build_parser, config_from_flags
    from vo.method.checkpoint import load_model
    from vo.training import trainer as T

    out = work / f"run_{mode}"
    budget = (["--steps", str(a.steps)] if a.steps else
              ["--steps", "100000000", "--time-limit-s", str(a.minutes * 60)])
    argv_train = ["--config", a.config, "--data-root", str(root),
                  "--sequences", ",".join(train_names), "--mode", mode, "--size", a.size,
                  "--batch", str(a.batch), "--ckpt-every", "100000000", "--log-every", "10",
                  "--device", a.device, "--out", str(out), *budget]
    if a.lr is not None:
        argv_train += ["--lr", str(a.lr)]
    cfg, _ = config_from_flags(build_parser().parse_args(argv_train))
    T.seed_everything(int(cfg["train"]["seed"]))
    untrained = T.build_model(cfg)  # the initial weights vo-train starts from
    before = {k: depth_abs_rel(untrained, s, size) for k, s in held.items()}
    resume = (out / "last.safetensors").is_file()
    t1 = time.monotonic()
    summary = T.train(cfg, resume=resume, stream=sys.stderr if sys.stderr.isatty() else io.StringIO())
    train_s = time.monotonic() - t1
    model, _, _ = load_model(out / "last.safetensors")  # evaluated on the CPU
    after = {k: depth_abs_rel(model, s, size) for k, s in held.items()}
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    return {"steps": summary["step"], "train_s": train_s, "before": before, "after": after,
            "photometric_first": log[0].get("photometric") if log else None,
            "photometric_last": log[-1].get("photometric") if log else None}


def _print_results(results: dict) -> None:
    """The table of Abs Rel per mode and held-out sequence, then baseline vs motion."""
    print(f"\n{'mode':9} {'steps':>6} {'held-out':9} {'AbsRel untrained':>17} {'trained':>8} "
          f"{'moving untrained':>17} {'trained':>8}")
    for mode, r in results.items():
        for seq_kind in ("mixed", "lead"):
            b, f = r["before"][seq_kind], r["after"][seq_kind]
            print(f"{mode:9} {r['steps']:6d} {seq_kind:9} {b['abs_rel']:17.3f} {f['abs_rel']:8.3f} "
                  f"{b['moving_abs_rel']:17.3f} {f['moving_abs_rel']:8.3f}")
    if "baseline" in results and "motion" in results:
        mb, mm = results["baseline"]["after"], results["motion"]["after"]
        print(f"\nmoving-object Abs Rel, baseline vs motion: mixed {mb['mixed']['moving_abs_rel']:.3f} "
              f"vs {mm['mixed']['moving_abs_rel']:.3f}; lead car {mb['lead']['moving_abs_rel']:.3f} "
              f"vs {mm['lead']['moving_abs_rel']:.3f}")


def main(argv: list[str] | None = None) -> int:
    a = _parse_args(argv)
    check_results_path(a.json)
    from vo.data import parse_size

    torch.set_num_threads(a.threads)
    size = parse_size(a.size)
    work = Path(a.workdir) if a.workdir else Path(tempfile.mkdtemp(prefix="bench_learning_"))
    root = work / "data"
    t0 = time.monotonic()
    train_names, held = _render_data(a, root, size, t0)
    results = {}
    for mode in [m.strip() for m in a.modes.split(",") if m.strip()]:
        results[mode] = _train_and_score(a, mode, work, root, train_names, held, size)
    _print_results(results)
    budget = f"{a.steps} steps" if a.steps else f"{a.minutes:g} min"
    print(f"(budget {budget} per mode, config {a.config}, batch {a.batch}, {a.threads} threads; "
          f"total {time.monotonic() - t0:.0f} s; runs in {work})")
    write_results(a.json, results, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
