"""Inference backends for ``vo-run``: the same depth and ego-motion, cheaper (issue 12).

:func:`inference_model` wraps a trained :class:`vo.method.model.Struct2Depth` in an object with the
two methods the plain ``vo-run`` loop calls, ``predict_depth`` and ``predict_ego_motion``;
everything else (object motion, the config, refinement's training forward) goes to the wrapped
model unchanged, in float32.

``backend="torch"``
    The networks with batch norm folded into the convolutions (eval mode: exact up to float
    rounding) and, for ``precision="bf16"``, weights and activations in bfloat16, channels-last
    (oneDNN's AMX / AVX512-BF16 kernels; several times the fp32 rate on CPUs that have them, and
    far slower emulation on those that do not, hence :func:`cpu_supports_bf16`). The ego-motion
    net stays float32 unless ``ego_fp32=False``: it is ~5% of the arithmetic, bf16 bought it
    ~1 ms a frame and cost +0.17% 5-frame ATE on clip 01 (bench/bench_precision.py). On CUDA,
    ``bf16`` is autocast mixed precision instead (unmeasured here: no GPU in this session).
``backend="onnx"``
    ONNX Runtime sessions of :mod:`vo.inference.onnx_export`'s files; ``precision="int8"`` quantises the
    depth net's encoder statically (QDQ, per-channel int8 weights, uint8 activations calibrated
    on frames of the sequence being run; :data:`INT8_RECIPE`: the decoder stays float32, int8
    there is 3e-2 off fp32's depth); the ego-motion net stays float32 (it is ~5% of the
    arithmetic and the trajectory's only input).

Depth comes back float32 whatever the precision: the disparity is cast before ``1 / disp``
and the mean normalisation, so the scale chain and the files see float32 as before.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from rundir.atomic import atomic_path
from vo.inference.gates import Gate
from vo.inference.int8 import int8_recipe_key, quantize_depth_int8

BACKENDS = ("torch", "onnx")
PRECISIONS = ("fp32", "bf16", "int8")


class BackendError(ValueError):
    """A backend / precision / device combination that cannot run here, and why."""


def cpu_flags() -> set[str]:
    """The CPU feature flags of /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_supports_bf16() -> bool:
    """Native bfloat16 arithmetic (AVX512-BF16 or AMX-BF16), as oneDNN needs for speed."""
    flags = cpu_flags()
    native = bool(flags & {"avx512_bf16", "amx_bf16"})
    with contextlib.suppress(AttributeError, RuntimeError):  # an older torch: the flags decide
        native = native and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return native and torch.backends.mkldnn.is_available()


