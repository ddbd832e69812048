"""Command line of ``vo-synth`` (thin: parsing and messages; the work is in :mod:`.writer`)."""

from __future__ import annotations

import argparse
import sys
import time

from vo.common.paths import resolve_data_root

from .writer import DEMO_NAME, DEMO_RECIPE, SCENARIOS, SynthError, ensure_demo, generate, parse_size


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vo-synth",
        description=(
            "Render a synthetic street sequence with exact ground truth (depth, camera poses, "
            "instance masks, object poses) in the KITTI odometry layout: "
            "DATA_ROOT/sequences/NAME/{image_2,depth_2,instances_2,calib.txt,times.txt,objects.txt,meta.json} "
            "and DATA_ROOT/poses/NAME.txt. `vo-synth demo` makes the embedded demo sequence "
            f"({DEMO_RECIPE['frames']} frames, seed {DEMO_RECIPE['seed']}, "
            f"{DEMO_RECIPE['size'][0]}x{DEMO_RECIPE['size'][1]}, scenario {DEMO_RECIPE['scenario']}) if it is missing."
        ),
    )
    p.add_argument("name", help="sequence name (a folder name), or 'demo' for the embedded demo sequence")
    p.add_argument("--data-root", default=None, help="data root in KITTI's dataset/ layout (default: $VO_DATA_ROOT or the repository's sequences/)")
    p.add_argument("--frames", type=int, default=None, help="number of frames (>= 3; default 80)")
    p.add_argument("--seed", type=int, default=None, help="random seed of the city and the drive (default 0)")
    p.add_argument("--size", default=None, help="image size WIDTHxHEIGHT (default 416x128; KITTI's 1242x375 works)")
    p.add_argument("--scenario", choices=SCENARIOS, default=None, help="static: no moving objects; traffic: oncoming and crossing cars, pedestrians; lead: a car ahead at the camera's own speed; mixed: all of them (default)")
    p.add_argument("--force", action="store_true", help="overwrite an existing sequence of that name")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vo-synth`` and ``python -m vo.synth``."""
    args = build_parser().parse_args(argv)
    from vo.common.validate import FlagError, check_number

    try:
        # numpy would reject seed -1 with a traceback; refuse it here, by name
        check_number("--seed", args.seed, minimum=0, maximum=2**32 - 1, integer=True)
        from .writer import MAX_FRAMES

        check_number("--frames", args.frames, minimum=3, maximum=MAX_FRAMES, integer=True)
    except FlagError as exc:
        print(f"vo-synth: error: {exc}", file=sys.stderr)
        return 2
    try:
        root = resolve_data_root(args.data_root)
        custom = any(v is not None for v in (args.frames, args.seed, args.size, args.scenario))
        t0 = time.perf_counter()
        if args.name == DEMO_NAME and not custom and not args.force:
            path = ensure_demo(root)
        else:
            size = parse_size(args.size) if args.size is not None else (416, 128)

            def progress(done: int, total: int) -> None:
                if not args.quiet and (done == total or done % 10 == 0):
                    print(f"\r{args.name}: frame {done}/{total}", end="\n" if done == total else "", file=sys.stderr, flush=True)

            path = generate(
                args.name,
                root,
                frames=args.frames if args.frames is not None else 80,
                seed=args.seed if args.seed is not None else 0,
                size=size,
                scenario=args.scenario or "mixed",
                force=args.force,
                progress=progress,
            )
        if not args.quiet:
            print(f"{path} ({time.perf_counter() - t0:.1f} s)")
        return 0
    except SynthError as exc:
        print(f"vo-synth: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a read-only or full disk: the half-written sequence is removed
        from rundir.errors import os_error_text

        print(f"vo-synth: error: {os_error_text(exc)}", file=sys.stderr)
        return 2
