"""Write a Rerun recording (.rrd) of a vo-run run directory.

Entity layout (one concept per path, camera pose and pinhole on one entity,
rerun's structure_from_motion example):

    world                        ViewCoordinates RDF (static)
    world/camera                 Transform3D T_w_c per frame, Pinhole (static, sized to the scene)
    world/camera/image           EncodedImage (JPEG) of the input frame (also on the frustum)
    world/camera/depth           DepthImage, predicted depth (scaled, see below)
    world/camera/segmentation    SegmentationImage of instance ids (+ AnnotationContext)
    world/points                 Points3D, the frame's back-projected cloud (world), sky dropped
    world/map                    Points3D, fused map of the run (static, optional)
    world/trajectory/pred        LineStrips3D of the predicted camera path (static)
    world/trajectory/gt          LineStrips3D of the ground truth (static)
    world/trajectory/gt_now      Points3D per frame: where the ground-truth camera is
    world/objects/pred           Arrows3D per frame: object centroid -> predicted velocity x 1 s
    world/objects/gt             Arrows3D per frame: ground-truth velocity x 1 s
    world/objects/tracks         LineStrips3D of object_tracks.json (static)
    world/objects/gt_tracks      LineStrips3D of the ground-truth object paths (static)
    errors/position_m            Scalars per frame: |t_pred - t_gt| after alignment (m)
    errors/relative_translation_m  Scalars per frame: translation error of the step k-1 -> k (m)
    errors/relative_rotation_deg   Scalars per frame: rotation error of the step k-1 -> k (deg)
    legend/depth                 Image + labelled ticks: the depth colour scale (static)
    run                          TextDocument: mode, checkpoint, alignment, ATE, legend (static)

Timelines: ``frame`` (absolute frame index) and ``time`` (times.txt, seconds).

Scale: depth is in network units (monocular, up to scale). With ground truth
the trajectory is aligned by :func:`eval.align.choose_alignment`, vo-eval's
fit with its conditioning test (a near-straight or short path keeps the first
poses together and fits the scale only, rather than invent a roll), and the
same similarity moves the depth images, clouds, object arrows and tracks, so
they sit on the ground truth in metres.
"""

from __future__ import annotations

import colorsys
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

from eval.align import AlignmentChoice, choose_alignment, fit_alignment, rebase
from eval.errors import DegenerateAlignmentError
from eval.kitti_odom import ate_rmse
from rundir.atomic import atomic_path

from .blueprint import CHASE_ENTITY, Eye, make_blueprint
from .geometry import (
    Similarity,
    frame_errors,
    gt_object_motion,
    motion_matrix,
    object_motion_vector,
)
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
from .rrdsink import FileSink
from .runreader import Run, load_depth, read_run

log = logging.getLogger(__name__)

DEFAULT_EVERY = 1
DEFAULT_VOXEL = 0.25  # metres with GT, network units otherwise
DEFAULT_MAX_DEPTH = 50.0  # clouds only; farther monocular depth is mostly clutter
DEFAULT_JPEG_QUALITY = 85
DEFAULT_ALIGN = "auto"  # se3 for a run written in metres, else vo-eval's sim3 (resolve_align)
SIM3_ALIGN = "sim3"  # vo-eval's default (kitti-odom-eval 7dof)
APP_ID = "vo-viz"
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


@dataclass
class Alignment:
    """How the prediction was put on the ground truth (or not)."""

    choice: AlignmentChoice | None  # None without ground truth
    sim3: Similarity
    poses: np.ndarray  # aligned T_w_k (N, 4, 4)
    gt: np.ndarray | None  # re-based GT (N, 4, 4)
    T_gt0_inv: np.ndarray | None  # inv(G_first): re-bases GT-world quantities (objects.txt)

    @property
    def method(self) -> str:
        return self.choice.method if self.choice is not None else "none"

    def describe(self) -> str:
        return self.choice.describe() if self.choice is not None else "none (no ground truth)"


def align_run(run: Run, method: str = SIM3_ALIGN) -> Alignment:
    """Re-base GT to the run's first frame and align the prediction to it.

    :func:`eval.align.choose_alignment`: vo-eval's fit, falling back to first
    pose + scale where the path does not determine the rotation (said in the
    recording). The similarity is kept so depth, clouds and object motion
    follow the trajectory.
    """
    if run.gt_poses is None:
        return Alignment(None, Similarity(), rebase(run.poses), None, None)
    gt, pred = rebase(run.gt_poses), rebase(run.poses)
    choice = choose_alignment(gt, pred, method)
    if choice.fell_back:
        log.warning("alignment: %s", choice.describe())
    sim3 = Similarity(choice.scale, np.asarray(choice.rotation, float),
                      np.asarray(choice.translation, float))
    return Alignment(choice, sim3, sim3.poses(pred), gt, np.linalg.inv(run.gt_poses[0]))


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


