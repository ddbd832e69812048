"""``vo-run``: depth, ego-motion and object motion over a whole sequence, into a run directory.

The command line: flags, checks, the checkpoint and the sequence; the engine (streaming, the
pair-motion choice, the scale chain, objects, the manifest) is :mod:`vo.inference.engine`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rundir.outputs import sha256_file
from vo.cli.run_report import report
from vo.common.paths import resolve_data_root
from vo.data.kitti import SequenceError
from vo.data.preprocess import parse_size
from vo.inference import options as opts
from vo.inference.checks import MODES, RunError, check_camera_height, parse_frames
from vo.inference.engine import run_sequence
from vo.inference.lite import LITE_CHECKPOINT, SHIPPED_CHECKPOINT

#: --window's default: pair by pair (0). The window was measured on the tuning clips (04, raw
#: drive 0005) at 3 keyframes: Sim(3) ATE 0.101 -> 0.064 m and 0.156 -> 0.144 m, but 04's
#: 5-frame ATE 0.0069 -> 0.0079 (bench/bench_pose.py, docs/pose.md): not better everywhere
DEFAULT_WINDOW = 0


def build_parser() -> argparse.ArgumentParser:
    """vo-run's flags, by group (docs/architecture.md lists where each is handled)."""
    p = argparse.ArgumentParser(
        prog="vo-run",
        description="Run the struct2depth networks over a sequence: depth for every frame, "
                    "ego-motion for every pair, object motions when masks exist; writes a run "
                    "directory and prints the ATE when ground truth exists. "
                    "`vo-run demo` generates the synthetic demo sequence and uses the shipped "
                    "checkpoint.")
    for add in (_add_input_flags, _add_pose_flags, _add_scale_flags, _add_refine_flags,
                _add_output_flags, _add_inference_flags):
        add(p)
    return p


