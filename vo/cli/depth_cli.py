"""``vo-depth``: depth of one image, an image folder, a video or a split list.

    vo-depth photo.jpg --out depth/                       # depth/photo.npy + depth/photo.png
    vo-depth clip.mp4 --every 10 --ply --fov 70 --out depth/clip
    vo-depth --split eigen --raw /data/kitti_raw --out preds.npz

Per frame it writes ``NAME.npy`` (float32 depth, H x W of the network input, or of the input
with ``--full-res``), ``NAME.png`` (the disparity colour-mapped with ``--cmap`` between robust
percentiles ``--range``, as monodepth2 shows it) and with ``--ply`` ``NAME.ply`` (the
back-projected cloud, coloured by the image, with K from ``--K``/``--calib``/``--fov``).
``depth.json`` says what the numbers are: the network's units (up to scale: monocular), or
metres with ``--scale M`` (multiply), ``--gt-scale RUN_DIR`` (the similarity scale that aligns
that run's trajectory to its ground truth, as ``vo-eval traj`` computes it; the run must come
from the same checkpoint) or ``--camera-height H`` (each frame scaled so that the camera is H
metres above the ground plane fitted to its depth, :func:`vo.inference.scale.ground_height`; a frame
without a level plane takes the median scale of the input's frames that had one).

``--split FILE`` (lines ``DATE/DRIVE FRAME l|r``, or ``eigen`` for the 697 Eigen test frames)
with ``--raw ROOT`` writes one ``.npz`` whose names match ``vo-prep eigen-gt``'s, so
``vo-eval depth --gt eigen_gt.npz --pred preds.npz`` pairs them.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from vo.data.kitti import SequenceError

DEFAULT_CMAP = "magma"
DEFAULT_RANGE = (5.0, 95.0)


class DepthCliError(ValueError):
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
        raise DepthCliError(f"--cmap {cmap!r} is not a matplotlib colour map (e.g. magma, "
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
    z = depth.astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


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
            raise DepthCliError(f"--checkpoint {checkpoint}: file not found")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        try:
            self.model, cfg, self.info = load_model(checkpoint, device=device)
        except CheckpointError as exc:
            raise DepthCliError(str(exc)) from None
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
    :meth:`finish` releases the frames still held (none with a plane: DepthCliError).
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
            raise DepthCliError(f"--camera-height: no frame of {self.what} shows a level ground "
                                f"plane in its depth ({len(self.held)} frames), so none can be "
                                "put in metres; nothing was written for it (use --scale M)")
        out = [(held, float(np.median(self.factors)), "median") for held in self.held]
        self.held = []
        return out


def _network_K(K_native: np.ndarray, native_wh: tuple[int, int], size: tuple[int, int]):
    from vo.data.preprocess import scale_intrinsics

    return scale_intrinsics(np.asarray(K_native, dtype=np.float64), size[0] / native_wh[0],
                            size[1] / native_wh[1])


def gt_scale_of_run(run_dir: str, checkpoint: str | Path | None = None) -> float:
    """The Sim(3) scale that aligns a run's trajectory to its ground truth (vo-eval's).

    ``checkpoint``: the checkpoint vo-depth predicts with; the run must have been made with
    the same file (run.json ``checkpoint.sha256``), or its scale means nothing for it."""
    from eval.summary import evaluate_prediction, load_prediction

    if checkpoint is not None:
        from rundir.format import read_manifest
        from rundir.outputs import sha256_file

        try:
            made_with = (read_manifest(run_dir).get("checkpoint") or {})
        except ValueError as exc:
            raise DepthCliError(f"--gt-scale {run_dir}: {exc}") from None
        if not Path(checkpoint).is_file():
            raise DepthCliError(f"--checkpoint {checkpoint}: file not found")
        want = made_with.get("sha256") if isinstance(made_with, dict) else None
        if not want:
            raise DepthCliError(f"--gt-scale {run_dir}: run.json does not record the checkpoint "
                                f"it was made with (checkpoint.sha256), so its scale cannot be "
                                f"trusted for --checkpoint {checkpoint}")
        if want != sha256_file(Path(checkpoint)):
            raise DepthCliError(f"--gt-scale {run_dir}: the run was made with another checkpoint "
                                f"({made_with.get('path')}, sha256 {str(want)[:12]}...) than "
                                f"--checkpoint {checkpoint}; its scale is not this model's")
    try:
        pred = load_prediction(run_dir)
        res = evaluate_prediction(pred, align="sim3")
    except (ValueError, FileNotFoundError) as exc:
        raise DepthCliError(f"--gt-scale {run_dir}: {exc}") from None
    scale = float(res["align_scale"])
    if not np.isfinite(scale) or scale <= 0:
        raise DepthCliError(f"--gt-scale {run_dir}: alignment scale {scale} is not positive")
    return scale


# --------------------------------------------------------------------------- commands

def _parse_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise DepthCliError(f"--range must be LO,HI percentiles (e.g. 5,95), got {text!r}") from None
    if not 0 <= lo < hi <= 100:
        raise DepthCliError(f"--range {text}: need 0 <= LO < HI <= 100")
    return lo, hi


def _resize(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    if (depth.shape[1], depth.shape[0]) == tuple(size):
        return depth
    return cv2.resize(depth, tuple(size), interpolation=cv2.INTER_LINEAR)


def _open_input(path: str, args):
    """The frames of INPUT: (name, sequence) where sequence has read_image/frame_names/K."""
    from vo.inference.footage import open_footage

    p = Path(path).expanduser()
    if p.is_file() and p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"):
        from vo.data.image_folder import ImageListSequence, image_size
        from vo.data.intrinsics import IntrinsicsError, resolve_intrinsics
        from vo.inference.footage import _report_assumed

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                K, source = resolve_intrinsics(*image_size(p), K=args.K, calib=args.calib,
                                               fov=args.fov, what=str(p))
            except IntrinsicsError as exc:
                raise DepthCliError(str(exc)) from None
        if args.ply or args.camera_height is not None:
            _report_assumed(caught, "vo-depth")
        seq = ImageListSequence(p.stem, p.parent, [p], K, np.zeros(1))
        seq.K_source = source.to_dict()
        return seq
    if (not args.ply and args.camera_height is None and args.K is None and args.calib is None
            and args.fov is None):
        args.fov = 60.0  # K only matters for the cloud; do not warn about an unused default
        seq = open_footage(p, fps=args.fps, frames=args.frames, every=args.every, fov=args.fov,
                           prog="vo-depth")
        seq.K_source = {"kind": "unused", "detail": "no --ply: K not needed"}
        return seq
    return open_footage(p, K=args.K, calib=args.calib, fov=args.fov, fps=args.fps,
                        frames=args.frames, every=args.every, prog="vo-depth")


def _output_folders(args, seqs) -> list[Path]:
    """One folder per INPUT (``--out`` itself for one), refused before any work where it is
    an input or a folder vo-depth did not write."""
    from rundir.outputs import check_output_dir

    out = Path(args.out) if args.out else Path("depth")
    inputs = [Path(i).expanduser() for i in args.inputs]
    folders = [out] if len(seqs) == 1 else [out / seq.name for seq in seqs]
    if len(seqs) > 1:
        check_output_dir(out, "--out", lambda _f: True, "", inputs=inputs)
        if len(set(folders)) != len(folders):
            raise DepthCliError(f"--out {out}: two INPUTs have the same name; give one "
                                f"--out per INPUT")
    for folder in folders:  # before any work: never into the input or a user's folder
        check_output_dir(folder, "--out", _owned_depth_folder,
                         f"depth.json with \"format\": \"{DEPTH_FORMAT}\"", inputs=inputs)
    return folders


def _write_frame(args, folder: Path, seq, name: str, img: np.ndarray, d: np.ndarray,
                 factor: float, percentiles: tuple[float, float]) -> None:
    """One frame's NAME.npy (and .png, .ply) in ``folder``, its depth times ``factor``."""
    import cv2

    from rundir.atomic import write_text_atomic

    d = d * np.float32(factor)
    if args.full_res:
        d = _resize(d, (img.shape[1], img.shape[0]))
    d = d.astype(np.float32)
    if not _owned_depth_folder(folder):  # claimed first: an interrupted run stays ours
        write_text_atomic(folder / "depth.json", json.dumps(
            {"format": DEPTH_FORMAT, "complete": False}) + "\n")
    stem = folder / name
    _save_npy(stem.with_suffix(".npy"), d)  # all or nothing (a full disk: OSError)
    if not args.no_png:
        rgb = colourise(d, args.cmap, percentiles)
        _save_png(stem.with_suffix(".png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if args.ply:
        h, w = d.shape
        K = _network_K(seq.K_native, (img.shape[1], img.shape[0]), (w, h))
        pts = backproject(d, K).reshape(-1, 3)
        cols = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).reshape(-1, 3)
        ok = np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0)
        write_ply(stem.with_suffix(".ply"), pts[ok], cols[ok])