def fold_batchnorm(net: nn.Module) -> nn.Module:
    """A copy of ``net`` (eval mode) with every ``conv -> BatchNorm2d`` pair of the ResNet
    folded into the conv (the BN becomes ``Identity``)."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    from vo.method.networks import BasicBlock, ResNet18Encoder

    net = copy.deepcopy(net).eval()
    for m in net.modules():
        if isinstance(m, BasicBlock):
            m.conv1, m.bn1 = fuse_conv_bn_eval(m.conv1, m.bn1), nn.Identity()
            m.conv2, m.bn2 = fuse_conv_bn_eval(m.conv2, m.bn2), nn.Identity()
            if m.downsample is not None:
                m.downsample = nn.Sequential(fuse_conv_bn_eval(m.downsample[0],
                                                               m.downsample[1]))
        elif isinstance(m, ResNet18Encoder):
            m.conv1, m.bn1 = fuse_conv_bn_eval(m.conv1, m.bn1), nn.Identity()
    return net


class InferenceModel:
    """``predict_depth`` / ``predict_ego_motion`` of ``model`` through a backend; any other
    attribute is the wrapped model's (see the module docstring)."""

    def __init__(self, model, backend: str = "torch", precision: str = "fp32",
                 device: str = "cpu", onnx_dir: str | Path | None = None,
                 calibration: torch.Tensor | None = None, size: tuple[int, int] | None = None,
                 ego_fp32: bool = True):
        if backend not in BACKENDS:
            raise BackendError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if precision not in PRECISIONS:
            raise BackendError(f"--precision must be one of {', '.join(PRECISIONS)}, got "
                               f"{precision!r}")
        dev = torch.device(device)
        if backend == "onnx" and dev.type != "cpu":
            raise BackendError("--backend onnx runs on the CPU here (onnxruntime's CPU provider);"
                               " use --backend torch with --device cuda")
        if backend == "onnx" and precision == "bf16":
            raise BackendError("--backend onnx has no bf16 kernels on the CPU; use --backend "
                               "torch --precision bf16, or --precision int8")
        if backend == "torch" and precision == "int8":
            raise BackendError("--precision int8 is ONNX Runtime static quantisation: use "
                               "--backend onnx --precision int8")
        if precision == "bf16" and dev.type == "cpu" and not cpu_supports_bf16():
            raise BackendError("--precision bf16: this CPU has no native bfloat16 (no "
                               "avx512_bf16 / amx_bf16 flag); it would be emulated and slower "
                               "than fp32. Use --precision fp32 or --backend onnx --precision "
                               "int8")
        self.model = model
        self.backend, self.precision, self.device = backend, precision, dev
        self.ego_fp32 = ego_fp32
        self.config = model.config
        self.assumptions: list[str] = []  # what was assumed; vo-run records it in run.json
        self.calibration_source: str | None = None  # int8: what the ranges were calibrated on
        if backend == "torch":
            self._init_torch()
        else:
            self._init_onnx(onnx_dir, calibration, size)

    def __getattr__(self, name):  # only called for what this class does not define
        return getattr(self.__dict__["model"], name)

    def describe(self) -> dict:
        d = {"backend": self.backend, "precision": self.precision,
             "device": str(self.device), "threads": torch.get_num_threads(),
             "ego_fp32": self.ego_fp32 or self.precision != "bf16",
             "cpu_bf16": cpu_supports_bf16(), "cpu_class": cpu_class()}
        if self.backend == "onnx":  # what the exported graphs do not cover runs on torch
            d["torch_parts"] = ["masked ego-motion", "object motion"]
            d["onnx_threads"] = self.onnx_threads
        if self.calibration_source is not None:
            d["int8_calibration"] = self.calibration_source
        return d

    # ------------------------------------------------------------------------------ torch
    def _init_torch(self) -> None:
        depth = fold_batchnorm(self.model.depth_net)
        ego = copy.deepcopy(self.model.ego_net).eval()
        self._autocast = None
        self._dtype = torch.float32
        if self.precision == "bf16":
            if self.device.type == "cpu":
                self._dtype = torch.bfloat16
                depth = depth.to(torch.bfloat16)
                if not self.ego_fp32:
                    ego = ego.to(torch.bfloat16)
            else:  # CUDA: mixed precision, float32 weights
                self._autocast = torch.bfloat16
        cl = self.device.type == "cuda" or self.precision == "bf16"
        self._channels_last = cl
        if cl:
            depth = depth.to(memory_format=torch.channels_last)
        self._depth_net, self._ego_net = depth.to(self.device), ego.to(self.device)

    def _run(self, fn, x):
        if self._autocast is not None:
            with torch.autocast(self.device.type, dtype=self._autocast):
                return fn(x)
        return fn(x)

    # ------------------------------------------------------------------------------ onnx
    def _init_onnx(self, onnx_dir, calibration, size) -> None:
        ort = import_onnxruntime()
        if size is None:
            raise BackendError("--backend onnx needs the network size (W, H)")
        d = (Path(onnx_dir) if onnx_dir else default_onnx_cache()) / _state_key(self.model, size)
        so = ort.SessionOptions()
        self.onnx_threads = so.intra_op_num_threads = torch.get_num_threads()
        so.inter_op_num_threads = 1
        # the pool's threads wait blocked, not spinning: a spinning thread holds its core while
        # the other one, or the decode, the batching and torch's threads between the runs, wait
        # for one (issue 25, 2 cores at load 10, one process, min of 12 interleaved runs: the
        # depth net 75 ms a frame blocked against 141 spinning within runs only; vo-run 04's
        # loop with the AVX2 cap 453 -> 274 ms a frame together with the engine's changes)
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        export = lambda: export_model_onnx(self.model, d, size)
        ego_file = d / "ego_motion.onnx"
        self._ego_sess = _cached_session(ort, ego_file, so, export, ["frames"], "transforms")
        depth_file = fp32_file = d / "depth.onnx"
        build = export
        if self.precision == "int8":  # the fp32 graph is loaded only where it is quantised
            depth_file = self._int8_file(d, calibration, size)

            def build():
                _cached_session(ort, fp32_file, so, export, ["images"], "depth")
                quantize_depth_int8(fp32_file, depth_file, self._calibration)
        self._depth_sess = _cached_session(ort, depth_file, so, build, ["images"], "depth")
        self.onnx_files = {"depth": str(depth_file), "ego_motion": str(ego_file)}

    def _int8_file(self, d: Path, calibration, size) -> Path:
        """The int8 depth graph's cache file for these calibration frames (random ones, said
        in ``assumptions``, when none are given)."""
        W, H = size
        if calibration is None:
            calibration = torch.rand(4, 3, H, W)
            self.calibration_source = "4 random frames (no calibration frames given)"
            note = ("--precision int8: no calibration frames given, the depth net's "
                    "activation ranges are calibrated on 4 random frames, not on footage")
            self.assumptions.append(note)
            warnings.warn(note, stacklevel=4)
        else:
            self.calibration_source = f"{len(calibration)} frames"
        self._calibration = calibration
        cal_key = hashlib.sha256(calibration.numpy().tobytes()).hexdigest()[:12]
        return d / f"depth_int8_{int8_recipe_key()}_{cal_key}.onnx"

    # ------------------------------------------------------------------------------ API
    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        """As :meth:`vo.method.model.Struct2Depth.predict_depth`; float32 out."""
        if self.backend == "onnx":
            x = np.ascontiguousarray(images.detach().cpu().float().numpy())
            d = self._depth_sess.run(["depth"], {"images": x})[0]
            return torch.from_numpy(d).to(images.device)
        x = images.to(self.device, self._dtype)
        if self._channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.no_grad():
            disp = self._run(lambda t: self._depth_net(t)[0], x)
        disp = disp.float().contiguous()
        return self.model.depth_from_disparity(disp)

    def predict_ego_motion(self, images: torch.Tensor, masks: torch.Tensor | None = None):
        """As :meth:`vo.method.model.Struct2Depth.predict_ego_motion`; float32 out."""
        if self.backend == "onnx" and masks is None:
            x = np.ascontiguousarray(images.detach().cpu().float().numpy())
            T = self._ego_sess.run(["transforms"], {"frames": x})[0]
            return torch.from_numpy(T).to(images.device)
        if self.backend == "onnx":  # masked ego-motion: not in the exported graph
            return self.model.predict_ego_motion(images, masks=masks)
        static = None if masks is None else self.model.static_mask(masks)
        dtype = torch.float32 if self.ego_fp32 else self._dtype
        x = images.to(self.device, dtype)
        if static is not None:
            static = static.to(dtype)
        with torch.no_grad():
            vec = self._run(lambda t: self._ego_net(t, static), x)
        return self.model.ego_net.transforms(vec.float())