def _add_input_flags(p: argparse.ArgumentParser) -> None:
    """The sequence, the checkpoint, the mode, frames, size, --out, batch, device and the
    input's format and intrinsics."""
    p.add_argument("sequence", help="sequence name under DATA_ROOT/sequences (e.g. 09), 'demo', "
                   "or a video file (.mp4/.avi/.mov: --format video is then implied)")
    p.add_argument("--data-root", help="KITTI-layout data root (default: $VO_DATA_ROOT or the "
                   "repository's sequences/ folder)")
    p.add_argument("--checkpoint", help=f"model checkpoint (default: the shipped "
                   f"{SHIPPED_CHECKPOINT.name}; in baseline mode on a CPU without AMX "
                   f"its distilled student {LITE_CHECKPOINT.name} where that passed its "
                   "validation gate: vo.inference.lite)")
    p.add_argument("--mode", default="baseline", choices=MODES,
                   help="baseline: depth + ego-motion; motion: + object motion (needs masks); "
                        "refine: online refinement; motion+refine: both (default baseline)")
    p.add_argument("--frames", help="A:B frame range (B exclusive); for a video, source frame "
                   "numbers, applied before --every/--fps")
    p.add_argument("--size", help="network input WxH (default: the checkpoint's)")
    p.add_argument("--out", help="run directory (default: runs/SEQ-MODE)")
    p.add_argument("--batch", type=int, default=4,
                   help="triplets per forward pass in plain modes (default 4: on 2 CPU cores "
                        "1.5x the frames/s of 1; refinement runs one triplet at a time)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                   help="where the networks run (default auto: GPU if present)")
    p.add_argument("--format", default="kitti",
                   choices=("kitti", "kitti-raw", "cityscapes", "folder", "video"),
                   help="data layout of --data-root (see docs/datasets.md); video: SEQUENCE is "
                        "a video file (or a file under --data-root)")
    from vo.data.intrinsics import add_footage_flags

    add_footage_flags(p)
    p.add_argument("--camera", type=int, help="camera index (default: 2 if present, else 0)")

def _add_pose_flags(p: argparse.ArgumentParser) -> None:
    """Where each pair's ego-motion and each object's motion come from."""
    p.add_argument("--pair-motion", default="mean", choices=("mean", "forward", "backward"),
                   help="which of the two overlapping 3-frame estimates of a pair to use")
    p.add_argument("--pose", default="geometric", choices=("net", "geometric"),
                   help="where each pair's ego-motion comes from: geometric (default), tracked "
                        "corners at the native resolution and the network's depth (essential "
                        "matrix scaled by depth and tracks, PnP where parallax is small, moving "
                        "objects' masks left out; the network's motion where geometry fails: "
                        "vo.inference.geometric); net, the paper's ego-motion network (the "
                        "faithful reproduction of struct2depth)")
    p.add_argument("--pose-refine", type=int, default=0, metavar="STEPS",
                   help="refine each pair's motion (after --pose) by STEPS Gauss-Newton steps "
                        "of direct photometric alignment on the network's depth, the network "
                        "untouched; a pair whose loss does not decrease keeps its motion "
                        "(default 0: off; vo.inference.pose_refine)")
    p.add_argument("--pose-refine-dof", default="se3", choices=("se3", "so3"),
                   help="what --pose-refine adjusts: se3, rotation and translation (default); "
                        "so3, the rotation only (the translation kept as --pose gave it)")
    p.add_argument("--pose-method", default="auto", choices=("auto", "essential", "pnp"),
                   help="--pose geometric's solver (default auto: essential matrix where the "
                        "parallax allows, else PnP)")
    p.add_argument("--window", type=int, default=None, metavar="N",
                   help="--pose geometric: bundle-adjust the poses and the tracked corners over a "
                        "sliding window of N keyframes (0: pair by pair; default "
                        f"{DEFAULT_WINDOW}; vo.inference.window, docs/pose.md)")
    p.add_argument("--object-motion", default="net", choices=("net", "geometric"),
                   help="motion modes: where each object's motion comes from: net, the "
                        "object-motion network (default); geometric, corners tracked inside "
                        "the object's mask and the network's depth (PnP), composed with the "
                        "run's ego-motion; the network's motion where too few corners or "
                        "inliers, or where it fits the corners already (vo.inference.geometric_objects)")

def _add_scale_flags(p: argparse.ArgumentParser) -> None:
    """The run's unit: the scale chain and the camera height."""
    p.add_argument("--scale-chain", default="auto", choices=("auto", "ground", "depth", "none"),
                   help="bring every frame's depth and motion into the first frame's unit: "
                        "depth: by the depth-warp ratio chain (vo.inference.scale; drifts where the "
                        "network's depth is inconsistent); ground: that chain anchored to the "
                        "camera's height above the road (road footage; frames without a ground "
                        "plane take the chain alone); none: each triplet's own unit; auto: "
                        "ground when the model's depth is mean-normalised, else none")
    p.add_argument("--camera-height", type=float, metavar="METRES",
                   help="the camera's height above the road in metres (KITTI: 1.65): write "
                        "the run in metres, the ground-anchored chain's unit set by it (road "
                        "footage; run.json units.metric says whether a ground plane was found; "
                        "score with vo-eval traj --align se3)")

def _add_refine_flags(p: argparse.ArgumentParser) -> None:
    """Online refinement (--mode refine): steps, rate, continuous, guards and cost."""
    p.add_argument("--refine-steps", type=int, default=20,
                   help="Adam steps of online refinement per triplet (default 20, the paper's)")
    p.add_argument("--refine-lr", type=float, default=1e-4,
                   help="learning rate of online refinement (default 1e-4)")
    p.add_argument("--refine-continuous", action="store_true",
                   help="carry adapted weights from triplet to triplet (fewer steps each)")
    p.add_argument("--refine-continuous-steps", type=int, default=5,
                   help="steps per triplet with --refine-continuous (default 5)")
    p.add_argument("--refine-small-motion", choices=("relative", "absolute"), default="relative",
                   help="keep the unrefined prediction when the refined translation is below "
                        "--refine-min-translation: relative to the median depth (default) or "
                        "absolute (the original, with 0.01)")
    p.add_argument("--refine-min-translation", type=float,
                   help="threshold of that test (default 0.001 relative, 0.01 absolute)")
    p.add_argument("--refine-adapt-scale", type=float, default=1.0, metavar="F",
                   help="run the refinement's adaptation steps on the triplet resized by F "
                        "(0.5: a quarter of the pixels); predictions stay at --size (default 1)")
    p.add_argument("--refine-loss-scales", type=int, metavar="N",
                   help="adaptation loss over the finest N disparity scales only (default: 2 "
                        "with --refine-continuous, all of them per triplet, as the paper)")
    p.add_argument("--refine-precision", default="auto", choices=("auto", "fp32", "bf16"),
                   help="the depth net of the adaptation steps in bf16 autocast (weights and "
                        "Adam stay fp32); auto: bf16 with --refine-continuous on a CPU with "
                        "native bf16, else fp32")
    p.add_argument("--refine-freeze-encoder", action="store_true",
                   help="adapt the depth decoder and the motion nets only, not the depth "
                        "encoder (cheaper backward pass)")

def _add_output_flags(p: argparse.ArgumentParser) -> None:
    """What happens with the run directory: overwrite, a recording, the ATE table."""
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument("--rerun", action="store_true", help="also write a Rerun recording (vo-viz)")
    p.add_argument("--no-eval", action="store_true", help="skip the ATE table at the end")

def _add_inference_flags(p: argparse.ArgumentParser) -> None:
    """How the networks run: threads, backend, precision, id alignment, pipeline."""
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--backend", choices=("torch", "onnx"),
                   help="plain modes: run the networks with torch (batch norm folded) or ONNX "
                        "Runtime (see vo.inference.backends). Default, with neither --backend nor "
                        "--precision: onnx fp32 in baseline mode on a CPU without native "
                        "bfloat16 where onnxruntime is installed (faster, same depth within "
                        "~1e-4), else torch fp32; run.json config.inference says which and why")
    p.add_argument("--precision", choices=("fp32", "bf16", "int8"),
                   help="plain modes: fp32 (default); bf16 (torch, CPUs with native bfloat16 "
                        "or CUDA autocast); int8 (onnx: static quantisation of the depth net, "
                        "calibrated on the run's frames; approximate: with the shipped 416x128 "
                        "checkpoint its depth is ~8-13%% off fp32's Abs Rel, bf16 < 1%%)")
    p.add_argument("--id-alignment", default="auto", choices=("auto", "iou", "ids"),
                   help="motion modes: match each triplet's instance ids by IoU (struct2depth's "
                        "greedy matching, for per-frame ids) or trust stored ids (stable "
                        "across the sequence); default: what the checkpoint was trained with")
    pipe = p.add_mutually_exclusive_group()
    pipe.add_argument("--pipeline", dest="pipeline", action="store_const", const=True,
                      default="auto", help="read and write on their own threads (default: "
                      "only where torch's threads leave a CPU core free, or on a GPU)")
    pipe.add_argument("--no-pipeline", dest="pipeline", action="store_const", const=False,
                      help="read and write in the main loop (no reader/writer threads)")


