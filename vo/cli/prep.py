"""``vo-prep``: prepare real datasets (struct2depth strips, Eigen depth GT, instance masks).

Subcommands::

    vo-prep strips SEQ... --data-root ROOT --out DIR [--size 416x128] [--format FMT]
    vo-prep eigen-gt --raw KITTI_RAW_ROOT [--split FILE] --out FILE.npz
    vo-prep masks SEQ --data-root ROOT [--format FMT] [--model WEIGHTS]
    vo-prep import-masks SRC --data-root ROOT --sequence SEQ [--format FMT]

Formats: kitti (default), kitti-raw, cityscapes, folder. See docs/datasets.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vo.data.formats import SEQUENCE_FORMATS, open_sequences
from vo.data.intrinsics import FootageOptions
from vo.data.kitti import SequenceError
from vo.data.preprocess import parse_size


def _progress(label: str):
    def report(done: int, total: int) -> None:
        if done == total or done % max(1, total // 10) == 0:
            print(f"  {label}: {done}/{total}", file=sys.stderr, flush=True)
    return report


def _add_source(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-root", help="data root of the format (KITTI: ROOT/sequences/NN; "
                                       "kitti-raw: the folder holding DATE/; cityscapes: the "
                                       "folder holding leftImg8bit_sequence/; folder: a frame "
                                       "folder or its parent)")
    p.add_argument("--format", default="kitti", choices=SEQUENCE_FORMATS,
                   help="layout of --data-root (default kitti)")
    p.add_argument("--K", help="folder format: intrinsics fx,fy,cx,cy in pixels")
    p.add_argument("--calib", help="folder format: calibration file (KITTI calib.txt or a 3x3)")
    p.add_argument("--fps", type=float, help="folder format: frame rate when there is no "
                                             "times.txt (default 10)")


def _open(args, names, size=None):
    return open_sequences(args.format, args.data_root, names, size=size,
                          footage=FootageOptions(K=args.K, calib=args.calib, fps=args.fps))


def cmd_strips(args) -> int:
    from rundir.outputs import check_output_dir
    from vo.data.struct2depth import write_strips

    try:
        size = parse_size(args.size)
    except ValueError as exc:
        raise ValueError(f"--size: {exc}") from None
    if args.step < 1:
        raise ValueError(f"--step must be an integer >= 1, got {args.step}")
    check_output_dir(args.out, "--out", lambda d: (d / "train.txt").is_file(),
                     "train.txt of earlier strips", inputs=[args.data_root] if args.data_root
                     else [])
    seqs = _open(args, args.sequences or None, size)
    total = 0
    for seq in seqs:
        print(f"{seq.name}: {len(seq)} frames -> {args.out}/{seq.name}", file=sys.stderr)
        lines = write_strips(seq, args.out, size=size, fseg_bits=args.fseg_bits,
                             step=args.step, progress=_progress(seq.name))
        total += len(lines)
    print(f"wrote {total} strips for {len(seqs)} sequence(s); list: {args.out}/train.txt")
    return 0


def cmd_eigen_gt(args) -> int:
    from rundir.outputs import check_output_file
    from vo.data.velodyne import eigen_ground_truth, write_depth_npz

    check_output_file(args.out, "--out", inputs=[args.split] if args.split else [],
                      input_dirs=[args.raw])
    names, depths = eigen_ground_truth(args.raw, args.split, vel_depth=not args.projected_depth,
                                       progress=_progress("eigen-gt"))
    write_depth_npz(args.out, names, depths)
    valid = sum(int((d > 0).sum()) for d in depths)
    print(f"wrote {len(depths)} depth maps ({valid} points) to {args.out}")
    return 0


def cmd_masks(args) -> int:
    import math

    from vo.data.segmenter import load_segmenter, segment_sequence

    if not (math.isfinite(args.score) and 0 <= args.score <= 1):
        # nan kept no detection at all; it was named only after the segmenter was found
        raise ValueError(f"--score must be a number in [0, 1], got {args.score}")
    segmenter = load_segmenter(args.model, device=args.device)
    for seq in _open(args, [args.sequence]):
        summary = segment_sequence(seq, segmenter, score_threshold=args.score,
                                   progress=_progress(seq.name))
        print(f"{seq.name}: {summary['instances']} instances "
              f"({', '.join(summary['classes']) or 'none'}) over {summary['frames']} frames "
              f"-> {summary['mask_dir']}")
    return 0


def cmd_import_masks(args) -> int:
    from vo.data.masks_import import import_masks

    seqs = _open(args, [args.sequence])
    if len(seqs) != 1:
        raise SequenceError(f"{args.sequence!r} names {len(seqs)} sequences "
                            f"({', '.join(s.name for s in seqs)}); name one (e.g. a camera)")
    from vo.data.masks_import import mask_dir_of

    existing = mask_dir_of(seqs[0])
    src, dest = Path(args.src).resolve(), existing.resolve()
    if src == dest or dest in src.parents:
        # the import rewrote the masks (and classes.json) it was reading, even with --force
        raise SequenceError(f"SRC {args.src} is the sequence's own mask folder {existing}; "
                            f"import from a copy elsewhere")
    held = sorted(existing.glob("*.png")) if existing.is_dir() else []
    if held and not args.force and Path(args.src).exists():  # (a bad SRC is named first)  # e.g. vo-synth's ground-truth masks: never replaced unasked
        raise SequenceError(f"{existing} already holds {len(held)} masks; pass --force to "
                            f"replace them")
    summary = import_masks(args.src, seqs[0], link=args.link)
    print(f"{seqs[0].name}: {summary['instances']} instances "
          f"({', '.join(summary['classes']) or 'none'}) over {summary['frames']} frames "
          f"-> {summary['mask_dir']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vo-prep", description="Prepare real datasets: struct2depth strips, Eigen-split "
                                    "depth ground truth, instance masks.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("strips", help="write the original struct2depth training format")
    p.add_argument("sequences", nargs="*", metavar="SEQ",
                   help="sequence names (default: all of the data root)")
    _add_source(p)
    p.add_argument("--out", required=True, help="output folder (DIR/SEQ/..., DIR/train.txt)")
    p.add_argument("--size", default="416x128", help="frame size WxH (default 416x128)")
    p.add_argument("--fseg-bits", type=int, choices=(8, 16), default=16,
                   help="16: exact ids, 1-channel 16-bit PNG (default); 8: the original's "
                        "3-channel 8-bit encoding")
    p.add_argument("--step", type=int, default=1, help="use every n-th frame (default 1)")
    p.set_defaults(func=cmd_strips)

    p = sub.add_parser("eigen-gt", help="Eigen-split depth ground truth from velodyne scans")
    p.add_argument("--raw", required=True, help="KITTI raw root (holds DATE/ folders)")
    p.add_argument("--split", help="split file, lines 'DATE/DRIVE FRAME l|r' (default: the 697 "
                                   "Eigen test frames from ../shared/data/reference/splits or "
                                   "$VO_SPLITS_DIR)")
    p.add_argument("--out", required=True, help="output .npz (names, depth_0000, ...)")
    p.add_argument("--projected-depth", action="store_true",
                   help="store the projected camera depth instead of velodyne x (not the "
                        "standard protocol)")
    p.set_defaults(func=cmd_eigen_gt)

    p = sub.add_parser("masks", help="run an instance segmenter on a sequence")
    p.add_argument("sequence", metavar="SEQ", help="sequence name of the data root")
    _add_source(p)
    p.add_argument("--model", help="Mask R-CNN weights file (torchvision COCO model; default "
                                   "$VO_MASKRCNN_WEIGHTS), or module:factory of a plug-in "
                                   "segmenter with predict(image)")
    p.add_argument("--device", default="cpu", help="where the segmenter runs (default cpu)")
    p.add_argument("--score", type=float, default=0.5, help="minimum detection score")
    p.set_defaults(func=cmd_masks)

    p = sub.add_parser("import-masks", help="import masks from PNGs + class map or COCO JSON")
    p.add_argument("src", metavar="SRC", help="folder of instance-id PNGs, or a COCO JSON file")
    p.add_argument("--sequence", required=True, metavar="SEQ",
                   help="sequence of the data root the masks belong to")
    _add_source(p)
    p.add_argument("--link", choices=("auto", "keep", "iou"), default="auto",
                   help="keep source ids (stable) or link per-frame ids by IoU (auto: keep for "
                        "PNGs with one classes.json, iou otherwise)")
    p.add_argument("--force", action="store_true",
                   help="replace the masks the sequence already has")
    p.set_defaults(func=cmd_import_masks)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vo-prep`` (also ``python -m vo.prep``)."""
    from vo.data.segmenter import SegmenterUnavailable

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (SequenceError, FileNotFoundError, ValueError, SegmenterUnavailable) as exc:
        print(f"vo-prep {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full or read-only disk: files are written atomically
        from rundir.errors import os_error_text

        print(f"vo-prep {args.command}: error: {os_error_text(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
