"""The ``vo-run`` engine: a model over a whole sequence, into a run directory (``vo.cli.run`` is its
command line).

The sequence is streamed: at most ``batch + 2`` preprocessed frames are held at once, depth is
written frame by frame, so memory stays flat whatever the sequence's length.

Which of the overlapping 3-frame predictions is used: the 3-frame network predicts, for the
triplet centred at k, both ``T_k-1_k`` and ``T_k_k+1``; every inner pair ``(k, k+1)`` is thus
predicted twice, by the triplets centred at k and at k+1. Both are estimates of the same motion
from the same training objective, so by default (``--pair-motion mean``) we average them on
SE(3) (mean of the two se(3) logs, mapped back with exp), which cancels part of their noise;
``forward`` (only the triplet centred at k, whose middle-frame depth is frame k's) and
``backward`` are available (:data:`PAIR_MOTIONS`). The first and last pairs have one estimate
only.

Units: every frame's depth and motion are brought into the first frame's unit by
:class:`vo.inference.scale.ScaleChain` (``scale_chain="depth"``), each frame's depth computed once
(plain runs) or by the refined weights of its triplet (refinement).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vo.common.progress import Progress, format_duration
from vo.data.preprocess import Preprocess
from vo.inference.checks import check_options, parse_frames
from vo.inference.frames import FrameSource, TripletPredictor, predict, triplet_batch
from vo.inference.manifest import build_manifest, gt_poses
from vo.inference.objects import GeometricObjects, ObjectLog
from vo.inference.options import RunOptions
from vo.inference.pairs import PairMotions
from vo.inference.pose_stages import (
    GeometricPairs,
    NetPairs,
    PairInput,
    PoseStage,
    WindowedPairs,
)

__all__ = ["GROUND_ANCHOR", "FrameProgress", "RunSetup", "run_sequence"]

#: the camera height's weight in each frame's scale with scale_chain="ground" (vo.inference.scale); chosen
#: on sequences no trajectory figure is scored on (KITTI 04, synthetic test1/test2, shipped
#: checkpoint; bench/bench_scale_chain.py): full-trajectory Sim(3) ATE 0.40 / 2.69 / 3.04 m
#: against 2.74 / 3.51 / 4.35 for the ratio chain alone and 0.54 / 2.68 / 3.08 unchained
#: (anchor 0.1: 0.32 on 04; 0.5: 0.60; 1: 0.64; ``bench/bench_scale_chain.py --anchor A``)
GROUND_ANCHOR = 0.2


class FrameProgress(Progress):
    """A progress bar in frames and frames/s (the training bar speaks in steps)."""

    def __init__(self, total: int, label: str) -> None:
        super().__init__(total=total, every_s=10.0)
        self.label = label

    def line(self) -> str:
        frac = 0.0 if self.total <= 0 else min(1.0, self._step / self.total)
        filled = round(frac * self.width)
        bar = "#" * filled + "-" * (self.width - filled)
        return (f"{self.label}: frame {self._step}/{self.total} [{bar}] {self.rate():.2f} "
                f"frames/s | ETA {format_duration(self.eta())}")


class _Run:
    """The state of one run between batches: the scale chain, the pair estimates, the
    trajectory in memory and the object log, written to ``writer`` as they complete."""

    def __init__(self, writer, chain, a: int, b: int, pair_motion: str, objects,
                 pose: PoseStage) -> None:
        self.writer, self.chain, self.a, self.b = writer, chain, a, b
        self.pairs = PairMotions(b - a, pair_motion)
        self.objects = objects  # an ObjectLog in motion mode, else None
        self.pose = pose  # the pose back-end (vo.inference.pose_stages)
        #: run-unit depth of each frame whose outgoing pair is not given to the back-end yet;
        #: None: the back-end reads no depth (the network's pose, unrefined)
        self.pair_depth: dict[int, np.ndarray] | None = (
            {} if pose.name != "net" or pose.refine is not None else None)
        self.next_pair = 0  # the pairs given to the back-end
        self.fwd_raw: dict[int, np.ndarray] = {}  # T_c_c+1 of centre c in frame c's own unit
        self.prev_scaled_depth = None
        self.poses = [np.eye(4)]  # T_w_k, chained as the writer chains them

    def add_triplet(self, i: int, c: int, ego: np.ndarray, pred: dict, raw_depth, masks,
                    orig_ids) -> None:
        """Depth, pair estimates and object records of triplet ``i`` (centred at ``c``)."""
        from vo.inference.scale import scaled_translation

        p, writer, chain = c - self.a, self.writer, self.chain
        if p == 1:
            d_first = raw_depth(i, self.a, c)
            d_first = (d_first * chain.start(d_first)).astype(np.float32)  # g_0: 1 or metres
            self.prev_scaled_depth = d_first
            writer.add_depth(self.a, d_first)
            if self.pair_depth is not None:
                self.pair_depth[self.a] = d_first
        d_c = raw_depth(i, c, c)
        g_c = chain.step(d_c, T_fwd=self.fwd_raw.pop(c - 1, None), T_bwd=ego[i, 0])
        scaled_c = (d_c * g_c).astype(np.float32)
        writer.add_depth(c, scaled_c)
        if self.pair_depth is not None:
            self.pair_depth[c] = scaled_c
        ego_c = scaled_translation(ego[i], g_c)  # [T_c-1_c, T_c_c+1] in the run's unit
        self.pairs.add(p, ego_c[0], ego_c[1])
        self.fwd_raw[c] = ego[i, 1]
        if self.objects is not None and "objects" in pred:
            objects_c = scaled_translation(pred["objects"][i].detach().double().cpu().numpy(),
                                           g_c)
            self.objects.flush(writer, self.poses, self.a)  # pairs written since
            self.objects.add(writer, objects_c, c, orig_ids[i], masks[i],
                             [self.prev_scaled_depth, scaled_c], ego=ego_c)
        self.prev_scaled_depth = scaled_c
        if p == self.b - self.a - 2:
            d_last = raw_depth(i, self.b - 1, c)
            g_last = chain.step(d_last, T_fwd=self.fwd_raw.pop(c, None), T_bwd=None)
            writer.add_depth(self.b - 1, (d_last * g_last).astype(np.float32))

    def emit_pairs(self, last_centre: int) -> None:
        """The pairs whose estimates are complete, through the pose back-end; what it
        releases written."""
        for T in self.pairs.ready(last_centre):
            k = self.a + self.next_pair
            self.next_pair += 1
            depth_k = self.pair_depth.pop(k) if self.pair_depth is not None else None
            plane = self.chain.take_plane(k - self.a)
            self.write(self.pose.push(PairInput(k, np.asarray(T), depth_k, plane)))

    def write(self, motions: list[np.ndarray]) -> None:
        for T in motions:
            self.writer.add_motion(T)
            self.poses.append(self.poses[-1] @ np.asarray(T, dtype=np.float64))


@dataclass
class RunSetup:
    """What :func:`run_sequence` builds before its first frame."""

    a: int  # the run's frames: a .. b-1
    b: int
    use_masks: bool  # motion modes
    scale_chain: str  # as auto resolved it
    pipeline: bool
    batch: int  # 1 in refinement modes
    refiner: object  # a Refiner in refinement modes, else None
    config: dict  # run.json's config, with how the loop runs
    pre: Preprocess
    K: object  # 3x3 tensor, pixels of the network input
    class_of: dict  # instance id -> class index
    predictor: TripletPredictor
    chain: object  # the ScaleChain
    source: FrameSource
    pose: PoseStage | None = None  # the pose back-end (--pose, --pose-refine)
    geo_objects: GeometricObjects | None = None  # --object-motion geometric


def _setup(seq, model, o: RunOptions, scale_chain: str, pipeline: bool) -> RunSetup:
    """The frames, the refiner, preprocessing, K, the scale chain and the frame source."""
    import torch

    from vo.data.dataset import class_index
    from vo.inference.refine import RefineConfig, Refiner
    from vo.inference.scale import ScaleChain

    inf = o.inference
    a, b = inf.frames if inf.frames else parse_frames(None, len(seq), seq.name)
    use_masks = inf.mode.startswith("motion")
    refiner = Refiner(model, inf.refine or RefineConfig()) if "refine" in inf.mode else None
    batch = 1 if refiner is not None else inf.batch
    config = dict(o.output.config or {})  # run.json records how the loop ran, as decided here
    config["inference"] = {**config.get("inference", {}), "batch": batch,
                           "pipeline": bool(pipeline), "threads": torch.get_num_threads()}
    pre = Preprocess(tuple(inf.size), seq.native_size)
    K = torch.tensor(pre.K(seq.K_native), dtype=torch.float32, device=inf.device)
    chain = ScaleChain(K.cpu().double().numpy(), enabled=scale_chain in ("depth", "ground"),
                       ground_anchor=GROUND_ANCHOR if scale_chain == "ground" else 0.0,
                       camera_height=o.scale.camera_height)
    s = RunSetup(a, b, use_masks, scale_chain, pipeline, batch, refiner, config, pre, K,
               {i: class_index(c) for i, c in seq.class_map.items()},
               TripletPredictor(use_masks), chain,
               FrameSource(seq, pre, use_masks, model, inf.device, o.objects.id_alignment))
    _pair_stages(seq, o, s)
    return s


def _pair_stages(seq, o: RunOptions, s: RunSetup) -> None:
    """The stages that read native frames or the run's depth: the pose back-end (``--pose``,
    ``--pose-refine``) and ``--object-motion geometric``."""
    refine = None
    if o.pose.refine_steps:
        from vo.inference.pose_refine import PairPoseRefiner

        refine = PairPoseRefiner(s.source, s.K, o.pose.refine_steps, o.pose.refine_options)
    if o.pose.source == "geometric":
        from vo.inference.geometric import GeometricPose

        s.source.native = {}
        window = o.pose.window
        if window is not None and window.size > 0:
            s.pose = WindowedPairs(GeometricPose(o.pose.geometric), s.source, seq.K_native,
                                   window, s.chain, refine=refine)
        else:
            s.pose = GeometricPairs(GeometricPose(o.pose.geometric), s.source, seq.K_native,
                                    s.chain, refine=refine)
        s.chain.keep_planes = True  # the road's warp starts from the plane the anchor fitted
    else:
        s.pose = NetPairs(refine=refine)
    if o.objects.motion == "geometric":
        if s.source.native is None:
            s.source.native = {}
        s.geo_objects = GeometricObjects(s.source, seq.K_native, o.objects.geometric,
                                         exact_ids=o.objects.id_alignment == "ids",
                                         prune=s.pose.name == "net")


def _open_writer(seq, out: Path, o: RunOptions, s: RunSetup):
    """The run's writer (complete or absent), threaded with a frame reader when pipelined."""
    from rundir import RunWriter

    writer = RunWriter(out, overwrite=o.output.overwrite,
                       protect=(o.output.data_root, seq.path, getattr(seq, "image_dir", None)))
    if s.pipeline:
        from vo.inference.pipeline import FrameReader, ThreadedWriter

        writer = ThreadedWriter(writer)
        s.source.reader = FrameReader(s.source.read, range(s.a, s.b), ahead=o.inference.read_ahead)
    writer.first_frame = s.a
    return writer


