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

The module is the top level (:func:`write_recording`, the viewers); :mod:`viz.summary` puts
the prediction on the ground truth and writes the run summary, :mod:`viz.framelog` logs the
entities.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import rerun as rr

from rundir.atomic import atomic_path

from .framelog import (
    ARROW_SECONDS,
    CHASE_AHEAD,
    CHASE_BACK,
    CHASE_UP,
    EYE_FOV_Y_DEG,
    FRAMES_PER_SECOND,
    GT_COLOUR,
    MIN_MOTION,
    PRED_COLOUR,
    RESERVED_HUES,
    _blueprint,
    _log_depth_legend,
    _log_frames,
    _log_gt_tracks,
    _log_map,
    _log_static,
    _notes,
    _prepare,
    _Scene,
    _write_map,
    chase_eye,
    gt_shade,
    instance_colour,
    levelled,
    overview_eye,
)
from .pointcloud import MapAccumulator
from .rrdsink import FileSink
from .runreader import Run, read_run
from .summary import SIM3_ALIGN, Alignment, _summary_markdown, align_run, resolve_align

#: what the recording's modules gave here before they were split out (callers import them here)
__all__ = [
    "APP_ID", "ARROW_SECONDS", "CHASE_AHEAD", "CHASE_BACK", "CHASE_UP", "DEFAULT_ALIGN",
    "DEFAULT_EVERY", "DEFAULT_JPEG_QUALITY", "DEFAULT_MAX_DEPTH", "DEFAULT_VOXEL",
    "EYE_FOV_Y_DEG", "FRAMES_PER_SECOND", "GT_COLOUR", "MIN_MOTION", "PRED_COLOUR",
    "RESERVED_HUES", "SIM3_ALIGN", "Alignment", "RecordingOptions", "align_run", "chase_eye",
    "gt_shade", "instance_colour", "levelled", "open_native_viewer", "overview_eye",
    "resolve_align", "serve_web", "stop_process", "write_recording",
]

log = logging.getLogger(__name__)

DEFAULT_EVERY = 1
DEFAULT_VOXEL = 0.25  # metres with GT, network units otherwise
DEFAULT_MAX_DEPTH = 50.0  # clouds only; farther monocular depth is mostly clutter
DEFAULT_JPEG_QUALITY = 85
DEFAULT_ALIGN = "auto"  # se3 for a run written in metres, else vo-eval's sim3 (resolve_align)
APP_ID = "vo-viz"


@dataclass(frozen=True)
class RecordingOptions:
    """How :func:`write_recording` records a run (its keywords, one field each)."""

    every: int = DEFAULT_EVERY
    voxel: float = DEFAULT_VOXEL
    ply: str | os.PathLike | None = None
    spawn: bool = False
    serve: bool = False
    max_depth: float = DEFAULT_MAX_DEPTH
    align: str | None = DEFAULT_ALIGN
    keep_sky: bool = False
    log_map: bool | None = None
    jpeg_quality: int = DEFAULT_JPEG_QUALITY
    web_port: int = 9090
    grpc_port: int = 9876
    progress: bool = False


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
                    data_root: str | os.PathLike | None = None,
                    options: RecordingOptions | None = None, **settings) -> Path | None:
    """Replay a run directory into a Rerun recording; return the .rrd path.

    ``options`` (:class:`RecordingOptions`, defaults where None); ``settings``: any of its
    fields as keywords, over ``options`` (``write_recording(run, every=2)``).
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
    opts = replace(options if options is not None else RecordingOptions(), **settings)
    ply = opts.ply
    run = _read_checked(run_dir, data_root, opts.every, opts.voxel, opts.max_depth)
    al = align_run(run, resolve_align(run, opts.align))
    out = Path(out) if out is not None else run.path / "recording.rrd"
    _check_outputs(run, out, ply)
    made = _make_folders(out.parent)
    want_map = (ply is not None) if opts.log_map is None else opts.log_map
    sc = _prepare(run, al, opts.max_depth)
    try:
        ply_written = _record(out, run, al, sc, opts, want_map=want_map)
        _record_ledger(out, ply if ply_written else None)
    except BaseException:
        for folder in reversed(made):  # the folders made for --out, if still empty
            try:
                folder.rmdir()
            except OSError:
                break
        raise
    if opts.serve:
        serve_web(out, web_port=opts.web_port, grpc_port=opts.grpc_port)
    elif opts.spawn:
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


def _record(out: Path, run: Run, al: Alignment, sc: _Scene, opts: RecordingOptions, *,
            want_map: bool) -> bool:
    """Log the static entities, every frame and (optionally) the fused map into ``out``;
    return whether ``opts.ply`` was written.

    The recording appears complete or not at all (rundir.atomic); a fresh recording id
    each time, so re-recordings do not merge. ``ply`` is written beside it when given.
    """
    voxel, ply = opts.voxel, opts.ply
    has_masks = run.mask_dir is not None
    summary = _summary_markdown(run, al, sc.units, *_notes(sc, opts.max_depth, opts.keep_sky))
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
            _log_frames(rec, sc, opts, accumulator, probe=sink.probe)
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
