"""The geometric back-end offline over one plain run's depth, one configuration at a time: how
the tables of ``GeometricConfig``'s weights (``ground_scale_weight``, ``road_depth_weight``,
``road_prior``, ``depth_scale_weight``, ...; docs/pose.md, vo/inference/geometric.py) are
reproduced.

    python3 -m bench.bench_geometric_offline [--clips 04,raw0005] [--frames 51]
        [--set ground_scale_weight=0.2 --set depth_scale_weight=0.05,road_prior=2] [--json OUT]

For each clip, one metric plain run (``vo-run CLIP --pose net --camera-height 1.65 --backend
torch --precision fp32``: the shipped teacher's depth in metres and its pair motions), then
:class:`vo.inference.geometric.GeometricPose` over the native frames with that depth, the run's
motions as the network's guess and 1.65 m as the camera's height, once with the defaults and
once per ``--set`` (``GeometricConfig`` fields, comma-separated; ``road.FIELD=V`` sets a
``RoadScaleConfig`` field). The road plane is fitted to each frame's depth here (a run takes
the scale chain's anchor plane instead: the same RANSAC on the same depth, so a run and this
harness agree to the few per mille the road's chain moves by). Columns: 5-frame ATE, Sim(3) and
SE(3) ATE (m), path length over the ground truth's. Printed, never asserted; the held-out 07
and raw drive 0009 are refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from bench.common import (
    KITTI_MINI,
    SHARED_DATA,
    check_results_path,
    markdown_table,
    score_trajectory,
    vo_run,
    write_results,
)

RAW_DRIVE = "2011_09_26_drive_0005_sync_02"
HELD_OUT = ("07", "0009")


def parse_set(text: str):
    """``field=v,road.field=v`` -> a GeometricConfig."""
    from vo.inference.geometric import GeometricConfig
    from vo.inference.road_scale import RoadScaleConfig

    base, road = GeometricConfig(), {}
    top = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        target, obj = (road, RoadScaleConfig()) if key.startswith("road.") else (top, base)
        name = key.removeprefix("road.")
        if name not in {f.name for f in dataclasses.fields(obj)}:
            raise SystemExit(f"--set {text}: {key!r} is not a field of {type(obj).__name__}")
        kind = type(getattr(obj, name))
        target[name] = (value.lower() in ("1", "true", "yes")) if kind is bool else kind(value)
    if road:
        top["road"] = dataclasses.replace(base.road, **road)
    return dataclasses.replace(base, **top)


def plain_run(name: str, n: int, work: Path) -> Path:
    out = work / f"{name}-plain"
    if name == "raw0005":
        argv = [RAW_DRIVE, "--format", "kitti-raw", "--data-root",
                str(SHARED_DATA / "kitti-raw-train")]
    else:
        argv = [name, "--data-root", str(KITTI_MINI)]
    vo_run(argv + ["--frames", f"0:{n}", "--pose", "net", "--camera-height", "1.65",
                   "--backend", "torch", "--precision", "fp32"], out)
    return out


def offline(run_dir: Path, cfg) -> np.ndarray:
    """The geometric back-end's trajectory over ``run_dir``'s frames, depth and motions."""
    from rundir.reader import load_depth, read_run
    from vo.data.formats import open_sequences
    from vo.data.kitti import open_sequence
    from vo.inference.geometric import GeometricPose

    run = read_run(run_dir)
    m = run.manifest
    if m["sequence"].startswith("2011_"):
        seq = open_sequences("kitti-raw", SHARED_DATA / "kitti-raw-train", [m["sequence"]])[0]
    else:
        seq = open_sequence(m["sequence"], KITTI_MINI)
    K = np.asarray(seq.K_native, dtype=np.float64)
    height = (m.get("units") or {}).get("camera_height") or 1.65
    be = GeometricPose(cfg)
    first = m["first_frame"]
    poses = [np.eye(4)]
    image_k = seq.read_image(first, keep_gray=True)
    for i, T_net in enumerate(run.motions):
        k = first + i
        image_k1 = seq.read_image(k + 1, keep_gray=True)
        T, _info = be.estimate(image_k, image_k1, load_depth(run, k), K, T_net,
                               camera_height=height)
        poses.append(poses[-1] @ T)
        image_k = image_k1
    return np.stack(poses)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", default="04,raw0005")
    p.add_argument("--frames", type=int, default=51)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=V,...")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    out = check_results_path(args.json)
    from rundir.reader import read_run
    from vo.inference.geometric import GeometricConfig

    configs = [("defaults", GeometricConfig())] + [(s, parse_set(s)) for s in args.set]
    work = Path(tempfile.mkdtemp(prefix="bench_geometric_offline_"))
    rows = []
    for name in args.clips.split(","):
        if name in HELD_OUT:
            raise SystemExit(f"{name} is held out: never tuned on (bench/README.md)")
        run_dir = plain_run(name, args.frames, work)
        gt = read_run(run_dir).gt_poses
        for label, cfg in configs:
            poses = offline(run_dir, cfg)
            rows.append({"clip": name, "config": label, **score_trajectory(poses, gt, work)})
            print(rows[-1], flush=True)
    markdown_table(["clip", "configuration", "5-frame ATE", "Sim(3) ATE (m)", "SE(3) ATE (m)",
                    "path / GT"],
                   [[r["clip"], r["config"], f"{r['ate5']:.4f}", f"{r['ate_sim3']:.3f}",
                     f"{r['ate_se3']:.3f}", f"{r['path']:.3f}"] for r in rows])
    write_results(out, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
