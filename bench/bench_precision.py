"""Accuracy gates of vo-run's backends and precisions (issue 12), against the fp32 torch model.

    python3 -m bench.bench_precision [--data-root ROOT] [--sequences 06,01] [--size 416x128]
                                    [--synth-frames 30] [--threads 1]

For every configuration (torch fp32 with batch norm folded, torch bf16 (ego-motion net in fp32,
vo-run's choice), torch bf16 with the ego-motion net in bf16 too, onnx fp32, onnx int8):

* depth Abs Rel (median-scaled, per image, as ``bench.common.depth_abs_rel``) on held-out synthetic
  frames (two sequences rendered here with seeds no training recipe uses), gate: within 1%
  (relative) of the fp32 model's Abs Rel;
* 5-frame ATE of a full ``vo-run`` (:func:`vo.inference.engine.run_sequence`, baseline mode) on the real
  clips (KITTI odometry 06 and 01 of ``shared/data/kitti-odometry-mini``; never 07), gate:
  within 2% (relative) of the fp32 run's; also the largest per-pixel relative depth difference
  against the fp32 run's written depth (median over frames).

Prints a table and one JSON line; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bench.common import KITTI_MINI, SHIPPED_CHECKPOINT, SYNTH_SEEDS, render_gate_sequences

CONFIGS = [  # (backend, precision, ego net in fp32)
    ("torch", "fp32", True),
    ("torch", "bf16", True),   # vo-run --precision bf16
    ("torch", "bf16", False),  # the ego-motion net in bf16 too
    ("onnx", "fp32", True),
    ("onnx", "int8", True),
]


def label(backend, precision, ego_fp32):
    return f"{backend}/{precision}" + ("" if ego_fp32 else " ego-bf16")


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--data-root", default=str(KITTI_MINI))
    p.add_argument("--sequences", default="06,01")
    p.add_argument("--size", default="416x128")
    p.add_argument("--synth-frames", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--configs", default="all", help="comma list of labels, or all")
    return p.parse_args()


def _runner(model, spec, seq, size, tmp: Path):
    """``spec`` itself (the fp32 model) or the model wrapped as (backend, precision, ego
    fp32), int8 calibrated on ``seq``."""
    from vo.inference.backends import InferenceModel
    from vo.inference.int8 import calibration_frames

    return spec if not isinstance(spec, tuple) else InferenceModel(
        model, spec[0], spec[1], ego_fp32=spec[2], size=size,
        onnx_dir=tmp / "onnx", calibration=calibration_frames(seq, size, (0, len(seq)))
        if spec[1] == "int8" else None)


@dataclass(frozen=True)
class _Clips:
    """What each configuration is scored on: the synthetic and the real sequences by name, the
    network size, the folder the runs go to and the real clips' data root."""

    synth: dict
    real: dict
    size: tuple
    tmp: Path
    data_root: str


def _score(lab: str, spec, model, clips: _Clips, ref: dict) -> dict:
    """One configuration: Abs Rel on the synthetic frames, ATE5 of a vo-run on each real clip
    and the median relative depth difference against the fp32 run's (whose runs go to ``ref``)."""
    from bench.common import depth_abs_rel
    from eval.summary import evaluate_run
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions

    synth, real, size, tmp, data_root = (clips.synth, clips.real, clips.size, clips.tmp,
                                         clips.data_root)
    row = {}
    for sname, seq in synth.items():
        row[f"absrel_{sname}"] = depth_abs_rel(_runner(model, spec, seq, size, tmp), seq,
                                          size)["abs_rel"]
    for rname, seq in real.items():
        m = _runner(model, spec, seq, size, tmp)
        out = tmp / f"run-{rname}-{lab.replace('/', '_').replace(' ', '_')}"
        run_sequence(seq, m, out,
                     RunOptions(inference=InferenceOptions(size=size),
                                output=OutputOptions(progress=False, data_root=Path(data_root))))
        row[f"ate5_{rname}"] = evaluate_run(out)["ate5_mean"]
        depths = sorted((out / "depth").glob("*.npy"))
        if lab == "fp32 (unfused model)":
            ref[rname] = out
        else:
            diffs = []
            for f in depths:
                a = np.load(f).astype(np.float64)
                b = np.load(ref[rname] / "depth" / f.name).astype(np.float64)
                diffs.append(float(np.mean(np.abs(a - b) / b)))
            row[f"depth_reldiff_{rname}"] = float(np.median(diffs))
    return row


def _print_gates(res: dict, size) -> None:
    """The table against the fp32 model: Abs Rel within 1%, ATE5 within 2% (relative); sets
    each row's ``gates_pass``."""
    base = res["configs"]["fp32 (unfused model)"]
    keys = list(dict.fromkeys(k for row in res["configs"].values() for k in row))
    print(f"\n| config ({size[0]}x{size[1]}) | " + " | ".join(keys) + " | gates |")
    print("|---" * (len(keys) + 2) + "|")
    for lab, row in res["configs"].items():
        ok = True
        cells = []
        for k in keys:
            v = row.get(k)
            if v is None:
                cells.append("—")
            elif k.startswith("depth_reldiff"):
                cells.append(f"{v:.4f}")
            else:
                rel = (v - base[k]) / base[k]
                ok &= abs(rel) <= (0.01 if k.startswith("absrel") else 0.02)
                cells.append(f"{v:.4f} ({100 * rel:+.2f}%)")
        row["gates_pass"] = bool(ok)
        print(f"| {lab} | " + " | ".join(cells) + f" | {'pass' if ok else 'FAIL'} |")


def main() -> int:
    args = _parse_args()
    if "07" in args.sequences.split(","):
        raise SystemExit("07 is held out: not used for gates")
    torch.set_num_threads(args.threads)

    from vo.data import open_sequence
    from vo.data.preprocess import parse_size
    from vo.inference.backends import cpu_supports_bf16
    from vo.method.checkpoint import load_model
    from vo.synth import generate  # noqa: F401  (fails early if the renderer is missing)

    size = tuple(parse_size(args.size))
    model, _, _ = load_model(args.checkpoint)
    model.eval()
    configs = [c for c in CONFIGS if args.configs == "all" or label(*c) in args.configs.split(",")]
    if not cpu_supports_bf16():
        configs = [c for c in configs if c[1] != "bf16"]
        print("this CPU has no native bf16: bf16 configurations skipped")
    res: dict = {"size": list(size), "threads": args.threads, "configs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        render_gate_sequences(tmp, args.synth_frames, size)
        synth = {n: open_sequence(n, tmp) for n in SYNTH_SEEDS}
        real = {n: open_sequence(n, args.data_root) for n in args.sequences.split(",")}
        runners = {"fp32 (unfused model)": model}
        for backend, precision, ego32 in configs:
            runners[label(backend, precision, ego32)] = (backend, precision, ego32)
        ref = {}
        clips = _Clips(synth, real, size, tmp, args.data_root)
        for lab, spec in runners.items():
            res["configs"][lab] = _score(lab, spec, model, clips, ref)
            print(lab, json.dumps(res["configs"][lab]), flush=True)
    _print_gates(res, size)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