# Numeric flags of vo-run and their ranges (vo.common.validate): refused, never clamped.
RUN_FLAG_RULES = {
    "batch": {"minimum": 1, "integer": True},
    "threads": {"minimum": 1, "integer": True},
    "refine_steps": {"minimum": 1, "integer": True},
    "pose_refine": {"minimum": 0, "maximum": 50, "integer": True},
    "window": {"minimum": 0, "maximum": 50, "integer": True},
    "refine_lr": {"above": 0},
    "refine_continuous_steps": {"minimum": 1, "integer": True},
    "refine_min_translation": {"minimum": 0},
    "refine_adapt_scale": {"minimum": 0.1, "maximum": 1},
    "refine_loss_scales": {"minimum": 1, "maximum": 4, "integer": True},
    "fps": {"above": 0},
    "fov": {"above": 0, "maximum": 179},
    "every": {"minimum": 1, "integer": True},
    "camera": {"minimum": 0, "maximum": 3, "integer": True},
}


def validate_args(args) -> None:
    """Refuse out-of-range flags before anything is read or written (RunError names it)."""
    from vo.common.validate import FlagError, check_args
    from vo.data.preprocess import parse_size

    try:
        check_args(vars(args), RUN_FLAG_RULES)
    except FlagError as exc:
        raise RunError(str(exc)) from None
    if getattr(args, "window", None) == 1:
        raise RunError("--window must be 0 (pair by pair) or at least 2 keyframes, got 1")
    if getattr(args, "window", None) and getattr(args, "pose", "geometric") != "geometric":
        raise RunError(f"--window {args.window} adjusts the geometric back-end's tracks: it "
                       f"needs --pose geometric, got --pose {args.pose}")
    if getattr(args, "pose_method", "auto") != "auto" and getattr(args, "pose",
                                                                   "geometric") != "geometric":
        raise RunError(f"--pose-method {args.pose_method} picks the geometric back-end's solver: "
                       f"it needs --pose geometric, got --pose {args.pose}")
    if getattr(args, "camera_height", None) is not None:
        check_camera_height(args.camera_height, getattr(args, "scale_chain", "auto"))
    if getattr(args, "size", None):
        try:
            from vo.data.preprocess import check_size_memory

            check_size_memory(parse_size(args.size), getattr(args, "batch", 1) or 1)
        except ValueError as exc:
            raise RunError(str(exc) if str(exc).startswith("--size") else f"--size: {exc}") from None
    if getattr(args, "device", None) == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise RunError("--device cuda: no CUDA device is available to this torch "
                           f"({torch.__version__}); use --device cpu or auto")


