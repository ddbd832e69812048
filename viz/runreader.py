"""Read a ``vo-run`` run directory for replay: :func:`rundir.read_run` plus what a replay
needs (``frame_count``, ``image_size``, ``intrinsics``, ``poses.txt``, ``depth/``).

The run directory is the only contract between ``vo`` and ``viz``: nothing here imports
``vo`` or torch. Input images, instance masks, ground-truth poses and ground-truth object
poses live outside the run directory (in the sequence folder named by ``run.json``) and are
optional: a run replays without them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rundir import (  # noqa: F401  (viz.runreader's names before rundir)
    RUN_FORMAT,
    ObjectRecord,
    ObjectTrack,
    Run,
    RunDirError,
    RunDirNotFoundError,
    load_depth,
)
from rundir import RUN_FORMAT_VERSION as RUN_VERSION  # noqa: F401
from rundir import ObjectPose as GtObjectPose  # noqa: F401
from rundir import read_run as _read_run


def read_run(run_dir: str | Path, data_root: str | Path | None = None) -> Run:
    """Read and check a run directory for replay; locate its images, masks and ground truth.

    Images come from ``run.json`` ``image_dir``; if that folder does not exist and
    ``data_root`` is given, from ``data_root/sequences/<sequence>/image_<camera>``. Masks from
    the sibling ``instances_<camera>/`` (with ``classes.json``), GT object poses from the
    sibling ``objects.txt``, GT camera poses from ``run.json`` ``gt_poses`` (or
    ``data_root/poses/<seq>.txt`` / ``sequences/<seq>/poses.txt`` when moved), sliced to the
    run's frames.

    Raises RunDirNotFoundError / RunDirError naming the offending file.
    """
    path = Path(run_dir)
    run = _read_run(path, data_root=data_root, manifest_root=False)
    mpath = path / "run.json"
    missing = [k for k in ("first_frame", "frame_count", "image_size", "intrinsics")
               if run.manifest.get(k) is None]
    if missing:
        raise RunDirError(f"{mpath}: needs first_frame, frame_count, image_size [W, H] and a "
                          f"3x3 intrinsics (missing: {', '.join(missing)})")
    if not (path / "poses.txt").is_file():
        raise RunDirNotFoundError(f"{path / 'poses.txt'}: missing (T_w_k per frame)")
    depth_dir = path / "depth"
    if not depth_dir.is_dir():
        raise RunDirNotFoundError(f"{depth_dir}: missing (per-frame predicted depth NNNNNN.npy)")
    for rec in run.objects:
        if not np.isfinite(rec.centroid_cam).all():
            raise RunDirError(f"{path / 'objects.jsonl'}: frame {rec.frame} id {rec.id}: "
                              f"expected centroid_cam[3] (the arrows start there)")
    return run