def _summary_markdown(run: Run, al: Alignment, units: str, arrow_note: str,
                      cloud_note: str) -> str:
    """The run summary shown in the text view: what was run, how it is aligned, how good it is."""
    m = run.manifest
    ck = m.get("checkpoint") or {}
    ck_text = (f"`{Path(str(ck.get('path', '?'))).name}`"
               + (f" (sha256 {str(ck['sha256'])[:12]}" if ck.get("sha256") else "")
               + (f", step {ck['step']}" if ck.get("step") is not None else "")
               + (")" if ck.get("sha256") else "")) if isinstance(ck, dict) else f"`{ck}`"
    frames = run.frames
    run_units = m.get("units") if isinstance(m.get("units"), dict) else {}
    metric = bool(run_units.get("metric"))
    lines = [f"## {m.get('sequence', '?')} · {m.get('mode', '?')}", "",
             f"- **checkpoint** {ck_text}",
             f"- **pose** {_pose_text(m.get('pose'))}",
             f"- **frames** {int(frames[0])}..{int(frames[-1])} ({len(frames)})"]
    if metric:
        shown_as_written = al.choice is not None and al.choice.requested == "se3"
        lines.append(f"- **written in metres** (camera {run_units.get('camera_height', '?')} m "
                     "above the road, `vo-run --camera-height`)"
                     + ("" if shown_as_written else "; `--align se3` shows them as they are"))
    if al.gt is not None:
        ate, _ = ate_rmse(al.gt, al.poses)
        lines += [f"- **alignment** {al.describe()}; scale {al.sim3.s:.4g}",
                  f"- **ATE** {ate:.3f} m (this alignment)"]
        lines += _other_ates(run, al, metric)
    else:
        lines.append("- **no ground truth**: poses and depth in "
                     + ("metres" if metric else "network units (up to scale)"))
    lines += ["", "### Legend", "",
              "- orange line + frustum: **prediction**; blue line + dot: **ground truth**",
              "- each object its own colour; its ground truth a lighter shade",
              f"- arrows: {arrow_note}",
              f"- clouds: {cloud_note}",
              (f"- plots: aligned position error ({units}), error of each frame-to-frame step "
               f"(translation {units}, rotation deg); 0 at the first frame")]
    return "\n".join(lines) + "\n"


def _fitted_ate(run: Run, gt: np.ndarray, method: str) -> float | None:
    """ATE (m) of vo-eval's ``method`` fit, without the fallback; None where it is degenerate."""
    try:
        R, t, s = fit_alignment(gt, rebase(run.poses), method)
    except DegenerateAlignmentError:
        return None
    return float(ate_rmse(gt, Similarity(s, R, t).poses(rebase(run.poses)))[0])


def _pose_text(pose) -> str:
    """Which pose back-end made the run (run.json's ``pose``), as the summary says it."""
    if not isinstance(pose, dict) or pose.get("backend", "net") == "net":
        return "the ego-motion network (`--pose net`, the paper's mode)"
    window = pose.get("window")
    how = (f"bundle-adjusted over {window.get('config', {}).get('size', '?')} keyframes"
           if isinstance(window, dict) else "pair by pair")
    sources = pose.get("sources") if isinstance(pose.get("sources"), dict) else {}
    counts = ", ".join(f"{k} {v}" for k, v in sorted(sources.items()))
    return f"geometric on the network's depth, {how}" + (f" ({counts})" if counts else "")


def _other_ates(run: Run, al: Alignment, metric: bool) -> list[str]:
    """Summary lines beside the shown alignment: what vo-eval's fits report."""
    lines, requested = [], al.choice.requested
    if metric and requested == "se3":
        lines.append("- SE(3), the default for a run written in metres: the paths as written, "
                     "no scale fitted (`--align sim3` fits one)")
    if al.choice.fell_back and requested in ("sim3", "se3"):
        ate = _fitted_ate(run, al.gt, requested)
        if ate is not None:
            lines.append(f"- vo-eval `--align {requested}` fits it anyway: ATE {ate:.3f} m")
    if requested != SIM3_ALIGN:
        ate = _fitted_ate(run, al.gt, SIM3_ALIGN)
        if ate is not None:
            lines.append(f"- **Sim(3) ATE** {ate:.3f} m (vo-eval's default `--align sim3`)")
    return lines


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