def _assume(seq, note: str) -> None:
    """Warn of an assumption as vo-run warns of the sequence's, and record it in run.json."""
    print(f"vo-run: warning: {note}", file=sys.stderr)
    if getattr(seq, "assumptions", None) is None:
        seq.assumptions = []
    seq.assumptions.append(note)


def refine_cost_options(args, device: str) -> tuple[int | None, str]:
    """``(loss_scales, adapt_precision)`` of the refinement from the flags and their defaults.

    Continuous refinement adapts over the 2 finest scales in bf16 where the CPU has it: on the
    real clips at 416x128 that cost 2.1-2.5x less a triplet than the 4 scales in fp32 at the
    same 5-frame ATE (06 +4 %, 01 +0.1 %, within the few % that rounding-level changes move
    it; ``bench/bench_refine.py``, README). Per-triplet refinement keeps the paper's 4 scales
    and fp32. An explicit ``bf16`` on a CPU without native bf16 is refused (it would be
    emulated, several times slower)."""
    from vo.inference.backends import cpu_supports_bf16

    loss_scales = args.refine_loss_scales
    if loss_scales is None and args.refine_continuous:
        loss_scales = 2
    precision = args.refine_precision
    native = device == "cpu" and cpu_supports_bf16()
    if precision == "auto":
        precision = "bf16" if args.refine_continuous and native else "fp32"
    elif precision == "bf16" and device == "cpu" and not native:
        raise RunError("--refine-precision bf16: this CPU has no native bfloat16 "
                       "(avx512_bf16 / amx_bf16); use fp32 (or auto)")
    return loss_scales, precision


def _window_config(args):
    """--window's configuration (None: pair by pair, and for --pose net)."""
    size = DEFAULT_WINDOW if args.window is None else args.window
    if args.pose != "geometric" or size == 0:
        return None
    from vo.inference.window import WindowConfig

    return WindowConfig(size=size)


def _geometric_config(args):
    """--pose geometric's configuration from the flags (None for --pose net)."""
    if args.pose != "geometric":
        return None
    from vo.inference.geometric import GeometricConfig

    return GeometricConfig(method=args.pose_method)


