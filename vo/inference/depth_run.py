"""The engine of ``vo-depth`` (:mod:`vo.cli.depth_cli` parses its flags): depth of images,
image folders, videos and split lists, written frame by frame.

Per frame :func:`run_inputs` writes ``NAME.npy`` (float32 depth, at the network's size or the
input's with ``full_res``), ``NAME.png`` (the disparity colour-mapped between robust
percentiles, :func:`colourise`) and optionally ``NAME.ply`` (the back-projected cloud coloured
by the image), then the folder's ``depth.json`` (what the numbers are and where they came
from). Depth is in the network's units times a fixed scale, or each frame in metres from its
ground plane (:class:`GroundScale`). :func:`run_split` writes one ``.npz`` of a KITTI raw
split list, named as ``vo-prep eigen-gt`` names its ground truth. Bad input raises
:class:`DepthError` naming the flag or file.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vo.common import camera
from vo.data.intrinsics import FootageOptions
from vo.data.kitti import SequenceError

DEFAULT_CMAP = "magma"
DEFAULT_RANGE = (5.0, 95.0)


class DepthError(ValueError):
    """Bad input to vo-depth; the message names the flag or file."""


# --------------------------------------------------------------------------- outputs

def colourise(depth: np.ndarray, cmap: str = DEFAULT_CMAP,
              percentiles: tuple[float, float] = DEFAULT_RANGE) -> np.ndarray:
    """uint8 (H, W, 3) RGB of the disparity ``1 / depth`` mapped through ``cmap`` between its
    ``percentiles`` (robust to a few far or near outliers)."""
    import matplotlib

    try:
        cm = matplotlib.colormaps[cmap]
    except KeyError:
        raise DepthError(f"--cmap {cmap!r} is not a matplotlib colour map (e.g. magma, "
                         f"viridis, turbo, plasma)") from None
    disp = np.zeros_like(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    disp[valid] = 1.0 / depth[valid]
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    lo, hi = np.percentile(disp[valid], percentiles)
    norm = np.clip((disp - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    rgb = (cm(norm)[..., :3] * 255).round().astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) camera points ``z * K^-1 [u v 1]`` (x right, y down, z fwd)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return camera.backproject(u, v, depth.astype(np.float64), K)


def write_ply(path: Path, points: np.ndarray, colours: np.ndarray) -> None:
    """Binary little-endian PLY of (N, 3) float points with (N, 3) uint8 colours."""
    n = len(points)
    rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                             ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["red"], rec["green"], rec["blue"] = colours[:, 0], colours[:, 1], colours[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    from rundir.atomic import write_bytes_atomic

    write_bytes_atomic(path, header.encode("ascii") + rec.tobytes(), durable=False)


def read_ply_vertices(path: Path) -> np.ndarray:
    """The vertex records of a PLY written by :func:`write_ply` (for tests and checks)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int(data[:end].decode().split("element vertex ")[1].split()[0])
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                   ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    return np.frombuffer(data[end:end + n * dt.itemsize], dtype=dt)


#: ``depth.json`` of a folder vo-depth wrote says so: only such a folder (or a new or empty
#: one) is written into (rundir.outputs.check_output_dir).
DEPTH_FORMAT = "vo-depth"


def _owned_depth_folder(folder: Path) -> bool:
    from rundir.outputs import json_marker

    return json_marker("depth.json", lambda d: d.get("format") == DEPTH_FORMAT or (
        "frames" in d and "units" in d and "checkpoint" in d))(folder)


def _save_npy(path: Path, d: np.ndarray) -> None:
    from rundir.atomic import atomic_path

    with atomic_path(path, suffix=".npy", durable=False) as tmp:
        np.save(tmp, d)


def _save_png(path: Path, bgr: np.ndarray) -> None:
    import cv2

    from rundir.atomic import write_bytes_atomic

    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    write_bytes_atomic(path, buf.tobytes(), durable=False)


# --------------------------------------------------------------------------- the model

