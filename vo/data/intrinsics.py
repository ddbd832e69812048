"""Camera intrinsics of a user's own footage: from ``--K``, ``--calib``, ``--fov`` or a default.

Torch-free. Every opener of an image folder or a video resolves its 3x3 ``K`` (pixels of the
files) here and keeps where it came from (:class:`IntrinsicsSource`), which ``vo-run`` writes
into ``run.json`` (``intrinsics_source``) so a run says whether its K was measured or assumed.

Precedence, first found: ``K`` (``fx,fy,cx,cy``, 9 numbers of a row-major 3x3, a list or an
array), ``calib`` (a KITTI ``calib.txt`` or a text 3x3 / ``fx fy cx cy``), ``fov`` (horizontal
field of view in degrees, principal point at the image centre), files beside the frames
(``calib.txt``, ``K.txt``), else :data:`DEFAULT_FOV_DEG` with an :class:`IntrinsicsWarning`
saying what was assumed.

The image centre is ``((W - 1) / 2, (H - 1) / 2)``: pixel centres sit at integers
(:mod:`vo.data.preprocess`).
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

#: Horizontal field of view assumed when nothing says what the camera is. 60 degrees is a
#: middle-of-the-road value for dash cams and phone main cameras (KITTI's colour cameras: 81).
DEFAULT_FOV_DEG = 60.0


class IntrinsicsError(ValueError):
    """Intrinsics that cannot be parsed or make no sense; the message names the flag or file."""


class IntrinsicsWarning(UserWarning):
    """Intrinsics were assumed, not given."""


@dataclass(frozen=True)
class IntrinsicsSource:
    """Where a K came from: ``kind`` is ``K``, ``calib``, ``fov``, ``file`` or ``default``."""

    kind: str
    detail: str

    def to_dict(self) -> dict:
        return asdict(self)


def as_K(value, what: str = "--K") -> np.ndarray:
    """A 3x3 float64 K from ``'fx,fy,cx,cy'``, 9 numbers, a 4- or 9-list or a 3x3 array."""
    if isinstance(value, str):
        try:
            v = [float(x) for x in re.split(r"[,\s]+", value.strip()) if x]
        except ValueError:
            raise IntrinsicsError(f"{what}: intrinsics must be numbers 'fx,fy,cx,cy', got "
                                  f"{value!r}") from None
    else:
        try:
            v = np.asarray(value, dtype=np.float64).reshape(-1).tolist()
        except (TypeError, ValueError):
            raise IntrinsicsError(f"{what}: intrinsics must be numbers, got {value!r}") from None
    if len(v) == 4:
        fx, fy, cx, cy = v
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif len(v) == 9:
        K = np.array(v, dtype=np.float64).reshape(3, 3)
    else:
        raise IntrinsicsError(f"{what}: intrinsics need 4 numbers (fx,fy,cx,cy) or 9 (3x3), "
                              f"got {len(v)}: {value!r}")
    check_K(K, what)
    return K


def check_K(K: np.ndarray, what: str) -> None:
    """Raise IntrinsicsError unless K is finite with positive focal lengths and last row 0 0 1."""
    if not np.all(np.isfinite(K)):
        raise IntrinsicsError(f"{what}: intrinsics contain NaN or inf: {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise IntrinsicsError(f"{what}: focal lengths fx, fy must be positive, got "
                              f"{K[0, 0]:g}, {K[1, 1]:g}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise IntrinsicsError(f"{what}: the last row of K must be 0 0 1, got {K[2].tolist()}")


def check_K_fits(K: np.ndarray, width: int, height: int, what: str) -> None:
    """Refuse a K that cannot be this ``width`` x ``height`` camera's: a principal point more
    than a frame away from the image, or a focal length giving a field of view outside
    0.1..179 degrees (``--K 1e-30,...`` was accepted without a word)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
        raise IntrinsicsError(f"{what}: principal point ({cx:g}, {cy:g}) lies far outside the "
                              f"{width}x{height} frames (expected near the image, e.g. "
                              f"{(width - 1) / 2:g}, {(height - 1) / 2:g}); is K for another "
                              f"image size?")
    for name, f, side in (("fx", fx, width), ("fy", fy, height)):
        fov = math.degrees(2 * math.atan(side / (2 * f)))
        if not 0.1 <= fov <= 179.0:
            raise IntrinsicsError(f"{what}: {name} = {f:g} gives a {fov:.3g} degree field of "
                                  f"view over {side} pixels; expected 0.1..179 degrees (is K "
                                  f"in pixels of these frames?)")


