"""Is the geometric back-end's direction offset a property of the clip (the ground truth's, or
the camera's) or noise? Estimate it on one half of a run, take it out of the other half, and
score that half.

    python3 -m bench.bench_offset_halves RUN [RUN ...] [--json OUT.json]

Each RUN is a run directory with ground truth (``vo-run SEQ --pose geometric``). For each, the
offset is the mean azimuth (about the camera's y axis, + right) and elevation (about x, + down)
of the pairs' translation directions against the ground truth's, over the pairs of one half
(pairs shorter than 0.3 m skipped: their direction is noise-bound); the other half's
translations are rotated by it and its 5-frame ATE scored before and after, both ways round
(estimate on the first half, score the second; and the reverse). An offset that is the clip's
lowers the scored half's ATE; one that is noise raises it. Printed, never asserted; nothing is
tuned here.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from bench.common import check_results_path, markdown_table, write_results

MIN_STEP_M = 0.3


def direction_angles(T: np.ndarray) -> tuple[float, float]:
    """Azimuth and elevation (deg) of a motion's translation in camera k."""
    x, y, z = T[:3, 3]
    return math.degrees(math.atan2(x, z)), math.degrees(math.atan2(y, math.hypot(x, z)))


def offset(motions: np.ndarray, gt_motions: np.ndarray) -> tuple[float, float] | None:
    """The mean (azimuth, elevation) difference of ``motions`` against ``gt_motions`` (deg)
    over the pairs the ground truth moves at least :data:`MIN_STEP_M`."""
    diffs = [np.subtract(direction_angles(T), direction_angles(G))
             for T, G in zip(motions, gt_motions) if np.linalg.norm(G[:3, 3]) >= MIN_STEP_M]
    if not diffs:
        return None
    d = np.mean(diffs, axis=0)
    return float(d[0]), float(d[1])


def take_out(motions: np.ndarray, off: tuple[float, float]) -> np.ndarray:
    """``motions`` with each translation turned back by the offset (azimuth about y, then
    elevation about x)."""
    az, el = math.radians(off[0]), math.radians(off[1])
    ca, sa = math.cos(-az), math.sin(-az)
    Ry = np.array([[ca, 0, sa], [0, 1, 0], [-sa, 0, ca]])
    Rx = np.array([[1, 0, 0], [0, math.cos(el), -math.sin(el)], [0, math.sin(el), math.cos(el)]])
    out = motions.copy()
    out[:, :3, 3] = motions[:, :3, 3] @ (Rx @ Ry).T
    return out


def score_halves(run_dir) -> list[dict]:
    from eval.ate5 import ate_snippets
    from rundir.reader import chain, motions_from_poses, read_run

    run = read_run(run_dir)
    if run.gt_poses is None:
        raise SystemExit(f"{run_dir}: no ground truth for this run")
    gt = run.gt_poses
    m, g = run.motions, motions_from_poses(gt)
    half = len(m) // 2
    rows = []
    for est, score in ((slice(0, half), slice(half, len(m))), (slice(half, len(m)),
                                                               slice(0, half))):
        off = offset(m[est], g[est])
        if off is None:
            continue
        ms = m[score]
        gt_half = gt[score.start:score.stop + 1]
        before = ate_snippets(gt_half, chain(ms))["mean"]
        after = ate_snippets(gt_half, chain(take_out(ms, off)))["mean"]
        rows.append({"run": str(run_dir), "sequence": run.manifest.get("sequence"),
                     "estimated_on": f"{est.start}-{est.stop}",
                     "scored_on": f"{score.start}-{score.stop}",
                     "offset_az_deg": off[0], "offset_el_deg": off[1],
                     "ate5_before": before, "ate5_after": after})
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    out = check_results_path(args.json)
    rows = [r for run in args.runs for r in score_halves(run)]
    markdown_table(["sequence", "offset from", "scored", "azimuth", "elevation",
                    "5-frame ATE", "offset taken out"],
                   [[r["sequence"], r["estimated_on"], r["scored_on"],
                     f"{r['offset_az_deg']:+.3f}", f"{r['offset_el_deg']:+.3f}",
                     f"{r['ate5_before']:.4f}", f"{r['ate5_after']:.4f}"] for r in rows])
    write_results(out, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