def main(argv: list[str] | None = None) -> int:
    from vo.common.validate import glue_dash_values

    args = build_parser().parse_args(glue_dash_values(argv, ("--frames",)))
    from rundir.command import run_command

    def body() -> int:
        validate_args(args)
        return _main(args)

    # ValueError: bad values met past the checks (--K abc, a checkpoint, ...); a full or
    # read-only disk (OSError): the partial run directory is removed
    return run_command("vo-run", body, (RunError, SequenceError, FileExistsError, ValueError),
                       interrupted="interrupted; no run directory was written (the partial "
                                   "one is removed)")


def resolve_inference(args, device: str, model=None, size=None) -> tuple[str, str, str]:
    """``(backend, precision, why)`` of the run's networks: the flags where either is given
    (the other then defaults to torch / fp32, as before), else the fastest path that passes
    the accuracy gates for this CPU (issue 25; ``bench/bench_fp32_paths.py``,
    ``bench/bench_int8.py``, ``bench/bench_cpu_class.py``): in baseline mode on a CPU without
    AMX (:func:`vo.inference.backends.cpu_class`: native bf16 without AMX measured slower than
    ONNX Runtime, so it runs what a CPU without native bf16 runs), ONNX Runtime with
    the depth net's encoder in int8 where :func:`vo.inference.backends.int8_default_refused`
    has nothing against it for ``model`` at ``size``, else ONNX Runtime fp32 (its NCHWc
    convolutions beat torch's oneDNN fp32 there, depth within ~1e-4 relative); torch fp32
    otherwise."""
    if args.backend is not None or args.precision is not None:
        return args.backend or "torch", args.precision or "fp32", "flags"
    if "refine" in args.mode:
        return "torch", "fp32", "default: refinement adapts the float32 torch weights"
    if args.mode != "baseline":
        return "torch", "fp32", ("default: the exported ONNX graphs take no instance masks "
                                 "(--mode motion)")
    if device != "cpu":
        return "torch", "fp32", f"default: torch on {device}"
    from vo.inference.backends import cpu_class

    cls = cpu_class()  # vo.inference.backends.CPU_CLASSES; run.json's inference.cpu_class
    if cls == "amx":
        return "torch", "fp32", ("default: torch fp32 (a CPU with AMX: --precision bf16 is "
                                 "faster, approximate)")
    cpu = ("a CPU without native bf16" if cls in ("vnni", "avx2") else "a CPU with native "
           "bf16 but no AMX (ONNX Runtime measured faster there than torch fp32 or bf16)")
    from importlib.util import find_spec

    if find_spec("onnx") is None or find_spec("onnxruntime") is None:  # found, not imported
        return "torch", "fp32", (f"default: torch fp32 ({cpu}; ONNX Runtime fp32 would be "
                                 "faster: pip install 'struct2depth-vo[onnx]')")
    from vo.inference.backends import int8_default_refused, int8_gate

    pose = getattr(args, "pose", "net")
    refused = "no model given" if model is None else int8_default_refused(model, size, pose)
    if refused is None:
        gate = int8_gate(model, size, pose)
        figures = ", ".join(f"{k} {v:+.2%}" for k, v in gate.figures.items())
        return "onnx", "int8", ("default: ONNX Runtime, the depth net's encoder in int8, on "
                                f"{cpu} and with VNNI (faster than fp32 there; "
                                f"its --pose {pose} accuracy gate against fp32: {figures}; "
                                "--backend onnx --precision fp32 for fp32)")
    return "onnx", "fp32", (f"default: ONNX Runtime fp32 on {cpu} (faster "
                            "than torch fp32 there, the same depth within ~1e-4 relative; "
                            f"--backend torch for torch; not int8: {refused})")


def glue_threads() -> str:
    """Every network of a baseline run on ONNX Runtime (its own pool, sized by ``--threads``):
    torch is left with the work between them (stacking and converting frames, small SE(3)
    products), on one thread, and says so for run.json. Two torch threads stalled on each
    other's barriers there for copies of a few MB; with one (and the reader and writer threads
    that ``--pipeline auto`` then turns on) vo-run 04 ran 1.3x faster end to end on 2 loaded
    cores (AVX2 cap), the same files (issue 25)."""
    import torch

    torch.set_num_threads(1)
    return ("1: the networks run on ONNX Runtime's onnx_threads; torch only stacks and "
            "converts frames between them")


