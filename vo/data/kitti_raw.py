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
``2011_09_26_drive_0001_sync_02`` and ``..._03`` as the original struct2depth preparation did;
a name with the suffix ``_00`` or ``_01`` opens a gray camera (``image_00``/``image_01``, read
repeated to 3 channels as the odometry gray clips are, with its own ``P_rect_00``/``P_rect_01``).
Ground-truth poses, when ``oxts/data`` (one GPS/IMU record per frame) and
``calib_imu_to_velo.txt`` are present: the KITTI devkit's ``convertOxtsToPose`` (Mercator
projection with the first frame's latitude scale, ``R = Rz(yaw) Ry(pitch) Rx(roll)``), then
moved into the rectified camera: ``T_w_c(k) = T_c_imu @ inv(T_imu0_w) T_w_imu(k) @ inv(T_c_imu)``,
so frame 0 is the identity, as in KITTI odometry pose files. Otherwise ``poses`` is None.
"""

from __future__ import annotations

import os
import re
import warnings
from datetime import datetime
from pathlib import Path

import numpy as np

from vo.data.image_folder import FrameExtras, ImageListSequence, list_images
from vo.data.kitti import STEREO_PARTNER, SequenceError, read_text_file, stereo_transform

COLOUR_CAMERAS = (2, 3)
GRAY_CAMERAS = (0, 1)
#: ``DRIVE_sync_0C``: one camera C of a drive (0/1 gray, 2/3 colour).
CAMERA_SUFFIX_RE = re.compile(r"^(.*_sync)_0([0-3])$")
DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")
#: Raw drives that hold KITTI odometry sequences 09 and 10, the standard pose test sequences.
ODOMETRY_TEST_DRIVES = {
    "2011_09_30_drive_0033_sync": "09",
    "2011_09_30_drive_0034_sync": "10",
}


#: Raw drives of the Eigen depth test split (monodepth2_eigen_test_files.txt, 697 frames);
#: training on one is warned about: depth scored on the Eigen split would have seen it.
EIGEN_TEST_DRIVES = frozenset({
    "2011_09_26_drive_0002_sync",
    "2011_09_26_drive_0009_sync",
    "2011_09_26_drive_0013_sync",
    "2011_09_26_drive_0020_sync",
    "2011_09_26_drive_0023_sync",
    "2011_09_26_drive_0027_sync",
    "2011_09_26_drive_0029_sync",
    "2011_09_26_drive_0036_sync",
    "2011_09_26_drive_0046_sync",
    "2011_09_26_drive_0048_sync",
    "2011_09_26_drive_0052_sync",
    "2011_09_26_drive_0056_sync",
    "2011_09_26_drive_0059_sync",
    "2011_09_26_drive_0064_sync",
    "2011_09_26_drive_0084_sync",
    "2011_09_26_drive_0086_sync",
    "2011_09_26_drive_0093_sync",
    "2011_09_26_drive_0096_sync",
    "2011_09_26_drive_0101_sync",
    "2011_09_26_drive_0106_sync",
    "2011_09_26_drive_0117_sync",
    "2011_09_28_drive_0002_sync",
    "2011_09_29_drive_0071_sync",
    "2011_09_30_drive_0016_sync",
    "2011_09_30_drive_0018_sync",
    "2011_09_30_drive_0027_sync",
    "2011_10_03_drive_0027_sync",
    "2011_10_03_drive_0047_sync",
})


def eigen_test_drive_warning(what: str, drive: str) -> None:
    """Warn that training on ``drive`` (``what`` names it) leaks the Eigen depth test split."""
    warnings.warn(f"WARNING: {what} is (on) raw drive {drive}, which holds frames of the "
                  f"Eigen depth test split; depth evaluated on that split (vo-eval depth, "
                  f"vo-prep eigen-gt) will have been trained on", stacklevel=3)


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
    for lineno, line in enumerate(read_text_file(path, "calibration").splitlines(), start=1):
        if not line.strip():
            continue
        if ":" not in line:
            raise SequenceError(f"{path}:{lineno}: expected 'key: values', got {line[:60]!r}")
        key, value = line.split(":", 1)
        try:
            numbers = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            continue  # calib_time and other text fields
        if not np.all(np.isfinite(numbers)):
            raise SequenceError(f"{path}:{lineno}: {key.strip()} must be finite numbers, got "
                                f"{value.strip()[:80]!r}")
        out[key.strip()] = numbers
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
    for lineno, line in enumerate(read_text_file(path, "timestamps").splitlines(), start=1):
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
    either with a camera suffix ``_00`` / ``_01`` (gray) or ``_02`` / ``_03`` (colour): that
    camera only. Without a suffix: both colour cameras.
    """
    root = Path(root)
    text = str(name).strip().strip("/")
    cameras = list(COLOUR_CAMERAS)
    m = CAMERA_SUFFIX_RE.match(text)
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