def _predict_sequence(args, seq, predictor: DepthPredictor, scale: float, ground, write) -> None:
    """Every frame of ``seq`` through the depth network, ``--batch`` at a time, handed to
    ``write(i, image, depth, factor, source)``: at ``scale``, or as ``ground`` (a
    :class:`GroundScale`, ``--camera-height``) releases it with its metres."""
    step = max(1, args.batch)
    for start in range(0, len(seq), step):
        idx = list(range(start, min(len(seq), start + step)))
        images = [seq.read_image(i) for i in idx]
        batch = dict(zip(idx, images))
        for i, img, d in zip(idx, images, predictor(images)):
            if ground is None:
                write(i, img, d, scale, None)
                continue
            K = _network_K(seq.K_native, (img.shape[1], img.shape[0]), predictor.size)
            for (j, dj), factor, source in ground.add((i, d), d, K):  # held: no image kept
                write(j, batch[j] if j in batch else seq.read_image(j), dj, factor, source)
    if ground is not None:
        for (j, dj), factor, source in ground.finish():
            write(j, seq.read_image(j), dj, factor, source)


def _depth_info(args, seq, predictor: DepthPredictor, names: list[str], scale: float,
                units: str, ground, scales: dict) -> dict:
    """depth.json: what the numbers are and where they came from."""
    info = {"format": DEPTH_FORMAT, "units": units, "scale": scale if ground is None else None,
            "checkpoint": str(predictor.checkpoint.resolve()),
            "network_size": list(predictor.size), "full_res": bool(args.full_res),
            "source": str(Path(getattr(seq, "video_path", seq.path)).resolve()),
            "frames": names, "intrinsics_source": getattr(seq, "K_source", None),
            "K_native": np.asarray(seq.K_native).tolist()}
    if ground is not None:  # name -> [metres per network unit, "ground" | "median"]
        info.update(camera_height=args.camera_height, scales=scales)
    return info


