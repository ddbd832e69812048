"""Depth-net inference paths on a CPU with and without native bf16 (issue 25).

    python3 -m bench.bench_fp32_paths [--isa both|native|avx2] [--threads 1] [--rounds 15]
                                     [--size 416x128] [--no-compile] [--frames 5]

For the depth net of the shipped checkpoint at ``--size``, batch 1, ``--threads`` threads, each
path's median time per frame (variants interleaved in one process, ``--rounds`` rounds) and
its depth against torch fp32's on real frames of KITTI clip 04 (validation; never 07): the
largest relative difference of any pixel and the Abs Rel (mean |d - d_fp32| / d_fp32).
Paths: torch fp32 as vo-run runs it today (batch norm folded, contiguous), the same
channels-last, TorchScript frozen + ``optimize_for_inference``, ``torch.compile`` (inductor;
``--no-compile`` skips it), ONNX Runtime fp32 (all graph optimisations), ONNX Runtime int8
(static QDQ as vo-run's ``--precision int8``, the same with the first and last convolutions
left fp32, and dynamic), and, where the CPU has it natively, torch bf16 channels-last.

``--isa avx2`` runs it in a child process with ``ONEDNN_MAX_CPU_ISA=AVX2``,
``ATEN_CPU_CAPABILITY=avx2`` and ``MKL_ENABLE_INSTRUCTIONS=AVX2`` set before torch is imported:
an emulation of a CPU without AVX-512 / native bf16 for torch's kernels (oneDNN, ATen, MKL,
inductor's generated code). ONNX Runtime's MLAS kernels have no such switch and still use
whatever this CPU has (AVX-512, VNNI), so its rows there are NOT figures for an AVX2 CPU.
``--isa both`` (the default) runs native then avx2 and prints both tables (each child with
its own inductor cache: code cached under one ISA segfaulted under the other). Prints only;
asserts nothing (the machine may be shared: the load average is printed).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import KITTI_MINI, SHIPPED_CHECKPOINT, interleaved_times

AVX2_ENV = {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2",
            "MKL_ENABLE_INSTRUCTIONS": "AVX2"}


def parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--isa", default="both", choices=("both", "native", "avx2"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--size", default="416x128")
    p.add_argument("--frames", type=int, default=5, help="real frames of 04 for the accuracy")
    p.add_argument("--no-compile", action="store_true", help="skip torch.compile")
    p.add_argument("--no-int8", action="store_true", help="skip the ONNX Runtime int8 paths")
    p.add_argument("--data-root", default=str(KITTI_MINI))
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINT))
    p.add_argument("--json", help="write the results here (used by --isa both)")
    return p.parse_args()


def real_frames(root: str, n: int, size, lo: float = 0.0, hi: float = 1.0):
    import cv2
    import numpy as np
    import torch

    from vo.data.preprocess import Preprocess

    d = Path(root) / "sequences" / "04" / "image_2"
    files = sorted(d.glob("*.png"))
    last = len(files) - 1
    idx = sorted(set(np.linspace(lo * last, hi * last, n).round().astype(int).tolist()))
    out = []
    for j in idx:
        img = cv2.cvtColor(cv2.imread(str(files[j])), cv2.COLOR_BGR2RGB)
        pre = Preprocess(tuple(size), (img.shape[1], img.shape[0]))
        out.append(torch.from_numpy(pre.image(img)).permute(2, 0, 1).float() / 255.0)
    return torch.stack(out), idx


def child(args) -> dict:
    import warnings

    import torch

    warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning)

    torch.set_num_threads(args.threads)
    from vo.data.preprocess import parse_size
    from vo.inference.backends import InferenceModel, cpu_supports_bf16
    from vo.method.checkpoint import load_model

    W, H = parse_size(args.size)
    model, _, _ = load_model(args.checkpoint)
    model.eval()
    frames, idx = real_frames(args.data_root, args.frames, (W, H))
    calib, _ = real_frames(args.data_root, 8, (W, H), 0.03, 0.97)  # int8: not the eval frames
    isa = os.environ.get("ONEDNN_MAX_CPU_ISA", "native")
    info = {"isa": isa, "threads": torch.get_num_threads(), "torch": torch.__version__,
            "mkldnn": torch.backends.mkldnn.is_available(),
            "aten_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpu_bf16_native_reported": cpu_supports_bf16(), "load_before": os.getloadavg()}

    paths: dict = {}  # name -> (depth fn on a (1,3,H,W) float tensor, setup seconds)
    ref = InferenceModel(model, "torch", "fp32")
    paths["torch fp32 (vo-run today)"] = (ref.predict_depth, 0.0)
    _add_torch_paths(args, model, frames, paths)
    tmp, so = _add_onnx_paths(args, model, (W, H), calib, paths)
    acc = _accuracy(paths, ref, frames)
    ego = _ego_candidates(ref, frames, tmp, so, acc)
    times = _interleaved_times(paths, ego, frames, args.rounds)
    info["load_after"] = os.getloadavg()
    rows = [{"path": k, "ms": 1e3 * statistics.median(v), "ms_min": 1e3 * min(v),
             "max_rel": acc[k][0], "abs_rel": acc[k][1],
             "setup_s": paths[k][1] if k in paths else 0.0}
            for k, v in times.items()]
    return {"info": info, "rows": rows, "eval_frames": idx}


def _finest_disparity(net):
    """``net`` (the depth net) as a module returning its finest disparity only (the class is
    built here: torch is imported in the child only)."""
    import torch

    class Disp(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, x):
            return self.net(x)[0]

    return Disp(net)


def _add_torch_paths(args, model, frames, paths: dict) -> None:
    """Into ``paths``: channels-last, TorchScript frozen, torch.compile (unless --no-compile)
    and, on a CPU with native bf16, torch bf16; a path that does not run here is reported."""
    import torch

    from vo.inference.backends import InferenceModel, cpu_supports_bf16, fold_batchnorm

    folded = fold_batchnorm(model.depth_net)
    cl = copy.deepcopy(folded).to(memory_format=torch.channels_last)

    def cl_fn(x, net=cl):
        with torch.no_grad():
            disp = net(x.contiguous(memory_format=torch.channels_last))[0]
        return model.depth_from_disparity(disp.float().contiguous())
    paths["torch fp32 channels-last"] = (cl_fn, 0.0)

    t = time.perf_counter()
    try:
        with torch.no_grad():
            ts = torch.jit.freeze(torch.jit.trace(_finest_disparity(copy.deepcopy(folded)).eval(),
                                                  frames[:1]))
            ts = torch.jit.optimize_for_inference(ts)
            ts(frames[:1]), ts(frames[:1])

        def ts_fn(x, net=ts):
            with torch.no_grad():
                return model.depth_from_disparity(net(x).float().contiguous())
        paths["torchscript frozen+optimize_for_inference"] = (ts_fn, time.perf_counter() - t)
    except Exception as exc:  # noqa: BLE001 - a path that does not run here is reported
        print(f"torchscript: skipped ({type(exc).__name__}: {exc})", flush=True)

    if not args.no_compile:
        t = time.perf_counter()
        try:
            comp = torch.compile(_finest_disparity(copy.deepcopy(folded)).eval())
            with torch.no_grad():
                comp(frames[:1]), comp(frames[:1])

            def comp_fn(x, net=comp):
                with torch.no_grad():
                    return model.depth_from_disparity(net(x).float().contiguous())
            paths["torch.compile (inductor)"] = (comp_fn, time.perf_counter() - t)
        except Exception as exc:  # noqa: BLE001
            print(f"torch.compile: skipped ({type(exc).__name__}: {str(exc)[:300]})", flush=True)

    if cpu_supports_bf16():
        bf = InferenceModel(model, "torch", "bf16")
        paths["torch bf16 channels-last (native only)"] = (bf.predict_depth, 0.0)


def _ort_path(so):
    """``file -> depth fn`` with an ONNX Runtime session of the options ``so`` holds now."""
    import numpy as np
    import onnxruntime as ort
    import torch

    def make(file):
        sess = ort.InferenceSession(str(file), so, providers=["CPUExecutionProvider"])

        def fn(x, s=sess):
            return torch.from_numpy(s.run(["depth"], {"images": np.ascontiguousarray(
                x.numpy())})[0])
        return fn
    return make


def _add_onnx_paths(args, model, size, calib, paths: dict):
    """Into ``paths``: ONNX Runtime fp32 (all and extended optimisations) and, unless
    --no-int8, the int8 ones; return the export folder and the session options."""
    import onnxruntime as ort

    from vo.inference.backends import export_model_onnx

    tmp = Path(tempfile.mkdtemp(prefix="bench_fp32_paths-"))
    export_model_onnx(model, tmp, size)
    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    ort_path = _ort_path(so)

    paths["onnxruntime fp32"] = (ort_path(tmp / "depth.onnx"), 0.0)
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    paths["onnxruntime fp32, no NCHWc layout (extended opts)"] = (ort_path(tmp / "depth.onnx"),
                                                                  0.0)
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if not args.no_int8:
        _add_int8_paths(tmp, calib, ort_path, paths)
    return tmp, so


def _add_int8_paths(tmp: Path, calib, ort_path, paths: dict) -> None:
    """vo-run's static QDQ int8, the same with its ends fp32, and dynamic int8."""
    from vo.inference.int8 import quantize_depth_int8

    t = time.perf_counter()
    quantize_depth_int8(tmp / "depth.onnx", tmp / "int8.onnx", calib)
    paths["onnxruntime int8 static (vo-run's)"] = (ort_path(tmp / "int8.onnx"),
                                                   time.perf_counter() - t)
    try:
        t = time.perf_counter()
        _int8_fallback(tmp / "depth.onnx", tmp / "int8_fb.onnx", calib)
        paths["onnxruntime int8 static, ends fp32"] = (ort_path(tmp / "int8_fb.onnx"),
                                                       time.perf_counter() - t)
    except Exception as exc:  # noqa: BLE001
        print(f"int8 fallback: skipped ({type(exc).__name__}: {exc})", flush=True)
    try:
        from onnxruntime.quantization import QuantType, quantize_dynamic
        from onnxruntime.quantization.shape_inference import quant_pre_process

        quant_pre_process(str(tmp / "depth.onnx"), str(tmp / "pre_dyn.onnx"))
        quantize_dynamic(str(tmp / "pre_dyn.onnx"), str(tmp / "int8_dyn.onnx"),
                         weight_type=QuantType.QUInt8)
        paths["onnxruntime int8 dynamic"] = (ort_path(tmp / "int8_dyn.onnx"), 0.0)
    except Exception as exc:  # noqa: BLE001
        print(f"int8 dynamic: skipped ({type(exc).__name__}: {exc})", flush=True)


