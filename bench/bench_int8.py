"""Why the int8 depth net is off fp32, and which recipe is not (issue 25).

    python3 -m bench.bench_int8 [--checkpoint CKPT] [--size 416x128] [--synth-frames 30]
                               [--calib-frames 8] [--groups calib,acts,ops,sens]
                               [--variants NAME,...] [--threads 2] [--json FILE]

The depth graph of ``--checkpoint`` (``depth.onnx`` as vo-run exports it) is quantised by
:func:`vo.inference.int8.quantize_depth_int8` with one recipe per variant, its ranges
calibrated on training-type frames only (``--calib-frames`` spread over the synthetic
training streets train1..train12 and drive 0005's left camera; never 07 / 0009, never the
frames scored), and each variant's depth is compared with ONNX Runtime fp32's on

* the held-out synthetic gate sequences of ``bench_precision.py`` (seeds 9101 / 9102, rendered
  here): mean and 99th percentile of |log(d_int8 / d_fp32)| over every pixel, and the depth
  Abs Rel against ground truth (median-scaled, ``bench.common.depth_abs_rel``'s), relative to
  fp32's (the gate: within +1 %);
* frames of KITTI 04 (validation) and drive 0005: mean |log ratio| (no ground truth used).

Groups of variants: ``calib`` (MinMax, more frames, Percentile, Entropy, Distribution),
``acts`` (int8 / uint8 activations, symmetric, reduce_range), ``ops`` (op types quantised),
``sens`` (every block of the net kept fp32 in turn, and quantised alone), ``fix`` (the
candidate recipes), ``split`` (the disparity inputs of the decoder's concatenations convolved
apart, in float32), ``mixed`` (only the encoder, or the encoder and the coarsest decoder
levels, in int8). The first rows: the old recipe (everything int8) and vo-run's.
``--speed`` times the variants named instead (batch 1, 1 and 2 threads). Prints a table and one JSON
line; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import (
    SHARED_DATA,
    SHIPPED_CHECKPOINT,
    SYNTH_SEEDS,
    check_results_path,
    frame_depth_errors,
    render_gate_sequences,
    write_results,
)

RAW_DRIVE = "2011_09_26_drive_0005_sync_02"

# blocks of the exported depth graph, as regular expressions of node names
DISP_TAIL = [r"/heads\.\d/", r"/depth_net/Sigmoid", r"/depth_net/Mul(_\d+)?$",
             r"/depth_net/Add(_\d+)?$"]
DISP_RESIZE = [r"/depth_net/Resize"]
SKIP_CONCAT = [r"/depth_net/Concat(_1|_4|_7|_10)?$"]
# the concatenations that take an upsampled disparity, and the convolutions that read them
DISP_CONCAT = [r"/depth_net/Concat(_4|_7|_10)$", r"/iconvs\.[234]/iconvs\.[234]\.0/"]
BLOCKS = {
    "stem": [r"/encoder/conv1/", r"/encoder/relu/", r"/encoder/maxpool/"],
    **{f"layer{k}": [rf"/encoder/layer{k}/"] for k in range(1, 5)},
    **{f"dec{i}": [rf"/upconvs\.{i}/", rf"/iconvs\.{i}/"] for i in range(5)},
    "disp_tails": DISP_TAIL,
    "disp_resizes": DISP_RESIZE,
    "skip_concats": SKIP_CONCAT,
}


#: vo-run's recipe before issue 25 (everything ONNX Runtime can quantise, MinMax ranges)
OLD_RECIPE = {"only": None, "input_range": False}


def variants() -> dict[str, dict]:
    """name -> (group, recipe: overrides of OLD_RECIPE, calibration frames' multiple)."""
    from vo.inference.int8 import INT8_RECIPE

    v = {"old (all int8, minmax uint8)": ("base", {}, None),
         "vo-run's recipe (INT8_RECIPE)": ("base", dict(INT8_RECIPE), None)}
    v["minmax, 4x calib frames"] = ("calib", {}, 4)
    for p in (99.9, 99.99, 99.999):
        v[f"percentile {p}"] = ("calib", {"method": "percentile", "percentile": p}, None)
    v["entropy"] = ("calib", {"method": "entropy"}, None)
    v["distribution"] = ("calib", {"method": "distribution"}, None)
    v["int8 acts"] = ("acts", {"activation": "int8"}, None)
    v["uint8 symmetric"] = ("acts", {"symmetric": True}, None)
    v["int8 symmetric"] = ("acts", {"activation": "int8", "symmetric": True}, None)
    v["reduce_range"] = ("acts", {"reduce_range": True}, None)
    v["ops: Conv only"] = ("ops", {"op_types": ["Conv"]}, None)
    v["ops: Conv, ConvTranspose"] = ("ops", {"op_types": ["Conv", "ConvTranspose"]}, None)
    v["ops: no Concat/Resize"] = ("ops", {"op_types": ["Conv", "ConvTranspose", "Add", "Mul",
                                                       "Sigmoid", "Relu", "MaxPool"]}, None)
    for name, pats in BLOCKS.items():
        v[f"fp32: {name}"] = ("sens", {"fp32": pats}, None)
    for name, pats in BLOCKS.items():
        v[f"only: {name}"] = ("sens", {"only": pats}, None)
    tails = DISP_TAIL + DISP_RESIZE
    v["fix: fp32 disp tails+resizes"] = ("fix", {"fp32": tails}, None)
    v["fix: fp32 tails, dec4"] = ("fix", {"fp32": tails + BLOCKS["dec4"]}, None)
    v["fix: fp32 tails, dec4 concat+iconv"] = ("fix", {"fp32": tails + [
        r"/depth_net/Concat_10$", r"/iconvs\.4/"]}, None)
    v["fix: fp32 tails, disp concats+iconvs"] = ("fix", {"fp32": tails + DISP_CONCAT}, None)
    v["fix: fp32 tails, dec4, stem"] = ("fix", {"fp32": tails + BLOCKS["dec4"]
                                                 + BLOCKS["stem"]}, None)
    v["fix: fp32 tails, dec3-4"] = ("fix", {"fp32": tails + BLOCKS["dec4"]
                                             + BLOCKS["dec3"]}, None)
    v["fix: fp32 tails, dec4, 4x frames"] = ("fix", {"fp32": tails + BLOCKS["dec4"]}, 4)
    v["fix: fp32 tails, dec4, pct 99.99"] = ("fix", {"fp32": tails + BLOCKS["dec4"],
                                                     "method": "percentile",
                                                     "percentile": 99.99}, None)
    sp = {"split_thin": True, "fp32": tails}
    v["split: tails fp32"] = ("split", sp, None)
    v["split: tails fp32, 4x frames"] = ("split", sp, 4)
    v["split: tails, stem fp32"] = ("split", {**sp, "fp32": tails + BLOCKS["stem"]}, None)
    for p in (99.99, 99.999):
        v[f"split: tails fp32, pct {p}"] = ("split", {**sp, "method": "percentile",
                                                      "percentile": p}, None)
    v["split: tails fp32, entropy"] = ("split", {**sp, "method": "entropy"}, None)
    v["split only (tails int8)"] = ("split", {"split_thin": True}, None)
    enc = [p for k in ("stem", "layer1", "layer2", "layer3", "layer4") for p in BLOCKS[k]]
    v["mixed: encoder int8"] = ("mixed", {"only": enc}, None)
    v["mixed: encoder int8, stem fp32"] = ("mixed", {"only": enc[3:]}, None)
    for k in range(3):
        dec = [p for i in range(k + 1) for p in BLOCKS[f"dec{i}"]]
        v[f"mixed: encoder, dec0-{k} int8"] = ("mixed", {"only": enc + dec}, None)
    v["mixed: encoder int8, pct 99.99"] = ("mixed", {"only": enc, "method": "percentile",
                                                     "percentile": 99.99}, None)
    v["mixed: encoder int8, 4x frames"] = ("mixed", {"only": enc}, 4)
    v["mixed: encoder int8, input range"] = ("mixed", {"only": enc, "input_range": True}, None)
    v["mixed: encoder, dec0 int8, input range"] = ("mixed", {
        "only": enc + BLOCKS["dec0"], "input_range": True}, None)
    v["input range (all int8)"] = ("mixed", {"input_range": True}, None)
    return v


def _parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--size", default="416x128")
    p.add_argument("--synth", type=Path, required=True,
                   help="root of the synthetic train1..train12 the calibration frames come from")
    p.add_argument("--synth-frames", type=int, default=30)
    p.add_argument("--calib-frames", type=int, default=8)
    p.add_argument("--groups", default="base,calib,acts,ops,sens,fix")
    p.add_argument("--variants", default="", help="variant names separated by | (overrides "
                                                  "--groups)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--speed", default="", help="|-separated variants to time (batch 1, "
                   "interleaved with ONNX Runtime fp32 and torch fp32) instead of scoring")
    p.add_argument("--speed-threads", default="1,2")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--json", help="write the results here too")
    return p.parse_args()


def _frames(seq, size, idx) -> torch.Tensor:
    from vo.data.preprocess import Preprocess

    pre = Preprocess(tuple(size), seq.native_size)
    return torch.stack([torch.from_numpy(pre.image(seq.read_image(j))).permute(2, 0, 1).float()
                        / 255.0 for j in idx])


def calibration_set(size, count: int, synth: Path) -> torch.Tensor:
    """``count`` training-type frames: spread over ``synth``'s train1..train12 and drive 0005."""
    from vo.data import open_sequence
    from vo.data.formats import open_sequences

    seqs = [open_sequence(f"train{k}", synth) for k in range(1, 13)]
    seqs.append(open_sequences("kitti-raw", SHARED_DATA / "kitti-raw-train", [RAW_DRIVE])[0])
    out = []
    for j in range(count):
        seq = seqs[j % len(seqs)]
        k = j // len(seqs)  # the k-th pass over the sequences takes a later frame
        out.append(_frames(seq, size, [int((0.1 + 0.37 * k) % 1.0 * (len(seq) - 1))]))
    return torch.cat(out)


def _session(path: Path, threads: int):
    """An ONNX Runtime session with vo-run's options (pool threads wait blocked)."""
    from vo.inference.backends import import_onnxruntime

    ort = import_onnxruntime()
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def speed(model, names: list[str], tmp: Path, calib, args) -> dict:
    """Median ms of one 416x128 frame (batch 1) for torch fp32 (batch norm folded, as vo-run),
    ONNX Runtime fp32 and each variant's int8 graph, ``args.rounds`` interleaved rounds, per
    thread count; the load average before and after."""
    import os
    import statistics

    from vo.inference.backends import fold_batchnorm
    from vo.inference.int8 import quantize_depth_int8

    table = variants()
    for k, name in enumerate(names):
        quantize_depth_int8(tmp / "depth.onnx", tmp / f"speed{k}.onnx", calib,
                            {**OLD_RECIPE, **table[name][1]})
    x = calib[:1].contiguous()
    res = {"load_before": os.getloadavg()[0]}
    net = fold_batchnorm(model.depth_net)
    for threads in [int(t) for t in args.speed_threads.split(",")]:
        torch.set_num_threads(threads)
        paths = {"torch fp32": lambda: net(x)}
        for label, f in [("onnx fp32", tmp / "depth.onnx")] + [
                (n, tmp / f"speed{k}.onnx") for k, n in enumerate(names)]:
            sess = _session(f, threads)
            paths[label] = lambda s=sess: s.run(["depth"], {"images": x.numpy()})
        times = {k: [] for k in paths}
        with torch.no_grad():
            for fn in paths.values():
                fn()
            for _ in range(args.rounds):
                for k, fn in paths.items():
                    t = time.perf_counter()
                    fn()
                    times[k].append(1e3 * (time.perf_counter() - t))
        res[f"{threads} threads"] = {k: statistics.median(v) for k, v in times.items()}
        print(threads, "threads", json.dumps(res[f"{threads} threads"]), flush=True)
    res["load_after"] = os.getloadavg()[0]
    return res


def _predict(sess, x: torch.Tensor) -> np.ndarray:
    outs = [sess.run(["depth"], {"images": x[i:i + 4].numpy()})[0] for i in range(0, len(x), 4)]
    return np.concatenate(outs)[:, 0].astype(np.float64)


def _abs_rel(seq, preds: np.ndarray) -> float:
    rels = [frame_depth_errors(seq, i, seq.read_depth(i), preds[i])[0] for i in range(len(seq))]
    return float(np.mean([r for r in rels if r is not None]))


def _score(sess, evalset: dict, ref: dict | None) -> dict:
    """Abs Rel on the gate sequences and |log ratio| against ``ref``'s depths (None: this is
    the reference)."""
    row, depths, logs = {}, {}, []
    for name, (seq, x) in evalset.items():
        d = _predict(sess, x)
        depths[name] = d
        if seq is not None:
            row[f"absrel_{name}"] = _abs_rel(seq, d)
        if ref is not None:
            lr = np.abs(np.log(d / ref["depths"][name]))
            row[f"logdev_{name}"] = float(lr.mean())
            if seq is not None:
                logs.append(lr.ravel())
    if logs:
        lr = np.concatenate(logs)
        row["logdev_gate"], row["logdev_gate_p99"] = float(lr.mean()), float(np.quantile(lr, .99))
    return {"row": row, "depths": depths}


def build_evalset(tmp: Path, size, synth_frames: int) -> dict:
    """name -> (sequence with ground truth or None, frames)."""
    from vo.data import open_sequence
    from vo.data.formats import open_sequences

    render_gate_sequences(tmp, synth_frames, size)
    ev = {}
    for name in SYNTH_SEEDS:
        seq = open_sequence(name, tmp)
        ev[name] = (seq, _frames(seq, size, range(len(seq))))
    s04 = open_sequence("04", SHARED_DATA / "kitti-odometry-mini")
    ev["kitti04"] = (None, _frames(s04, size, np.linspace(2, len(s04) - 3, 6).astype(int)))
    raw = open_sequences("kitti-raw", SHARED_DATA / "kitti-raw-train", [RAW_DRIVE])[0]
    ev["drive0005"] = (None, _frames(raw, size, np.linspace(len(raw) * 0.6, len(raw) - 1,
                                                             6).astype(int)))
    return ev


def run_variant(name, spec, pre: Path, tmp: Path, calib, args, evalset, ref) -> dict:
    from vo.inference.int8 import quantize_depth_int8

    _, recipe, mult = spec
    cal = calib if mult is None else calibration_set(ref["size"], args.calib_frames * mult,
                                                     args.synth)
    dst = tmp / "v.onnx"
    t = time.perf_counter()
    quantize_depth_int8(pre, dst, cal, {**OLD_RECIPE, **recipe})
    t_q = time.perf_counter() - t
    res = _score(_session(dst, args.threads), evalset, ref)["row"]
    for k in [k for k in res if k.startswith("absrel_")]:
        res[k.replace("absrel_", "absrel_rel_")] = res[k] / ref["row"][k] - 1
    res["quantise_s"] = t_q
    return res


def _print(res: dict) -> None:
    keys = ["logdev_gate", "logdev_gate_p99", "absrel_rel_gate_a", "absrel_rel_gate_b",
            "logdev_kitti04", "logdev_drive0005"]
    print("\n| variant | mean abs log ratio (gate) | p99 | Abs Rel gate_a | Abs Rel gate_b | "
          "04 | 0005 |")
    print("|---" * 7 + "|")
    for name, row in res["variants"].items():
        cells = [f"{100 * row[k]:+.2f} %" if "rel_" in k else f"{row[k]:.4f}" for k in keys]
        print(f"| {name} | " + " | ".join(cells) + " |")


def main() -> int:
    args = _parse_args()
    check_results_path(args.json)
    torch.set_num_threads(args.threads)
    from vo.data.preprocess import parse_size
    from vo.inference.backends import export_model_onnx
    from vo.method.checkpoint import load_model

    size = tuple(parse_size(args.size))
    model, _, _ = load_model(args.checkpoint)
    model.eval()
    wanted = [v for v in args.variants.split("|") if v]
    todo = {k: v for k, v in variants().items()
            if (k in wanted if wanted else v[0] in args.groups.split(","))}
    res = {"size": list(size), "calib_frames": args.calib_frames, "variants": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        export_model_onnx(model, tmp, size)
        if args.speed:
            res["speed"] = speed(model, args.speed.split("|"), tmp,
                                 calibration_set(size, args.calib_frames, args.synth), args)
            print(json.dumps(res))
            return 0
        evalset = build_evalset(tmp, size, args.synth_frames)
        calib = calibration_set(size, args.calib_frames, args.synth)
        ref = _score(_session(tmp / "depth.onnx", args.threads), evalset, None)
        ref["size"] = size
        res["fp32"] = ref["row"]
        print("onnx fp32", json.dumps(ref["row"]), flush=True)
        for name, spec in todo.items():
            res["variants"][name] = run_variant(name, spec, tmp / "depth.onnx", tmp, calib,
                                                args, evalset, ref)
            print(name, json.dumps(res["variants"][name]), flush=True)
    _print(res)
    print(json.dumps(res))
    write_results(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
