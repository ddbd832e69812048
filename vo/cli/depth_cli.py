"""``vo-depth``: depth of one image, an image folder, a video or a split list.

    vo-depth photo.jpg --out depth/                       # depth/photo.npy + depth/photo.png
    vo-depth clip.mp4 --every 10 --ply --fov 70 --out depth/clip
    vo-depth --split eigen --raw /data/kitti_raw --out preds.npz

Per frame it writes ``NAME.npy`` (float32 depth, H x W of the network input, or of the input
with ``--full-res``), ``NAME.png`` (the disparity colour-mapped with ``--cmap`` between robust
percentiles ``--range``, as monodepth2 shows it) and with ``--ply`` ``NAME.ply`` (the
back-projected cloud, coloured by the image, with K from ``--K``/``--calib``/``--fov``).
``depth.json`` says what the numbers are: the network's units (up to scale: monocular), or
metres with ``--scale M`` (multiply), ``--gt-scale RUN_DIR`` (the similarity scale that aligns
that run's trajectory to its ground truth, as ``vo-eval traj`` computes it; the run must come
from the same checkpoint) or ``--camera-height H`` (each frame scaled so that the camera is H
metres above the ground plane fitted to its depth, :func:`vo.inference.scale.ground_height`; a frame
without a level plane takes the median scale of the input's frames that had one).

``--split FILE`` (lines ``DATE/DRIVE FRAME l|r``, or ``eigen`` for the 697 Eigen test frames)
with ``--raw ROOT`` writes one ``.npz`` whose names match ``vo-prep eigen-gt``'s, so
``vo-eval depth --gt eigen_gt.npz --pred preds.npz`` pairs them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vo.data.intrinsics import FootageOptions
from vo.data.kitti import SequenceError
from vo.inference.depth_run import (
    DEFAULT_CMAP,
    DepthError,
    DepthOutputs,
    DepthPredictor,
    DepthRequest,
    run_inputs,
    run_split,
)


def gt_scale_of_run(run_dir: str, checkpoint: str | Path | None = None) -> float:
    """The Sim(3) scale that aligns a run's trajectory to its ground truth (vo-eval's).

    ``checkpoint``: the checkpoint vo-depth predicts with; the run must have been made with
    the same file (run.json ``checkpoint.sha256``), or its scale means nothing for it."""
    from eval.summary import evaluate_prediction, load_prediction

    if checkpoint is not None:
        from rundir.format import read_manifest
        from rundir.outputs import sha256_file

        try:
            made_with = (read_manifest(run_dir).get("checkpoint") or {})
        except ValueError as exc:
            raise DepthError(f"--gt-scale {run_dir}: {exc}") from None
        if not Path(checkpoint).is_file():
            raise DepthError(f"--checkpoint {checkpoint}: file not found")
        want = made_with.get("sha256") if isinstance(made_with, dict) else None
        if not want:
            raise DepthError(f"--gt-scale {run_dir}: run.json does not record the checkpoint "
                                f"it was made with (checkpoint.sha256), so its scale cannot be "
                                f"trusted for --checkpoint {checkpoint}")
        if want != sha256_file(Path(checkpoint)):
            raise DepthError(f"--gt-scale {run_dir}: the run was made with another checkpoint "
                                f"({made_with.get('path')}, sha256 {str(want)[:12]}...) than "
                                f"--checkpoint {checkpoint}; its scale is not this model's")
    try:
        pred = load_prediction(run_dir)
        res = evaluate_prediction(pred, align="sim3")
    except (ValueError, FileNotFoundError) as exc:
        raise DepthError(f"--gt-scale {run_dir}: {exc}") from None
    scale = float(res["align_scale"])
    if not np.isfinite(scale) or scale <= 0:
        raise DepthError(f"--gt-scale {run_dir}: alignment scale {scale} is not positive")
    return scale


def _parse_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise DepthError(f"--range must be LO,HI percentiles (e.g. 5,95), got {text!r}") from None
    if not 0 <= lo < hi <= 100:
        raise DepthError(f"--range {text}: need 0 <= LO < HI <= 100")
    return lo, hi


#: vo-depth's description in --help
DESCRIPTION = ("Depth of an image, an image folder, a video, or the frames of a split list "
               "(KITTI raw): .npy float32, a colour-mapped .png, optionally a .ply cloud; "
               "network units (up to scale) unless --scale, --gt-scale or --camera-height.")


def build_parser() -> argparse.ArgumentParser:
    from vo.cli.run import SHIPPED_CHECKPOINT

    p = argparse.ArgumentParser(prog="vo-depth", description=DESCRIPTION)
    p.add_argument("inputs", nargs="*", metavar="INPUT",
                   help="image file, folder of frames or video file (.mp4/.avi/.mov)")
    p.add_argument("--out", metavar="PATH", help="output folder (default ./depth; one "
                   "sub-folder per INPUT when several), or FILE.npz with --split")
    p.add_argument("--checkpoint", metavar="FILE", default=str(SHIPPED_CHECKPOINT),
                   help=f"model checkpoint (default: the shipped {SHIPPED_CHECKPOINT.name})")
    p.add_argument("--size", metavar="WxH", help="network input size (default: the checkpoint's)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                   help="where the network runs (default auto: GPU if present)")
    p.add_argument("--batch", type=int, default=4, help="frames per forward pass (default 4)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    g = p.add_argument_group("outputs")
    g.add_argument("--cmap", default=DEFAULT_CMAP,
                   help=f"matplotlib colour map of the .png (default {DEFAULT_CMAP})")
    g.add_argument("--range", default="5,95", metavar="LO,HI",
                   help="disparity percentiles mapped to the ends of the colour map (default 5,95)")
    g.add_argument("--no-png", action="store_true", help="write only the .npy (and .ply)")
    g.add_argument("--ply", action="store_true",
                   help="also write NAME.ply, the back-projected cloud coloured by the image")
    g.add_argument("--full-res", action="store_true",
                   help="resize depth to the input's resolution (default: the network's)")
    g = p.add_argument_group("metric depth (default: network units, up to scale)")
    m = g.add_mutually_exclusive_group()
    m.add_argument("--scale", type=float, metavar="M", help="multiply depth by M (metres per unit)")
    m.add_argument("--gt-scale", metavar="RUN_DIR",
                   help="scale from a run of the same checkpoint with ground truth: its "
                        "trajectory's Sim(3) alignment scale")
    m.add_argument("--camera-height", type=float, metavar="METRES",
                   help="the camera's height above the road (KITTI: 1.65): each frame scaled "
                        "by the ground plane of its depth (needs K: --K/--calib/--fov, "
                        "or the dataset's; frames without a plane take the input's median)")
    g = p.add_argument_group("own footage (folders and videos)")
    g.add_argument("--K", help="intrinsics fx,fy,cx,cy in pixels of the input (for --ply)")
    g.add_argument("--calib", metavar="FILE", help="calibration file (KITTI calib.txt, 3x3, "
                   "or 'fx fy cx cy'; for --ply)")
    g.add_argument("--fov", type=float, metavar="DEG", help="horizontal field of view when K "
                   "is unknown (principal point at the centre; default 60, warned; for --ply)")
    g.add_argument("--fps", type=float, help="video: subsample to this many frames per second")
    g.add_argument("--frames", metavar="A:B", help="folder/video: source frame range (B "
                   "exclusive)")
    g.add_argument("--every", type=int, metavar="N", help="folder/video: every N-th frame")
    g = p.add_argument_group("split lists (KITTI raw, vo-eval depth)")
    g.add_argument("--split", metavar="FILE", help="split file of lines 'DATE/DRIVE FRAME l|r', "
                   "or 'eigen' for the 697 Eigen test frames")
    g.add_argument("--raw", metavar="ROOT", help="KITTI raw root (holds DATE/ folders)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vo-depth`` (also ``python -m vo.cli.depth_cli``)."""
    from vo.common.validate import glue_dash_values

    parser = build_parser()
    args = parser.parse_args(glue_dash_values(argv, ("--frames",)))
    if bool(args.split) == bool(args.inputs):
        parser.error("give INPUT (image, folder or video) or --split FILE --raw ROOT")
    from rundir.command import run_command

    def body() -> int:
        size = _check_flags(args)
        scale, units = _unit(args)
        predictor = DepthPredictor(Path(args.checkpoint), size=size, device=args.device)
        if args.split:
            run_split(args.split, args.raw, _request(args, scale, units), predictor)
        else:
            outputs = DepthOutputs(cmap=args.cmap, percentiles=_parse_range(args.range),
                                   png=not args.no_png, ply=args.ply, full_res=args.full_res)
            run_inputs(_request(args, scale, units, outputs), predictor)
        return 0

    # a full or read-only disk (OSError): the file being written is not left
    return run_command("vo-depth", body, (DepthError, SequenceError, FileNotFoundError,
                                          ValueError))


