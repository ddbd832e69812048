"""The entities of a recording, logged into a Rerun stream: the static ones (camera, paths,
legend, summary) and each frame's pose, objects, images and cloud (:mod:`viz.recording`)."""

from __future__ import annotations

import colorsys
import logging
import sys
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import rerun as rr

from .blueprint import CHASE_ENTITY, Eye, make_blueprint
from .geometry import frame_errors, gt_object_motion, motion_matrix, object_motion_vector
from .pointcloud import (
    SKY_FRACTION,
    MapAccumulator,
    VideoFrames,
    backproject,
    depth_colours,
    far_sky_mask,
    read_image_rgb,
    read_mask,
    to_network_rgb,
    write_ply,
)
from .runreader import Run, load_depth
from .summary import Alignment

if TYPE_CHECKING:
    from .recording import RecordingOptions

log = logging.getLogger("viz.recording")  # the recording's warnings, under one name

MIN_MOTION = 1e-3  # GT objects moving less than this (m) per frame count as parked
ARROW_SECONDS = 1.0  # object arrows show the motion over this long (velocity x 1 s)
FRAMES_PER_SECOND = 10.0  # assumed without times.txt (KITTI's rate)
# The chase view, in scene depths (the first frame's median depth): behind, above, look ahead.
CHASE_BACK, CHASE_UP, CHASE_AHEAD = 0.35, 0.22, 0.9
EYE_FOV_Y_DEG = 45.0  # the viewer's vertical field of view of a 3D eye

PRED_COLOUR = (255, 140, 0)  # orange
GT_COLOUR = (70, 160, 255)  # blue
#: Hue bands (degrees) kept free for the prediction's orange and the ground truth's blue.
RESERVED_HUES = ((15.0, 55.0), (185.0, 250.0))


def instance_colour(inst: int) -> tuple[int, int, int]:
    """The colour of an instance (its masks, predicted arrow and track), stable per id.

    Hues follow the golden ratio by id (neighbouring ids far apart), squeezed
    out of :data:`RESERVED_HUES` so no object looks like either trajectory.
    """
    free = 360.0 - sum(b - a for a, b in RESERVED_HUES)
    h = (int(inst) * 0.6180339887) % 1.0 * free  # golden ratio of the free hue circle
    for a, b in RESERVED_HUES:
        if h >= a:
            h += b - a
    r, g, b = colorsys.hsv_to_rgb(h / 360.0, 0.8, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def gt_shade(colour: tuple[int, int, int], amount: float = 0.55) -> tuple[int, int, int]:
    """A lighter shade (mixed towards white): the ground truth of the same object."""
    return tuple(round(c + (255 - c) * amount) for c in colour)


def _strip_ok(points: np.ndarray) -> bool:
    return len(points) >= 2 and bool(np.isfinite(points).all())


def _frame_seconds(run: Run) -> np.ndarray:
    """Seconds from each frame to the next (N,): times.txt, else 1 / FRAMES_PER_SECOND."""
    n = len(run.frames)
    if run.times is not None and n >= 2:
        dt = np.diff(np.asarray(run.times, float))
        dt = np.append(dt, dt[-1])
        if np.all(dt > 0):
            return dt
    return np.full(n, 1.0 / FRAMES_PER_SECOND)

def _log_depth_legend(rec: rr.RecordingStream, depth_max: float, units: str) -> None:
    """A turbo colour bar with labelled ticks, the same mapping as the depth view."""
    W, H = 256, 16
    bar = cv2.applyColorMap(np.tile(np.arange(W, dtype=np.uint8), (H, 1)), cv2.COLORMAP_TURBO)
    rec.log("legend/depth/bar", rr.Image(cv2.cvtColor(bar, cv2.COLOR_BGR2RGB)), static=True)
    ticks = np.linspace(0.0, depth_max, 5)
    rec.log("legend/depth/ticks", rr.Points2D(
        [[t / depth_max * (W - 1), H + 2] for t in ticks], radii=[1.0],
        colors=[(220, 220, 220)], labels=[f"{t:.0f} {units}" for t in ticks], show_labels=True),
        static=True)


def _log_static(rec: rr.RecordingStream, run: Run, al: Alignment, has_masks: bool,
                image_plane: float, summary: str) -> None:
    W, H = run.image_size
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    rec.log("world/camera", rr.Pinhole(image_from_camera=run.intrinsics, resolution=[W, H],
                                        camera_xyz=rr.ViewCoordinates.RDF,
                                        image_plane_distance=image_plane, color=PRED_COLOUR,
                                        line_width=-2.0), static=True)
    if has_masks:
        ids = set(run.class_map)
        for o in run.objects:
            ids.add(o.id)
        infos = [rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0))]
        for i in sorted(ids - {0}):
            cls = run.class_map.get(i, "object")
            infos.append(rr.AnnotationInfo(id=i, label=f"{cls} {i}", color=instance_colour(i)))
        rec.log("world/camera/segmentation", rr.AnnotationContext(infos), static=True)
    # No labels on static lines: they would sit on every frame, one on top of the other.
    rec.log("world/trajectory/pred", rr.LineStrips3D([al.poses[:, :3, 3]], colors=[PRED_COLOUR],
                                                      radii=[-2.0]), static=True)
    if al.gt is not None:
        rec.log("world/trajectory/gt", rr.LineStrips3D([al.gt[:, :3, 3]], colors=[GT_COLOUR],
                                                        radii=[-2.0]), static=True)
        for name, unit, colour in (("position_m", "m", (255, 255, 255)),
                                   ("relative_translation_m", "m", PRED_COLOUR),
                                   ("relative_rotation_deg", "deg", (230, 60, 200))):
            rec.log(f"errors/{name}", rr.SeriesLines(colors=[colour], names=[
                name.replace("_m", f" ({unit})").replace("_deg", f" ({unit})").replace("_", " ")]),
                static=True)
    strips, colours = [], []
    for tr in run.tracks:
        pos = al.sim3.points(tr.positions)
        if _strip_ok(pos):
            strips.append(pos)
            colours.append(instance_colour(tr.id))
    if strips:
        rec.log("world/objects/tracks", rr.LineStrips3D(strips, colors=colours, radii=[-1.0]),
                static=True)
    rec.log("run", rr.TextDocument(summary, media_type=rr.MediaType.MARKDOWN), static=True)