def _open_input(args):
    """``(data_root, seq, frames)``: the sequence the flags name (the demo generated if
    missing), its warnings printed, the run's frame range."""
    data_root = resolve_data_root(args.data_root)
    if args.sequence == "demo":
        from vo.synth import ensure_demo

        ensure_demo(data_root)
    from vo.data.intrinsics import FootageOptions
    from vo.inference.footage import RunInput, open_run_input

    footage = FootageOptions(K=args.K, calib=args.calib, fov=args.fov, fps=args.fps,
                             every=args.every, frames=args.frames)
    seq, subsampled = open_run_input(
        RunInput(args.sequence, args.format, args.camera, args.size, footage), data_root)
    for note in getattr(seq, "assumptions", None) or []:  # also recorded in run.json
        print(f"vo-run: warning: {note}", file=sys.stderr)
    frames = parse_frames(None if subsampled else args.frames, len(seq), seq.name)
    return data_root, seq, frames


def _load_checkpoint(args, device: str):
    """``(path, model, config, info, size, why)`` of ``--checkpoint`` (default: the shipped one,
    or its distilled student where :mod:`vo.inference.lite` picks it; ``why`` says which);
    ``--size`` or the size it was trained at; motion modes need a motion-mode checkpoint."""
    from vo.inference.lite import CheckpointRequest, choose_checkpoint
    from vo.method.checkpoint import CheckpointError, load_model

    ckpt, why = choose_checkpoint(args.checkpoint, CheckpointRequest(
        mode=args.mode, device=device, size=parse_size(args.size) if args.size else None,
        inference_flags=args.backend is not None or args.precision is not None,
        pose=args.pose, metric=args.camera_height is not None))
    if not ckpt.is_file():
        raise RunError(f"checkpoint {ckpt} not found")
    try:
        model, cfg, info = load_model(ckpt, device=device)
    except CheckpointError as exc:
        raise RunError(str(exc)) from None
    model_cfg = cfg.get("model", {})
    trained_size = cfg.get("data", {}).get("size", (416, 128))
    size = parse_size(args.size) if args.size else tuple(trained_size)
    if args.mode.startswith("motion") and model_cfg.get("mode") != "motion":
        raise RunError(f"--mode {args.mode} needs a checkpoint trained in motion mode; {ckpt} "
                       f"was trained in {model_cfg.get('mode')!r} mode")
    return ckpt, model, cfg, info, size, why


def _out_dir(args, seq, data_root: Path) -> Path:
    """``--out`` (default runs/SEQ-MODE), refused before any work where it would destroy the
    input or a user's folder."""
    out = Path(args.out) if args.out else Path("runs") / f"{seq.name}-{args.mode.replace('+', '_')}"
    from rundir import check_out_dir

    check_out_dir(out, args.overwrite, protect=(data_root, getattr(seq, "path", None),
                                                getattr(seq, "image_dir", None)))
    return out


def refine_config(args, device: str):
    """The online refinement's :class:`~vo.inference.refine.RefineConfig` from ``--refine-*``."""
    from vo.inference.refine import RefineConfig

    min_t = args.refine_min_translation
    if min_t is None:
        min_t = 0.001 if args.refine_small_motion == "relative" else 0.01
    loss_scales, refine_precision = refine_cost_options(args, device)
    return RefineConfig(steps=args.refine_steps, lr=args.refine_lr,
                        continuous=args.refine_continuous,
                        continuous_steps=args.refine_continuous_steps,
                        small_motion=args.refine_small_motion, min_translation=min_t,
                        adapt_scale=args.refine_adapt_scale,
                        loss_scales=loss_scales,
                        adapt_precision=refine_precision,
                        freeze_depth_encoder=args.refine_freeze_encoder)