def import_onnxruntime():
    """``onnxruntime``, imported with its telemetry off (``ORT_DISABLE_TELEMETRY``, unless the
    environment says otherwise): its import otherwise writes a device id under
    ``~/.cache/Microsoft``, and a vo-run writes nothing outside its run directory and the ONNX
    cache. BackendError where it is not installed."""
    os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
    try:
        import onnxruntime
    except ImportError:
        raise BackendError("--backend onnx needs onnxruntime: pip install "
                           "'struct2depth-vo[onnx]'") from None
    return onnxruntime


def _cached_session(ort, path: Path, so, build, inputs: list[str], output: str):
    """An ONNX Runtime session of the cache file ``path``, written by ``build()`` where it is
    missing, and rebuilt once where it does not load or is not the graph expected (inputs
    ``inputs``, an output ``output``): a truncated, corrupt or foreign file in the cache is
    replaced, never crashed on (the cache holds only files this toolkit wrote)."""
    prov = ["CPUExecutionProvider"]
    for attempt in range(2):
        if attempt or not path.is_file():
            build()
        try:
            sess = ort.InferenceSession(str(path), so, providers=prov)
        except Exception as exc:  # noqa: BLE001  (onnxruntime's errors are bare Exceptions)
            if attempt:
                raise BackendError(f"{path}: ONNX Runtime cannot load the file it just "
                                   f"exported ({exc})") from None
            continue
        names_in = [i.name for i in sess.get_inputs()]
        if names_in == inputs and output in [o.name for o in sess.get_outputs()]:
            return sess
        if attempt:
            raise BackendError(f"{path}: the exported graph has inputs {names_in}, expected "
                               f"{inputs} and an output {output!r}")
    raise AssertionError("unreachable")


def default_onnx_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "struct2depth-vo" / "onnx"


def _state_key(model, size) -> str:
    """A folder name for the exported files of these weights at this size."""
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        if k.startswith(("depth_net.", "ego_net.")):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
    h.update(repr(tuple(size)).encode())
    return f"{h.hexdigest()[:16]}-{size[0]}x{size[1]}"