def _gt_object_data(run: Run, al: Alignment, predicted: dict[int, set[int]]):
    """GT object motion in the display world: ({frame: [(origin, vector, id)]}, tracks).

    Synthetic sequences list every object of the map in ``objects.txt``
    (hundreds of parked cars); only objects that move between k and k+1, or
    that the run predicted at k, get an arrow, and only objects that move at
    all get a track. Vectors are per frame (callers scale them to velocity).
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
                per_frame.setdefault(f, []).append((poses[f][:3, 3], v_world, oid))
    return per_frame, tracks


def _scene_depth(run: Run, s: float) -> float:
    """Median predicted depth of the first frame after scaling: the size of the scene."""
    d = load_depth(run, int(run.frames[0])).astype(np.float64) * s
    d = d[np.isfinite(d) & (d > 0)]
    return float(np.median(d)) if len(d) else 1.0


def _object_stretch(run: Run, by_frame: dict[int, list]) -> tuple[int, int] | None:
    """The longest run of consecutive frames with predicted objects: (first, last), or None."""
    best, cur = None, None
    for f in (int(f) for f in run.frames):
        if by_frame.get(f):
            cur = (cur[0], f) if cur is not None else (f, f)
            if best is None or cur[1] - cur[0] > best[1] - best[0]:
                best = cur
        else:
            cur = None
    return best

def levelled(T_w_k: np.ndarray) -> np.ndarray:
    """The camera's position and heading without its pitch and roll (world up is -y):
    the frame the chase view follows, so it does not rock with the camera."""
    f = T_w_k[:3, 2]
    yaw = float(np.arctan2(f[0], f[2]))
    c, s_ = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]]
    T[:3, 3] = T_w_k[:3, 3]
    return T


def chase_eye(scene: float) -> Eye:
    """Behind and above the camera looking ahead along its heading (in the levelled camera
    frame), sized to the scene's median depth: about 4 m back and 2.5 m up on a street."""
    return Eye(position=np.array([0.0, -CHASE_UP * scene, -CHASE_BACK * scene]),
               target=np.array([0.0, 0.1 * scene, CHASE_AHEAD * scene]))