def run_inputs(args, predictor: DepthPredictor, scale: float, units: str) -> int:
    """Depth of every INPUT into its folder (:func:`_output_folders`), frame by frame
    (:func:`_predict_sequence`, :func:`_write_frame`), then its depth.json; frames written."""
    from rundir.atomic import write_text_atomic

    percentiles = _parse_range(args.range)
    colourise(np.ones((1, 1), np.float32), args.cmap, percentiles)  # check --cmap up front
    seqs = [_open_input(i, args) for i in args.inputs]
    folders = _output_folders(args, seqs)
    written = 0
    for seq, folder in zip(seqs, folders):
        names = list(seq.frame_names)
        ground = (GroundScale(args.camera_height, str(getattr(seq, "video_path", seq.path)))
                  if args.camera_height is not None else None)
        scales: dict[str, list] = {}

        def write(i, img, d, factor, source, folder=folder, names=names, seq=seq,
                  scales=scales):
            if source is not None:
                scales[names[i]] = [factor, source]
            _write_frame(args, folder, seq, names[i], img, d, factor, percentiles)

        _predict_sequence(args, seq, predictor, scale, ground, write)
        written += len(names)
        info = _depth_info(args, seq, predictor, names, scale, units, ground, scales)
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
        raise DepthCliError(f"--camera-height needs the intrinsics of {folder}: {exc}") from None


