"""Export a training checkpoint as the small weights-only file that ``vo-run`` loads.

    python -m vo.export runs/train-shipped/last.safetensors vo/checkpoints/struct2depth_synth.safetensors
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m vo.export", description=__doc__.splitlines()[0])
    p.add_argument("src", help="training checkpoint (.safetensors)")
    p.add_argument("dst", help="weights-only output (.safetensors)")
    p.add_argument("--dtype", default="auto", choices=("auto", "float32", "float16", "int8"),
                   help="storage: auto = float16 if it fits 30 MiB, else int8 per-channel")
    args = p.parse_args(argv)

    from vo.checkpoint import CheckpointError, load_model, save_model_only

    try:
        model, cfg, info = load_model(args.src)
    except CheckpointError as exc:
        print(f"vo.export: error: {exc}", file=sys.stderr)
        return 2
    Path(args.dst).parent.mkdir(parents=True, exist_ok=True)
    meta = {"source": Path(args.src).name, "step": info.get("step")}
    size = save_model_only(model, cfg, args.dst, dtype=args.dtype, info=meta)
    print(json.dumps({"dst": args.dst, "bytes": size, "step": info.get("step")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
