"""Benchmark: every trajectory metric of a full sequence-09 run (1,591 poses).

Builds a run directory (poses.txt, motions.txt, run.json) from the
kitti-odom-eval example prediction ``example_1/09.txt`` (or, without the
shared data, from a synthetic 1,591-pose drive), then times reading, the
5-frame ATE, the full-trajectory metrics under each alignment, the whole
``evaluate_run`` and a top-view plot. Prints figures; asserts nothing.

    python3 -m bench.bench_eval
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

T0 = time.perf_counter()
import numpy as np

from bench.common import SHARED_DATA
from eval.ate5 import ate_snippets
from eval.io import read_poses, read_run, write_poses
from eval.summary import evaluate_run
from eval.trajectory import align_to_gt, trajectory_metrics

T_IMPORT = time.perf_counter() - T0


def synthetic(n: int = 1591) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial.transform import Rotation

    s = np.arange(n, dtype=float)
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, :3, :3] = Rotation.from_rotvec(np.stack([0 * s, 0.004 * s, 0 * s], 1)).as_matrix()
    gt[:, :3, 3] = np.stack([150 * np.sin(s / 300), 0 * s, 150 * np.sin(s / 150) + s], 1)
    pred = gt.copy()
    pred[:, :3, 3] *= 1.02
    return gt, pred


def timed(label: str, fn, repeat: int = 3):
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    print(f"  {label:<38} {best * 1000:8.1f} ms")
    return out, best


def main() -> None:
    gt_file = SHARED_DATA / "kitti-odometry-gt" / "poses" / "09.txt"
    example = SHARED_DATA / "reference" / "kitti-odom-eval-examples" / "example_1" / "09.txt"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if gt_file.is_file() and example.is_file():
            _, gt = read_poses(gt_file)
            _, pred = read_poses(example)
            source = f"{example} vs {gt_file}"
        else:
            gt, pred = synthetic()
            gt_file = tmp / "gt09.txt"
            write_poses(gt_file, gt)
            source = "synthetic 1,591-pose drive (shared data not found)"
        run = tmp / "run09"
        run.mkdir()
        pred = np.linalg.inv(pred[:1]) @ pred
        write_poses(run / "poses.txt", pred)
        write_poses(run / "motions.txt", np.linalg.inv(pred[:-1]) @ pred[1:])
        (run / "run.json").write_text(json.dumps({"format": "vo-run", "version": 1, "sequence": "09",
                                                  "first_frame": 0, "frame_count": int(pred.shape[0]),
                                                  "gt_poses": str(gt_file)}))
        print(f"eval benchmark: {pred.shape[0]} poses; {source}")
        print(f"  {'import eval (numpy, scipy, evo)':<38} {T_IMPORT * 1000:8.1f} ms")
        data, _ = timed("read_run (poses, motions, GT)", lambda: read_run(run))
        timed("5-frame ATE (1587 snippets)", lambda: ate_snippets(data.gt_poses, data.poses, 5,
                                                                   pred_motions=data.motions))
        for method in ("none", "scale", "se3", "sim3"):
            timed(f"traj metrics --align {method}", lambda m=method: trajectory_metrics(align_to_gt(
                data.gt_frames_all, data.gt_poses_all, data.frames, data.poses, m)))
        res, t_all = timed("evaluate_run (all metrics, sim3)", lambda: evaluate_run(run))
        from eval.plot import plot_top_view

        aligned = align_to_gt(data.gt_frames_all, data.gt_poses_all, data.frames, data.poses, "sim3")
        _, t_plot = timed("top-view PNG (matplotlib Agg)", lambda: plot_top_view(aligned, tmp / "p.png"), 1)
        total = T_IMPORT + t_all
        print(f"  ATE-5 {res['ate5_mean']:.4f} ± {res['ate5_std']:.4f} m, ATE {res['ate']:.3f} m, "
              f"t_err {res['t_err']:.3f} %, r_err {res['r_err']:.3f} deg/100 m")
        print(f"all metrics of one run incl. imports: {total:.2f} s (target < 3 s); with plot {total + t_plot:.2f} s")


if __name__ == "__main__":
    main()