def _check_flags(args) -> tuple[int, int] | None:
    """The numeric flags checked (never clamped: --batch 0 became 1), ``--threads`` applied;
    the network size ``--size`` names (None: the checkpoint's)."""
    import torch

    from vo.common.validate import check_number
    from vo.data.preprocess import parse_size

    for flag, value, rule in (("--batch", args.batch, {"minimum": 1, "integer": True}),
                              ("--threads", args.threads, {"minimum": 1, "integer": True}),
                              ("--every", args.every, {"minimum": 1, "integer": True}),
                              ("--fps", args.fps, {"above": 0}),
                              ("--fov", args.fov, {"above": 0, "maximum": 179.9})):
        check_number(flag, value, **rule)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        size = parse_size(args.size) if args.size else None
        if size is not None:
            from vo.data.preprocess import check_size_memory

            check_size_memory(size, args.batch)
    except ValueError as exc:
        raise DepthError(str(exc) if str(exc).startswith("--size")
                         else f"--size: {exc}") from None
    if args.scale is not None and not args.scale > 0:
        raise DepthError(f"--scale must be positive, got {args.scale}")
    return size


def _unit(args) -> tuple[float, str]:
    """``(scale, units)``: what depth is multiplied by and what depth.json calls the result."""
    if args.camera_height is not None:
        from vo.inference.checks import check_camera_height

        check_camera_height(args.camera_height, "ground")  # vo-run's rule (RunError: exit 2)
        return 1.0, f"metres (--camera-height {args.camera_height:g}: ground plane)"
    if args.gt_scale:
        return gt_scale_of_run(args.gt_scale, args.checkpoint), "metres (--gt-scale)"
    if args.scale is not None:
        return float(args.scale), "metres (--scale)"
    return 1.0, "network units (up to scale)"


def _request(args, scale: float, units: str,
             outputs: DepthOutputs | None = None) -> DepthRequest:
    """The engine's :class:`~vo.inference.depth_run.DepthRequest` from the flags."""
    footage = FootageOptions(K=args.K, calib=args.calib, fov=args.fov, fps=args.fps,
                             every=args.every, frames=args.frames)
    return DepthRequest(inputs=list(args.inputs), out=args.out,
                        outputs=outputs if outputs is not None else DepthOutputs(),
                        footage=footage, batch=args.batch, scale=scale, units=units,
                        camera_height=args.camera_height)


if __name__ == "__main__":
    raise SystemExit(main())
