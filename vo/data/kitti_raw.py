"""Readers for the KITTI raw layout (torch-free).

::

    ROOT/2011_09_26/calib_cam_to_cam.txt       S_rect_xx, R_rect_00, P_rect_00..03, ...
    ROOT/2011_09_26/calib_velo_to_cam.txt      R (9 numbers), T (3 numbers)
    ROOT/2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000000.png   left colour
                                              /image_03/data/...             right colour
                                              /image_02/timestamps.txt       one datetime a line
                                              /velodyne_points/data/0000000000.bin  float32 x y z r
                                              /instances_02/                 optional masks

Both colour cameras of a drive are separate training sequences, named
``2011_09_26_drive_0001_sync_02`` and ``..._03`` as the original struct2depth preparation did.
Raw drives carry no ground-truth camera poses here (``poses`` is None).
"""

from __future__ import annotations

import os
import re
import warnings
from datetime import datetime
from pathlib import Path

import numpy as np

from vo.data.image_folder import ImageListSequence, list_images
from vo.data.kitti import SequenceError

COLOUR_CAMERAS = (2, 3)
DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")
#: Raw drives that hold KITTI odometry sequences 09 and 10, the standard pose test sequences.
ODOMETRY_TEST_DRIVES = {
    "2011_09_30_drive_0033_sync": "09",
    "2011_09_30_drive_0034_sync": "10",
}


class TestDriveError(SequenceError):
    """A training set would contain the odometry test drives (09 = 2011_09_30_drive_0033,
    10 = 2011_09_30_drive_0034)."""

    __test__ = False  # not a pytest test class despite the name


def parse_raw_calib(path: Path) -> dict[str, np.ndarray]:
    """Parse a KITTI raw calibration file (``key: numbers`` lines; text values such as
    ``calib_time`` are skipped) -> {key: flat float64 array}."""
    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: calibration file not found")
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        if ":" not in line:
            raise SequenceError(f"{path}:{lineno}: expected 'key: values', got {line[:60]!r}")
        key, value = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            continue  # calib_time and other text fields
    return out