def _stream(seq, o: RunOptions, s: RunSetup, writer, bar) -> _Run:
    """Every triplet through the networks, batch by batch; depth, motions and objects written
    as they complete."""
    a, b = s.a, s.b
    writer.write_times(seq.times[a:b])
    writer.add_first_pose()
    run = _Run(writer, s.chain, a, b, o.pose.pair_motion,
               ObjectLog(seq, s.K, s.geo_objects) if s.use_masks else None, s.pose)
    centres = list(range(a + 1, b - 1))
    for start in range(0, len(centres), s.batch):
        chunk = centres[start:start + s.batch]
        s.source.forget_before(chunk[0] - 1)
        bt, orig_ids = triplet_batch(s.source, chunk, s.class_of, s.K, o.inference.size,
                                      o.inference.device)
        pred, raw_depth = predict(s.source, chunk, bt, s.predictor, s.refiner, (a, b - 1))
        ego = pred["ego"].detach().double().cpu().numpy()
        for i, c in enumerate(chunk):
            run.add_triplet(i, c, ego, pred, raw_depth, bt["masks"], orig_ids)
        run.emit_pairs(chunk[-1] - a)
        if bar:  # frames whose depth is written
            bar.update(chunk[-1] - a + 1 + (1 if chunk[-1] == b - 2 else 0))
    run.write(s.pose.finish())
    if len(run.poses) != b - a:
        raise RuntimeError(f"internal error: wrote {len(run.poses) - 1} motions for {b - a} "
                           "frames")
    if s.pipeline:
        s.source.reader.close()
        writer.flush()
    return run