def K_from_fov(fov_deg: float, width: int, height: int) -> np.ndarray:
    """K of a ``width`` x ``height`` image with horizontal field of view ``fov_deg``, square
    pixels and the principal point at the centre: ``fx = fy = (W / 2) / tan(fov / 2)``."""
    fov = float(fov_deg)
    if not 0.0 < fov < 180.0:
        raise IntrinsicsError(f"--fov: horizontal field of view must be in (0, 180) degrees, "
                              f"got {fov_deg!r}")
    f = (width / 2.0) / math.tan(math.radians(fov) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def read_K_file(path: Path) -> np.ndarray:
    """A calibration file: KITTI ``calib.txt`` (``P2`` if present, else the first ``P``), a 3x3
    matrix in text, or ``fx fy cx cy``."""
    path = Path(path)
    if not path.is_file():
        raise IntrinsicsError(f"{path}: calibration file not found")
    try:
        from rundir.kitti import read_text_file

        text = read_text_file(path, "calibration file")
    except ValueError as exc:  # binary bytes: named, not a bare codec error
        raise IntrinsicsError(str(exc)) from None
    if ":" in text:
        from vo.data.kitti import SequenceError, parse_calib

        try:
            calib = parse_calib(path)
        except SequenceError as exc:
            raise IntrinsicsError(str(exc)) from None
        keys = sorted(k for k in calib if k.startswith("P"))
        if not keys:
            raise IntrinsicsError(f"{path}: no 'P0: ...' projection line (KITTI calib.txt)")
        key = "P2" if "P2" in calib else keys[0]
        return np.asarray(calib[key], dtype=np.float64).reshape(3, 4)[:, :3].copy()
    return as_K(text, what=str(path))


def resolve_intrinsics(width: int, height: int, K=None, calib=None, fov: float | None = None,
                       candidates: tuple = (), what: str = "footage"
                       ) -> tuple[np.ndarray, IntrinsicsSource]:
    """The 3x3 K of ``width`` x ``height`` frames and where it came from (see module doc).

    ``candidates``: files beside the frames tried after the flags (e.g. ``calib.txt``,
    ``K.txt``). With nothing given, warns (:class:`IntrinsicsWarning`) and assumes
    :data:`DEFAULT_FOV_DEG`.
    """
    given = [n for n, v in (("--K", K), ("--calib", calib), ("--fov", fov)) if v is not None]
    if len(given) > 1:
        raise IntrinsicsError(f"give one of --K, --calib, --fov, not {' and '.join(given)}")
    if width < 2 or height < 2:
        raise IntrinsicsError(f"{what}: frames of {width}x{height} pixels hold no image to "
                              f"estimate depth or motion from")
    if K is not None:
        K_given = as_K(K)
        check_K_fits(K_given, width, height, "--K")
        return K_given, IntrinsicsSource("K", "--K " + (K if isinstance(K, str) else
                                                         ",".join(f"{float(v):g}" for v in
                                                                  np.ravel(K))))
    if calib is not None:
        if not Path(calib).is_file():
            what = "a folder" if Path(calib).is_dir() else "not found"
            raise IntrinsicsError(f"--calib {calib}: {what}; expected a calibration file (KITTI "
                                  "calib.txt, a 3x3 matrix, or fx fy cx cy)")
        K_file = read_K_file(Path(calib))
        check_K_fits(K_file, width, height, f"--calib {calib}")
        return K_file, IntrinsicsSource("calib", str(Path(calib).resolve()))
    if fov is not None:
        return K_from_fov(fov, width, height), IntrinsicsSource(
            "fov", f"--fov {float(fov):g} (horizontal), principal point at the centre")
    for cand in candidates:
        if Path(cand).is_file():
            return read_K_file(Path(cand)), IntrinsicsSource("file", str(Path(cand).resolve()))
    K_default = K_from_fov(DEFAULT_FOV_DEG, width, height)
    msg = (f"{what}: no intrinsics given; assuming a {DEFAULT_FOV_DEG:g} degree horizontal "
           f"field of view with the principal point at the centre (fx = fy = "
           f"{K_default[0, 0]:.1f}, cx = {K_default[0, 2]:.1f}, cy = {K_default[1, 2]:.1f} for "
           f"{width}x{height}); pass --K fx,fy,cx,cy, --calib FILE or --fov DEG for your camera")
    warnings.warn(msg, IntrinsicsWarning, stacklevel=2)
    return K_default, IntrinsicsSource("default", msg)


@dataclass(frozen=True)
class FootageOptions:
    """How a user's own footage (an image folder or a video) is read: the values of the flags
    :func:`add_footage_flags` adds, and ``--frames``. None everywhere: the footage as it is,
    K from the files beside it or assumed (with a warning)."""

    #: ``fx,fy,cx,cy``, 9 numbers or a 3x3 (:func:`resolve_intrinsics`)
    K: np.ndarray | str | None = None
    #: a calibration file (KITTI calib.txt, a 3x3 or ``fx fy cx cy``)
    calib: str | Path | None = None
    #: horizontal field of view in degrees when K is unknown
    fov: float | None = None
    #: folder: frame rate without times.txt; video: subsample to this rate
    fps: float | None = None
    #: keep every N-th frame
    every: int | None = None
    #: ``'A:B'`` or ``(A, B)``: source frame range (B exclusive)
    frames: str | tuple[int, int] | None = None


def add_footage_flags(parser) -> None:
    """The own-footage flags vo-run and vo-train share: ``--K``, ``--calib``, ``--fov``,
    ``--fps``, ``--every`` (``parser``: an argparse parser or argument group)."""
    parser.add_argument("--K", help="folder/video: intrinsics fx,fy,cx,cy in pixels of the frames")
    parser.add_argument("--calib", metavar="FILE", help="folder/video: calibration file (KITTI "
                        "calib.txt, a 3x3 matrix or 'fx fy cx cy')")
    parser.add_argument("--fov", type=float, metavar="DEG", help="folder/video: horizontal "
                        "field of view in degrees when K is unknown (principal point at the "
                        "centre); with none of --K/--calib/--fov a 60 degree view is assumed, "
                        "with a warning")
    parser.add_argument("--fps", type=float, help="folder: frame rate of the frames when there "
                        "is no times.txt (default 10); video: subsample to this many frames per "
                        "second")
    parser.add_argument("--every", type=int, metavar="N",
                        help="folder/video: keep every N-th frame")