def overview_eye(al: Alignment, scene: float, aspect: float = 0.5) -> Eye:
    """High above the middle of both paths, slightly behind, so the whole run fits a view
    ``aspect`` (width / height) wide; the first camera's forward points up the screen."""
    xyz = al.poses[:, :3, 3] if al.gt is None else np.vstack([al.poses[:, :3, 3], al.gt[:, :3, 3]])
    lo, hi = xyz.min(0), xyz.max(0)
    centre = (lo + hi) / 2
    half = np.maximum((hi - lo) / 2 + 0.25 * scene, 1e-3)  # margin: the cloud around the path
    tan_half_fov = np.tan(np.radians(EYE_FOV_Y_DEG / 2))
    h = max(half[2] / tan_half_fov, half[0] / (tan_half_fov * aspect))
    return Eye(position=centre + np.array([0.0, -h, -0.12 * h]), target=centre)


@dataclass
class _Scene:
    """What every frame of a recording needs (the steps of :func:`write_recording`)."""

    run: Run
    al: Alignment
    units: str
    by_frame: dict
    gt_arrows: dict
    gt_tracks: list
    errors: dict | None
    dt: np.ndarray
    scene: float
    depth_max: float
    video: VideoFrames | None


def _prepare(run: Run, al: Alignment, max_depth: float) -> _Scene:
    by_frame: dict[int, list] = {}
    for o in run.objects:
        by_frame.setdefault(o.frame, []).append(o)
    gt_arrows, gt_tracks = _gt_object_data(run, al, {f: {o.id for o in objs}
                                                     for f, objs in by_frame.items()})
    depth_max = float(np.ceil(max(max_depth, 1e-6) / 10.0) * 10.0) if max_depth >= 10 else max_depth
    return _Scene(run, al, "m" if al.gt is not None else "units", by_frame, gt_arrows,
                  gt_tracks, frame_errors(al.gt, al.poses) if al.gt is not None else None,
                  _frame_seconds(run), _scene_depth(run, al.sim3.s), depth_max,
                  VideoFrames(run.image_video) if run.image_video is not None else None)


def _notes(sc: _Scene, max_depth: float, keep_sky: bool) -> tuple[str, str]:
    per_second = ("per second" if sc.run.times is not None
                  else f"per second at {FRAMES_PER_SECOND:g} fps")
    arrow_note = (f"object velocity, drawn as the motion over {ARROW_SECONDS:g} s "
                  f"(length = {sc.units}/s {per_second}), in 3D and on the image; labels on the "
                  "current frame's objects only")
    cloud_note = (f"points up to {max_depth:g} {sc.units}" + ("" if keep_sky else
                  ", sky and far background dropped (above the horizon and beyond "
                  f"{SKY_FRACTION:.0%} of the frame's largest depth; --keep-sky keeps them)"))
    return arrow_note, cloud_note


def _blueprint(sc: _Scene, has_masks: bool):
    run = sc.run
    stretch = _object_stretch(run, sc.by_frame) or (None, None)
    has_images = run.image_dir is not None or run.image_video is not None
    return make_blueprint(has_images, has_masks, sc.al.gt is not None,
                          start_frame=stretch[0], end_frame=stretch[1],
                          fps=1.0 / float(np.median(sc.dt)), chase=chase_eye(sc.scene),
                          overview=overview_eye(sc.al, sc.scene))


def _log_pose(rec: rr.RecordingStream, sc: _Scene, k: int) -> None:
    """The camera, the frame the chase view follows, the errors and the GT camera of frame k."""
    T_w_k = sc.al.poses[k]
    rec.log("world/camera", rr.Transform3D(translation=T_w_k[:3, 3], mat3x3=T_w_k[:3, :3]))
    L = levelled(T_w_k)
    rec.log(CHASE_ENTITY, rr.Transform3D(translation=L[:3, 3], mat3x3=L[:3, :3]))
    if sc.errors is not None:
        for name, values in sc.errors.items():
            rec.log(f"errors/{name}", rr.Scalars(float(values[k])))
        rec.log("world/trajectory/gt_now", rr.Points3D([sc.al.gt[k, :3, 3]], colors=[GT_COLOUR],
                                                       radii=[-6.0]))