def _finish(seq, model, o: RunOptions, s: RunSetup, writer, run: _Run, elapsed: float) -> dict:
    """run.json's manifest, the pose back-ends' and the objects' summaries; the object log and
    its tracks written."""
    manifest = build_manifest(seq, model, o, s, gt_poses(seq, writer), elapsed)
    manifest["pose"] = s.pose.summary()
    if s.use_masks:
        run.objects.flush(writer, run.poses, s.a)
        manifest["object_motion"] = (s.geo_objects.summary() if s.geo_objects is not None
                                     else {"source": "net"})
        writer.write_json("object_tracks.json", {"tracks": run.objects.tracks(run.poses, s.a)})
    return manifest


def run_sequence(seq, model, out: Path, options: RunOptions | None = None) -> Path:
    """Run the model over ``seq`` and write the run directory ``out`` (see docs/run-directory.md)
    as ``options`` say (:class:`vo.inference.options.RunOptions`; None: every default).

    The steps: the options checked (:func:`_check_options`), the run's parts built
    (:func:`_setup`: frames, refiner, preprocessing, scale chain, frame source, the pair stages
    of ``--pose geometric``, ``--object-motion geometric`` and ``--pose-refine``), the writer
    opened (:func:`_open_writer`; reader and writer threads with ``pipeline``, the outputs the
    serial loop's), the triplets streamed (:func:`_stream`), run.json assembled
    (:func:`_finish`) and the directory published whole. On any error nothing is left under
    ``out``; the caller's model leaves as it came (continuous refinement adapts it)."""
    o = options if options is not None else RunOptions()
    scale_chain, pipeline = check_options(seq, model, o)
    s = _setup(seq, model, o, scale_chain, pipeline)
    writer = _open_writer(seq, out, o, s)
    t0 = time.perf_counter()
    bar = (FrameProgress(total=s.b - s.a, label=f"vo-run {seq.name} {o.inference.mode}")
           if o.output.progress else None)
    try:
        run = _stream(seq, o, s, writer, bar)
        manifest = _finish(seq, model, o, s, writer, run, time.perf_counter() - t0)
        if bar:
            bar.close()
        return writer.finish(manifest)
    except BaseException:
        if s.source.reader is not None:
            s.source.reader.close()
        writer.abort()
        raise
    finally:
        if s.refiner is not None:  # the caller's model leaves as it came (continuous adapts it)
            s.refiner.restore()
