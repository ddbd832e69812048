"""Export a training checkpoint as the small weights-only file that ``vo-run`` loads.

    python -m vo.export runs/train-shipped/last.safetensors vo/checkpoints/struct2depth_synth.safetensors
    python -m vo.export --onnx onnx/                  # the shipped checkpoint's networks as ONNX
    python -m vo.export runs/m/last.safetensors --onnx onnx/

``--onnx DIR`` writes ``depth.onnx``, ``ego_motion.onnx``, ``object_motion.onnx`` and
``onnx.json`` (:mod:`vo.inference.onnx_export`; needs the ``onnx`` extra).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vo.export", description=__doc__.splitlines()[0])
    p.add_argument("src", nargs="?", help="training checkpoint (.safetensors); with --onnx "
                   "alone it defaults to the shipped checkpoint")
    p.add_argument("dst", nargs="?", help="weights-only output (.safetensors)")
    p.add_argument("--dtype", default="auto", choices=("auto", "float32", "float16", "int8"),
                   help="storage: auto = float16 if it fits 30 MiB, else int8 per-channel")
    p.add_argument("--onnx", metavar="DIR", help="write the depth and motion networks as ONNX "
                   "(opset 17, dynamic batch) into DIR")
    p.add_argument("--size", metavar="WxH", help="input size of the ONNX files (default: the "
                   "checkpoint's)")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.onnx is None and (args.src is None or args.dst is None):
        p.error("give SRC DST (weights-only export) and/or --onnx DIR")

    from vo.method.checkpoint import CheckpointError, load_model, save_model_only

    try:
        _check_outputs(args)
    except ValueError as exc:
        print(f"vo.export: error: {exc}", file=sys.stderr)
        return 2
    if args.onnx is not None:
        rc = _onnx(args)
        if rc or args.dst is None:
            return rc
    try:
        model, cfg, info = load_model(args.src)
        meta = {"source": Path(args.src).name, "step": info.get("step")}
        size = save_model_only(model, cfg, args.dst, dtype=args.dtype, info=meta)
    except (CheckpointError, ValueError) as exc:
        print(f"vo.export: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full or read-only disk: DST is written atomically, not left
        print(f"vo.export: error: {exc.filename or args.dst}: {exc.strerror or exc}",
              file=sys.stderr)
        return 2
    print(json.dumps({"dst": args.dst, "bytes": size, "step": info.get("step")}))
    return 0


def _is_training_checkpoint(path: Path) -> bool:
    """True when ``path`` is a resumable training checkpoint (its header says so)."""
    from vo.method.checkpoint import checkpoint_header

    return (checkpoint_header(path) or {}).get("kind") == "training"


def _is_weights_only(path: Path) -> bool:
    """True when ``path`` is a weights-only checkpoint the toolkit wrote (header kind)."""
    from vo.method.checkpoint import checkpoint_header

    return (checkpoint_header(path) or {}).get("kind") == "model"


def _check_outputs(args) -> None:
    """Before any work (rundir.outputs): DST may not be SRC, a folder, or a training
    checkpoint (``SRC SRC`` replaced a resumable checkpoint with a weights-only one)."""
    from rundir.outputs import OutputPathError, check_output_dir, check_output_file
    from vo.cli.run import SHIPPED_CHECKPOINT

    src = Path(args.src) if args.src else SHIPPED_CHECKPOINT
    if args.dst is not None:
        # an existing DST is replaced only when it is a weights-only export (its header)
        dst = check_output_file(args.dst, "DST", inputs=(src,), own=_is_weights_only)
        if dst.is_file() and _is_training_checkpoint(dst):
            raise OutputPathError(f"DST {args.dst} is a training checkpoint (resumable); a "
                                  f"weights-only export would replace it: choose another file")
    if args.onnx is not None:
        from rundir.outputs import json_marker

        check_output_dir(args.onnx, "--onnx", json_marker("onnx.json", lambda d: "opset" in d),
                         "onnx.json of an earlier export", inputs=(src,))


def _onnx(args) -> int:
    from vo.cli.run import SHIPPED_CHECKPOINT
    from vo.data.preprocess import parse_size
    from vo.inference.onnx_export import export_onnx
    from vo.method.checkpoint import CheckpointError

    src = Path(args.src) if args.src else SHIPPED_CHECKPOINT
    if not src.is_file():
        print(f"vo.export: error: checkpoint {src} not found", file=sys.stderr)
        return 2
    from vo.data.preprocess import check_size_memory

    try:
        size = None
        if args.size:
            try:
                size = parse_size(args.size)
            except ValueError as exc:
                raise ValueError(f"--size: {exc}") from None
            # the trace runs the ego network on 2 x 3 frames: --size 100000x100000 was an
            # allocator traceback
            check_size_memory(size, batch=6, flag="--size")
        meta = export_onnx(src, args.onnx, size=size)
    except (CheckpointError, ImportError, ValueError) as exc:
        print(f"vo.export: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a read-only or full disk
        print(f"vo.export: error: {exc.filename or args.onnx}: {exc.strerror or exc}",
              file=sys.stderr)
        return 2
    print(json.dumps({"onnx": args.onnx, "opset": meta["opset"], "size": meta["size"],
                      "files": sorted(meta["files"])}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
