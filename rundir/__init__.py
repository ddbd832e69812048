"""The run directory and the KITTI text formats: the one contract between vo, eval and viz.

Torch-free (numpy, scipy): ``vo`` writes runs with :class:`RunWriter`, ``eval`` and ``viz``
read them with :func:`read_run`; all three read and write pose, calib, times and
``objects.txt`` files here, with the one atomic write. Every reader's error derives from
:class:`FormatError`. The format itself: docs/run-directory.md.
"""

from rundir.atomic import (
    TEMP_GLOB,
    atomic_path,
    publish_atomic,
    write_bytes_atomic,
    write_text_atomic,
)
from rundir.errors import (
    FormatError,
    FormatFileNotFoundError,
    RunDirError,
    RunDirNotFoundError,
    SequenceError,
)
from rundir.format import RUN_FORMAT, RUN_FORMAT_VERSION, is_run_dir, read_manifest
from rundir.kitti import (
    RIGID_TOL,
    ObjectPose,
    check_rigid,
    format_poses,
    parse_calib,
    read_kitti_pose_file,
    read_objects_txt,
    read_times_file,
    write_poses,
)
from rundir.reader import (
    ObjectRecord,
    ObjectTrack,
    Run,
    find_gt_poses,
    load_depth,
    read_object_tracks,
    read_objects_jsonl,
    read_run,
    select_frames,
)
from rundir.writer import RunWriter, check_out_dir, remove_stale_partials

__all__ = [
    "RIGID_TOL", "RUN_FORMAT", "RUN_FORMAT_VERSION", "TEMP_GLOB", "FormatError", "FormatFileNotFoundError",
    "ObjectPose", "ObjectRecord", "ObjectTrack", "Run", "RunDirError", "RunDirNotFoundError",
    "RunWriter", "SequenceError", "atomic_path", "check_out_dir", "check_rigid",
    "find_gt_poses", "format_poses", "is_run_dir", "load_depth", "parse_calib",
    "publish_atomic",
    "read_kitti_pose_file", "read_manifest", "read_object_tracks", "read_objects_jsonl",
    "read_objects_txt", "read_run", "read_times_file", "remove_stale_partials",
    "select_frames", "write_bytes_atomic", "write_poses", "write_text_atomic",
]