def _need(calib: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in calib:
        raise SequenceError(f"{path}: missing {key} ({size} numbers)")
    v = calib[key]
    if v.size != size:
        raise SequenceError(f"{path}: {key} must have {size} numbers, got {v.size}")
    return v


def read_cam_to_cam(date_dir: Path) -> dict[str, np.ndarray]:
    """``calib_cam_to_cam.txt`` of a date folder -> its numeric fields (flat arrays)."""
    return parse_raw_calib(Path(date_dir) / "calib_cam_to_cam.txt")


def rect_projection(date_dir: Path, camera: int) -> np.ndarray:
    """``P_rect_0C`` (3x4) of a date folder: projects rectified camera-0 coordinates into
    camera C's rectified image."""
    path = Path(date_dir) / "calib_cam_to_cam.txt"
    return _need(read_cam_to_cam(date_dir), f"P_rect_0{camera}", 12, path).reshape(3, 4)


def velo_to_cam(date_dir: Path) -> np.ndarray:
    """``T_cam0_velo`` (4x4) from ``calib_velo_to_cam.txt`` (R, T): velodyne -> unrectified
    camera 0."""
    path = Path(date_dir) / "calib_velo_to_cam.txt"
    calib = parse_raw_calib(path)
    T = np.eye(4)
    T[:3, :3] = _need(calib, "R", 9, path).reshape(3, 3)
    T[:3, 3] = _need(calib, "T", 3, path)
    return T


def read_timestamps(path: Path) -> np.ndarray:
    """KITTI raw ``timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.fffffffff``) -> (N,) seconds since
    the first line (nanosecond digits kept)."""
    path = Path(path)
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        try:
            stamp, _, frac = line.partition(".")
            t = datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S").timestamp()
            out.append((t, float("0." + frac) if frac else 0.0))
        except ValueError:
            raise SequenceError(f"{path}:{lineno}: expected 'YYYY-MM-DD HH:MM:SS.fff', "
                                f"got {line[:40]!r}") from None
    if not out:
        raise SequenceError(f"{path}: no timestamps")
    t0, f0 = out[0]
    return np.array([(t - t0) + (f - f0) for t, f in out], dtype=np.float64)


def drive_name(date: str, drive: str) -> str:
    return f"{date}_drive_{int(drive):04d}_sync"


def find_drive(root: Path, name: str) -> tuple[Path, list[int]]:
    """Resolve a drive name -> (drive folder, cameras).

    Accepts ``2011_09_26_drive_0001_sync``, ``2011_09_26/2011_09_26_drive_0001_sync``, and
    either with a camera suffix ``_02`` / ``_03`` (one camera only).
    """
    root = Path(root)
    text = str(name).strip().strip("/")
    cameras = list(COLOUR_CAMERAS)
    m = re.match(r"^(.*_sync)_0([23])$", text)
    if m:
        text, cameras = m.group(1), [int(m.group(2))]
    base = text.split("/")[-1]
    dm = DRIVE_RE.match(base)
    if not dm:
        raise SequenceError(f"{name!r} is not a KITTI raw drive name (expected e.g. "
                            f"2011_09_26_drive_0001_sync or 2011_09_26/2011_09_26_drive_0001_sync)")
    path = root / dm.group(1) / base
    if not path.is_dir():
        raise SequenceError(f"KITTI raw drive {base} not found at {path}")
    return path, cameras


def available_drives(root: str | os.PathLike) -> list[str]:
    """Drive folder names ``DATE_drive_NNNN_sync`` under a KITTI raw root, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise SequenceError(f"KITTI raw root {root} not found")
    out = []
    for date_dir in sorted(root.iterdir()):
        if not date_dir.is_dir():
            continue
        out.extend(p.name for p in sorted(date_dir.iterdir())
                   if p.is_dir() and DRIVE_RE.match(p.name))
    return out


class RawSequence(ImageListSequence):
    """One colour camera of one KITTI raw drive. ``K_native`` = ``P_rect_0C[:, :3]``."""

    def __init__(self, drive_dir: Path, camera: int = 2):
        drive_dir = Path(drive_dir)
        if camera not in COLOUR_CAMERAS + (0, 1):
            raise SequenceError(f"camera must be 0..3, got {camera}")
        image_dir = drive_dir / f"image_0{camera}" / "data"
        files = list_images(image_dir)
        date_dir = drive_dir.parent
        self.P = rect_projection(date_dir, camera)
        self.date_dir = date_dir
        self.drive = drive_dir.name
        ts = drive_dir / f"image_0{camera}" / "timestamps.txt"
        if ts.is_file():
            times = read_timestamps(ts)
            if len(times) != len(files):
                raise SequenceError(f"{ts}: {len(times)} timestamps but {len(files)} frames "
                                    f"in {image_dir}")
        else:
            warnings.warn(f"{ts} not found: assuming 10 Hz timestamps", stacklevel=2)
            times = np.arange(len(files), dtype=np.float64) / 10.0
        super().__init__(f"{drive_dir.name}_0{camera}", drive_dir, files, self.P[:, :3].copy(),
                         times, camera=camera, mask_dir=drive_dir / f"instances_0{camera}")


def open_raw_sequences(root: str | os.PathLike, names: list[str] | None = None,
                       allow_test_drives: bool = False,
                       check_split: bool = True) -> list[RawSequence]:
    """KITTI raw drives as sequences, both colour cameras each (unless a name ends in _02/_03).

    ``names=None`` takes every drive under ``root`` except the odometry test drives (skipped
    with a warning unless ``allow_test_drives``). Naming a test drive explicitly raises
    :class:`TestDriveError` unless ``allow_test_drives`` (then a warning): pose results on
    odometry 09/10 are only meaningful from models that never saw those drives.
    ``check_split=False`` opens any drive silently (inference, data preparation).
    """
    root = Path(root).expanduser()
    if names is None:
        drives = available_drives(root)
        if not drives:
            raise SequenceError(f"{root}: no KITTI raw drives (expected DATE/DATE_drive_NNNN_sync)")
        test = [d for d in drives if d in ODOMETRY_TEST_DRIVES]
        if test and check_split and not allow_test_drives:
            warnings.warn(f"skipping the odometry test drives {test} (sequences 09/10) from the "
                          f"training set; pass allow_test_drives to include them", stacklevel=2)
            drives = [d for d in drives if d not in ODOMETRY_TEST_DRIVES]
        names = drives
    out: list[RawSequence] = []
    for name in names:
        path, cameras = find_drive(root, name)
        if check_split:
            check_test_drive(path.name, allow_test_drives)
        if len(cameras) > 1:  # a drive downloaded with one colour camera only still opens
            present = [c for c in cameras if (path / f"image_0{c}" / "data").is_dir()]
            cameras = present or cameras
        out.extend(RawSequence(path, c) for c in cameras)
    return out


def check_test_drive(drive: str, allow: bool) -> None:
    """Refuse (or, with ``allow``, loudly warn about) an odometry test drive in training."""
    base = re.sub(r"_0[23]$", "", drive.split("/")[-1])
    if base not in ODOMETRY_TEST_DRIVES:
        return
    msg = (f"KITTI raw drive {base} is odometry sequence {ODOMETRY_TEST_DRIVES[base]}, a "
           f"standard pose test sequence; training on it leaks the test set into any pose "
           f"evaluation on 09/10")
    if not allow:
        raise TestDriveError(msg + " (pass allow_test_drives=True / --allow-test-drives to "
                                   "train on it anyway)")
    warnings.warn("WARNING: " + msg, stacklevel=3)
