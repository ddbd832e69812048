"""``vo-eval``: score trajectories, snippets, depth and object motions.

Subcommands: ``ate5``, ``traj``, ``snippets``, ``depth``, ``table``,
``objects``. ``--json`` prints one JSON object whose keys name the metrics
(units in docs/eval.md). Bad input exits with status 2 and a message naming
the file.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from eval.align import ALIASES, METHODS
from eval.errors import EvalInputError

_ALIGN_CHOICES = list(METHODS) + sorted(k for k in ALIASES if k != "None")


def _add_gt_options(p: argparse.ArgumentParser, gt_help: str) -> None:
    p.add_argument("--gt", help=gt_help)
    p.add_argument("--data-root", help="KITTI-layout root searched for poses/SEQ.txt")
    p.add_argument("--gt-dir", help="KITTI odometry ground truth folder (poses/NN.txt); default "
                   "$VO_KITTI_GT or ../shared/data/kitti-odometry-gt")
    p.add_argument("--rigid-tol", type=float, default=1e-4,
                   help="tolerance of the rotation check max|R^T R - I|, |det R - 1| (default 1e-4)")


def _add_ate5_command(sub) -> None:
    """``ate5``: snippet ATE of a run, pose file or snippet folder."""
    p = sub.add_parser("ate5", help="snippet ATE (mean ± std over all L-frame snippets)")
    _add_gt_options(p, "ground-truth KITTI pose file (default: the run's gt_poses or GT_DIR/poses/SEQ.txt)")
    p.add_argument("--pred", required=True, help="run directory, KITTI pose file (12/13 columns) or snippet folder")
    p.add_argument("--length", type=int, default=5, help="snippet length L (default 5)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _add_traj_command(sub) -> None:
    """``traj``: full-trajectory ATE, RPE and KITTI segment errors."""
    p = sub.add_parser("traj", help="full-trajectory ATE, RPE and KITTI segment errors")
    _add_gt_options(p, "ground-truth KITTI pose file")
    p.add_argument("--pred", required=True, help="run directory or KITTI pose file (12/13 columns)")
    p.add_argument("--align", default="sim3", choices=_ALIGN_CHOICES,
                   help="alignment before scoring (default sim3; 6dof/7dof/scale_7dof = kitti-odom-eval names)")
    p.add_argument("--length", type=int, default=5, help="snippet length of the ATE-5 keys (default 5)")
    p.add_argument("--plot", metavar="DIR", help="write a top-view PNG into DIR")
    p.add_argument("--save-results", metavar="FILE.zip",
                   help="also write evo's result format (APE after this alignment) for evo_res")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _add_snippets_command(sub) -> None:
    """``snippets``: cut a trajectory into L-frame snippet files."""
    p = sub.add_parser("snippets", help="write L-frame snippets in the TUM/SfMLearner format")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--gt", help="KITTI pose file to cut into snippets")
    src.add_argument("--pred", help="run directory or pose file to cut into snippets")
    p.add_argument("--times", help="times.txt (default: sequences/NN/times.txt beside poses/NN.txt, "
                   "the run's times.txt, else 10 Hz)")
    p.add_argument("--length", type=int, required=True, help="snippet length L")
    p.add_argument("--out", required=True, help="output folder (files %%06d.txt)")


def _add_depth_command(sub) -> None:
    """``depth``: depth metrics against KITTI ground-truth depth."""
    p = sub.add_parser("depth", help="depth metrics (abs_rel, sq_rel, rmse, rmse_log, a1-a3)")
    p.add_argument("--gt", required=True, help="folder of 16-bit KITTI PNGs or .npy, or an .npz (vo-prep eigen-gt)")
    p.add_argument("--pred", required=True, help="run directory (depth/NNNNNN.npy), folder of .npy/.png, or .npz")
    p.add_argument("--cap", type=float, default=80.0, help="maximum depth in metres (default 80; 50 also common)")
    p.add_argument("--min-depth", type=float, default=1e-3, help="minimum depth in metres (default 1e-3)")
    p.add_argument("--crop", default="garg", choices=["garg", "eigen", "none"], help="evaluation crop (default garg)")
    p.add_argument("--scaling", default="median", choices=["median", "none"],
                   help="per-image median scaling (default) or none (metric predictions)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _add_table_command(sub) -> None:
    """``table``: the ATE table of several runs."""
    p = sub.add_parser("table", help="ATE table of runs: rows = methods, columns = sequences")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories or KITTI pose files named NN.txt")
    p.add_argument("--data-root", help="KITTI-layout root searched for poses/SEQ.txt")
    p.add_argument("--gt-dir", help="KITTI odometry ground truth (default $VO_KITTI_GT or "
                   "../shared/data/kitti-odometry-gt)")
    p.add_argument("--align", default="sim3", choices=_ALIGN_CHOICES, help="alignment of the full-trajectory metrics")
    p.add_argument("--length", type=int, default=5, help="snippet length (default 5)")
    p.add_argument("--baselines", action="store_true", help="add 'Zero motion' and 'Mean odometry' rows")
    p.add_argument("--train-seqs", default=",".join(f"{i:02d}" for i in range(9)),
                   help="sequences of the mean-odometry snippet (default 00-08)")
    p.add_argument("--csv", metavar="FILE", help="also write the table as CSV")
    p.add_argument("--json", metavar="FILE", help="also write the table as JSON")
    p.add_argument("--latex", metavar="FILE", help="also write the table as LaTeX")
    p.add_argument("--plot", metavar="DIR", help="write top-view PNGs per run and sequence")


def _add_objects_command(sub) -> None:
    """``objects``: object-motion errors against synthetic ground truth."""
    p = sub.add_parser("objects", help="object-motion errors of a run against synthetic ground truth")
    p.add_argument("run", metavar="RUN_DIR", help="run directory with objects.jsonl")
    p.add_argument("--gt-objects", required=True, help="objects.txt: 'frame id class' + 12 numbers of T_w_o")
    p.add_argument("--gt", help="ground-truth camera poses (default: the run's gt_poses)")
    p.add_argument("--data-root", help="KITTI-layout root searched for poses/SEQ.txt")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vo-eval",
        description="Evaluate visual odometry and depth: 5-frame ATE (Zhou et al. 2017), full-trajectory "
                    "ATE/RPE/KITTI segment errors (as kitti-odom-eval), depth metrics (Eigen protocol), "
                    "object motions. See docs/eval.md.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_ate5_command(sub)
    _add_traj_command(sub)
    _add_snippets_command(sub)
    _add_depth_command(sub)
    _add_table_command(sub)
    _add_objects_command(sub)
    return parser


def _gt_dir(arg: str | None) -> Path:
    from eval.summary import default_gt_dir

    return Path(arg) if arg else default_gt_dir()


def _print(obj: dict, as_json: bool, lines: list[str]) -> None:
    from eval.summary import jsonable

    if as_json:
        print(json.dumps(jsonable(obj), indent=2))
    else:
        print("\n".join(lines))


def _cmd_ate5(a) -> None:
    from eval.summary import ate5_keys, ate5_of, jsonable, load_prediction

    pred = load_prediction(a.pred, gt_path=a.gt, data_root=a.data_root, gt_dir=_gt_dir(a.gt_dir),
                           rigid_tol=a.rigid_tol)
    res = ate5_keys(ate5_of(pred, a.length))
    res.update(sequence=pred["sequence"], pred=pred["path"], gt=pred["gt_path"])
    _print(jsonable(res), a.json, [
        f"{a.length}-frame ATE: {res['ate5_mean']:.4f} ± {res['ate5_std']:.4f} m over {res['ate5_count']} snippets",
        f"  prediction {res['pred']}", f"  ground truth {res['gt']}"])


def _cmd_traj(a) -> None:
    from eval.plot import plot_top_view
    from eval.summary import evaluate_prediction, load_prediction

    pred = load_prediction(a.pred, gt_path=a.gt, data_root=a.data_root, gt_dir=_gt_dir(a.gt_dir),
                           rigid_tol=a.rigid_tol)
    if pred["kind"] == "snippets":
        raise ValueError(f"{a.pred}: a snippet folder has no full trajectory; use 'vo-eval ate5'")
    if a.plot:  # before any work: never over a PNG of the user's (rundir.outputs ledger)
        from rundir.outputs import check_output_file, check_replaceable

        plot_path = Path(a.plot) / f"{pred['name']}_{pred['sequence'] or 'traj'}.png"
        check_output_file(plot_path, "--plot", inputs=[p for p in (a.pred, a.gt) if p])
        check_replaceable(plot_path, "--plot")
    res = evaluate_prediction(pred, align=a.align, length=a.length,
                              keep_arrays=bool(a.plot or a.save_results))
    if a.plot:
        res["plot"] = str(plot_top_view(res["_aligned"], plot_path, title=f"{pred['name']}"))
    if a.save_results:
        res["save_results"] = str(_save_evo_results(a.save_results, pred, res, a.align))

    def f(k, d=4):
        v = res.get(k)
        return "n/a" if v is None or math.isnan(v) else f"{v:.{d}f}"

    _print(res, a.json, [
        (f"frames {res['first_frame']}..{res['last_frame']} ({res['frame_count']} poses), align {res['align']}"
        f" (scale {res['align_scale']:.6g})"),
        f"ATE (m):                  {f('ate')}",
        f"RPE trans (m):            {f('rpe_trans')}",
        f"RPE rot (deg):            {f('rpe_rot')}",
        f"t_err (%):                {f('t_err')}  over {res['segment_count']} segments",
        f"r_err (deg/100 m):        {f('r_err')}",
        f"{res['ate5_length']}-frame ATE (m):        {f('ate5_mean')} ± {f('ate5_std')} ({res['ate5_count']} snippets)",
    ] + ([] if res.get("align_determined", True) else [
        (f"note: the path does not pin the {res['align']} rotation (roll uncertain by "
         f"{res['align_roll_uncertainty_deg']:.0f} deg); vo-viz falls back to first pose + scale")
    ]) + ([f"plot: {res['plot']}"] if a.plot else []))


def _save_evo_results(path: str, pred: dict, res: dict, align: str) -> Path:
    import numpy as np

    from eval.evo_results import ape_result, save_results
    from eval.io import read_times

    aligned = res["_aligned"]
    stamps = pred.get("stamps")
    run_times = Path(pred["path"]) / "times.txt"
    if stamps is None and pred["kind"] == "run" and run_times.is_file():
        stamps = read_times(run_times)
    if stamps is not None and len(stamps) == len(pred["frames"]):
        stamps = np.asarray(stamps)[np.searchsorted(pred["frames"], aligned.frames)]
    else:
        stamps = None
    extra = {k: v for k, v in res.items() if not k.startswith("_")}
    result = ape_result(aligned, est_name=pred["name"], ref_name=Path(str(pred["gt_path"])).name,
                        align=align, stamps=stamps, extra=extra)
    return save_results(path, result)


def _cmd_snippets(a) -> None:
    import numpy as np

    from eval.ate5 import write_snippets
    from eval.io import is_run_dir, read_poses, read_run, read_times, sibling_times

    frames = None
    times = None
    if a.gt:
        frames, poses = read_poses(a.gt)
        source = Path(a.gt)
    elif is_run_dir(a.pred):
        run = read_run(a.pred)
        frames, poses, times = run.frames, run.poses, run.times
        source = Path(a.pred)
        manifest = run.manifest
        seq_times = Path(str(manifest.get("data_root", ""))) / "sequences" / str(manifest.get("sequence")) / "times.txt"
        if times is None and not a.times and manifest.get("data_root") and seq_times.is_file():
            times = read_times(seq_times, expected=int(frames[-1]) + 1)[frames]
    else:
        frames, poses = read_poses(a.pred)
        source = Path(a.pred)
    if a.length > poses.shape[0]:  # --length 1e9 looped a billion times to write nothing
        raise EvalInputError(f"--length {a.length} is longer than the {poses.shape[0]} poses of "
                             f"{source}")
    idx = frames if frames is not None else np.arange(poses.shape[0])
    if a.times:
        all_times = read_times(a.times, expected=int(idx[-1]) + 1)
        times = all_times[idx]
    elif times is None:
        found = sibling_times(source) if source.is_file() else None
        if found is not None:
            times = read_times(found, expected=int(idx[-1]) + 1)[idx]
        else:
            print(f"vo-eval: note: no times.txt for {source}; timestamps assume 10 Hz", file=sys.stderr)
            times = idx * 0.1
    written = write_snippets(poses, times, a.length, a.out, frames=frames)
    print(f"wrote {len(written)} {a.length}-frame snippets to {a.out}")


def _cmd_depth(a) -> None:
    from eval.depth import METRICS, evaluate_depth

    res = evaluate_depth(a.gt, a.pred, cap=a.cap, crop=None if a.crop == "none" else a.crop,
                         scaling=a.scaling, min_depth=a.min_depth)
    head = " | ".join(f"{k:>8}" for k in METRICS)
    vals = " | ".join(f"{res[k]:8.4f}" for k in METRICS)
    other = (f", {res['not_paired']} ground-truth maps of other drives not scored"
             if res["not_paired"] else "")
    _print(res, a.json, [f"{res['count']} images (skipped {res['skipped']}{other}), cap {res['cap']:g} m, "
                         f"crop {res['crop']}, scaling {res['scaling']}"
                         + (f" (ratio median {res['scale_median']:.4g}, std {res['scale_std']:.4g})"
                            if res["scaling"] == "median" else ""),
                         head, vals])


def _cmd_table(a) -> None:
    from eval.table import build_table, to_markdown, write_outputs, write_plots

    table = build_table(a.runs, align=a.align, length=a.length, data_root=a.data_root, gt_dir=_gt_dir(a.gt_dir),
                        baselines=a.baselines, train_sequences=tuple(s.strip() for s in a.train_seqs.split(",")),
                        keep_arrays=bool(a.plot))
    sys.stdout.write(to_markdown(table))
    write_outputs(table, a.csv, a.json, a.latex)
    if a.plot:
        for path in write_plots(table, a.plot):
            print(f"plot: {path}", file=sys.stderr)


def _cmd_objects(a) -> None:
    from eval.objects import evaluate_objects

    res = evaluate_objects(a.run, a.gt_objects, gt_path=a.gt, data_root=a.data_root)

    def f(k, d=4):
        v = res.get(k)
        return "n/a" if v is None else f"{v:.{d}f}"

    lines = [(f"{res['obj_count']} object motions matched ({res['obj_unmatched']} without ground truth), "
             f"ego scale {res['ego_scale']:.6g}"),
             "                      predicted   static (M = I)",
             f"translation (m)       {f('obj_trans_err'):>9}   {f('static_trans_err'):>9}",
             f"rotation (deg)        {f('obj_rot_err'):>9}   {f('static_rot_err'):>9}",
             f"centroid motion (m)   {f('obj_centroid_err'):>9}   {f('static_centroid_err'):>9}"]
    if "track_count" in res:
        lines.append(f"tracks ({res['track_count']}) RMSE (m)   {f('track_err'):>9}   {f('static_track_err'):>9}")
    _print(res, a.json, lines)


_COMMANDS = {"ate5": _cmd_ate5, "traj": _cmd_traj, "snippets": _cmd_snippets, "depth": _cmd_depth,
             "table": _cmd_table, "objects": _cmd_objects}


def _check_numbers(a) -> None:
    """Every numeric flag in range before any work (``--rigid-tol nan`` turned the check off)."""
    for flag, key, ok, expected in (
            # 1e300 accepted any matrix as a rotation: a tolerance is small
            ("--rigid-tol", "rigid_tol", lambda v: math.isfinite(v) and 0 < v <= 0.1,
             "a number in (0, 0.1]"),
            ("--cap", "cap", lambda v: math.isfinite(v) and v > 0, "a finite number > 0"),
            ("--min-depth", "min_depth", lambda v: math.isfinite(v) and v >= 0,
             "a finite number >= 0")):
        value = getattr(a, key, None)
        if value is not None and not ok(value):
            raise EvalInputError(f"{flag} must be {expected}, got {value!r}")
    if getattr(a, "cap", None) is not None and a.min_depth >= a.cap:
        raise EvalInputError(f"--min-depth {a.min_depth:g} must be below --cap {a.cap:g}")


def _check_outputs(a) -> None:
    """Before any work: no output file may be an input, a file of a run or inside an input
    folder (``--csv POSES`` overwrote the pose file it scores); rundir.outputs decides."""
    from rundir.outputs import check_output_dir, check_output_file

    reads = [Path(p) for p in [*(getattr(a, "runs", None) or []), getattr(a, "pred", None),
                               getattr(a, "gt", None), getattr(a, "times", None),
                               getattr(a, "gt_objects", None)] if p]
    from eval.io import is_run_dir

    files = [p for p in reads if not p.is_dir()]
    # input folders (depth maps, snippets) take no outputs; a run takes any but its own files
    dirs = [p for p in reads if p.is_dir() and not is_run_dir(p)]
    outs = [("--csv", getattr(a, "csv", None)), ("--latex", getattr(a, "latex", None)),
            ("--save-results", getattr(a, "save_results", None))]
    if isinstance(getattr(a, "json", None), str):
        outs.append(("--json", a.json))
    named = {}
    for flag, path in outs:
        if path:
            check_output_file(path, flag, inputs=files, input_dirs=dirs)
            key = os.path.abspath(path)
            if key in named:
                raise EvalInputError(f"{flag} {path} is also {named[key]}; give two files")
            named[key] = flag
    plot = getattr(a, "plot", None)
    if plot and Path(plot).exists() and not Path(plot).is_dir():
        raise EvalInputError(f"--plot {plot} is a file; expected a folder")
    if a.command == "snippets":
        from eval.ate5 import owned_snippet_folder

        check_output_dir(a.out, "--out", owned_snippet_folder,
                         "ledger .vo-written.json recording each of them unchanged",
                         inputs=reads)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vo-eval`` (and ``python -m eval``); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "length", 5) is not None and getattr(args, "length", 5) < 2:
        parser.error("--length must be at least 2")
    from rundir.command import run_command

    def body() -> int:
        _check_numbers(args)
        _check_outputs(args)
        _COMMANDS[args.command](args)
        return 0

    # a full or read-only disk (OSError): the file being written is not left
    return run_command("vo-eval", body, (ValueError, FileNotFoundError))


if __name__ == "__main__":
    sys.exit(main())