EARTH_RADIUS_M = 6378137.0


def frame_numbers(files: list[Path]) -> list[int]:
    """The frame number of each image of a drive: its file name (``0000000007.png`` -> 7), or
    its position in the list where a name is not a number."""
    stems = [f.stem for f in files]
    if all(s.isdigit() for s in stems):
        return [int(s) for s in stems]
    return list(range(len(files)))


def read_oxts(drive_dir: Path, frames: list[int]) -> np.ndarray | None:
    """(N, 6) lat, lon (deg), alt (m), roll, pitch, yaw (rad) of ``oxts/data``, the record of
    each frame number in ``frames`` (records are matched to images by number, so a drive whose
    images are a part of the recording, as a copied clip is, keeps the recording's oxts); None
    when the drive has no oxts folder. SequenceError when a frame has no record."""
    d = Path(drive_dir) / "oxts" / "data"
    if not d.is_dir():
        return None
    files = sorted(d.glob("*.txt"))
    by_number = dict(zip(frame_numbers(files), files))
    missing = [n for n in frames if n not in by_number]
    if missing:
        raise SequenceError(f"{d}: {len(files)} oxts records, none for frame {missing[0]} "
                            f"({len(missing)} of the {len(frames)} frames have none)")
    out = np.empty((len(frames), 6))
    for i, n in enumerate(frames):
        f = by_number[n]
        try:
            values = [float(v) for v in f.read_text().split()]
        except ValueError:
            raise SequenceError(f"{f}: non-numeric oxts record") from None
        if len(values) < 6:
            raise SequenceError(f"{f}: oxts record needs lat lon alt roll pitch yaw, got "
                                f"{len(values)} numbers")
        out[i] = values[:6]
    return out


def oxts_to_poses(oxts: np.ndarray) -> np.ndarray:
    """GPS/IMU records (N, 6) -> (N, 4, 4) ``T_imu0_imuk`` (KITTI devkit convertOxtsToPose)."""
    oxts = np.asarray(oxts, dtype=np.float64)
    scale = np.cos(np.deg2rad(oxts[0, 0]))
    poses = np.tile(np.eye(4), (len(oxts), 1, 1))
    for k, (lat, lon, alt, roll, pitch, yaw) in enumerate(oxts):
        tx = scale * EARTH_RADIUS_M * np.deg2rad(lon)
        ty = scale * EARTH_RADIUS_M * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0))
        cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                                  np.cos(yaw), np.sin(yaw))
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        poses[k, :3, :3] = Rz @ Ry @ Rx
        poses[k, :3, 3] = (tx, ty, alt)
    return np.linalg.inv(poses[0]) @ poses


def imu_to_rect_camera(date_dir: Path, camera: int) -> np.ndarray:
    """``T_camC_imu`` (4x4): IMU -> rectified camera C (translation of ``P_rect_0C`` included)."""
    date_dir = Path(date_dir)
    path = date_dir / "calib_imu_to_velo.txt"
    calib = parse_raw_calib(path)
    T_velo_imu = np.eye(4)
    T_velo_imu[:3, :3] = _need(calib, "R", 9, path).reshape(3, 3)
    T_velo_imu[:3, 3] = _need(calib, "T", 3, path)
    cam_path = date_dir / "calib_cam_to_cam.txt"
    cam = read_cam_to_cam(date_dir)
    R_rect = np.eye(4)
    R_rect[:3, :3] = _need(cam, "R_rect_00", 9, cam_path).reshape(3, 3)
    P = _need(cam, f"P_rect_0{camera}", 12, cam_path).reshape(3, 4)
    T_c_rect0 = np.eye(4)
    T_c_rect0[:3, 3] = np.linalg.solve(P[:, :3], P[:, 3])
    return T_c_rect0 @ R_rect @ velo_to_cam(date_dir) @ T_velo_imu


