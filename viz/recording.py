"""Write a Rerun recording (.rrd) of a vo-run run directory.

Entity layout (one concept per path, camera pose and pinhole on one entity,
rerun's structure_from_motion example):

    world                      ViewCoordinates RDF (static)
    world/camera               Transform3D T_w_c per frame, Pinhole (static)
    world/camera/image         EncodedImage (JPEG) of the input frame
    world/camera/depth         DepthImage, predicted depth (scaled, see below)
    world/camera/segmentation  SegmentationImage of instance ids (+ AnnotationContext)
    world/points               Points3D, the frame's back-projected cloud (world)
    world/map                  Points3D, fused map of the run (static, optional)
    world/trajectory/pred      LineStrips3D of the predicted camera path (static)
    world/trajectory/gt        LineStrips3D of the ground truth (static)
    world/objects/pred         Arrows3D per frame: object centroid -> predicted 3D motion
    world/objects/gt           Arrows3D per frame: ground-truth object motion
    world/objects/tracks       LineStrips3D of object_tracks.json (static)
    world/objects/gt_tracks    LineStrips3D of the ground-truth object paths (static)
    errors/translation         Scalars per frame: |t_pred - t_gt| after alignment
    errors/rotation_deg        Scalars per frame: geodesic angle of R_gt^T R_pred
    run                        TextDocument: the manifest summary (static)

Timelines: ``frame`` (absolute frame index) and ``time`` (times.txt, seconds).

Scale: depth is in network units (monocular, up to scale). With ground truth
the trajectory is aligned as ``vo-eval`` aligns it, and the same similarity
(scale s, and for 7dof/6dof a rotation and offset) moves the depth images,
clouds, object arrows and tracks, so they sit on the ground truth in metres.
"""

from __future__ import annotations

import colorsys
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from .blueprint import make_blueprint
from .geometry import (
    Sim3,
    fit_sim3,
    gt_object_motion,
    motion_matrix,
    object_motion_vector,
    per_frame_errors,
    rebase,
)
from .pointcloud import (
    MapAccumulator,
    backproject,
    depth_colours,
    read_image_rgb,
    read_mask,
    write_ply,
)
from .runreader import Run, load_depth, read_run

log = logging.getLogger(__name__)

DEFAULT_EVERY = 1
DEFAULT_VOXEL = 0.25  # metres with GT, network units otherwise
DEFAULT_MAX_DEPTH = 80.0  # KITTI's evaluation cap; same units as DEFAULT_VOXEL
DEFAULT_JPEG_QUALITY = 85
DEFAULT_ALIGN = "sim3"  # vo-eval's default (kitti-odom-eval 7dof)
APP_ID = "vo-viz"
MIN_MOTION = 1e-3  # GT objects moving less than this (m) per frame count as parked


@dataclass
class Alignment:
    """How the prediction was put on the ground truth (or not)."""

    method: str
    source: str
    sim3: Sim3
    poses: np.ndarray  # aligned T_w_k (N, 4, 4)
    gt: np.ndarray | None  # re-based GT (N, 4, 4)
    T_gt0_inv: np.ndarray | None  # inv(G_first): re-bases GT-world quantities (objects.txt)


def align_run(run: Run, method: str = DEFAULT_ALIGN) -> Alignment:
    """Re-base GT to the run's first frame and align the prediction to it (vo-eval protocol).

    The fitted similarity (scale s; rotation and offset for se3/sim3) is
    kept so depth, clouds and object motion follow the trajectory. A
    degenerate fit (e.g. sim3 on a straight path) falls back to ``scale``
    with a warning rather than failing the recording.
    """
    if run.gt_poses is None:
        return Alignment("none", "no ground truth", Sim3(), run.poses.copy(), None, None)
    gt = rebase(run.gt_poses)
    pred = rebase(run.poses)
    try:
        sim3, source = fit_sim3(gt, pred, method)
    except ValueError as exc:
        fallback = "scale" if method not in ("scale", "none") else "none"
        log.warning("%s alignment failed (%s); using %s", method, exc, fallback)
        method = fallback
        sim3, source = fit_sim3(gt, pred, "scale") if fallback == "scale" else (Sim3(), "none")
    return Alignment(method, source, sim3, sim3.poses(pred), gt, np.linalg.inv(run.gt_poses[0]))


