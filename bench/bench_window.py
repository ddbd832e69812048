"""The sliding-window bundle adjustment (``vo-run --window N``) against the pair-by-pair
geometric back-end, on the same pairs: one ``--pose geometric`` run a clip records each pair's
motion and inlier tracks, then each window configuration is replayed over them offline.

    python3 -m bench.bench_window [--clips 04,raw0005] [--set size=3 --set size=5,depth_sigma=0.3]
        [--solvers] [--json OUT.json]

Shipped checkpoint at its size, ``--camera-height 1.65``, first 51 frames (07: 160; held out:
score it only after the choice). Columns: 5-frame ATE, full-trajectory Sim(3) ATE and SE(3)
ATE in metres, path length over the ground truth's, and the window's own milliseconds a frame
(the replay alone: the run's networks and tracking are the same for every row). ``--set``
takes :class:`vo.inference.window.WindowConfig` fields, comma-separated, one configuration a
flag; ``--solvers`` adds SciPy's trust-region least squares on the same problems beside the
window's Levenberg-Marquardt. Printed, never asserted.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import (
    SHARED_DATA,
    check_results_path,
    markdown_table,
    score_trajectory,
    write_results,
)

RAW_DRIVE = "2011_09_26_drive_0005_sync_02"
HELD_OUT = "07"


def open_clip(name: str):
    from vo.data import open_sequence
    from vo.data.formats import open_sequences

    if name == "raw0005":
        return open_sequences("kitti-raw", SHARED_DATA / "kitti-raw-train", [RAW_DRIVE])[0]
    return open_sequence(name, SHARED_DATA / "kitti-odometry-mini")


def record(seq, model, size, n: int, work: Path) -> list[tuple[np.ndarray, tuple | None]]:
    """Each pair's pair-by-pair motion and its inlier tracks, from one geometric run."""
    import vo.inference.pose_stages as stages
    from vo.inference.engine import run_sequence
    from vo.inference.options import (
        InferenceOptions,
        OutputOptions,
        PoseOptions,
        RunOptions,
        ScaleOptions,
    )

    pairs: list = []

    class Recorder(stages.GeometricPairs):
        def release(self, pair, T):
            tracks = self.backend.last_tracks
            pairs.append((np.array(T), None if tracks is None else tuple(map(np.array, tracks))))
            return [T]

    saved = stages.GeometricPairs
    from vo.inference import engine

    engine.GeometricPairs = Recorder
    try:
        run_sequence(seq, model, work / seq.name, RunOptions(
            inference=InferenceOptions(size=size, frames=(0, n)),
            scale=ScaleOptions(camera_height=1.65), pose=PoseOptions(source="geometric"),
            output=OutputOptions(progress=False)))
    finally:
        engine.GeometricPairs = saved
    return pairs


def replay(pairs, K, cfg, window_class=None) -> tuple[np.ndarray, float]:
    """The trajectory through the window configured by ``cfg`` (None: the pairs as they are)
    and the window's milliseconds a frame (``window_class``: another solver's window)."""
    from vo.inference.window import SlidingWindow

    t0 = time.perf_counter()
    if cfg is None:
        out = [T for T, _ in pairs]
    else:
        win = (window_class or SlidingWindow)(cfg, K)
        out = []
        for T, tracks in pairs:
            out += win.add(T, tracks)
        out += win.finish()
    ms = (time.perf_counter() - t0) / len(pairs) * 1000
    poses = [np.eye(4)]
    for T in out:
        poses.append(poses[-1] @ T)
    return np.stack(poses), ms


def parse_set(text: str) -> dict:
    from vo.inference.window import WindowConfig

    fields = WindowConfig.__dataclass_fields__
    out = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        if key not in fields:
            raise SystemExit(f"--set {text}: {key!r} is not a WindowConfig field "
                             f"({', '.join(fields)})")
        out[key] = type(getattr(WindowConfig(), key))(value)
    return out


def scipy_window(cfg):
    """A window whose problems SciPy's trust-region least squares solves (``--solvers``)."""
    from scipy.optimize import least_squares

    from vo.inference import window

    class SciPyWindow(window.SlidingWindow):
        def _solve(self):
            frames = self._frames()
            pb = self._problem(frames) if len(frames) > 1 else None
            if pb is None:
                return
            res = window._Residuals(pb, self.cfg)
            x0 = res.x0()
            if not np.all(np.isfinite(x0)):
                return
            out = least_squares(res.residuals, x0, method="trf", loss="huber", f_scale=1.0,
                                max_nfev=self.cfg.max_nfev, x_scale="jac", tr_solver="lsmr")
            R, t, _ = res.unpack(out.x)
            for f, Rf, tf in zip(frames, R, t):
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = Rf, tf
                self.pose[f] = T
    return SciPyWindow


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", default="04,raw0005")
    p.add_argument("--set", action="append", default=None, metavar="FIELD=V,...",
                   help="a WindowConfig to replay (default: the defaults)")
    p.add_argument("--solvers", action="store_true")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    out = check_results_path(args.json)
    from vo.inference.lite import SHIPPED_CHECKPOINT
    from vo.inference.window import WindowConfig
    from vo.method.checkpoint import load_model

    configs = [("pair by pair", None)] + [
        (s, WindowConfig(**parse_set(s))) for s in (args.set or ["size=3"])]
    model, cfg, _ = load_model(SHIPPED_CHECKPOINT)
    size = tuple(cfg["data"]["size"])
    rows = []
    work = Path(tempfile.mkdtemp(prefix="bench_window_"))
    for name in args.clips.split(","):
        seq = open_clip(name)
        n = min(160 if name == HELD_OUT else 51, len(seq))
        pairs = record(seq, model, size, n, work)
        K = np.asarray(seq.K_native, dtype=np.float64)
        variants = list(configs)
        if args.solvers:
            variants += [(f"{label} (SciPy TRF)", c) for label, c in configs if c is not None]
        for label, c in variants:
            if "SciPy" in label:
                poses, ms = replay(pairs, K, c, scipy_window(c))
            else:
                poses, ms = replay(pairs, K, c)
            rows.append({"clip": name, "variant": label,
                         **score_trajectory(poses, seq.poses[:n], work),
                         "window_ms_per_frame": ms})
            print(rows[-1], flush=True)
    markdown_table(["clip", "variant", "5-frame ATE", "Sim(3) ATE (m)", "SE(3) ATE (m)",
                    "path / GT", "window ms / frame"],
                   [[r["clip"], r["variant"], f"{r['ate5']:.4f}", f"{r['ate_sim3']:.3f}",
                     f"{r['ate_se3']:.3f}", f"{r['path']:.3f}",
                     f"{r['window_ms_per_frame']:.1f}"] for r in rows])
    write_results(out, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
