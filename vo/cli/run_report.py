"""What ``vo-run`` says after a run: its directory, which pose back-end made it, the scale
warnings, the ATE table where ground truth exists and the Rerun recording (``--rerun``)."""

from __future__ import annotations

import sys
from pathlib import Path


def baselines_available() -> bool:
    """The mean-odometry baseline needs the KITTI ground truth of 00-08."""
    from eval.summary import default_gt_dir

    gt = default_gt_dir()
    return gt is not None and (Path(gt) / "poses" / "00.txt").is_file()


#: vo-run warns when the scale chain moved the run's unit by more than this factor
SCALE_DRIFT_WARN = 2.0


def warn_scale_drift(run_dir: Path) -> None:
    """Say so when the scale chain moved the unit a lot: on real video the shipped network's
    depth changes less between frames than its motion implies, and the ratio chain's
    trajectory shrinks (vo.inference.scale, docs/training.md); --scale-chain ground anchors it
    to the camera height, none keeps per-triplet units."""
    from rundir import read_manifest

    chain = read_manifest(run_dir).get("scale_chain") or {}
    drift = chain.get("scale_range")
    if chain.get("enabled") and drift is not None and drift > SCALE_DRIFT_WARN:
        print(f"vo-run: warning: the scale chain moved the run's unit by {drift:.1f}x over "
              f"{chain.get('pairs')} pairs (final {chain.get('final_scale'):.3g}); the network's "
              "depth is not consistent between frames here, so the full trajectory's scale "
              "drifts; --scale-chain ground anchors it to the camera's height on road "
              "footage, none keeps each triplet's own unit", file=sys.stderr)


def warn_not_metric(units: dict) -> None:
    """--camera-height given, but no frame showed a ground plane: the run is not in metres."""
    if units.get("camera_height") is not None and not units.get("metric"):
        print("vo-run: warning: --camera-height: no frame showed a level ground plane in its "
              "depth, so the run is in the first frame's unit, not metres (run.json units)",
              file=sys.stderr)


#: a note when the geometric back-end took the network's motion on more than this share of pairs
FALLBACK_NOTE_SHARE = 0.2


def pose_summary(pose: dict) -> str:
    """One line on which pose back-end made the run (run.json's ``pose``) and, for the
    geometric one, how its pairs were solved; a note where geometry failed on many pairs and
    the network's motion stands in (the run is still written, every pair counted)."""
    from rundir.format import describe_pose

    line = f"pose: {describe_pose(pose)}"
    if pose.get("backend") != "geometric":
        return line
    pairs, fallbacks = pose.get("pairs") or 0, pose.get("fallbacks") or 0
    if pairs and fallbacks / pairs > FALLBACK_NOTE_SHARE:
        reasons = "; ".join(f"{k}: {v}" for k, v in (pose.get("fallback_reasons") or {}).items())
        line += (f"\nvo-run: note: geometry failed on {fallbacks} of {pairs} pairs ({reasons}); "
                 "those pairs take the network's motion (--pose net runs the network alone)")
    return line


def report(args, run_dir: Path, seq, data_root: Path) -> None:
    """After the run: its directory, the scale warnings, the ATE table where ground truth
    exists (unless ``--no-eval``), the Rerun recording with ``--rerun``."""
    from rundir import read_manifest

    print(f"run directory: {run_dir}")
    manifest = read_manifest(run_dir)
    print(pose_summary(manifest.get("pose") or {}))
    warn_scale_drift(run_dir)
    units = manifest.get("units") or {}
    warn_not_metric(units)
    if not args.no_eval and seq.poses is not None:
        from eval.table import build_table, to_markdown

        try:
            print(to_markdown(build_table([run_dir],
                                          baselines=baselines_available() or "zero")))
            if units.get("metric"):  # the metres as written
                se3 = to_markdown(build_table([run_dir], align="se3"))
                print(se3[se3.index("Full trajectory"):])
        except ValueError as exc:  # the run is written; a degenerate GT only costs the table
            print(f"vo-run: evaluation skipped: {exc}", file=sys.stderr)
    if args.rerun:
        from viz.recording import write_recording

        rrd = write_recording(run_dir, data_root=data_root)
        print(f"recording: {rrd}")