def resolve_align(run: Run, align: str | None) -> str:
    """The alignment to show: ``align`` if given; for a run written in metres
    (``vo-run --camera-height``) ``se3``, the metres as written; else vo-eval's default."""
    if align not in (None, "auto"):
        return align
    units = run.manifest.get("units") if isinstance(run.manifest.get("units"), dict) else {}
    return "se3" if units.get("metric") else SIM3_ALIGN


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
               rgb: np.ndarray | None, voxel: float, max_depth: float, keep_sky: bool,
               warned: bool):
    """Frame k's back-projected cloud; returns (open3d cloud, whether an empty one was warned)."""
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


def _log_frames(rec: rr.RecordingStream, sc: _Scene, *, every: int, voxel: float,
                max_depth: float, keep_sky: bool, jpeg_quality: int,
                accumulator: MapAccumulator | None, progress: bool, probe=None) -> None:
    """Log every frame's pose and objects, and every ``every``-th frame's images and cloud;
    ``probe(k)`` before each frame (the sink's check that it still writes)."""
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
        pcd, warned = _log_cloud(rec, sc, k, frame, depth, rgb, voxel, max_depth, keep_sky, warned)
        if accumulator is not None:
            accumulator.add(pcd)
        if progress and (k % 100 == 0 or k == n - 1):
            el = time.perf_counter() - t_start
            print(f"vo-viz: frame {k + 1}/{n} ({(k + 1) / max(el, 1e-9):.1f} frames/s)",
                  file=sys.stderr)


def _read_checked(run_dir, data_root, every: int, voxel: float, max_depth: float) -> Run:
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if voxel < 0 or max_depth <= 0:
        raise ValueError(f"voxel must be >= 0 and max_depth > 0, got {voxel}, {max_depth}")
    run = read_run(run_dir, data_root=data_root)
    if run.image_dir is None and run.image_video is None:
        log.warning("%s: images not found (run.json image_dir %s); clouds coloured by depth",
                    run.path, run.manifest.get("image_dir"))
    return run


def write_recording(run_dir: str | os.PathLike, out: str | os.PathLike | None = None,
                    data_root: str | os.PathLike | None = None, every: int = DEFAULT_EVERY,
                    voxel: float = DEFAULT_VOXEL, ply: str | os.PathLike | None = None,
                    spawn: bool = False, serve: bool = False,
                    max_depth: float = DEFAULT_MAX_DEPTH, *, align: str | None = DEFAULT_ALIGN,
                    keep_sky: bool = False, log_map: bool | None = None,
                    jpeg_quality: int = DEFAULT_JPEG_QUALITY, web_port: int = 9090,
                    grpc_port: int = 9876, progress: bool = False) -> Path | None:
    """Replay a run directory into a Rerun recording; return the .rrd path.

    ``every``: log images, depth and clouds of every N-th frame (poses, errors
    and object arrows of all frames). ``voxel`` / ``max_depth``: cloud
    down-sampling size and far cut, in metres when GT exists (depth scaled by
    the alignment scale), network units otherwise. ``align``: as vo-eval;
    ``auto`` (default): ``se3`` for a run written in metres, ``sim3`` otherwise
    (:func:`resolve_align`). ``keep_sky``: keep the
    pixels :func:`viz.pointcloud.far_sky_mask` drops from the clouds. ``ply``:
    also fuse the per-frame clouds into one map, log it once at ``world/map``
    and write it as .ply (``log_map`` overrides whether it is logged).
    ``spawn``: open the native viewer on the written file; ``serve``: host the
    web viewer on 127.0.0.1 only (blocks until interrupted). Default output
    ``RUN_DIR/recording.rrd``; written atomically. Raises RunDirError /
    RunDirNotFoundError naming the offending file, OSError naming the output a full disk
    stopped (:mod:`viz.rrdsink`; nothing is left behind).
    """
    run = _read_checked(run_dir, data_root, every, voxel, max_depth)
    al = align_run(run, resolve_align(run, align))
    out = Path(out) if out is not None else run.path / "recording.rrd"
    _check_outputs(run, out, ply)
    made = _make_folders(out.parent)
    want_map = (ply is not None) if log_map is None else log_map
    sc = _prepare(run, al, max_depth)
    try:
        ply_written = _record(out, run, al, sc, want_map=want_map, every=every, voxel=voxel,
                              ply=ply, max_depth=max_depth, keep_sky=keep_sky,
                              jpeg_quality=jpeg_quality, progress=progress)
        _record_ledger(out, ply if ply_written else None)
    except BaseException:
        for folder in reversed(made):  # the folders made for --out, if still empty
            try:
                folder.rmdir()
            except OSError:
                break
        raise
    if serve:
        serve_web(out, web_port=web_port, grpc_port=grpc_port)
    elif spawn:
        open_native_viewer(out)
    return out