def _colour(key: str) -> tuple[int, int, int]:
    """A stable, saturated colour per string (class name or instance)."""
    h = int(hashlib.sha1(key.encode()).hexdigest()[:6], 16) / 0xFFFFFF
    r, g, b = colorsys.hsv_to_rgb(h, 0.75, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def _instance_colour(cls: str, inst: int) -> tuple[int, int, int]:
    return _colour(f"{cls}:{inst}")


def _strip_ok(points: np.ndarray) -> bool:
    return len(points) >= 2 and bool(np.isfinite(points).all())


def _log_static(rec: rr.RecordingStream, run: Run, al: Alignment, has_masks: bool,
                image_plane: float) -> None:
    W, H = run.image_size
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    rec.log("world/camera", rr.Pinhole(image_from_camera=run.intrinsics, resolution=[W, H],
                                        camera_xyz=rr.ViewCoordinates.RDF,
                                        image_plane_distance=image_plane), static=True)
    if has_masks:
        ids = set(run.class_map)
        for o in run.objects:
            ids.add(o.id)
        infos = [rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0))]
        for i in sorted(ids - {0}):
            cls = run.class_map.get(i, "object")
            infos.append(rr.AnnotationInfo(id=i, label=f"{cls} {i}", color=_instance_colour(cls, i)))
        rec.log("world/camera/segmentation", rr.AnnotationContext(infos), static=True)
    rec.log("world/trajectory/pred", rr.LineStrips3D([al.poses[:, :3, 3]], colors=[(255, 140, 0)],
                                                      labels=["prediction"], radii=[-1.5]),
            static=True)
    if al.gt is not None:
        rec.log("world/trajectory/gt", rr.LineStrips3D([al.gt[:, :3, 3]], colors=[(40, 200, 80)],
                                                        labels=["ground truth"], radii=[-1.5]),
                static=True)
    strips, colours, labels = [], [], []
    for tr in run.tracks:
        pos = al.sim3.points(tr.positions)
        if _strip_ok(pos):
            strips.append(pos)
            colours.append(_instance_colour(tr.cls, tr.id))
            labels.append(f"{tr.cls} {tr.id}")
    if strips:
        rec.log("world/objects/tracks", rr.LineStrips3D(strips, colors=colours, labels=labels,
                                                         radii=[-1.0]), static=True)
    summary = {k: run.manifest.get(k) for k in ("sequence", "camera", "mode", "first_frame",
                                                "frame_count", "image_size", "checkpoint",
                                                "motion_source", "timings")}
    summary["alignment"] = {"method": al.method, "implementation": al.source,
                            "scale": al.sim3.s, "gt_poses": str(run.gt_pose_file)
                            if run.gt_pose_file else None}
    rec.log("run", rr.TextDocument("```json\n" + json.dumps(summary, indent=2, default=str)
                                   + "\n```", media_type=rr.MediaType.MARKDOWN), static=True)


def _gt_object_data(run: Run, al: Alignment, predicted: dict[int, set[int]]):
    """GT object motion in the display world: ({frame: [(origin, vector, label)]}, tracks).

    Synthetic sequences list every object of the map in ``objects.txt``
    (hundreds of parked cars); only objects that move between k and k+1, or
    that the run predicted at k, get an arrow, and only objects that move at
    all get a track.
    """
    if run.gt_objects is None or al.gt is None:
        return {}, []
    frame_to_k = {int(f): k for k, f in enumerate(run.frames)}
    by_obj: dict[int, dict[int, np.ndarray]] = {}
    cls_of: dict[int, str] = {}
    for g in run.gt_objects:
        if g.frame in frame_to_k:
            by_obj.setdefault(g.id, {})[g.frame] = al.T_gt0_inv @ g.T_w_o
            cls_of[g.id] = g.cls
    per_frame: dict[int, list] = {}
    tracks = []
    for oid, poses in by_obj.items():
        frames = sorted(poses)
        path = np.array([poses[f][:3, 3] for f in frames])
        if len(path) >= 2 and np.linalg.norm(np.diff(path, axis=0), axis=1).sum() > MIN_MOTION:
            tracks.append((oid, cls_of[oid], path))
        for f in frames:
            if f + 1 not in poses:
                continue
            T_w_k = al.gt[frame_to_k[f]]
            M_k = gt_object_motion(T_w_k, poses[f], poses[f + 1])
            c_cam = (np.linalg.inv(T_w_k) @ np.append(poses[f][:3, 3], 1.0))[:3]
            v_world = T_w_k[:3, :3] @ object_motion_vector(M_k, c_cam)
            if np.linalg.norm(v_world) > MIN_MOTION or oid in predicted.get(f, ()):
                per_frame.setdefault(f, []).append(
                    (poses[f][:3, 3], v_world, f"GT {cls_of[oid]} {oid}"))
    return per_frame, tracks


