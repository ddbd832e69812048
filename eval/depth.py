"""Monocular depth metrics of the Eigen et al. 2014 protocol, as the monocular
tables (Zhou et al. 2017, struct2depth, monodepth2) compute them.

Per image: prediction resized to the ground-truth size (bilinear, OpenCV);
valid pixels ``min_depth < gt < cap`` (zeros of sparse ground truth are
therefore masked) inside an optional crop; per-image median scaling
``pred *= median(gt) / median(pred)`` (or none); prediction clamped to
``[min_depth, cap]``; then

* ``abs_rel`` = mean(|gt - pred| / gt), ``sq_rel`` = mean((gt - pred)^2 / gt),
* ``rmse`` = sqrt(mean((gt - pred)^2)) (m), ``rmse_log`` = sqrt(mean((ln gt - ln pred)^2)),
* ``a1``, ``a2``, ``a3`` = fraction with max(gt/pred, pred/gt) < 1.25, 1.25^2, 1.25^3;

each averaged over images.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from eval.errors import EvalFileNotFoundError, EvalInputError
from eval.io import PathLike, is_run_dir
from rundir.format import natural_key

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
MIN_DEPTH = 1e-3

#: Crops as fractions ``(top, bottom, left, right)`` of the image height/width.
#: Garg et al. 2016 (used by the monocular tables); Eigen et al. 2014.
CROPS = {
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}


def crop_mask(height: int, width: int, crop: str | None) -> np.ndarray:
    """Boolean ``(H, W)`` mask of the named crop (``None``/``"none"``: everything)."""
    mask = np.ones((height, width), dtype=bool)
    if crop in (None, "none"):
        return mask
    if crop not in CROPS:
        raise EvalInputError(f"unknown crop {crop!r}; choose garg, eigen or none")
    top, bottom, left, right = CROPS[crop]
    inner = np.zeros_like(mask)
    inner[int(top * height):int(bottom * height), int(left * width):int(right * width)] = True
    return inner


def compute_errors(gt: np.ndarray, pred: np.ndarray) -> dict:
    """The seven metrics of 1-D arrays of valid ground truth and prediction (metres, > 0)."""
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25 ** 2)),
        "a3": float(np.mean(thresh < 1.25 ** 3)),
    }


def resize_to(pred: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize of an ``(h, w)`` depth map to ``(height, width)`` (OpenCV)."""
    pred = np.asarray(pred, dtype=np.float32)
    if pred.shape == (height, width):
        return pred
    return cv2.resize(pred, (width, height), interpolation=cv2.INTER_LINEAR)


def evaluate_image(gt: np.ndarray, pred: np.ndarray, cap: float = 80.0, crop: str | None = "garg",
                   scaling: str = "median", min_depth: float = MIN_DEPTH) -> tuple[dict, float] | None:
    """Metrics of one image.

    Args:
        gt: ``(H, W)`` metres, 0 = no measurement.
        pred: ``(h, w)`` predicted depth (any units if ``scaling="median"``).
        cap: maximum depth (m), 80 or 50 in the tables.
        crop: ``garg``, ``eigen`` or ``None``.
        scaling: ``median`` (per image) or ``none``.

    Returns:
        ``(metrics, ratio)`` or ``None`` if the image has no valid pixel.
    """
    gt = np.asarray(gt, dtype=np.float64)
    if gt.ndim != 2:
        raise EvalInputError(f"ground-truth depth must be (H, W), got {gt.shape}")
    pred = np.asarray(pred)
    if pred.ndim == 3 and 1 in (pred.shape[0], pred.shape[-1]):
        pred = pred.reshape(pred.shape[1:] if pred.shape[0] == 1 else pred.shape[:-1])
    if pred.ndim != 2:
        raise EvalInputError(f"predicted depth must be (H, W), got {pred.shape}")
    pred = resize_to(pred, *gt.shape).astype(np.float64)
    mask = (gt > min_depth) & (gt < cap) & crop_mask(*gt.shape, crop)
    if not mask.any():
        return None
    gt_v, pred_v = gt[mask], pred[mask]
    if not np.isfinite(pred_v).all():
        raise EvalInputError("predicted depth contains NaN or inf at valid pixels")
    ratio = 1.0
    if scaling == "median":
        med = float(np.median(pred_v))
        if not med > 0:
            raise EvalInputError("predicted depth has a non-positive median; cannot median-scale")
        ratio = float(np.median(gt_v)) / med
        pred_v = pred_v * ratio
    elif scaling != "none":
        raise EvalInputError(f"unknown scaling {scaling!r}; choose median or none")
    pred_v = np.clip(pred_v, min_depth, cap)
    return compute_errors(gt_v, pred_v), ratio


# ---------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------

