"""``vo-viz``: replay a run directory as a Rerun recording (.rrd), optionally in a viewer."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from eval.align import ALIASES as ALIGN_ALIASES
from eval.align import METHODS as ALIGN_METHODS

# Not viz.recording: `vo-viz --help` must not import rerun or open3d (see main()).
from .defaults import (
    DEFAULT_ALIGN,
    DEFAULT_EVERY,
    DEFAULT_JPEG_QUALITY,
    DEFAULT_MAX_DEPTH,
    DEFAULT_VOXEL,
    MIN_VOXEL,
    heavy_import_error,
)
from .runreader import RunDirError, RunDirNotFoundError

#: vo-viz's description in --help
DESCRIPTION = ("Write a Rerun recording of a vo-run run directory: camera poses, images, depth, "
               "instance masks, back-projected point clouds, trajectories (with ground truth "
               "aligned as vo-eval aligns it), trajectory error, per-object 3D motion arrows and "
               "tracks.")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vo-viz", description=DESCRIPTION)
    p.add_argument("run_dir", metavar="RUN_DIR", help="run directory written by vo-run")
    p.add_argument("--data-root", metavar="ROOT",
                   help="data root (KITTI layout) to find images/GT if run.json's paths moved")
    p.add_argument("--out", metavar="FILE.rrd", help="output recording (default RUN_DIR/recording.rrd)")
    p.add_argument("--spawn", action="store_true", help="open the native viewer on the recording")
    p.add_argument("--serve", action="store_true",
                   help="host the web viewer on 127.0.0.1 (localhost only) until Ctrl-C")
    p.add_argument("--every", type=int, default=DEFAULT_EVERY, metavar="N",
                   help=f"log images/depth/clouds of every N-th frame (default {DEFAULT_EVERY})")
    p.add_argument("--voxel", type=float, default=DEFAULT_VOXEL, metavar="M",
                   help=f"voxel size of the clouds, metres with GT (default {DEFAULT_VOXEL}; 0=off)")
    p.add_argument("--max-depth", type=float, default=DEFAULT_MAX_DEPTH, metavar="M",
                   help=f"drop cloud points farther than this (default {DEFAULT_MAX_DEPTH}; metres "
                        "with GT, network units without)")
    p.add_argument("--ply", metavar="FILE.ply",
                   help="fuse the clouds into one map: log it at world/map and write it here")
    p.add_argument("--align", choices=["auto", *ALIGN_METHODS, *ALIGN_ALIASES],
                   default=DEFAULT_ALIGN,
                   help=f"ground-truth alignment, as vo-eval (default {DEFAULT_ALIGN}: se3 for a "
                        "run written in metres (vo-run --camera-height), the metres as written, "
                        "else sim3, vo-eval's default); se3/sim3 fall back to first pose + scale where the path does not determine "
                        "the rotation (eval.align.choose_alignment), said in the recording")
    p.add_argument("--keep-sky", action="store_true",
                   help="keep far pixels above the horizon (sky) in the clouds")
    p.add_argument("--jpeg-quality", type=int, default=DEFAULT_JPEG_QUALITY,
                   help=f"JPEG quality of logged images (default {DEFAULT_JPEG_QUALITY})")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer port for --serve")
    p.add_argument("--grpc-port", type=int, default=9876, help="gRPC port for --serve")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    return p


def _port_free(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def check_args(args) -> str | None:
    """Everything that would make vo-viz fail after the work is done, checked before it:
    numeric ranges, an output path that is a directory, a --serve port already taken.
    Returns the error message, or None."""
    import math
    from pathlib import Path

    for flag, value, ok, expected in (
            ("--every", args.every, lambda v: v >= 1, ">= 1"),
            ("--voxel", args.voxel, lambda v: v == 0 or math.isfinite(v) and v >= MIN_VOXEL,
             f"0 (off) or a finite number >= {MIN_VOXEL}"),
            ("--max-depth", args.max_depth, lambda v: math.isfinite(v) and v > 0,
             "a finite number > 0"),
            ("--jpeg-quality", args.jpeg_quality, lambda v: 1 <= v <= 100, "1..100"),
            ("--web-port", args.web_port, lambda v: 1 <= v <= 65535, "1..65535"),
            ("--grpc-port", args.grpc_port, lambda v: 1 <= v <= 65535, "1..65535")):
        if not ok(value):
            return f"{flag} must be {expected}, got {value!r}"
    for flag, value in (("--out", args.out), ("--ply", args.ply)):
        if value is not None and Path(value).is_dir():
            return f"{flag} {value} is a directory; give a file name ({flag} DIR/name)"
    if args.serve:
        for flag, port in (("--web-port", args.web_port), ("--grpc-port", args.grpc_port)):
            if not _port_free(port):
                return (f"{flag} {port}: the port is already in use on 127.0.0.1 (another "
                        f"viewer?); choose another with {flag}")
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="vo-viz: %(message)s")
    problem = check_args(args)
    if problem:
        print(f"vo-viz: error: {problem}", file=sys.stderr)
        return 2
    # rerun's own log lines (a full disk's "Failed to write", "File-writer thread shut down")
    # repeat what vo-viz reports in its one line (viz.rrdsink); RUST_LOG=warn brings them back
    os.environ.setdefault("RUST_LOG", "off")
    try:
        from .recording import RecordingOptions, write_recording
    except (ImportError, OSError) as exc:  # e.g. open3d without libusb-1.0
        print(f"vo-viz: error: {heavy_import_error(exc)}", file=sys.stderr)
        return 2
    try:
        options = RecordingOptions(every=args.every, voxel=args.voxel, ply=args.ply,
                                   spawn=args.spawn, serve=args.serve, max_depth=args.max_depth,
                                   align=args.align, keep_sky=args.keep_sky,
                                   jpeg_quality=args.jpeg_quality, web_port=args.web_port,
                                   grpc_port=args.grpc_port, progress=not args.quiet)
        out = write_recording(args.run_dir, out=args.out, data_root=args.data_root,
                              options=options)
    except (RunDirError, RunDirNotFoundError, ValueError) as exc:
        print(f"vo-viz: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full or read-only disk: FILE: reason
        from rundir.errors import os_error_text

        print(f"vo-viz: error: {os_error_text(exc)}", file=sys.stderr)
        return 2
    if out is not None and not args.quiet:
        print(f"vo-viz: wrote {out}" + (f" and {args.ply}" if args.ply else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