def _make_folders(folder: Path) -> list[Path]:
    """``mkdir -p folder``; return the folders it made, outermost first."""
    made = []
    for parent in [*reversed(folder.parents), folder]:
        if not parent.exists():
            parent.mkdir()
            made.append(parent)
    return made


def _check_outputs(run: Run, out: Path, ply) -> None:
    """Before any work: never write over a file of the run, an input image or the ground truth.

    A file already at ``out`` is replaced only when vo-viz wrote it (its ledger; the run's
    own recording.rrd): a user's scene.rrd or cloud.ply is not. Raises OutputPathError.
    """
    from rundir.outputs import OutputPathError, check_output_file

    reads = (run.image_video, run.gt_pose_file)
    folders = (run.image_dir, run.mask_dir)
    default = out == run.path / "recording.rrd"
    check_output_file(out, "--out", inputs=reads, input_dirs=folders,
                      own=lambda p: default)
    if ply is not None:
        check_output_file(ply, "--ply", inputs=reads, input_dirs=folders)
        if Path(os.path.abspath(ply)) == Path(os.path.abspath(out)):
            raise OutputPathError(f"--ply {ply} is the recording's --out; give two files")


def _record(out: Path, run: Run, al: Alignment, sc: _Scene, *, want_map: bool, every: int,
            voxel: float, ply, max_depth: float, keep_sky: bool, jpeg_quality: int,
            progress: bool) -> bool:
    """Log the static entities, every frame and (optionally) the fused map into ``out``;
    return whether ``ply`` was written.

    The recording appears complete or not at all (rundir.atomic); a fresh recording id
    each time, so re-recordings do not merge. ``ply`` is written beside it when given.
    """
    has_masks = run.mask_dir is not None
    summary = _summary_markdown(run, al, sc.units, *_notes(sc, max_depth, keep_sky))
    rec = rr.RecordingStream(APP_ID)
    with atomic_path(out, suffix=".rrd") as tmp:
        sink = FileSink(rec, out, tmp, _blueprint(sc, has_masks))
        # The map needs a grid even when the per-frame clouds are not down-sampled.
        accumulator = MapAccumulator(voxel if voxel > 0 else DEFAULT_VOXEL) \
            if (want_map or ply is not None) else None
        fused = None
        try:
            _log_static(rec, run, al, has_masks,
                        image_plane=float(np.clip(0.15 * sc.scene, 0.5, 5.0)), summary=summary)
            _log_depth_legend(rec, sc.depth_max, sc.units)
            _log_gt_tracks(rec, sc.gt_tracks)
            _log_frames(rec, sc, every=every, voxel=voxel, max_depth=max_depth, keep_sky=keep_sky,
                        jpeg_quality=jpeg_quality, accumulator=accumulator, progress=progress,
                        probe=sink.probe)
            if accumulator is not None:
                fused = _log_map(rec, accumulator, want_map)
        except BaseException:
            sink.abandon()
            raise
        finally:
            if sc.video is not None:
                sc.video.close()
        sink.close()  # OSError naming ``out`` where the disk filled: the temp file goes
        # once the recording is whole, so a failed .ply takes it along
        return ply is not None and _write_map(fused, ply)


def _record_ledger(out: Path, ply) -> None:
    """Note the recording (and ``ply``, None when none was written) in vo-viz's ledger.
    Where the ledger cannot be written (a full disk), the files just written go too: a file
    the ledger does not name would be refused later as a user's."""
    from rundir.outputs import record_written

    written = [(Path(out), "vo-viz --out")]
    if ply is not None:
        written.append((Path(ply), "vo-viz --ply"))
    try:
        for path, by in written:
            record_written(path, by)
    except OSError:
        for path, _ in written:
            path.unlink(missing_ok=True)
        raise


def stop_process(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    """Terminate a child viewer / server, then kill it if it has not gone after ``grace_s``."""
    proc.terminate()
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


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


def _die_with_parent() -> None:
    """In the server child (Linux): ask for SIGTERM when vo-viz dies, even by SIGKILL, so no
    web server is left listening behind it."""
    try:
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the terminate in serve_web still applies
        pass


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
    # preexec_fn runs one prctl call, no Python locks are taken (safe despite threads)
    proc = subprocess.Popen(cmd, preexec_fn=_die_with_parent if sys.platform == "linux"  # noqa: PLW1509
                            else None)
    try:
        status = proc.wait()
        if status != 0:  # e.g. a port taken between the check and the bind
            raise OSError(f"the rerun web viewer exited with status {status} (ports "
                          f"{grpc_port}/{web_port} on 127.0.0.1 taken?)")
    except KeyboardInterrupt:
        pass
    finally:
        if proc.poll() is None:  # never leave a server behind
            stop_process(proc)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