def write_recording(run_dir: str | os.PathLike, out: str | os.PathLike | None = None,
                    data_root: str | os.PathLike | None = None, every: int = DEFAULT_EVERY,
                    voxel: float = DEFAULT_VOXEL, ply: str | os.PathLike | None = None,
                    spawn: bool = False, serve: bool = False,
                    max_depth: float = DEFAULT_MAX_DEPTH, *, align: str = DEFAULT_ALIGN,
                    log_map: bool | None = None, jpeg_quality: int = DEFAULT_JPEG_QUALITY,
                    web_port: int = 9090, grpc_port: int = 9876,
                    progress: bool = False) -> Path | None:
    """Replay a run directory into a Rerun recording; return the .rrd path.

    ``every``: log images, depth and clouds of every N-th frame (poses, errors
    and object arrows of all frames). ``voxel`` / ``max_depth``: cloud
    down-sampling size and far cut, in metres when GT exists (depth scaled by
    the alignment scale), network units otherwise. ``ply``: also fuse the
    per-frame clouds into one map, log it once at ``world/map`` and write it
    as .ply (``log_map`` overrides whether it is logged). ``spawn``: open the
    native viewer on the written file; ``serve``: host the web viewer on
    127.0.0.1 only (blocks until interrupted). Default output
    ``RUN_DIR/recording.rrd``; written atomically. Raises RunDirError /
    RunDirNotFoundError naming the offending file.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if voxel < 0 or max_depth <= 0:
        raise ValueError(f"voxel must be >= 0 and max_depth > 0, got {voxel}, {max_depth}")
    t_start = time.perf_counter()
    run = read_run(run_dir, data_root=data_root)
    al = align_run(run, align)
    s = al.sim3.s
    out = Path(out) if out is not None else run.path / "recording.rrd"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    want_map = (ply is not None) if log_map is None else log_map
    spec = run.manifest.get("preprocess")
    size = run.image_size
    has_images = run.image_dir is not None
    has_masks = run.mask_dir is not None
    if not has_images:
        log.warning("%s: images not found (run.json image_dir %s); clouds coloured by depth",
                    run.path, run.manifest.get("image_dir"))

    by_frame: dict[int, list] = {}
    for o in run.objects:
        by_frame.setdefault(o.frame, []).append(o)
    gt_arrows, gt_tracks = _gt_object_data(
        run, al, {f: {o.id for o in objs} for f, objs in by_frame.items()})
    errors = per_frame_errors(al.gt, al.poses) if al.gt is not None else None

    rec = rr.RecordingStream(APP_ID)  # a fresh recording id: re-recordings must not merge
    blueprint = make_blueprint(has_images, has_masks, al.gt is not None)
    rec.save(tmp, default_blueprint=blueprint)
    # The map needs a grid even when the per-frame clouds are not down-sampled.
    warned_empty = False
    accumulator = MapAccumulator(voxel if voxel > 0 else DEFAULT_VOXEL) \
        if (want_map or ply is not None) else None
    try:
        _log_static(rec, run, al, has_masks, image_plane=1.0)
        if gt_tracks:
            rec.log("world/objects/gt_tracks", rr.LineStrips3D(
                [p for _, _, p in gt_tracks if _strip_ok(p)],
                colors=[(40, 200, 80)] * sum(_strip_ok(p) for _, _, p in gt_tracks),
                labels=[f"GT {c} {i}" for i, c, p in gt_tracks if _strip_ok(p)],
                radii=[-1.0]), static=True)
        n = len(run.frames)
        for k, frame in enumerate(run.frames):
            frame = int(frame)
            rec.set_time("frame", sequence=frame)
            if run.times is not None:
                rec.set_time("time", duration=float(run.times[k]))
            T_w_k = al.poses[k]
            rec.log("world/camera", rr.Transform3D(translation=T_w_k[:3, 3], mat3x3=T_w_k[:3, :3]))
            if errors is not None:
                rec.log("errors/translation", rr.Scalars(float(errors[0][k])))
                rec.log("errors/rotation_deg", rr.Scalars(float(errors[1][k])))
            objs = by_frame.get(frame, [])
            if objs:
                origins, vectors, labels, colours = [], [], [], []
                for o in objs:
                    M_k = motion_matrix(o.t * s, o.r)
                    c = o.centroid_cam * s
                    origins.append((T_w_k @ np.append(c, 1.0))[:3])
                    vectors.append(T_w_k[:3, :3] @ object_motion_vector(M_k, c))
                    labels.append(f"{o.cls} {o.id}")
                    colours.append(_instance_colour(o.cls, o.id))
                rec.log("world/objects/pred", rr.Arrows3D(origins=origins, vectors=vectors,
                                                          labels=labels, colors=colours))
            if frame in gt_arrows:
                g = gt_arrows[frame]
                rec.log("world/objects/gt", rr.Arrows3D(
                    origins=[a for a, _, _ in g], vectors=[v for _, v, _ in g],
                    labels=[lab for _, _, lab in g], colors=[(40, 200, 80)] * len(g)))
            if k % every:
                continue
            depth = load_depth(run, frame) * np.float32(s)
            # 0 is rerun's "no depth"; non-finite or float16-overflowing values would poison it.
            depth[~(np.isfinite(depth) & (depth > 0) & (depth < 6e4))] = 0.0
            rgb = None
            ipath = run.image_path(frame)
            if ipath is not None:
                rgb = read_image_rgb(ipath, spec, size)
                ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                       [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
                if ok:
                    rec.log("world/camera/image",
                            rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
            elif has_images:
                log.warning("%s: no image for frame %d", run.image_dir, frame)
            # float16 halves the recording; depth's own precision is float16 on disk.
            rec.log("world/camera/depth", rr.DepthImage(depth.astype(np.float16), meter=1.0,
                                                        colormap="turbo"))
            mpath = run.mask_path(frame)
            if mpath is not None:
                rec.log("world/camera/segmentation",
                        rr.SegmentationImage(read_mask(mpath, spec, size), opacity=0.5))
            colours_img = rgb if rgb is not None else depth_colours(depth, max_depth)
            pcd = backproject(depth, run.intrinsics, T_w_k, colours_img, voxel, max_depth)
            pts = np.asarray(pcd.points, dtype=np.float32)
            cols = (np.asarray(pcd.colors) * 255).astype(np.uint8)
            rec.log("world/points", rr.Points3D(pts, colors=cols, radii=[-1.0]))
            if not len(pts) and not warned_empty:
                warned_empty = True
                valid = depth[depth > 0]
                log.warning("%s: frame %d gives no points: median depth %.3g after scaling by "
                            "s=%.4g (%s alignment), --max-depth %.3g; a model whose depth and "
                            "motion scales disagree needs --max-depth or --align none",
                            run.depth_path(frame), frame,
                            float(np.median(valid)) if len(valid) else float("nan"), s,
                            al.method, max_depth)
            if accumulator is not None:
                accumulator.add(pcd)
            if progress and (k % 100 == 0 or k == n - 1):
                el = time.perf_counter() - t_start
                print(f"vo-viz: frame {k + 1}/{n} ({(k + 1) / max(el, 1e-9):.1f} frames/s)",
                      file=sys.stderr)
        if accumulator is not None:
            fused = accumulator.result()
            if want_map:
                rec.log("world/map", rr.Points3D(
                    np.asarray(fused.points, dtype=np.float32),
                    colors=(np.asarray(fused.colors) * 255).astype(np.uint8), radii=[-1.0]),
                    static=True)
            if ply is not None and len(fused.points):
                write_ply(fused, ply)
            elif ply is not None:
                log.warning("%s not written: the fused map has no points", ply)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    if serve:
        serve_web(out, web_port=web_port, grpc_port=grpc_port)
    elif spawn:
        open_native_viewer(out)
    return out


def _rerun_cli() -> str:
    """The ``rerun`` viewer binary of rerun-sdk (not a shell shim, so signals reach it)."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    exe = shutil.which("rerun")
    if exe is None:
        raise FileNotFoundError("the `rerun` viewer (from rerun-sdk) was not found")
    return exe


