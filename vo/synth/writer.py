"""Scene recipe and the KITTI-layout writer behind ``vo-synth``.

A sequence ``NAME`` under a data root ``DIR`` is written as::

    DIR/sequences/NAME/image_2/NNNNNN.png      RGB, 8 bit
    DIR/sequences/NAME/depth_2/NNNNNN.png      uint16, round(z * 256), 0 = sky or z > 255 m
    DIR/sequences/NAME/instances_2/NNNNNN.png  uint16 instance ids, 0 = background
    DIR/sequences/NAME/instances_2/classes.json  {"id": "class"}
    DIR/sequences/NAME/calib.txt               P0 and P2 (equal, [K | 0])
    DIR/sequences/NAME/times.txt               10 Hz, one "%e" per line
    DIR/sequences/NAME/objects.txt             frame id class T_w_o (12 numbers, row-major 3x4)
    DIR/sequences/NAME/meta.json               recipe, speeds, summary (written last)
    DIR/poses/NAME.txt                         T_w_c per frame (12 numbers), frame 0 = identity

The world frame ``w`` of the output is the camera frame of frame 0 (x right,
y down, z forward); ``T_w_c = T_m_c0^-1 @ T_m_c`` and ``T_w_o = T_m_c0^-1 @
T_m_o``. Depth is the camera z coordinate (not the ray length).

``objects.txt`` holds, for every frame and every object (all objects exist in
all frames), ``frame id class`` and the row-major 3x4 ``T_w_o``. The object
frame ``o`` has its origin at the centre of the object's bounding box, x to
the object's right, y down, z along its heading (the camera convention
applied to the object); a point fixed on object i moves from camera k to
camera k+1 as ``T_w_c(k+1)^-1 T_w_o(k+1) T_w_o(k)^-1 T_w_c(k)``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rundir.atomic import write_text_atomic

from .render import Renderer
from .trajectory import BLOCK_PITCH, camera_poses, plan_route, simulate_drive
from .world import CLASSES, World, build_world

GENERATOR_VERSION = "vo-synth 1"
SCENARIOS = ("static", "traffic", "lead", "mixed")
#: KITTI odometry 00-02 P2 intrinsics at 1241 x 376
KITTI_FX, KITTI_CX, KITTI_CY, KITTI_W, KITTI_H = 718.856, 607.1928, 185.2157, 1241, 376
DEPTH_SCALE = 256.0
DEPTH_MAX = 255.0
MIN_FRAMES = 3

#: the embedded demo sequence: fixed recipe, documented in docs/synth.md
DEMO_NAME = "demo"
DEMO_RECIPE = {"frames": 80, "seed": 0, "size": (416, 128), "scenario": "mixed"}


class SynthError(ValueError):
    """Bad ``vo-synth`` arguments or an existing sequence in the way."""


class SequenceExistsError(SynthError, FileExistsError):
    """The target sequence exists and ``force`` was not given."""


def kitti_intrinsics(width: int, height: int) -> np.ndarray:
    """KITTI's colour-camera intrinsics resized to ``width`` x ``height``, 3x3.

    Replicates the resize used by Zhou et al. (SfMLearner) and struct2depth to
    make 416x128 training images from 1241x376: fx and cx scale by W/1241, fy
    and cy by H/376 (so at other aspect ratios the fields of view follow the
    resize, not KITTI's square pixels).
    """
    sx, sy = width / KITTI_W, height / KITTI_H
    return np.array([[KITTI_FX * sx, 0, KITTI_CX * sx], [0, KITTI_FX * sy, KITTI_CY * sy], [0, 0, 1]], np.float64)


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> (W, H); both at least 16 pixels."""
    parts = str(text).lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise SynthError(f"--size: expected WIDTHxHEIGHT such as 416x128, got {text!r}")
    w, h = int(parts[0]), int(parts[1])
    if w < 16 or h < 16:
        raise SynthError(f"--size: width and height must be at least 16 pixels, got {text!r}")
    if w > MAX_SIDE or h > MAX_SIDE:  # 100000x100000 was a MemoryError traceback
        raise SynthError(f"--size: width and height must be at most {MAX_SIDE} pixels, got "
                         f"{text!r}")
    return w, h


#: The largest side vo-synth renders (KITTI's frames are 1242x375).
MAX_SIDE = 8192
#: The most frames vo-synth renders (1e9 rendered until the disk filled).
MAX_FRAMES = 100_000


@dataclass
class Scene:
    """A planned scene: the world, its intrinsics and the drive's speeds."""

    world: World
    K: np.ndarray
    size: tuple[int, int]
    speeds: np.ndarray
    stops: list[tuple[int, int]]
    T_w_m: np.ndarray


def plan_scene(frames: int, seed: int, size: tuple[int, int], scenario: str) -> Scene:
    """Build the route, drive, camera poses and world for a recipe (no rendering)."""
    if scenario not in SCENARIOS:
        raise SynthError(f"--scenario: expected one of {', '.join(SCENARIOS)}, got {scenario!r}")
    if int(frames) < MIN_FRAMES:
        raise SynthError(f"--frames: need at least {MIN_FRAMES} frames (triplets), got {frames}")
    rng = np.random.default_rng([int(seed), 1])
    cruise = float(rng.uniform(9.0, 11.0))
    lead = scenario in ("lead", "mixed")
    lead_gap = float(rng.uniform(10.0, 13.0)) if lead else 0.0
    stop_offset = (lead_gap + 2.2) if lead else 2.0
    start_before = float(stop_offset + rng.uniform(18.0, 26.0))
    length = frames * cruise * 0.1 + 2 * BLOCK_PITCH + lead_gap
    route = plan_route(rng, length, start_before, stop_probability=0.5)
    drive = simulate_drive(rng, route, frames, stop_offset, cruise)
    T_m_c = camera_poses(rng, route, drive)
    world = build_world(int(seed), route, drive, T_m_c, scenario, lead_gap)
    return Scene(world, kitti_intrinsics(*size), size, drive.v, drive.stops, np.linalg.inv(T_m_c[0]))


def _row12(T: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in T[:3, :4].reshape(-1))


def _row12_short(T: np.ndarray) -> str:
    # 7 significant digits: 0.1 mm at 1 km, and half the size of %.9e
    return " ".join(f"{v:.7g}" for v in T[:3, :4].reshape(-1))


def _write_png(path: Path, array: np.ndarray) -> None:
    if not cv2.imwrite(str(path), array):
        raise OSError(f"could not write {path}")


def sequence_complete(data_root: Path, name: str) -> bool:
    """Whether ``name`` under ``data_root`` was fully written by this generator version."""
    seq = Path(data_root) / "sequences" / name
    meta_path = seq / "meta.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError):
        return False
    n = int(meta.get("frames", -1))
    if meta.get("generator") != GENERATOR_VERSION or n < MIN_FRAMES:
        return False
    for sub in ("image_2", "depth_2", "instances_2"):
        if not (seq / sub / f"{n - 1:06d}.png").is_file() or len(list((seq / sub).glob("*.png"))) != n:
            return False
    poses = Path(data_root) / "poses" / f"{name}.txt"
    try:
        return len(poses.read_text().splitlines()) == n
    except OSError:
        return False


def generate(
    name: str,
    data_root: str | os.PathLike | None = None,
    frames: int = 80,
    seed: int = 0,
    size: tuple[int, int] = (416, 128),
    scenario: str = "mixed",
    force: bool = False,
    progress=None,
) -> Path:
    """Render a synthetic street sequence in the KITTI layout; returns its folder.

    The sequence is built in a temporary folder beside the target and renamed
    into place, so readers never see half a sequence. Raises
    :class:`SequenceExistsError` if ``DIR/sequences/NAME`` exists and
    ``force`` is false; :class:`SynthError` on bad options.
    ``progress``: optional callable ``(done, total)``.
    """
    from vo.common.paths import resolve_data_root

    if not name or "/" in name or name.startswith(".") or os.sep in name:
        raise SynthError(f"sequence name must be a plain folder name, got {name!r}")
    root = resolve_data_root(data_root)
    width, height = (int(size[0]), int(size[1]))
    if width < 16 or height < 16:
        raise SynthError(f"size must be at least 16x16 pixels, got {width}x{height}")
    seq_dir = root / "sequences" / name
    pose_path = root / "poses" / f"{name}.txt"
    if not force:
        for existing in (seq_dir, pose_path):
            if existing.exists():
                raise SequenceExistsError(f"{existing} already exists; pass --force (force=True) to overwrite it")
    else:
        _check_replaceable(seq_dir, pose_path)
    scene = plan_scene(int(frames), int(seed), (width, height), scenario)
    world = scene.world
    renderer = Renderer(world, scene.K, width, height)
    (root / "sequences").mkdir(parents=True, exist_ok=True)
    (root / "poses").mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=root / "sequences"))
    try:
        for sub in ("image_2", "depth_2", "instances_2"):
            (tmp / sub).mkdir()
        P = np.hstack([scene.K, np.zeros((3, 1))])
        row = " ".join(f"{v:.12e}" for v in P.reshape(-1))
        (tmp / "calib.txt").write_text(f"P0: {row}\nP2: {row}\n")
        (tmp / "times.txt").write_text("".join(f"{0.1 * k:e}\n" for k in range(frames)))
        classes = {str(ob.id): ob.cls for ob in world.objects}
        (tmp / "instances_2" / "classes.json").write_text(json.dumps(classes, indent=1, sort_keys=False) + "\n")
        T_w_m = scene.T_w_m
        lines = []
        for f in range(frames):
            for ob in world.objects:
                lines.append(f"{f} {ob.id} {ob.cls} {_row12_short(T_w_m @ ob.poses[f])}\n")
        (tmp / "objects.txt").write_text("".join(lines))
        for f in range(frames):
            rgb, depth, inst = renderer.render(f)
            d16 = np.where((depth > 0) & (depth <= DEPTH_MAX), np.round(depth * DEPTH_SCALE), 0).astype(np.uint16)
            _write_png(tmp / "image_2" / f"{f:06d}.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            _write_png(tmp / "depth_2" / f"{f:06d}.png", d16)
            _write_png(tmp / "instances_2" / f"{f:06d}.png", inst)
            if progress is not None:
                progress(f + 1, frames)
        T_w_c = T_w_m @ world.T_m_c
        T_w_c[0] = np.eye(4)  # exactly, not up to rounding
        pose_text = "".join(_row12(T) + "\n" for T in T_w_c)
        roles = {}
        for ob in world.objects:
            roles[ob.role] = roles.get(ob.role, 0) + 1
        meta = {
            "generator": GENERATOR_VERSION,
            "name": name,
            "seed": int(seed),
            "scenario": scenario,
            "size": [width, height],
            "frames": int(frames),
            "fps": 10.0,
            "intrinsics": {"fx": scene.K[0, 0], "fy": scene.K[1, 1], "cx": scene.K[0, 2], "cy": scene.K[1, 2]},
            "camera_height_m": 1.65,
            "speeds_mps": [round(float(v), 4) for v in scene.speeds],
            "mean_speed_mps": float(np.mean(scene.speeds)),
            "stops": [list(s) for s in scene.stops],
            "objects": roles,
            "classes_used": sorted(set(classes.values())),
            "class_names": list(CLASSES),
            "depth_png": "uint16, metres * 256, 0 = no surface or beyond 255 m",
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
        # swap into place: old sequence aside, new one in, old one removed
        old = None
        if seq_dir.exists():
            old = seq_dir.with_name(f".{name}.old-{os.getpid()}")
            os.replace(seq_dir, old)
        os.replace(tmp, seq_dir)
        write_text_atomic(pose_path, pose_text)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return seq_dir


#: What :func:`generate` writes into a sequence folder: ``--force`` replaces only these.
SYNTH_ENTRIES = frozenset({"image_2", "depth_2", "instances_2", "calib.txt", "times.txt",
                           "objects.txt", "meta.json"})


def _check_replaceable(seq_dir: Path, pose_path: Path) -> None:
    """``force``: replace only a sequence vo-synth wrote (its meta.json) holding nothing but
    its files, and its pose file; a user's file there is never deleted."""
    if not seq_dir.exists() and not seq_dir.is_symlink():
        if pose_path.exists():
            raise SequenceExistsError(f"{pose_path} exists but {seq_dir} does not: it is not a "
                                      f"vo-synth sequence's, so --force does not replace it")
        return
    try:
        meta = json.loads((seq_dir / "meta.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        meta = None
    if seq_dir.is_symlink() or not isinstance(meta, dict) or "generator" not in meta:
        raise SequenceExistsError(f"{seq_dir} is not a sequence vo-synth wrote (no meta.json "
                                  f"with its generator); --force replaces only those, so "
                                  f"remove or rename it yourself")
    foreign = sorted(e.name for e in seq_dir.iterdir()
                     if e.name not in SYNTH_ENTRIES and not e.name.startswith("."))
    if foreign:
        raise SequenceExistsError(f"{seq_dir} holds files vo-synth did not write "
                                  f"({', '.join(foreign[:5])}); --force would delete them: "
                                  f"move them out first")


def ensure_demo(data_root: str | os.PathLike | None = None) -> Path:
    """The embedded demo sequence ``demo`` (see :data:`DEMO_RECIPE`), generated if missing.

    Idempotent: returns the existing folder if it is complete and from this
    generator version, else (re)generates it.
    """
    from vo.common.paths import resolve_data_root

    root = resolve_data_root(data_root)
    if sequence_complete(root, DEMO_NAME):
        return root / "sequences" / DEMO_NAME
    return generate(DEMO_NAME, root, force=True, **DEMO_RECIPE)