class DepthPredictor:
    """Loads a checkpoint and predicts depth of uint8 RGB frames at the network size."""

    def __init__(self, checkpoint: Path, size: tuple[int, int] | None = None,
                 device: str = "auto"):
        import torch

        from vo.method.checkpoint import CheckpointError, load_model

        if not Path(checkpoint).is_file():
            raise DepthError(f"--checkpoint {checkpoint}: file not found")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        try:
            self.model, cfg, self.info = load_model(checkpoint, device=device)
        except CheckpointError as exc:
            raise DepthError(str(exc)) from None
        self.device = device
        self.checkpoint = Path(checkpoint)
        self.size = tuple(size) if size else tuple(cfg.get("data", {}).get("size", (416, 128)))

    def __call__(self, images: list[np.ndarray]) -> np.ndarray:
        """uint8 (H, W, 3) RGB frames (any sizes) -> (B, h, w) float32 depth at ``size``."""
        import torch

        from vo.data.preprocess import Preprocess

        batch = []
        for img in images:
            pre = Preprocess(self.size, (img.shape[1], img.shape[0]))
            batch.append(torch.from_numpy(pre.image(img)).permute(2, 0, 1).float() / 255.0)
        with torch.no_grad():
            depth = self.model.predict_depth(torch.stack(batch).to(self.device))
        return depth[:, 0].float().cpu().numpy()


class GroundScale:
    """``--camera-height``: each frame's metres per network unit from its ground plane.

    :meth:`add` takes a frame's depth (network size) and K (the same size) and returns the
    frames that can be written now, each with its factor and where it came from: a frame with
    a level plane at once (``"ground"``); one without, with the median factor of the planes
    seen so far (``"median"``), or, before the first plane, held back until one is seen.
    :meth:`finish` releases the frames still held (none with a plane: DepthError).
    """

    def __init__(self, height: float, what: str):
        self.height, self.what = float(height), what
        self.factors: list[float] = []
        self.held: list = []

    def add(self, item, depth: np.ndarray, K: np.ndarray) -> list[tuple]:
        from vo.inference.scale import ground_height

        h = ground_height(depth, K)
        if h is None:
            if not self.factors:
                self.held.append(item)
                return []
            return [(item, float(np.median(self.factors)), "median")]
        self.factors.append(self.height / h)
        out = [(held, float(np.median(self.factors)), "median") for held in self.held]
        self.held = []
        return out + [(item, self.factors[-1], "ground")]

    def finish(self) -> list[tuple]:
        if self.held and not self.factors:
            raise DepthError(f"--camera-height: no frame of {self.what} shows a level ground "
                             f"plane in its depth ({len(self.held)} frames), so none can be "
                             "put in metres; nothing was written for it (use --scale M)")
        out = [(held, float(np.median(self.factors)), "median") for held in self.held]
        self.held = []
        return out


def _network_K(K_native: np.ndarray, native_wh: tuple[int, int], size: tuple[int, int]):
    from vo.data.preprocess import scale_intrinsics

    return scale_intrinsics(np.asarray(K_native, dtype=np.float64), size[0] / native_wh[0],
                            size[1] / native_wh[1])


