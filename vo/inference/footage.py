"""Opening a user's own footage (an image folder or a video file) for the command-line tools.

Torch-free. :func:`open_footage` is what ``vo-depth`` reads; :func:`open_run_input` is the
sequence-opening step of ``vo-run`` (every ``--format``, with the intrinsics flags checked and
an assumed K reported on stderr). Errors are :class:`vo.data.kitti.SequenceError` naming the
file or flag.
"""

from __future__ import annotations

import dataclasses
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from vo.data.intrinsics import FootageOptions, IntrinsicsError, IntrinsicsWarning
from vo.data.kitti import SequenceError

OWN_FORMATS = ("folder", "video")


@dataclass(frozen=True)
class RunInput:
    """What ``vo-run`` reads: SEQUENCE, ``--format``, ``--camera``, ``--size`` (Cityscapes'
    crop aspect) and, for ``--format folder|video``, how the footage is read."""

    sequence: str
    format: str = "kitti"
    camera: int | None = None
    size: str | None = None
    footage: FootageOptions = field(default_factory=FootageOptions)


def report_assumed(caught, prog: str) -> None:
    """``PROG: warning: ...`` on stderr for each caught :class:`IntrinsicsWarning` (an assumed
    K)."""
    for w in caught:
        if issubclass(w.category, IntrinsicsWarning):
            print(f"{prog}: warning: {w.message}", file=sys.stderr)


def open_footage(path, options: FootageOptions | None = None, name=None, prog: str = "vo"):
    """A video file or an image folder as a sequence, ``options`` applied (its frames, every
    and fps select frames; K, calib and fov say what the camera is; None: the defaults).

    An assumed K (no ``K``/``calib``/``fov`` and no calibration file beside the frames) is
    reported as ``PROG: warning: ...`` on stderr.
    """
    from vo.data.image_folder import open_image_folder
    from vo.data.video import VideoSequence, is_video, subsample

    o = options if options is not None else FootageOptions()
    p = Path(path).expanduser()
    if not p.exists():
        raise SequenceError(f"{p}: no such image folder or video file")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", IntrinsicsWarning)
        try:
            if is_video(p):
                seq = VideoSequence(p, K=o.K, calib=o.calib, fov=o.fov, fps=o.fps,
                                    frames=o.frames, every=o.every, name=name)
            elif p.is_dir():
                seq = subsample(open_image_folder(p, K=o.K, calib=o.calib, fps=o.fps, fov=o.fov,
                                                  name=name), o.frames, o.every)
            else:
                from vo.data.video import VIDEO_SUFFIXES

                raise SequenceError(f"{p}: not an image folder or a video file "
                                    f"({', '.join(VIDEO_SUFFIXES)})")
        except IntrinsicsError as exc:
            raise SequenceError(str(exc)) from None
    report_assumed(caught, prog)
    return seq


def open_run_input(request: RunInput, data_root: Path):
    """The sequence ``vo-run`` runs on (``request``: what its flags name), and whether
    ``--frames`` was already applied to it."""
    from vo.data.kitti import available_sequences, open_sequence
    from vo.data.preprocess import parse_size
    from vo.data.video import is_video

    r, f = request, request.footage
    fmt = r.format
    if fmt == "kitti" and is_video(r.sequence):
        fmt = "video"
    given = [flag for flag, v in (("--K", f.K), ("--calib", f.calib), ("--fov", f.fov),
                                  ("--every", f.every)) if v is not None]
    if given and fmt not in OWN_FORMATS:
        raise SequenceError(f"{', '.join(given)} apply to --format folder or video (your own "
                            f"footage); --format {fmt} reads the dataset's calibration")
    if fmt in OWN_FORMATS:
        root = Path(data_root)
        cand = Path(r.sequence).expanduser()
        path = root / r.sequence if (root / r.sequence).exists() else cand
        if fmt == "video" and not is_video(path):
            raise SequenceError(f"{path}: video file not found (--format video takes a .mp4, "
                                f".avi, .mov, ... file as SEQUENCE)")
        if fmt == "folder" and not path.is_dir():
            raise SequenceError(f"{path}: image folder not found (--format folder takes a "
                                f"folder of frames as SEQUENCE, under --data-root or a path)")
        applied = fmt == "video" or f.every is not None
        seq = open_footage(path, f if applied else dataclasses.replace(f, frames=None),
                           prog="vo-run")
        return _with_native_K(seq), applied
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the 10 Hz notice is repeated in the manifest
            if fmt == "kitti":
                seq = open_sequence(r.sequence, data_root, camera=r.camera)
            else:
                from vo.data.formats import open_sequences

                seq = open_sequences(fmt, data_root, [r.sequence],
                                     footage=FootageOptions(fps=f.fps),
                                     size=parse_size(r.size) if r.size else None)[0]
    except SequenceError:
        if fmt == "kitti" and not (Path(data_root) / "sequences" / r.sequence).is_dir():
            avail = available_sequences(data_root)
            raise SequenceError(f"unknown sequence {r.sequence!r} under {data_root} "
                                f"(available: {', '.join(avail) or 'none'}; "
                                f"'demo' generates the synthetic demo; a video file or "
                                f"--format folder runs on your own footage)") from None
        raise
    if getattr(seq, "K_source", None) is None:
        seq.K_source = {"kind": "dataset", "detail": f"{fmt} calibration of {seq.path}"}
    return _with_native_K(seq), False


def _with_native_K(seq):
    """Record the K of the source frames next to where it came from (run.json keeps both)."""
    import numpy as np

    seq.K_source = {**seq.K_source, "K_native": np.asarray(seq.K_native, float).tolist(),
                    "native_size": list(seq.native_size)}
    return seq