def _accuracy(paths: dict, ref, frames) -> dict:
    """Per path, against torch fp32 on the real frames: (largest relative difference of any
    pixel, mean per-frame Abs Rel)."""
    import numpy as np
    import torch

    with torch.no_grad():
        want = [ref.predict_depth(frames[i:i + 1]).double() for i in range(len(frames))]
    acc = {}
    for name, (fn, _) in paths.items():
        rel, absrel = 0.0, []
        for i in range(len(frames)):
            got = fn(frames[i:i + 1]).double()
            r = (got - want[i]).abs() / want[i]
            rel, absrel = max(rel, r.max().item()), absrel + [r.mean().item()]
        acc[name] = (rel, float(np.mean(absrel)))
    return acc


def _ego_candidates(ref, frames, tmp: Path, so, acc: dict) -> dict:
    """The ego-motion net (3 frames, once a frame in vo-run): torch fp32 and ONNX Runtime
    fp32 as timed callables; their largest absolute difference into ``acc``."""
    import onnxruntime as ort
    import torch

    trip = frames[torch.arange(3) % len(frames)].unsqueeze(0).contiguous()
    ego_sess = ort.InferenceSession(str(tmp / "ego_motion.onnx"), so,
                                    providers=["CPUExecutionProvider"])
    ego = {"ego-motion net: torch fp32 (vo-run today)": lambda: ref.predict_ego_motion(trip),
           "ego-motion net: onnxruntime fp32": lambda: ego_sess.run(
               ["transforms"], {"frames": trip.numpy()})[0]}
    e_ref = ref.predict_ego_motion(trip).double()
    e_ort = torch.from_numpy(list(ego.values())[1]()).double()
    acc["ego-motion net: torch fp32 (vo-run today)"] = (0.0, 0.0)
    acc["ego-motion net: onnxruntime fp32"] = ((e_ort - e_ref).abs().max().item(), float("nan"))
    return ego