def export_model_onnx(model, out_dir: Path, size) -> None:
    """depth.onnx and ego_motion.onnx of an in-memory model, with vo.inference.onnx_export's wrappers
    (the same graphs as ``python -m vo.export --onnx``)."""
    from vo.inference.onnx_export import _export, _wrappers

    W, H = size
    out_dir.mkdir(parents=True, exist_ok=True)
    model = copy.deepcopy(model).cpu().eval()
    depth, ego, _ = _wrappers(model)
    with torch.no_grad():
        with atomic_path(out_dir / "depth.onnx", suffix=".onnx") as tmp:
            _export(depth, (torch.rand(2, 3, H, W),), tmp, ["images"], ["depth"])
        with atomic_path(out_dir / "ego_motion.onnx", suffix=".onnx") as tmp:
            _export(ego, (torch.rand(2, 3, 3, H, W),), tmp, ["frames"],
                    ["vectors", "transforms"])


#: The int8 depth net's accuracy gates (``python bench/bench_precision.py --threads 1 --configs
#: torch/fp32,onnx/fp32,onnx/int8 [--checkpoint FILE]``, 416x128, each run's int8 calibrated
#: on 8 of its frames), by the weights and size each was measured on (:func:`_state_key`), with
#: the recipe they were measured with (:func:`int8_recipe_key`), the figures relative to
#: fp32's and their thresholds (:data:`INT8_THRESHOLDS`), and the SHA-256 of the file.
INT8_GATE_RECIPE = "a54cf6e8"
#: depth Abs Rel on the held-out synthetic gate frames within +1 %, 5-frame ATE on 06 / 01
#: within +2 % of fp32's
INT8_THRESHOLDS = {"gate_a Abs Rel": 0.01, "gate_b Abs Rel": 0.01, "06 ATE5": 0.02,
                   "01 ATE5": 0.02}
_INT8_BENCH = "bench/bench_precision.py --configs torch/fp32,onnx/fp32,onnx/int8"
INT8_GATES: dict[str, Gate] = {
    "ff2c803b453d5198-416x128": Gate(
        weights="struct2depth_synth.safetensors",
        sha256="73f1b67205dd460bd7139566a91608e00333b00a216b06ec964994873a8bb472",
        figures={"gate_a Abs Rel": -0.0001, "gate_b Abs Rel": -0.0011, "06 ATE5": -0.0026,
                 "01 ATE5": 0.0008}, thresholds=INT8_THRESHOLDS, measured_with=_INT8_BENCH),
    "4f46217b2df7acc4-416x128": Gate(  # the same encoder, so the same int8 layers
        weights="struct2depth_synth_lite.safetensors",
        sha256="70dbc9ba250065977466bd179afa555dde2d2462e43cfe954e89c5870e6f22b3",
        figures={"gate_a Abs Rel": 0.0003, "gate_b Abs Rel": -0.0002, "06 ATE5": 0.0005,
                 "01 ATE5": 0.0004}, thresholds=INT8_THRESHOLDS, measured_with=_INT8_BENCH),
}
#: the int8 depth net under ``--pose geometric`` against each model's own ONNX Runtime fp32
#: run (``python3 -m bench.bench_lite_geometric``: vo-run on the first 51 frames of 04 / 06 /
#: 01 with ``--camera-height 1.65``, int8 calibrated on 8 of the run's frames): 5-frame ATE
#: within +2 % of fp32's (as :data:`INT8_THRESHOLDS`), path length within +-1 %
INT8_GEOMETRIC_THRESHOLDS = {f"{clip} {what}": bound for clip in ("04", "06", "01")
                             for what, bound in (("5-frame ATE", 0.02),
                                                 ("path length", (-0.01, 0.01)))}