def _project(K: np.ndarray, p_cam: np.ndarray) -> np.ndarray | None:
    return None if p_cam[2] <= 0.1 else (K @ p_cam)[:2] / p_cam[2]


def _log_objects(rec: rr.RecordingStream, sc: _Scene, k: int, frame: int) -> None:
    """Frame k's predicted object arrows, in 3D and on the image, and the GT arrows (3D)."""
    T_w_k, s = sc.al.poses[k], sc.al.sim3.s
    to_velocity = ARROW_SECONDS / float(sc.dt[k])
    objs = sc.by_frame.get(frame, [])
    K = np.asarray(sc.run.intrinsics, float)
    a3, a2 = {"origins": [], "vectors": [], "labels": [], "colors": []}, \
        {"origins": [], "vectors": [], "labels": [], "colors": []}
    for o in objs:
        c = o.centroid_cam * s
        v_cam = object_motion_vector(motion_matrix(o.t * s, o.r), c) * to_velocity
        label = f"{o.cls} {o.id}: {np.linalg.norm(v_cam) / ARROW_SECONDS:.1f} {sc.units}/s"
        uv0, uv1 = _project(K, c), _project(K, c + v_cam)
        ends = [(a3, (T_w_k @ np.append(c, 1.0))[:3], T_w_k[:3, :3] @ v_cam)]
        if uv0 is not None and uv1 is not None:
            ends.append((a2, uv0, uv1 - uv0))
        for d, origin, vector in ends:
            d["origins"].append(origin)
            d["vectors"].append(vector)
            d["labels"].append(label)
            d["colors"].append(instance_colour(o.id))
    for ent, d, arch, radius in (("world/objects/pred", a3, rr.Arrows3D, -3.0),
                                 ("world/camera/objects", a2, rr.Arrows2D, 2.0)):
        if d["origins"]:
            rec.log(ent, arch(**d, radii=[radius], show_labels=True))
        elif sc.by_frame:  # latest-at would keep showing the last frame's arrows
            rec.log(ent, rr.Clear(recursive=False))
    if frame in sc.gt_arrows:
        g = sc.gt_arrows[frame]
        rec.log("world/objects/gt", rr.Arrows3D(
            origins=[a for a, _, _ in g], vectors=[v * to_velocity for _, v, _ in g],
            colors=[gt_shade(instance_colour(i)) for _, _, i in g], radii=[-3.0],
            show_labels=False))
    elif sc.gt_arrows:
        rec.log("world/objects/gt", rr.Clear(recursive=False))


def _frame_rgb(sc: _Scene, frame: int, spec, size) -> np.ndarray | None:
    run = sc.run
    if sc.video is not None:
        return to_network_rgb(sc.video.read(run.source_frame(frame)), spec, size)
    ipath = run.image_path(frame)
    if ipath is not None:
        return read_image_rgb(ipath, spec, size)
    if run.image_dir is not None:
        log.warning("%s: no image for frame %d", run.image_dir, frame)
    return None