def _interleaved_times(paths: dict, ego: dict, frames, rounds: int) -> dict:
    """Seconds of each path on one frame (and of the ego candidates), ``rounds`` rounds with
    the candidates interleaved, after one warm-up call each."""
    x = frames[:1].clone()
    cands = {k: (lambda fn=fn: fn(x)) for k, (fn, _) in paths.items()} | ego
    return interleaved_times(cands, rounds)


def _int8_fallback(src: Path, dst: Path, calibration) -> None:
    """vo-run's static QDQ int8 with the first convolution and the decoder's disparity heads
    (and the convs that feed the finest disparity) kept fp32: the layers whose error the
    depth sees most directly."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = dst.with_name("pre_fb.onnx")
    quant_pre_process(str(src), str(pre))
    g = onnx.load(str(pre)).graph
    convs = [n.name for n in g.node if n.op_type == "Conv"]
    exclude = convs[:1] + convs[-4:]
    frames = [{"images": calibration[i:i + 1].numpy()} for i in range(len(calibration))]

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(frames)

        def get_next(self):
            return next(self.it, None)

    quantize_static(str(pre), str(dst), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    nodes_to_exclude=exclude)


def table(res: dict, label: str) -> None:
    info = res["info"]
    print(f"\n{label}: oneDNN max ISA {info['isa']}, ATen capability "
          f"{info['aten_cpu_capability']}, {info['threads']} thread(s), torch {info['torch']}, "
          f"native bf16 reported {info['cpu_bf16_native_reported']}; load average "
          f"{info['load_before'][0]:.1f} -> {info['load_after'][0]:.1f}; accuracy on frames "
          f"{res['eval_frames']} of 04 against torch fp32")
    print("| depth net, batch 1 | median ms | min ms | vs today | max rel diff | Abs Rel vs "
          "fp32 | setup s |\n|---|---|---|---|---|---|---|")
    base = res["rows"][0]["ms"]
    for r in res["rows"]:
        if r["path"].startswith("ego-motion net: torch"):
            base = r["ms"]  # the ego rows: against the ego net's torch fp32 (max abs diff)
        print(f"| {r['path']} | {r['ms']:.1f} | {r['ms_min']:.1f} | {base / r['ms']:.2f}x | "
              f"{r['max_rel']:.1e} | {r['abs_rel']:.1e} | {r['setup_s']:.0f} |")


def main() -> int:
    args = parse()
    if args.isa == "both" or (args.isa == "avx2" and
                              os.environ.get("ONEDNN_MAX_CPU_ISA") != "AVX2"):
        todo = ["native", "avx2"] if args.isa == "both" else ["avx2"]
        for isa in todo:
            with tempfile.NamedTemporaryFile(suffix=".json") as f:
                env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
                for k in AVX2_ENV:
                    env.pop(k, None)
                if isa == "avx2":
                    env.update(AVX2_ENV)
                # inductor's cache across the two ISAs served code that segfaulted: one each
                env["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix=f"inductor-{isa}-")
                argv = list(sys.argv[1:])
                cmd = [sys.executable, "-m", "bench.bench_fp32_paths", *argv, "--isa", isa,
                       "--json", f.name]
                subprocess.run(cmd, env=env, check=True)  # the parent's folder and path
        return 0
    res = child(args)
    label = ("CPU without native bf16 (emulated: ONEDNN_MAX_CPU_ISA=AVX2, ATEN_CPU_CAPABILITY="
             "avx2; onnxruntime NOT capped)" if args.isa == "avx2" else "native ISA")
    table(res, label)
    if args.json:
        Path(args.json).write_text(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