class RawSequence(ImageListSequence):
    """One camera of one KITTI raw drive (0/1 gray, 2/3 colour). ``K_native`` =
    ``P_rect_0C[:, :3]``; gray frames come back repeated to 3 channels."""

    def __init__(self, drive_dir: Path, camera: int = 2):
        drive_dir = Path(drive_dir)
        if camera not in GRAY_CAMERAS + COLOUR_CAMERAS:
            raise SequenceError(f"camera must be 0..3, got {camera}")
        image_dir = drive_dir / f"image_0{camera}" / "data"
        files = list_images(image_dir)
        numbers = frame_numbers(files)
        self.frame_numbers = numbers  # run.json source_frames: the drive's frame of each image
        date_dir = drive_dir.parent
        self.P = rect_projection(date_dir, camera)
        self.date_dir = date_dir
        self.drive = drive_dir.name
        ts = drive_dir / f"image_0{camera}" / "timestamps.txt"
        if ts.is_file():
            times = read_timestamps(ts)
            # Line n is frame n: more lines than images is a part of the drive's frames.
            if len(times) <= max(numbers):
                raise SequenceError(f"{ts}: {len(times)} timestamps but frames up to "
                                    f"{max(numbers)} in {image_dir}")
            times = times[numbers]
        else:
            warnings.warn(f"{ts} not found: assuming 10 Hz timestamps", stacklevel=2)
            times = np.arange(len(files), dtype=np.float64) / 10.0
        poses = None
        oxts = read_oxts(drive_dir, numbers)
        if oxts is not None and (date_dir / "calib_imu_to_velo.txt").is_file():
            T_c_imu = imu_to_rect_camera(date_dir, camera)
            poses = T_c_imu @ oxts_to_poses(oxts) @ np.linalg.inv(T_c_imu)
        super().__init__(f"{drive_dir.name}_0{camera}", drive_dir, files, self.P[:, :3].copy(),
                         times, FrameExtras(camera=camera, poses=poses,
                                            mask_dir=drive_dir / f"instances_0{camera}"))

    def stereo_partner(self) -> tuple[RawSequence, np.ndarray] | None:
        """The other camera of the rectified pair (00/01 gray, 02/03 colour) and
        ``T_partner_this`` (4x4, metres, from the two ``P_rect_0C``; about 0.54 m along x);
        None when the drive has no images of it. Frames are matched by number: the partner
        must hold the same frames."""
        other = STEREO_PARTNER[self.camera]
        if not (self.path / f"image_0{other}" / "data").is_dir():
            return None
        partner = RawSequence(self.path, other)
        if partner.frame_numbers != self.frame_numbers or partner.file_size != self.file_size:
            raise SequenceError(f"{partner.image_dir}: the stereo partner of {self.image_dir} "
                                f"must hold the same frames at the same size")
        return partner, stereo_transform(self.P, partner.P,
                                         str(self.date_dir / "calib_cam_to_cam.txt"))


def open_raw_sequences(root: str | os.PathLike, names: list[str] | None = None,
                       allow_test_drives: bool = False,
                       check_split: bool = True) -> list[RawSequence]:
    """KITTI raw drives as sequences, both colour cameras each (unless a name ends in a camera
    suffix ``_00``..``_03``: that camera only).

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
            if path.name in EIGEN_TEST_DRIVES:
                eigen_test_drive_warning(f"KITTI raw drive {path.name}", path.name)
        if len(cameras) > 1:  # a drive downloaded with one colour camera only still opens
            present = [c for c in cameras if (path / f"image_0{c}" / "data").is_dir()]
            cameras = present or cameras
        out.extend(RawSequence(path, c) for c in cameras)
    return out


def check_test_drive(drive: str, allow: bool) -> None:
    """Refuse (or, with ``allow``, loudly warn about) an odometry test drive in training."""
    base = re.sub(r"_0[0-3]$", "", drive.split("/")[-1])
    if base not in ODOMETRY_TEST_DRIVES:
        return
    msg = (f"KITTI raw drive {base} is odometry sequence {ODOMETRY_TEST_DRIVES[base]}, a "
           f"standard pose test sequence; training on it leaks the test set into any pose "
           f"evaluation on 09/10")
    if not allow:
        raise TestDriveError(msg + " (pass allow_test_drives=True / --allow-test-drives to "
                                   "train on it anyway)")
    warnings.warn("WARNING: " + msg, stacklevel=3)