def _run_model(args, seq, model, device: str, size, frames):
    """``(model, inference)``: the networks as ``--backend``/``--precision`` run them (plain
    modes; refinement adapts the torch weights themselves) and run.json's ``inference``."""
    backend, precision, chosen = resolve_inference(args, device, model, size)
    if "refine" in args.mode:
        if backend != "torch" or precision != "fp32":
            raise RunError(f"--mode {args.mode} adapts the float32 torch weights: --backend "
                           "torch --precision fp32 only (see the --refine-* options)")
        return model, {"backend": "torch", "precision": "fp32", "wrapped": False,
                       "chosen": chosen}
    from vo.inference.backends import BackendError, inference_model
    from vo.inference.int8 import calibration_frames

    calib = None
    if backend == "onnx" and precision == "int8":
        calib = calibration_frames(seq, size, frames)
    try:
        run_model = inference_model(model, backend, precision, device=device,
                                    calibration=calib, size=tuple(size))
    except BackendError as exc:
        raise RunError(str(exc)) from None
    inference = {**run_model.describe(), "wrapped": True, "chosen": chosen}
    if backend == "onnx" and args.mode == "baseline":
        inference["torch_threads"] = glue_threads()
    for note in run_model.assumptions:
        _assume(seq, note)
    if backend == "onnx" and args.mode == "motion":
        _assume(seq, "--backend onnx --mode motion: depth runs on ONNX Runtime, but the "
                     "masked ego-motion and the object motion run on torch (fp32): the "
                     "exported graphs do not take instance masks")
    return run_model, inference


def run_options(args, *, size, frames, device: str, refine, checkpoint_info: dict,
                config: dict, data_root: Path) -> opts.RunOptions:
    """The engine's :class:`~vo.inference.options.RunOptions` from vo-run's flags and what
    :func:`_main` resolved (size, frames, device, the refinement, the checkpoint, run.json's
    config with ``inference``)."""
    id_alignment = args.id_alignment
    if id_alignment == "auto":  # what training saw (vo.training.train_config's default is iou)
        id_alignment = config.get("data", {}).get("id_alignment") or "iou"
    return opts.RunOptions(
        inference=opts.InferenceOptions(mode=args.mode, size=size, frames=frames,
                                        batch=max(1, args.batch), device=device,
                                        pipeline=args.pipeline, refine=refine),
        scale=opts.ScaleOptions(chain=args.scale_chain, camera_height=args.camera_height),
        pose=opts.PoseOptions(source=args.pose, pair_motion=args.pair_motion,
                              geometric=_geometric_config(args), window=_window_config(args),
                              refine_steps=args.pose_refine,
                              refine_options=opts.PoseRefineOptions(dof=args.pose_refine_dof)),
        objects=opts.ObjectOptions(motion=args.object_motion, id_alignment=id_alignment),
        output=opts.OutputOptions(overwrite=args.overwrite, progress=True, data_root=data_root,
                                  checkpoint_info=checkpoint_info, config=config))


def _main(args) -> int:
    """vo-run after its flags are checked, in steps: the input, the checkpoint, the output
    folder, the refinement, the networks' backend, the engine's options, the run, the report."""
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    data_root, seq, frames = _open_input(args)
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    ckpt, model, cfg, info, size, model_why = _load_checkpoint(args, device)
    out = _out_dir(args, seq, data_root)
    refine = refine_config(args, device)
    run_model, inference = _run_model(args, seq, model, device, size, frames)
    inference = {**inference, "model": model_why}  # which checkpoint the run chose, and why
    options = run_options(
        args, size=size, frames=frames, device=device, refine=refine,
        checkpoint_info={"path": str(ckpt.resolve()), "sha256": sha256_file(ckpt),
                         "step": info.get("step")},
        config={**cfg, "inference": inference},  # the engine adds batch, pipeline and threads
        data_root=data_root)
    run_dir = run_sequence(seq, run_model, out, options)
    report(args, run_dir, seq, data_root)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