def open_native_viewer(rrd: Path) -> subprocess.Popen:
    """Open the native Rerun viewer on a written recording (returns at once)."""
    return subprocess.Popen([_rerun_cli(), str(rrd)], start_new_session=True)


def serve_web(rrd: Path, web_port: int = 9090, grpc_port: int = 9876) -> None:
    """Host the web viewer for ``rrd`` on 127.0.0.1 only, until interrupted (Ctrl-C or SIGTERM).

    ``rr.serve_grpc`` / ``rr.serve_web_viewer`` of rerun-sdk 0.41 take no bind
    address and listen on 0.0.0.0 (checked with ``ss -ltn``), so this runs the
    ``rerun`` CLI, whose ``--bind`` sets the address of both servers.
    """
    cmd = [_rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
           "--web-viewer-port", str(web_port), str(rrd)]
    print(f"vo-viz: web viewer at http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F"
          f"127.0.0.1%3A{grpc_port}%2Fproxy (Ctrl-C to stop)", file=sys.stderr)

    def _stop(signum, frame):
        raise KeyboardInterrupt

    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _stop)
    proc = subprocess.Popen(cmd)
    try:
        proc.wait()
    except KeyboardInterrupt:
        pass
    finally:
        if proc.poll() is None:  # never leave a server behind
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