def _resize(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if (depth.shape[1], depth.shape[0]) == tuple(size):
        return depth
    return cv2.resize(depth, tuple(size), interpolation=cv2.INTER_LINEAR)


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


@dataclass(frozen=True)
class DepthOutputs:
    """What is written per frame: ``--cmap``, ``--range``, ``--no-png``, ``--ply``,
    ``--full-res``."""

    cmap: str = DEFAULT_CMAP
    #: disparity percentiles mapped to the ends of the colour map
    percentiles: tuple[float, float] = DEFAULT_RANGE
    png: bool = True
    ply: bool = False
    #: depth resized to the input's resolution (else the network's)
    full_res: bool = False


@dataclass(frozen=True)
class DepthRequest:
    """One ``vo-depth`` call: its INPUTs and ``--out``, how frames are read and written,
    ``--batch``, and the unit (``scale`` times the network's, or with ``camera_height`` each
    frame's metres from its ground plane; ``units`` says which in depth.json)."""

    inputs: list[str]
    out: str | None = None
    outputs: DepthOutputs = field(default_factory=DepthOutputs)
    footage: FootageOptions = field(default_factory=FootageOptions)
    batch: int = 4
    scale: float = 1.0
    units: str = "network units (up to scale)"
    camera_height: float | None = None


def open_depth_input(path: str, footage: FootageOptions, needs_K: bool):
    """The frames of INPUT (an image, a folder or a video): a sequence with read_image,
    frame_names and K. ``needs_K``: the cloud or the ground plane uses K, so an assumed one is
    reported; without it and without ``--K``/``--calib``/``--fov`` nothing is assumed aloud."""
    from vo.inference.footage import open_footage, report_assumed

    p = Path(path).expanduser()
    f = footage
    if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
        from vo.data.image_folder import ImageListSequence, image_size
        from vo.data.intrinsics import IntrinsicsError, resolve_intrinsics

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                K, source = resolve_intrinsics(*image_size(p), K=f.K, calib=f.calib, fov=f.fov,
                                               what=str(p))
            except IntrinsicsError as exc:
                raise DepthError(str(exc)) from None
        if needs_K:
            report_assumed(caught, "vo-depth")
        seq = ImageListSequence(p.stem, p.parent, [p], K, np.zeros(1))
        seq.K_source = source.to_dict()
        return seq
    if not needs_K and f.K is None and f.calib is None and f.fov is None:
        # K only matters for the cloud; do not warn about an unused default
        seq = open_footage(p, dataclasses.replace(f, fov=60.0), prog="vo-depth")
        seq.K_source = {"kind": "unused", "detail": "no --ply: K not needed"}
        return seq
    return open_footage(p, f, prog="vo-depth")


def output_folders(out: str | None, inputs: list[str], seqs) -> list[Path]:
    """One folder per INPUT (``--out`` itself for one), refused before any work where it is
    an input or a folder vo-depth did not write."""
    from rundir.outputs import check_output_dir

    out = Path(out) if out else Path("depth")
    given = [Path(i).expanduser() for i in inputs]
    folders = [out] if len(seqs) == 1 else [out / seq.name for seq in seqs]
    if len(seqs) > 1:
        check_output_dir(out, "--out", lambda _f: True, "", inputs=given)
        if len(set(folders)) != len(folders):
            raise DepthError(f"--out {out}: two INPUTs have the same name; give one "
                             f"--out per INPUT")
    for folder in folders:  # before any work: never into the input or a user's folder
        check_output_dir(folder, "--out", _owned_depth_folder,
                         f"depth.json with \"format\": \"{DEPTH_FORMAT}\"", inputs=given)
    return folders


def write_frame(outputs: DepthOutputs, folder: Path, seq, name: str, img: np.ndarray,
                d: np.ndarray, factor: float) -> None:
    """One frame's NAME.npy (and .png, .ply) in ``folder``, its depth times ``factor``."""
    import cv2

    from rundir.atomic import write_text_atomic

    d = d * np.float32(factor)
    if outputs.full_res:
        d = _resize(d, (img.shape[1], img.shape[0]))
    d = d.astype(np.float32)
    if not _owned_depth_folder(folder):  # claimed first: an interrupted run stays ours
        write_text_atomic(folder / "depth.json", json.dumps(
            {"format": DEPTH_FORMAT, "complete": False}) + "\n")
    stem = folder / name
    _save_npy(stem.with_suffix(".npy"), d)  # all or nothing (a full disk: OSError)
    if outputs.png:
        rgb = colourise(d, outputs.cmap, outputs.percentiles)
        _save_png(stem.with_suffix(".png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if outputs.ply:
        h, w = d.shape
        K = _network_K(seq.K_native, (img.shape[1], img.shape[0]), (w, h))
        pts = backproject(d, K).reshape(-1, 3)
        cols = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).reshape(-1, 3)
        ok = np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0)
        write_ply(stem.with_suffix(".ply"), pts[ok], cols[ok])


def predict_sequence(seq, predictor: DepthPredictor, batch: int, scale: float, ground,
                     write) -> None:
    """Every frame of ``seq`` through the depth network, ``batch`` at a time, handed to
    ``write(i, image, depth, factor, source)``: at ``scale``, or as ``ground`` (a
    :class:`GroundScale`, ``--camera-height``) releases it with its metres."""
    step = max(1, batch)
    for start in range(0, len(seq), step):
        idx = list(range(start, min(len(seq), start + step)))
        images = [seq.read_image(i) for i in idx]
        chunk = dict(zip(idx, images))
        for i, img, d in zip(idx, images, predictor(images)):
            if ground is None:
                write(i, img, d, scale, None)
                continue
            K = _network_K(seq.K_native, (img.shape[1], img.shape[0]), predictor.size)
            for (j, dj), factor, source in ground.add((i, d), d, K):  # held: no image kept
                write(j, chunk[j] if j in chunk else seq.read_image(j), dj, factor, source)
    if ground is not None:
        for (j, dj), factor, source in ground.finish():
            write(j, seq.read_image(j), dj, factor, source)


def _depth_info(request: DepthRequest, seq, predictor: DepthPredictor, names: list[str],
                scales: dict) -> dict:
    """depth.json: what the numbers are and where they came from."""
    metric = request.camera_height is not None
    info = {"format": DEPTH_FORMAT, "units": request.units,
            "scale": None if metric else request.scale,
            "checkpoint": str(predictor.checkpoint.resolve()),
            "network_size": list(predictor.size), "full_res": bool(request.outputs.full_res),
            "source": str(Path(getattr(seq, "video_path", seq.path)).resolve()),
            "frames": names, "intrinsics_source": getattr(seq, "K_source", None),
            "K_native": np.asarray(seq.K_native).tolist()}
    if metric:  # name -> [metres per network unit, "ground" | "median"]
        info.update(camera_height=request.camera_height, scales=scales)
    return info


def _frame_writer(outputs: DepthOutputs, folder: Path, seq, names: list[str], scales: dict):
    """``write(i, image, depth, factor, source)`` of :func:`predict_sequence` for one INPUT:
    frame ``i`` into ``folder`` (:func:`write_frame`), its factor and source kept in
    ``scales`` where it has one (``--camera-height``)."""

    def write(i, img, d, factor, source):
        if source is not None:
            scales[names[i]] = [factor, source]
        write_frame(outputs, folder, seq, names[i], img, d, factor)

    return write


def run_inputs(request: DepthRequest, predictor: DepthPredictor) -> int:
    """Depth of every INPUT into its folder (:func:`output_folders`), frame by frame
    (:func:`predict_sequence`, :func:`write_frame`), then its depth.json; frames written."""
    from rundir.atomic import write_text_atomic

    outputs = request.outputs
    colourise(np.ones((1, 1), np.float32), outputs.cmap, outputs.percentiles)  # --cmap now
    needs_K = outputs.ply or request.camera_height is not None
    seqs = [open_depth_input(i, request.footage, needs_K) for i in request.inputs]
    folders = output_folders(request.out, request.inputs, seqs)
    written = 0
    for seq, folder in zip(seqs, folders):
        names = list(seq.frame_names)
        ground = (GroundScale(request.camera_height, str(getattr(seq, "video_path", seq.path)))
                  if request.camera_height is not None else None)
        scales: dict[str, list] = {}
        write = _frame_writer(outputs, folder, seq, names, scales)
        predict_sequence(seq, predictor, request.batch, request.scale, ground, write)
        written += len(names)
        info = _depth_info(request, seq, predictor, names, scales)
        write_text_atomic(folder / "depth.json", json.dumps(info, indent=1) + "\n")
        print(f"vo-depth: {len(names)} frames of {seq.name} -> {folder}", file=sys.stderr)
    return written


def split_image_path(raw: Path, folder: str, frame: int, side: str) -> Path:
    """The KITTI raw colour image of a split line (``l``: image_02, ``r``: image_03)."""
    cam = "image_02" if side == "l" else "image_03"
    base = raw / folder / cam / "data" / f"{frame:010d}"
    for ext in (".png", ".jpg"):
        if base.with_suffix(ext).is_file():
            return base.with_suffix(ext)
    return base.with_suffix(".png")


def _raw_K(raw: Path, folder: str, side: str) -> np.ndarray:
    """K of a split line's rectified colour camera (``P_rect_02`` / ``P_rect_03``)."""
    from vo.data.kitti_raw import rect_projection

    date_dir = raw / folder.split("/")[0]
    try:
        return rect_projection(date_dir, 2 if side == "l" else 3)[:, :3]
    except (OSError, SequenceError) as exc:
        raise DepthError(f"--camera-height needs the intrinsics of {folder}: {exc}") from None


def _split_images(split_arg: str, raw_arg: str | None, out: str | None):
    """``(split file, its lines, their image paths, raw root)`` of ``--split``/``--raw``,
    every image there and ``--out`` a new FILE.npz (refused before any work)."""
    from rundir.outputs import check_output_file
    from vo.data.velodyne import default_split_file, parse_split

    if not raw_arg:
        raise DepthError("--split needs --raw ROOT (the KITTI raw root holding DATE/ folders)")
    raw = Path(raw_arg).expanduser()
    if not raw.is_dir():
        raise DepthError(f"--raw {raw}: folder not found")
    split_file = default_split_file() if split_arg == "eigen" else Path(split_arg)
    split = parse_split(split_file)
    paths = [split_image_path(raw, f, n, s) for f, n, s in split]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise DepthError(f"--split {split_file}: {len(missing)} of {len(paths)} images are "
                         f"missing under --raw {raw} (first: {missing[0]})")
    if not out or Path(out).suffix != ".npz":
        raise DepthError("--split writes one file: give --out FILE.npz")
    check_output_file(out, "--out", inputs=(split_file,), input_dirs=(raw,))
    return split_file, split, paths, raw


def run_split(split_arg: str, raw_arg: str | None, request: DepthRequest,
              predictor: DepthPredictor) -> int:
    """``--split FILE|eigen --raw ROOT``: one ``.npz`` (``request.out``) of every line's
    depth, named as ``vo-prep eigen-gt`` names its ground truth; predictions written."""
    import cv2

    from vo.data.velodyne import write_depth_npz

    split_file, split, paths, raw = _split_images(split_arg, raw_arg, request.out)
    names = [f"{folder} {frame:010d} {side}" for folder, frame, side in split]  # eigen-gt's
    depths: list = [None] * len(split)
    ground = (GroundScale(request.camera_height, f"--split {split_file}")
              if request.camera_height is not None else None)
    step = max(1, request.batch)
    for start in range(0, len(split), step):
        chunk = list(range(start, min(len(split), start + step)))
        images = []
        for i in chunk:
            img = cv2.imread(str(paths[i]), cv2.IMREAD_COLOR)
            if img is None:
                raise DepthError(f"{paths[i]}: cannot read image")
            images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        for i, img, d in zip(chunk, images, predictor(images)):
            if ground is None:
                depths[i] = (d * np.float32(request.scale)).astype(np.float32)
                continue
            folder, _frame, side = split[i]
            K = _network_K(_raw_K(raw, folder, side), (img.shape[1], img.shape[0]),
                           predictor.size)
            for (j, dj), factor, _source in ground.add((i, d), d, K):
                depths[j] = (dj * np.float32(factor)).astype(np.float32)
    if ground is not None:
        for (j, dj), factor, _source in ground.finish():
            depths[j] = (dj * np.float32(factor)).astype(np.float32)
    write_depth_npz(request.out, names, depths)
    print(f"vo-depth: {len(names)} predictions of {split_file} -> {request.out}",
          file=sys.stderr)
    return len(names)