def run_split(args, predictor: DepthPredictor, scale: float) -> int:
    import cv2

    from vo.data.velodyne import default_split_file, parse_split, write_depth_npz

    if not args.raw:
        raise DepthCliError("--split needs --raw ROOT (the KITTI raw root holding DATE/ folders)")
    raw = Path(args.raw).expanduser()
    if not raw.is_dir():
        raise DepthCliError(f"--raw {raw}: folder not found")
    split_file = default_split_file() if args.split == "eigen" else Path(args.split)
    split = parse_split(split_file)
    paths = [split_image_path(raw, f, n, s) for f, n, s in split]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise DepthCliError(f"--split {split_file}: {len(missing)} of {len(paths)} images are "
                            f"missing under --raw {raw} (first: {missing[0]})")
    if not args.out or Path(args.out).suffix != ".npz":
        raise DepthCliError("--split writes one file: give --out FILE.npz")
    from rundir.outputs import check_output_file

    check_output_file(args.out, "--out", inputs=(split_file,), input_dirs=(raw,))
    names = [f"{folder} {frame:010d} {side}" for folder, frame, side in split]  # eigen-gt's
    depths: list = [None] * len(split)
    ground = (GroundScale(args.camera_height, f"--split {split_file}")
              if args.camera_height is not None else None)
    step = max(1, args.batch)
    for start in range(0, len(split), step):
        chunk = list(range(start, min(len(split), start + step)))
        images = []
        for i in chunk:
            img = cv2.imread(str(paths[i]), cv2.IMREAD_COLOR)
            if img is None:
                raise DepthCliError(f"{paths[i]}: cannot read image")
            images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        for i, img, d in zip(chunk, images, predictor(images)):
            if ground is None:
                depths[i] = (d * np.float32(scale)).astype(np.float32)
                continue
            folder, _frame, side = split[i]
            K = _network_K(_raw_K(raw, folder, side), (img.shape[1], img.shape[0]),
                           predictor.size)
            for (j, dj), factor, _source in ground.add((i, d), d, K):
                depths[j] = (dj * np.float32(factor)).astype(np.float32)
    if ground is not None:
        for (j, dj), factor, _source in ground.finish():
            depths[j] = (dj * np.float32(factor)).astype(np.float32)
    write_depth_npz(args.out, names, depths)
    print(f"vo-depth: {len(names)} predictions of {split_file} -> {args.out}", file=sys.stderr)
    return len(names)


