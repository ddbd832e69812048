"""The road plane's translation length against exact poses on KITTI-size synthetic streets.

Each pair of each street is measured by :func:`vo.inference.road_scale.road_length` as the
geometric back-end measures it, but with the pose's exact rotation and direction and a length
guess 15 % long (the warp's start), so what is left is the road measurement's own error: its
ratio to the true length, summarised per street and over all (geometric mean, median, the
turns' mean). Configurations side by side: the default, without the corridor along the car's
path, with the corridor straight ahead.

The streets (``vo-synth kNNN --size 1242x375 --scenario static|mixed``, 100 frames) are
rendered into ``--data-root`` where they are missing (about 1.5 min each on one core); the
knobs of :class:`vo.inference.road_scale.RoadScaleConfig` were chosen on them.

    python3 -m bench.bench_road_scale [--data-root DIR] [--seeds 102,103,...] [--step 2]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from bench.common import check_results_path, render_synth, write_results
from vo.data import open_sequence, read_kitti_poses
from vo.inference.road_scale import RoadInput, RoadScaleConfig, road_length

CONFIGS = {
    "default": {},
    "no corridor": {"corridor": 0.0},
    "corridor straight": {"follow_turn": False},
}
MIXED = {106, 107}  # seeds rendered with moving cars and pedestrians (masks unused here)


def ensure_street(root: Path, seed: int, frames: int) -> str:
    name = f"k{seed}"
    if not (root / "poses" / f"{name}.txt").exists():
        scenario = "mixed" if seed in MIXED else "static"
        render_synth(root, name, seed, frames, (1242, 375), scenario)
    return name


def measure(root: Path, name: str, cfg: RoadScaleConfig, step: int) -> np.ndarray:
    """(pairs, 2): each measured pair's turn (deg) and road length / true length (nan: none)."""
    seq = open_sequence(name, root)
    poses = read_kitti_poses(root / "poses" / f"{name}.txt")
    K = np.asarray(seq.K_native, dtype=np.float64)
    plane = (np.array([0.0, 1.0, 0.0]), 1.65)
    rows = []
    for k in range(0, len(poses) - 1, step):
        T = np.linalg.inv(poses[k]) @ poses[k + 1]          # camera k+1 in camera k
        R = T[:3, :3].T
        t = -R @ T[:3, 3]                                     # X_k+1 = R X_k + t
        length = float(np.linalg.norm(t))
        if length < 0.1:                                      # stopped: nothing to measure
            continue
        turn = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        g0, g1 = (cv2.cvtColor(seq.read_image(j), cv2.COLOR_RGB2GRAY) for j in (k, k + 1))
        got, _ = road_length(RoadInput(g0, g1, 1.15 * length, plane), K, R, t / length, 1.65,
                             cfg)
        rows.append((turn, np.nan if got is None else got / length))
    return np.array(rows, dtype=np.float64).reshape(-1, 2)


def summary(r: np.ndarray) -> dict:
    """Measured pairs, their length / truth (geometric mean, median, rms of the log) and the
    turns' (more than 1 deg) geometric mean; None where nothing was measured."""
    r = r.reshape(-1, 2)
    ok = np.isfinite(r[:, 1])
    lr = np.log(r[ok, 1])
    turns = ok & (r[:, 0] > 1.0)
    some = bool(ok.any())
    return {"measured": int(ok.sum()), "pairs": len(r),
            "geo_mean": float(np.exp(lr.mean())) if some else None,
            "median": float(np.exp(np.median(lr))) if some else None,
            "rms_log": float(np.sqrt(np.mean(lr ** 2))) if some else None,
            "turns": int(turns.sum()),
            "turns_geo_mean": float(np.exp(np.log(r[turns, 1]).mean())) if turns.any() else None}


def _fmt(x: float | None) -> str:
    return "—" if x is None else f"{x:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", type=Path, default=Path("runs/bench-synth-kitti"))
    ap.add_argument("--seeds", default="102,103,104,105,106,107")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--step", type=int, default=2, help="every STEP-th pair (default 2)")
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    check_results_path(args.json)
    cv2.setNumThreads(1)
    names = [ensure_street(args.data_root, int(s), args.frames) for s in args.seeds.split(",")]
    rows = []
    print("| configuration | street | measured | geo-mean | median | rms log | turns: geo-mean |")
    print("|---|---|---|---|---|---|---|")
    for tag in args.configs.split(","):
        cfg = RoadScaleConfig(**CONFIGS[tag])
        every = []
        for name in names:
            r = measure(args.data_root, name, cfg, args.step)
            every.append(r)
            rows.append({"config": tag, "street": name, **summary(r)})
        rows.append({"config": tag, "street": "all", **summary(np.concatenate(every))})
        for row in rows[-len(names) - 1:]:
            tm = row["turns_geo_mean"]
            turns = "—" if tm is None else f"{tm:.3f} ({row['turns']})"
            print(f"| {tag} | {row['street']} | {row['measured']}/{row['pairs']} | "
                  f"{_fmt(row['geo_mean'])} | {_fmt(row['median'])} | {_fmt(row['rms_log'])} | "
                  f"{turns} |", flush=True)
    write_results(args.json, rows)


if __name__ == "__main__":
    main()
