"""Which checkpoint a default ``vo-run`` loads (issue 25): the shipped model, or on a CPU without
AMX the depth net distilled from it (:mod:`vo.training.distill`), where that student passed
the validation gates of the run's pose back-end.

The student (:data:`LITE_CHECKPOINT`, beside the shipped file) is the shipped model with a
slimmer depth net: the shipped encoder exactly, its decoder at half the channels (1.13 GFLOP
at 416x128 against 3.12, the whole net 4.98 against 6.97; the same ego- and object-motion
nets), distilled by
``vo-distill --width 1 --decoder-width 0.5`` (``scripts/distill.sh``). It is the default only
where all of these hold, each because the gate was measured so:
no ``--checkpoint`` (a user's choice is kept), no ``--backend`` / ``--precision`` (the default
inference path), ``--mode baseline``, the CPU (not CUDA) without AMX (with it, bf16 is the fast
path and the defaults stay the teacher's; native bf16 without AMX, ``avx512_bf16``, was
measured slower than ONNX Runtime: ``bench/bench_cpu_class.py``), ``--size`` the
checkpoints' 416x128, the file present, and a gate for the run's ``--pose`` back-end
(:data:`LITE_GATES`: ``net``, the ego-motion network, and ``geometric``, tracked corners scaled
by the depth) that passed (its ``passed`` computed from its figures and thresholds,
:class:`vo.inference.gates.Gate`) on the very file that is there (its SHA-256), and in a
metric run (``--camera-height``) the metric gate of that back-end too where its own was not
measured in metres (:data:`LITE_METRIC_GATES`). Otherwise the shipped model, and
:func:`choose_checkpoint`'s reason says why; ``vo-run`` records it in run.json's
``config.inference.model``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vo.inference.gates import Gate

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED_CHECKPOINT = CHECKPOINTS / "struct2depth_synth.safetensors"
LITE_CHECKPOINT = CHECKPOINTS / "struct2depth_synth_lite.safetensors"
LITE_SIZE = (416, 128)

#: the student's validation against the teacher in baseline mode with ``--pose net``
#: (``python3 -m bench.bench_lite --skip speed``, torch fp32, 416x128): figures relative to the
#: teacher's; thresholds Abs Rel within +1 %, 5-frame ATE within +2 %; ``sha256`` the file it
#: was measured on.
LITE_GATE = Gate(
    figures={"synthetic test1 Abs Rel": -0.029, "test2 Abs Rel": -0.014,
             "drive 0005 Abs Rel": -0.057, "04 5-frame ATE": 0.009},
    thresholds={"synthetic test1 Abs Rel": 0.01, "test2 Abs Rel": 0.01,
                "drive 0005 Abs Rel": 0.01, "04 5-frame ATE": 0.02},
    sha256="70dbc9ba250065977466bd179afa555dde2d2462e43cfe954e89c5870e6f22b3",
    weights=LITE_CHECKPOINT.name, measured_with="bench/bench_lite.py --skip speed (torch fp32)")

#: the thresholds of the student under ``--pose geometric`` (the first 51 frames of 04 / 06 /
#: 01, ``--camera-height 1.65``): 5-frame ATE within +3 % of the teacher's, the estimated path
#: length within +-1 %
LITE_GEOMETRIC_THRESHOLDS = {f"{clip} {what}": bound for clip in ("04", "06", "01")
                             for what, bound in (("5-frame ATE", 0.03),
                                                 ("path length", (-0.01, 0.01)))}

#: the student under ``--pose geometric`` against the teacher (``python
#: bench/bench_lite_geometric.py``: vo-run on the first 51 frames of 04 / 06 / 01 with
#: ``--camera-height 1.65``, on both paths a default run of the student takes, ONNX Runtime
#: with the encoder in int8 and ONNX Runtime fp32; each figure the worse of the two). It fails:
#: 04's 5-frame ATE with int8 is +4.3 % of the teacher's (fp32 -0.0 %; 06 -0.5 / -3.8 %, 01
#: -3.4 / +1.5 %; path lengths -0.5 / -0.3 / +0.6 % at worst), so ``--pose geometric`` keeps
#: the teacher.
LITE_GEOMETRIC_GATE = Gate(
    figures={"04 5-frame ATE": 0.0431, "04 path length": -0.0051, "06 5-frame ATE": -0.005,
             "06 path length": 0.0064, "01 5-frame ATE": 0.0152, "01 path length": -0.0035},
    thresholds=LITE_GEOMETRIC_THRESHOLDS,
    sha256="70dbc9ba250065977466bd179afa555dde2d2462e43cfe954e89c5870e6f22b3",
    weights=LITE_CHECKPOINT.name,
    measured_with="bench/bench_lite_geometric.py (onnx/int8 and onnx/fp32, the worse of each)")

#: the thresholds of the student's metric runs with ``--pose net`` (``--camera-height 1.65``,
#: the first 51 frames of 04 / 06 / 01): 5-frame ATE within +2 % of the teacher's (as
#: :data:`LITE_GATE`), the path length in metres within +-1 %
LITE_METRIC_THRESHOLDS = {f"{clip} {what}": bound for clip in ("04", "06", "01")
                          for what, bound in (("5-frame ATE", 0.02),
                                              ("path length", (-0.01, 0.01)))}

#: the student in metric runs with ``--pose net`` against the teacher (``python3 -m
#: bench.bench_lite_geometric --pose net``, both ONNX Runtime paths, each figure the worse):
#: its 5-frame ATE is within the gate (+0.9 / -0.5 / -0.2 %), but its path length in metres
#: is 6.7 % shorter than the teacher's on 04 (-1.8 % on 06, -1.2 % on 01), so ``--pose net
#: --camera-height`` keeps the teacher.
LITE_NET_METRIC_GATE = Gate(
    figures={"04 5-frame ATE": 0.0087, "04 path length": -0.0666, "06 5-frame ATE": -0.0052,
             "06 path length": -0.0184, "01 5-frame ATE": -0.0023, "01 path length": -0.012},
    thresholds=LITE_METRIC_THRESHOLDS,
    sha256="70dbc9ba250065977466bd179afa555dde2d2462e43cfe954e89c5870e6f22b3",
    weights=LITE_CHECKPOINT.name,
    measured_with="bench.bench_lite_geometric --pose net (onnx/int8 and onnx/fp32, the worse "
                  "of each)")

#: the gate that decides the student for each ``--pose`` back-end
LITE_GATES: dict[str, Gate] = {"net": LITE_GATE, "geometric": LITE_GEOMETRIC_GATE}
#: the further gate of a metric run (``--camera-height``) for each ``--pose`` whose own gate
#: was not measured in metres (the geometric one was)
LITE_METRIC_GATES: dict[str, Gate] = {"net": LITE_NET_METRIC_GATE}


def _sha256(path: Path) -> str:
    from rundir.outputs import sha256_file

    return sha256_file(path)


@dataclass(frozen=True)
class CheckpointRequest:
    """What a vo-run asks of :func:`choose_checkpoint`: its ``--mode``, its device, ``--size``
    (None: not given), whether ``--backend`` / ``--precision`` were given (``inference_flags``),
    ``native_bf16`` (whether bf16 is this CPU's fast path, None: ask the CPU), ``pose``: the
    run's ``--pose`` back-end, and ``metric``: whether the run is in metres
    (``--camera-height``)."""

    mode: str
    device: str
    size: tuple[int, int] | None = None
    inference_flags: bool = False
    native_bf16: bool | None = None
    pose: str = "net"
    metric: bool = False


def choose_checkpoint(checkpoint: str | None, request: CheckpointRequest, *,
                      lite: Path | None = None, gate: Gate | None = None) -> tuple[Path, str]:
    """``(checkpoint path, why)`` of a vo-run (see the module docstring). ``request.pose``: the
    run's ``--pose`` back-end, whose gate decides (:data:`LITE_GATES`), and ``request.metric``:
    whether the run is in metres (``--camera-height``), which adds :data:`LITE_METRIC_GATES`'
    gate of ``pose``; ``request.native_bf16``: whether bf16 is this CPU's fast path, None: ask
    the CPU (:func:`vo.inference.backends.cpu_class` ``amx``: native bf16 without AMX was
    measured slower than the student on ONNX Runtime, so it counts as without); ``lite`` /
    ``gate``: the student file and the one gate record to decide by (tests pass their own)."""
    mode, device, size = request.mode, request.device, request.size
    inference_flags, native_bf16 = request.inference_flags, request.native_bf16
    pose, metric = request.pose, request.metric
    if checkpoint:
        return Path(checkpoint), "--checkpoint"
    lite = LITE_CHECKPOINT if lite is None else Path(lite)
    shipped = "default: the shipped model"
    if inference_flags:
        return SHIPPED_CHECKPOINT, shipped + " (--backend / --precision given)"
    if mode != "baseline":
        return SHIPPED_CHECKPOINT, shipped + f" (--mode {mode}: the student is gated in " \
                                             "baseline mode only)"
    if device != "cpu":
        return SHIPPED_CHECKPOINT, shipped + f" (on {device})"
    if native_bf16 is None:
        from vo.inference.backends import cpu_class

        native_bf16 = cpu_class() == "amx"
    if native_bf16:
        return SHIPPED_CHECKPOINT, shipped + " (a CPU with AMX: native bf16 is its fast path)"
    if size is not None and tuple(size) != LITE_SIZE:
        return SHIPPED_CHECKPOINT, shipped + (f" (--size {size[0]}x{size[1]}: the student "
                                              f"is gated at {LITE_SIZE[0]}x{LITE_SIZE[1]})")
    if not lite.is_file():
        return SHIPPED_CHECKPOINT, shipped + f" (no distilled student {lite.name})"
    gates = [(f"--pose {pose}", LITE_GATES.get(pose) if gate is None else gate)]
    if metric and gate is None and pose in LITE_METRIC_GATES:
        gates.append((f"--pose {pose} --camera-height", LITE_METRIC_GATES[pose]))
    sha = None
    for what, g in gates:
        why = _refused(g, what, lite)
        if why is None and g.sha256 != (sha := sha or _sha256(lite)):
            why = f"{lite.name} is not the file that passed the {what} gate: its SHA-256 differs"
        if why is not None:
            return SHIPPED_CHECKPOINT, f"{shipped} ({why})"
    return lite, (f"default: the distilled student {lite.name} on a CPU without AMX "
                  f"(the shipped encoder, a decoder of half the channels: 71 % of the depth "
                  f"net's arithmetic; its {' and '.join(w for w, _ in gates)} validation "
                  f"against the shipped model: {'; '.join(g.describe() for _, g in gates)})")


def _refused(gate: Gate | None, what: str, lite: Path) -> str | None:
    """Why ``gate`` (the gate of ``what``) keeps the shipped model, or None where it passed."""
    if gate is None:
        return (f"the distilled student {lite.name} has no gate for {what}; --checkpoint "
                f"{lite.name} runs it")
    if not gate.passed:
        return (f"the distilled student {lite.name} did not pass its {what} validation gate "
                f"against the shipped model, failing {', '.join(gate.failing())}; --checkpoint "
                f"{lite.name} runs it")
    return None