def build_parser() -> argparse.ArgumentParser:
    from vo.cli.run import SHIPPED_CHECKPOINT

    p = argparse.ArgumentParser(
        prog="vo-depth",
        description="Depth of an image, an image folder, a video, or the frames of a split "
                    "list (KITTI raw): .npy float32, a colour-mapped .png, optionally a .ply "
                    "cloud; network units (up to scale) unless --scale, --gt-scale or "
                    "--camera-height.")
    p.add_argument("inputs", nargs="*", metavar="INPUT",
                   help="image file, folder of frames or video file (.mp4/.avi/.mov)")
    p.add_argument("--out", metavar="PATH", help="output folder (default ./depth; one "
                   "sub-folder per INPUT when several), or FILE.npz with --split")
    p.add_argument("--checkpoint", metavar="FILE", default=str(SHIPPED_CHECKPOINT),
                   help=f"model checkpoint (default: the shipped {SHIPPED_CHECKPOINT.name})")
    p.add_argument("--size", metavar="WxH", help="network input size (default: the checkpoint's)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                   help="where the network runs (default auto: GPU if present)")
    p.add_argument("--batch", type=int, default=4, help="frames per forward pass (default 4)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    g = p.add_argument_group("outputs")
    g.add_argument("--cmap", default=DEFAULT_CMAP,
                   help=f"matplotlib colour map of the .png (default {DEFAULT_CMAP})")
    g.add_argument("--range", default="5,95", metavar="LO,HI",
                   help="disparity percentiles mapped to the ends of the colour map (default 5,95)")
    g.add_argument("--no-png", action="store_true", help="write only the .npy (and .ply)")
    g.add_argument("--ply", action="store_true",
                   help="also write NAME.ply, the back-projected cloud coloured by the image")
    g.add_argument("--full-res", action="store_true",
                   help="resize depth to the input's resolution (default: the network's)")
    g = p.add_argument_group("metric depth (default: network units, up to scale)")
    m = g.add_mutually_exclusive_group()
    m.add_argument("--scale", type=float, metavar="M", help="multiply depth by M (metres per unit)")
    m.add_argument("--gt-scale", metavar="RUN_DIR",
                   help="scale from a run of the same checkpoint with ground truth: its "
                        "trajectory's Sim(3) alignment scale")
    m.add_argument("--camera-height", type=float, metavar="METRES",
                   help="the camera's height above the road (KITTI: 1.65): each frame scaled "
                        "by the ground plane of its depth (needs K: --K/--calib/--fov, "
                        "or the dataset's; frames without a plane take the input's median)")
    g = p.add_argument_group("own footage (folders and videos)")
    g.add_argument("--K", help="intrinsics fx,fy,cx,cy in pixels of the input (for --ply)")
    g.add_argument("--calib", metavar="FILE", help="calibration file (KITTI calib.txt, 3x3, "
                   "or 'fx fy cx cy'; for --ply)")
    g.add_argument("--fov", type=float, metavar="DEG", help="horizontal field of view when K "
                   "is unknown (principal point at the centre; default 60, warned; for --ply)")
    g.add_argument("--fps", type=float, help="video: subsample to this many frames per second")
    g.add_argument("--frames", metavar="A:B", help="folder/video: source frame range (B "
                   "exclusive)")
    g.add_argument("--every", type=int, metavar="N", help="folder/video: every N-th frame")
    g = p.add_argument_group("split lists (KITTI raw, vo-eval depth)")
    g.add_argument("--split", metavar="FILE", help="split file of lines 'DATE/DRIVE FRAME l|r', "
                   "or 'eigen' for the 697 Eigen test frames")
    g.add_argument("--raw", metavar="ROOT", help="KITTI raw root (holds DATE/ folders)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vo-depth`` (also ``python -m vo.cli.depth_cli``)."""
    from vo.common.validate import glue_dash_values

    parser = build_parser()
    args = parser.parse_args(glue_dash_values(argv, ("--frames",)))
    if bool(args.split) == bool(args.inputs):
        parser.error("give INPUT (image, folder or video) or --split FILE --raw ROOT")
    try:
        import torch

        from vo.common.validate import check_number
        from vo.data.preprocess import parse_size

        for flag, value, rule in (("--batch", args.batch, {"minimum": 1, "integer": True}),
                                  ("--threads", args.threads, {"minimum": 1, "integer": True}),
                                  ("--every", args.every, {"minimum": 1, "integer": True}),
                                  ("--fps", args.fps, {"above": 0}),
                                  ("--fov", args.fov, {"above": 0, "maximum": 179.9})):
            check_number(flag, value, **rule)  # never clamped (--batch 0 became 1)
        if args.threads:
            torch.set_num_threads(args.threads)
        try:
            size = parse_size(args.size) if args.size else None
            if size is not None:
                from vo.data.preprocess import check_size_memory

                check_size_memory(size, args.batch)
        except ValueError as exc:
            raise DepthCliError(str(exc) if str(exc).startswith("--size") else f"--size: {exc}") from None
        if args.scale is not None and not args.scale > 0:
            raise DepthCliError(f"--scale must be positive, got {args.scale}")
        if args.camera_height is not None:
            from vo.inference.checks import check_camera_height

            check_camera_height(args.camera_height, "ground")  # vo-run's rule (RunError: exit 2)
            scale, units = 1.0, f"metres (--camera-height {args.camera_height:g}: ground plane)"
        elif args.gt_scale:
            scale, units = (gt_scale_of_run(args.gt_scale, args.checkpoint),
                            "metres (--gt-scale)")
        elif args.scale is not None:
            scale, units = float(args.scale), "metres (--scale)"
        else:
            scale, units = 1.0, "network units (up to scale)"
        predictor = DepthPredictor(Path(args.checkpoint), size=size, device=args.device)
        if args.split:
            run_split(args, predictor, scale)
        else:
            run_inputs(args, predictor, scale, units)
    except (DepthCliError, SequenceError, FileNotFoundError, ValueError) as exc:
        print(f"vo-depth: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full or read-only disk: the file being written is not left
        from rundir.errors import os_error_text

        print(f"vo-depth: error: {os_error_text(exc)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