_INT8_GEOMETRIC_BENCH = "bench.bench_lite_geometric (onnx/int8 against onnx/fp32)"
INT8_GEOMETRIC_GATES: dict[str, Gate] = {
    "ff2c803b453d5198-416x128": Gate(
        weights="struct2depth_synth.safetensors",
        sha256="73f1b67205dd460bd7139566a91608e00333b00a216b06ec964994873a8bb472",
        figures={"04 5-frame ATE": 0.0029, "04 path length": -0.0045,
                 "06 5-frame ATE": -0.0146, "06 path length": 0.0088,
                 "01 5-frame ATE": 0.0139, "01 path length": 0.0051},
        thresholds=INT8_GEOMETRIC_THRESHOLDS, measured_with=_INT8_GEOMETRIC_BENCH),
    "4f46217b2df7acc4-416x128": Gate(  # fails: 04's 5-frame ATE +4.6 %, 01's path +1.2 %
        weights="struct2depth_synth_lite.safetensors",
        sha256="70dbc9ba250065977466bd179afa555dde2d2462e43cfe954e89c5870e6f22b3",
        figures={"04 5-frame ATE": 0.0461, "04 path length": -0.0064,
                 "06 5-frame ATE": 0.0195, "06 path length": -0.0006,
                 "01 5-frame ATE": -0.0351, "01 path length": 0.0119},
        thresholds=INT8_GEOMETRIC_THRESHOLDS, measured_with=_INT8_GEOMETRIC_BENCH),
}
#: the int8 gates by ``--pose`` back-end (each measured with that back-end's trajectories)
INT8_GATES_BY_POSE = {"net": INT8_GATES, "geometric": INT8_GEOMETRIC_GATES}
#: the CPU flags of the int8 dot products (ONNX Runtime's MLAS VNNI kernels) the int8 depth net
#: was timed faster than ONNX Runtime fp32 with (1.39x, bench/bench_int8.py --speed); without
#: them (plain AVX2: u8s8 products through vpmaddubsw) it is unmeasured
INT8_FAST_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})


#: The CPU classes vo-run's default inference path is chosen by (:func:`cpu_class`), what
#: tells each apart, and what the default runs there (``vo.cli.run.resolve_inference``; the
#: student: :mod:`vo.inference.lite`), each as measured (``python3 -m bench.bench_cpu_class``)
CPU_CLASSES = {
    "amx": "AMX (amx_bf16): torch fp32, --precision bf16 offered (its gates passed; its speed "
           "there is unmeasured by this toolkit)",
    "avx512_bf16": "native bf16 (avx512_bf16) without AMX: ONNX Runtime measured faster than "
                   "torch fp32 and bf16 (a 2-core AMD EPYC, vo-run 04 end to end), so the "
                   "paths of a CPU without native bf16",
    "vnni": "VNNI (avx512_vnni / avx_vnni) without native bf16: ONNX Runtime, the depth "
            "net's encoder in int8",
    "avx2": "neither: ONNX Runtime fp32",
}


def cpu_class() -> str:
    """This CPU's key of :data:`CPU_CLASSES`: ``amx`` or ``avx512_bf16`` where it has native
    bf16 (:func:`cpu_supports_bf16`), with or without AMX; else ``vnni`` where it has the int8
    dot products (:data:`INT8_FAST_FLAGS`), else ``avx2``."""
    flags = cpu_flags()
    if cpu_supports_bf16():
        return "amx" if "amx_bf16" in flags else "avx512_bf16"
    return "vnni" if flags & INT8_FAST_FLAGS else "avx2"


def int8_gate(model, size, pose: str = "net") -> Gate | None:
    """The int8 gate record of ``model``'s weights at ``size`` for ``--pose`` ``pose``
    (:data:`INT8_GATES_BY_POSE`), or None."""
    return INT8_GATES_BY_POSE.get(pose, {}).get(_state_key(model, tuple(size)))


def int8_default_refused(model, size, pose: str = "net") -> str | None:
    """Why the int8 depth net is not a default for ``model`` at ``size`` with ``--pose``
    ``pose`` on this CPU, or None where it is (its gate for that pose passed for these very
    weights, size and recipe, and the CPU has the kernels it was timed with)."""
    if int8_recipe_key() != INT8_GATE_RECIPE:
        return "the int8 recipe is not the one its gates were measured with"
    if not cpu_flags() & INT8_FAST_FLAGS:
        return ("this CPU has no VNNI (avx512_vnni / avx_vnni): int8 was measured faster than "
                "fp32 only with it")
    gate = int8_gate(model, size, pose)
    if gate is None:
        gates = INT8_GATES_BY_POSE.get(pose, {})
        if not gates:
            return f"it has no accuracy gate for --pose {pose}"
        names = " and ".join(sorted({g.weights for g in gates.values()}))
        return (f"its --pose {pose} gate was measured with the weights of {names} at 416x128 "
                "only")
    if not gate.passed:
        return (f"its --pose {pose} accuracy gate with {gate.weights} did not pass (failing "
                f"{', '.join(gate.failing())})")
    return None


def inference_model(model, backend: str = "torch", precision: str = "fp32",
                    device: str = "cpu", **kwargs):
    """An :class:`InferenceModel` of ``model`` (batch norm folded even in fp32)."""
    return InferenceModel(model, backend=backend, precision=precision, device=device, **kwargs)