def _log_images(rec: rr.RecordingStream, sc: _Scene, frame: int,
                jpeg_quality: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Frame's image, depth and masks; returns (scaled depth, RGB or None)."""
    run = sc.run
    spec, size = run.manifest.get("preprocess"), run.image_size
    depth = load_depth(run, frame) * np.float32(sc.al.sim3.s)
    # 0 is rerun's "no depth"; non-finite or float16-overflowing values would poison it.
    depth[~(np.isfinite(depth) & (depth > 0) & (depth < 6e4))] = 0.0
    rgb = _frame_rgb(sc, frame, spec, size)
    if rgb is not None:
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if ok:
            rec.log("world/camera/image", rr.EncodedImage(contents=jpg.tobytes(),
                                                          media_type="image/jpeg"))
    # float16 halves the recording; depth's own precision is float16 on disk.
    rec.log("world/camera/depth", rr.DepthImage(depth.astype(np.float16), meter=1.0,
                                                colormap="turbo", depth_range=(0.0, sc.depth_max)))
    mpath = run.mask_path(frame)
    if mpath is not None:
        rec.log("world/camera/segmentation",
                rr.SegmentationImage(read_mask(mpath, spec, size), opacity=0.5))
    return depth, rgb


def _log_cloud(rec: rr.RecordingStream, sc: _Scene, k: int, frame: int, depth: np.ndarray,
               rgb: np.ndarray | None, opts: RecordingOptions, warned: bool):
    """Frame k's back-projected cloud (``opts``' voxel, max_depth and keep_sky); returns
    (open3d cloud, whether an empty one was warned)."""
    voxel, max_depth, keep_sky = opts.voxel, opts.max_depth, opts.keep_sky
    colours_img = rgb if rgb is not None else depth_colours(depth, sc.depth_max)
    drop = None if keep_sky else far_sky_mask(depth, sc.run.intrinsics)
    pcd = backproject(depth, sc.run.intrinsics, sc.al.poses[k], colours_img, voxel, max_depth, drop)
    pts = np.asarray(pcd.points, dtype=np.float32)
    cols = (np.asarray(pcd.colors) * 255).astype(np.uint8)
    # Voxel-sized points (scene units) make the down-sampled cloud a surface, not dots.
    radius = 0.6 * voxel if voxel > 0 else -1.5
    rec.log("world/points", rr.Points3D(pts, colors=cols, radii=[radius]))
    if not len(pts) and not warned:
        valid = depth[depth > 0]
        log.warning("%s: frame %d gives no points: median depth %.3g after scaling by "
                    "s=%.4g (%s alignment), --max-depth %.3g; a model whose depth and "
                    "motion scales disagree needs --max-depth or --align none",
                    sc.run.depth_path(frame), frame,
                    float(np.median(valid)) if len(valid) else float("nan"), sc.al.sim3.s,
                    sc.al.method, max_depth)
        warned = True
    return pcd, warned


def _log_map(rec: rr.RecordingStream, accumulator: MapAccumulator, want_map: bool):
    """Log the fused map at world/map (when ``want_map``); return it for the .ply."""
    fused = accumulator.result()
    if want_map:
        rec.log("world/map", rr.Points3D(np.asarray(fused.points, dtype=np.float32),
                                         colors=(np.asarray(fused.colors) * 255).astype(np.uint8),
                                         radii=[-1.0]), static=True)
    return fused


def _write_map(fused, ply) -> bool:
    """Write the fused map as ``ply``; False (with a warning) when it has no points."""
    if fused is not None and len(fused.points):
        write_ply(fused, ply)
        return True
    log.warning("%s not written: the fused map has no points", ply)
    return False


def _log_gt_tracks(rec: rr.RecordingStream, gt_tracks: list) -> None:
    ok_tracks = [(i, p) for i, _, p in gt_tracks if _strip_ok(p)]
    if ok_tracks:
        rec.log("world/objects/gt_tracks", rr.LineStrips3D(
            [p for _, p in ok_tracks], colors=[gt_shade(instance_colour(i)) for i, _ in ok_tracks],
            radii=[-1.0]), static=True)


def _log_frames(rec: rr.RecordingStream, sc: _Scene, opts: RecordingOptions,
                accumulator: MapAccumulator | None, probe=None) -> None:
    """Log every frame's pose and objects, and every ``opts.every``-th frame's images and cloud;
    ``probe(k)`` before each frame (the sink's check that it still writes)."""
    every, jpeg_quality, progress = opts.every, opts.jpeg_quality, opts.progress
    t_start, warned, n = time.perf_counter(), False, len(sc.run.frames)
    for k, frame in enumerate(int(f) for f in sc.run.frames):
        if probe is not None:
            probe(k)
        rec.set_time("frame", sequence=frame)
        if sc.run.times is not None:
            rec.set_time("time", duration=float(sc.run.times[k]))
        _log_pose(rec, sc, k)
        _log_objects(rec, sc, k, frame)
        if k % every:
            continue
        depth, rgb = _log_images(rec, sc, frame, jpeg_quality)
        pcd, warned = _log_cloud(rec, sc, k, frame, depth, rgb, opts, warned)
        if accumulator is not None:
            accumulator.add(pcd)
        if progress and (k % 100 == 0 or k == n - 1):
            el = time.perf_counter() - t_start
            print(f"vo-viz: frame {k + 1}/{n} ({(k + 1) / max(el, 1e-9):.1f} frames/s)",
                  file=sys.stderr)