def _key(name: str):
    """Matching key of an image name: an integer for numeric names (``000012`` == ``0000000012``)."""
    return int(name) if name.isdigit() else name


def read_png_depth(path: Path) -> np.ndarray:
    """16-bit KITTI depth PNG -> ``(H, W)`` float32 metres (value / 256, 0 = none)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise EvalInputError(f"{path}: cannot read image")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise EvalInputError(f"{path}: expected a single-channel 16-bit PNG (KITTI depth), got {img.dtype} {img.shape}")
    return img.astype(np.float32) / 256.0


class DepthSet:
    """An ordered set of named depth maps, loaded lazily.

    ``names`` keep the order of the source; ``get(i)`` returns ``(H, W)`` float32.
    """

    def __init__(self, names: list[str], loader, source: str, named: bool = True,
                 drive: tuple[str, str] | None = None):
        self.names, self._loader, self.source, self.named = names, loader, source, named
        # a run of one KITTI raw drive's camera: (drive, "l" | "r"), names its frame numbers
        self.drive = drive

    def __len__(self) -> int:
        return len(self.names)

    def get(self, i: int) -> np.ndarray:
        return self._loader(i)


def _np_load(path: Path):
    """``np.load`` without pickles, its errors naming the file (a pickled, truncated or
    non-NumPy file otherwise fails with numpy's bare message)."""
    import zipfile

    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise EvalInputError(f"{path}: not a readable NumPy .npy/.npz file without pickled "
                             f"objects ({exc})") from None


def open_depth_set(path: PathLike) -> DepthSet:
    """Open depth maps from a run directory (``depth/NNNNNN.npy``), a folder of
    ``.npy``/``.png`` files, or an ``.npz``: either ``names`` + ``depth_0000`` ...
    (``vo-prep eigen-gt``), or one ``(N, H, W)`` array (unnamed, matched by order)."""
    path = Path(path)
    if not path.exists():
        raise EvalFileNotFoundError(f"{path}: depth source not found")
    if path.is_file():
        if path.suffix == ".npy":
            arr = _np_load(path)
            if arr.ndim == 2:
                arr = arr[None]
            if arr.ndim != 3:
                raise EvalInputError(f"{path}: expected an (N, H, W) or (H, W) array, got {arr.shape}")
            return DepthSet([str(i) for i in range(arr.shape[0])], lambda i: arr[i], str(path), named=False)
        if path.suffix != ".npz":
            raise EvalInputError(f"{path}: expected a folder, a run directory, .npz or .npy")
        npz = _np_load(path)
        keys = list(npz.keys())
        depth_keys = sorted((k for k in keys if re.fullmatch(r"depth_\d+", k)), key=lambda k: int(k[6:]))
        if depth_keys:
            names = [str(n) for n in npz["names"]] if "names" in keys else [k[6:] for k in depth_keys]
            if len(names) != len(depth_keys):
                raise EvalInputError(f"{path}: {len(names)} names for {len(depth_keys)} depth_NNNN arrays")
            return DepthSet(names, lambda i: npz[depth_keys[i]], str(path), named="names" in keys)
        arrays = [k for k in keys if npz[k].ndim == 3]
        if len(arrays) != 1:
            raise EvalInputError(
                f"{path}: expected keys names + depth_0000..., or exactly one (N, H, W) array; got {keys}"
            )
        stack = npz[arrays[0]]
        names = [str(n) for n in npz["names"]] if "names" in keys else [str(i) for i in range(stack.shape[0])]
        return DepthSet(names, lambda i: stack[i], str(path), named="names" in keys)
    run = is_run_dir(path)
    folder = path / "depth" if run else path
    if not folder.is_dir():
        raise EvalFileNotFoundError(f"{folder}: no depth folder in the run directory")
    files = sorted((f for f in folder.iterdir() if f.suffix in (".npy", ".png")), key=natural_key)
    if not files:
        raise EvalInputError(f"{folder}: no .npy or .png depth files")
    if len({f.suffix for f in files}) > 1:
        raise EvalInputError(f"{folder}: mixes .npy and .png files")

    def load(i: int) -> np.ndarray:
        f = files[i]
        return read_png_depth(f) if f.suffix == ".png" else _np_load(f)

    if run:
        return _run_depth_set(path, files, load, str(folder))
    return DepthSet([f.stem for f in files], load, str(folder))


_RAW_SEQUENCE = re.compile(r"(\d{4}_\d\d_\d\d_drive_\d{4}_sync)_0([23])")


def _run_depth_set(run_dir: Path, files: list[Path], load, source: str) -> DepthSet:
    """A run directory's depth files named by their source frame (run.json ``source_frames``:
    a KITTI raw drive's image numbers), with the drive and side of a raw-drive run."""
    from rundir.format import read_manifest

    manifest = read_manifest(run_dir)
    names = [f.stem for f in files]
    src, first = manifest.get("source_frames"), manifest.get("first_frame", 0)
    if isinstance(src, list) and isinstance(first, int) and all(n.isdigit() for n in names):
        ks = [int(n) - first for n in names]
        if all(0 <= k < len(src) and isinstance(src[k], int) for k in ks):
            names = [str(src[k]) for k in ks]
    m = _RAW_SEQUENCE.fullmatch(str(manifest.get("sequence", "")))
    drive = (m.group(1), "l" if m.group(2) == "2" else "r") if m else None
    return DepthSet(names, load, source, drive=drive)


def _split_line(name: str) -> tuple[str, int, str] | None:
    """``DATE/DRIVE FRAME l|r`` (an Eigen split line, as vo-prep eigen-gt names its maps) ->
    (drive, frame, side); None for any other name."""
    parts = name.split()
    if len(parts) != 3 or not parts[1].isdigit() or parts[2] not in ("l", "r"):
        return None
    return parts[0].rsplit("/", 1)[-1], int(parts[1]), parts[2]


def pair_sets(gt: DepthSet, pred: DepthSet) -> list[tuple[int, int]]:
    """Pairs ``(gt_index, pred_index)``: by name (numeric names compare as integers),
    or by order when either side is unnamed (then the counts must match). A run of one KITTI
    raw drive against ground truth named by Eigen split lines (``vo-prep eigen-gt``): the
    lines of the run's drive and side, by frame number; the other drives' are not scored."""
    if not (gt.named and pred.named):
        if len(gt) != len(pred):
            raise EvalInputError(
                f"{pred.source}: {len(pred)} unnamed predictions for {len(gt)} ground-truth maps in {gt.source}"
            )
        return [(i, i) for i in range(len(gt))]
    pred_index = {_key(n): j for j, n in enumerate(pred.names)}
    keys = [_key(n) for n in gt.names]
    if pred.drive is not None:  # one drive's run: its frames of a split over many drives
        lines = [_split_line(n) for n in gt.names]
        if any(line is not None for line in lines):
            keys = [line[1] if line is not None and (line[0], line[2]) == pred.drive else None
                    for line in lines]
            if all(k is None for k in keys):
                raise EvalInputError(
                    f"{gt.source}: no ground-truth map of {pred.drive[0]} ({pred.drive[1]}), the "
                    f"drive and side of the run {pred.source}")
    pairs, missing = [], []
    for i, (n, key) in enumerate(zip(gt.names, keys)):
        if key is None:
            continue
        j = pred_index.get(key)
        if j is None:
            missing.append(n)
        else:
            pairs.append((i, j))
    if missing:
        raise EvalInputError(
            f"{pred.source}: no prediction for {len(missing)} of "
            f"{sum(k is not None for k in keys)} ground-truth maps of "
            f"{gt.source} (first: {missing[0]!r})"
        )
    return pairs


def evaluate_depth(gt_source: PathLike, pred_source: PathLike, cap: float = 80.0, crop: str | None = "garg",
                   scaling: str = "median", min_depth: float = MIN_DEPTH) -> dict:
    """Mean depth metrics over all ground-truth maps.

    Returns the metric keys of :data:`METRICS` plus ``count`` (images scored),
    ``skipped`` (without valid pixels), ``not_paired`` (ground-truth maps of other drives than
    a raw-drive run's, see :func:`pair_sets`), ``cap``, ``crop``, ``scaling`` and the
    median-scaling ratio statistics ``scale_median``/``scale_std``.
    """
    gt, pred = open_depth_set(gt_source), open_depth_set(pred_source)
    per_image, ratios, skipped = [], [], 0
    pairs = pair_sets(gt, pred)
    for i, j in pairs:
        try:
            res = evaluate_image(gt.get(i), pred.get(j), cap=cap, crop=crop, scaling=scaling, min_depth=min_depth)
        except EvalInputError as exc:
            raise EvalInputError(f"{pred.source} [{pred.names[j]}] vs {gt.source} [{gt.names[i]}]: {exc}") from None
        if res is None:
            skipped += 1
            continue
        per_image.append([res[0][k] for k in METRICS])
        ratios.append(res[1])
    if not per_image:
        raise EvalInputError(f"{gt.source}: no ground-truth map has a valid pixel under cap {cap} m")
    mean = np.mean(np.asarray(per_image), axis=0)
    out = {k: float(v) for k, v in zip(METRICS, mean)}
    out.update(count=len(per_image), skipped=skipped, not_paired=len(gt) - len(pairs),
               cap=float(cap), crop=crop or "none", scaling=scaling,
               scale_median=float(np.median(ratios)), scale_std=float(np.std(np.asarray(ratios) / np.median(ratios))))
    return out
