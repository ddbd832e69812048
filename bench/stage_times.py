"""Where a vo-run's frame goes: the loop's time split by stage (issue 25).

    python3 -m bench.stage_times [--stages-json OUT] [VO-RUN FLAGS ...]
    python3 -m bench.stage_times 04 --data-root ../shared/data/kitti-odometry-mini

runs ``vo-run`` in this process with timers around the functions each stage calls and prints
milliseconds per frame: PNG decode, resize, the rest of a frame's read (conversion to the
network's float tensor), batching (the triplets' tensors), the depth net, the ego-motion net,
the scale chain, the pair motions' SE(3) mean, the run directory's writes, and the rest of the
loop (run.json's ``timings.total_s`` less the stages: Python between them). Each stage's time is
its own, without the stages it calls (a read inside the batching counts as read). Stages that
run on the pipeline's reader or writer thread are reported separately (they overlap the loop).

Importable: :func:`stage_times` returns ``{stage: seconds}`` and the run's ``run.json``. The
timers add a few microseconds a call; the figures are as loaded as the machine they ran on.
"""

from __future__ import annotations

import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from bench.common import check_results_path, write_results
from rundir import read_manifest


def _targets():
    """``(owner, attribute, stage)`` of every timed function."""
    import rundir.writer
    import vo.data.kitti
    import vo.inference.scale
    from vo.data.preprocess import Preprocess
    from vo.inference import engine, pairs
    from vo.inference.backends import InferenceModel
    from vo.inference.frames import FrameSource

    return [
        (vo.data.kitti, "read_image_file", "PNG decode"),
        (Preprocess, "image", "resize"),
        (FrameSource, "read", "read: to float tensor"),
        (engine, "triplet_batch", "batching"),
        (FrameSource, "depth_once", "batching"),
        (InferenceModel, "predict_depth", "depth net"),
        (InferenceModel, "predict_ego_motion", "ego-motion net"),
        (vo.inference.scale.ScaleChain, "step", "scale chain"),
        (vo.inference.scale.ScaleChain, "start", "scale chain"),
        (pairs, "se3_mean", "pair motions"),
        (rundir.writer.RunWriter, "add_depth", "writes"),
        (rundir.writer.RunWriter, "add_motion", "writes"),
    ]


class _Timers:
    """Exclusive time per stage, per thread (a stage called inside another is subtracted from
    the caller's)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.local = threading.local()
        self.lock = threading.Lock()

    def wrap(self, fn, stage: str):
        def timed(*args, **kwargs):
            stack = self.local.__dict__.setdefault("stack", [])
            frame = [0.0]  # time of the stages called inside this one
            stack.append(frame)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                total = time.perf_counter() - t0
                stack.pop()
                if stack:
                    stack[-1][0] += total
                name = stage if threading.current_thread() is threading.main_thread() \
                    else f"{stage} ({threading.current_thread().name} thread)"
                with self.lock:
                    self.seconds[name] = self.seconds.get(name, 0.0) + total - frame[0]
        timed.__wrapped__ = fn
        return timed


@contextmanager
def _timed(timers: _Timers):
    saved = []
    try:
        for owner, attr, stage in _targets():
            fn = owner.__dict__[attr]
            saved.append((owner, attr, fn))
            setattr(owner, attr, timers.wrap(fn, stage))
        yield
    finally:
        for owner, attr, fn in reversed(saved):
            setattr(owner, attr, fn)


def stage_times(argv: list[str]) -> tuple[dict[str, float], dict]:
    """``({stage: seconds}, run.json)`` of ``vo-run argv`` (which must name ``--out``)."""
    from vo.cli.run import main

    timers = _Timers()
    with _timed(timers):
        rc = main(argv)
    if rc != 0:
        raise RuntimeError(f"vo-run {' '.join(argv)} exited {rc}")
    out = Path(argv[argv.index("--out") + 1])
    manifest = read_manifest(out)
    loop = manifest["timings"]["total_s"]
    stages = dict(timers.seconds)
    on_main = sum(v for k, v in stages.items() if "thread)" not in k)
    stages["rest of the loop"] = loop - on_main
    return stages, manifest


def print_stages(stages: dict[str, float], frames: int, title: str) -> None:
    print(f"\n{title}: ms per frame by stage ({frames} frames)\n")
    print("| stage | ms/frame |")
    print("|---|---|")
    for k, v in sorted(stages.items(), key=lambda kv: -kv[1]):
        print(f"| {k} | {1e3 * v / frames:.1f} |")
    total = sum(v for k, v in stages.items() if "thread)" not in k)
    print(f"| **loop (run.json timings)** | **{1e3 * total / frames:.1f}** |")


def main() -> int:
    import tempfile

    argv = sys.argv[1:]
    json_out = None
    if "--stages-json" in argv:
        i = argv.index("--stages-json")
        json_out = check_results_path(argv[i + 1], "--stages-json")
        del argv[i:i + 2]
    with tempfile.TemporaryDirectory() as tmp:
        if "--out" not in argv:
            argv += ["--out", str(Path(tmp) / "run")]
        if "--no-eval" not in argv:
            argv.append("--no-eval")
        stages, manifest = stage_times(argv)
    inf = manifest["config"]["inference"]
    write_results(json_out, {"frames": manifest["frame_count"], "seconds": stages,
                             "inference": inf}, indent=None, flag="--stages-json")
    print_stages(stages, manifest["frame_count"],
                 f"vo-run {' '.join(argv)} [{inf['backend']} {inf['precision']}, "
                 f"{inf['threads']} threads, pipeline {inf['pipeline']}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
