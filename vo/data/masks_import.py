"""Instance masks from other tools into our layout (torch-free).

Our layout (see ``docs/datasets.md``): one uint16 PNG per frame in the sequence's ``mask_dir``
(``sequences/NN/instances_C/NNNNNN.png`` for KITTI), named like the frame, 0 = background,
ids stable across the sequence, and ``classes.json`` mapping ids to class names. Only movable
classes are kept (``MOVABLE_CLASSES``).

Sources:

* a folder of PNGs of instance ids (any integer PNG; 8-bit colour-coded ones get one id per
  colour), one per frame, named like the frames (``000012.png``) or by index (``12.png``),
  with ``classes.json`` (one map for all frames: ids already stable) or ``<name>.json`` per
  frame (per-frame ids);
* a COCO-style JSON (``images``, ``annotations`` with ``segmentation`` as polygons,
  uncompressed RLE or compressed RLE, ``categories``); ``images[].file_name`` names the frame.

Per-frame ids are linked across frames by greedy IoU (>= ``LINK_IOU``, same class) with the
previous frame, so one object keeps one id.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from rundir.atomic import write_bytes_atomic, write_text_atomic
from rundir.format import natural_key
from vo.data.kitti import SequenceError, read_image_file

MOVABLE_CLASSES = ("car", "truck", "bus", "person", "bicycle", "motorcycle")
#: Names other tools use for our classes (Cityscapes, KITTI, COCO spellings).
CLASS_ALIASES = {
    "motorbike": "motorcycle", "pedestrian": "person", "rider": "person",
    "cyclist": "bicycle", "van": "car", "bike": "bicycle", "people": "person",
}
LINK_IOU = 0.3


def canonical_class(name: str) -> str | None:
    """Our class name for a source class name, or None when it is not movable."""
    n = str(name).strip().lower()
    n = CLASS_ALIASES.get(n, n)
    return n if n in MOVABLE_CLASSES else None


# --- COCO RLE -----------------------------------------------------------------------------

def rle_decode_counts(counts: Iterable[int], size: tuple[int, int]) -> np.ndarray:
    """Uncompressed COCO RLE -> bool (H, W). ``size`` is COCO's ``[height, width]``; runs
    alternate background/foreground starting with background, in column-major order."""
    h, w = (int(v) for v in size)
    counts = np.asarray(list(counts), dtype=np.int64)
    if counts.size and counts.min() < 0:
        raise ValueError("RLE counts must be non-negative")
    if counts.sum() != h * w:
        raise ValueError(f"RLE counts sum to {counts.sum()}, expected {h}x{w} = {h * w}")
    values = np.zeros(len(counts), dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, counts)
    return flat.reshape(w, h).T.copy()


def rle_string_to_counts(s: str | bytes) -> list[int]:
    """Decode COCO's compressed RLE string (``counts`` as text) -> run lengths.

    Each count is written in 5-bit groups, least significant first, as ``chr(48 + group)``;
    0x20 marks "more groups follow" and 0x10 in the last group is the sign. From the third
    count on, the value stored is the difference to the count two places before.
    """
    data = s.encode() if isinstance(s, str) else bytes(s)
    counts: list[int] = []
    p = 0
    while p < len(data):
        x, k, more = 0, 0, True
        while more:
            if p >= len(data):
                raise ValueError("truncated compressed RLE string")
            c = data[p] - 48
            if not 0 <= c < 64:
                raise ValueError(f"invalid character {chr(data[p])!r} in compressed RLE")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def counts_to_rle_string(counts: Iterable[int]) -> str:
    """Encode run lengths as COCO's compressed RLE string (inverse of
    :func:`rle_string_to_counts`)."""
    counts = list(counts)
    out = []
    for i, x in enumerate(counts):
        if i > 2:
            x -= counts[i - 2]
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def mask_to_counts(mask: np.ndarray) -> list[int]:
    """bool (H, W) -> uncompressed COCO RLE counts (column-major, background first)."""
    flat = np.asarray(mask, dtype=bool).T.reshape(-1)
    change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs
    return runs


def polygons_to_mask(polygons: list[list[float]], size: tuple[int, int]) -> np.ndarray:
    """COCO polygons ``[[x1, y1, x2, y2, ...], ...]`` -> bool (H, W).

    COCO coordinates are continuous (pixel (c, r) covers [c, c+1] x [r, r+1]); a pixel is set
    when its centre (c + 0.5, r + 0.5) lies inside a polygon (even-odd rule, scanline per row;
    each polygon is filled on its own, several polygons are united). pycocotools' rasteriser
    may differ from this on boundary pixels only.
    """
    h, w = (int(v) for v in size)
    out = np.zeros((h, w), dtype=bool)
    centres_x = np.arange(w) + 0.5
    for poly in polygons:
        xy = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
        if len(xy) < 3:
            continue
        x0, y0 = xy[:, 0], xy[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        r_lo = max(0, int(np.floor(y0.min() - 0.5)))
        r_hi = min(h - 1, int(np.ceil(y0.max())))
        fill = np.zeros((h, w), dtype=bool)
        for r in range(r_lo, r_hi + 1):
            yc = r + 0.5
            crosses = ((y0 <= yc) & (y1 > yc)) | ((y1 <= yc) & (y0 > yc))
            if not crosses.any():
                continue
            t = (yc - y0[crosses]) / (y1[crosses] - y0[crosses])
            xs = np.sort(x0[crosses] + t * (x1[crosses] - x0[crosses]))
            for xa, xb in zip(xs[0::2], xs[1::2]):
                fill[r] |= (centres_x >= xa) & (centres_x < xb)
        out |= fill
    return out


def decode_segmentation(seg, height: int, width: int, where: str = "segmentation") -> np.ndarray:
    """A COCO ``segmentation`` (polygon list, RLE dict with list or string counts) -> bool."""
    if isinstance(seg, list):
        return polygons_to_mask(seg, (height, width))
    if isinstance(seg, dict) and "counts" in seg:
        size = seg.get("size", [height, width])
        if [int(size[0]), int(size[1])] != [height, width]:
            raise ValueError(f"{where}: RLE size {size} differs from the image's "
                             f"[{height}, {width}]")
        counts = seg["counts"]
        if isinstance(counts, (str, bytes)):
            counts = rle_string_to_counts(counts)
        return rle_decode_counts(counts, (height, width))
    raise ValueError(f"{where}: expected polygons or an RLE dict with 'counts'")


# --- linking per-frame ids into sequence-stable ids ---------------------------------------

def link_instances(frames: list[list[tuple[np.ndarray, str]]], shape: tuple[int, int],
                   iou: float = LINK_IOU) -> tuple[list[np.ndarray], dict[int, str]]:
    """Per-frame instances -> id images with ids stable across frames.

    ``frames[t]`` is a list of (bool mask ``shape`` (H, W), class); a frame may be empty. Each
    instance takes the id of the previous frame's instance of the same class with the best IoU
    of at least ``iou`` (greedy, best pairs first, each used once), else a new id. Where
    instances of a frame overlap, the earlier one keeps the pixels. Returns (uint16 id images,
    {id: class}).
    """
    classes: dict[int, str] = {}
    out: list[np.ndarray] = []
    prev: list[tuple[np.ndarray, str, int]] = []
    next_id = 1
    for t, insts in enumerate(frames):
        pairs = []
        for a, (m, c) in enumerate(insts):
            if m.shape != tuple(shape):
                raise ValueError(f"frame {t}: mask shape {m.shape}, expected {tuple(shape)}")
            for b, (pm, pc, _) in enumerate(prev):
                if pc != c:
                    continue
                inter = np.count_nonzero(m & pm)
                if inter:
                    pairs.append((inter / np.count_nonzero(m | pm), a, b))
        pairs.sort(key=lambda p: -p[0])
        assigned: dict[int, int] = {}
        used_prev: set[int] = set()
        for v, a, b in pairs:
            if v < iou or a in assigned or b in used_prev:
                continue
            assigned[a] = prev[b][2]
            used_prev.add(b)
        ids = np.zeros(shape, dtype=np.uint16)
        current = []
        for a, (m, c) in enumerate(insts):
            if a not in assigned:
                if next_id > 65535:
                    raise ValueError("more than 65535 instances in one sequence")
                assigned[a] = next_id
                classes[next_id] = c
                next_id += 1
            ids[m & (ids == 0)] = assigned[a]
            current.append((m, c, assigned[a]))
        out.append(ids)
        prev = current
    return out, classes


def id_image_instances(ids: np.ndarray, class_of: dict[int, str]
                       ) -> list[tuple[np.ndarray, str]]:
    """An id image + {id: source class} -> movable instances [(bool mask, our class)]."""
    out = []
    for i in np.unique(ids):
        if i == 0:
            continue
        c = canonical_class(class_of.get(int(i), ""))
        if c is not None:
            out.append((ids == i, c))
    return out


# --- writing our layout -------------------------------------------------------------------

def write_masks(mask_dir: Path, frame_names: list[str], masks: list[np.ndarray],
                classes: dict[int, str]) -> None:
    """Write uint16 PNGs ``mask_dir/<frame name>.png`` and ``classes.json``, each atomically."""
    mask_dir = Path(mask_dir)
    mask_dir.mkdir(parents=True, exist_ok=True)
    if len(frame_names) != len(masks):
        raise ValueError(f"{len(masks)} masks for {len(frame_names)} frames")
    for name, m in zip(frame_names, masks):
        ok, buf = cv2.imencode(".png", np.asarray(m, dtype=np.uint16))
        if not ok:
            raise OSError(f"{mask_dir / name}.png: PNG encoding failed")
        write_bytes_atomic(mask_dir / f"{name}.png", buf.tobytes(), durable=False)
    write_text_atomic(mask_dir / "classes.json",
                      json.dumps({str(k): v for k, v in sorted(classes.items())}, indent=1))


def _mask_size_ok(sequence, shape: tuple[int, int], where: str) -> None:
    size = (shape[1], shape[0])
    allowed = {tuple(sequence.native_size)}
    if getattr(sequence, "box", None) is not None:
        allowed.add(tuple(sequence.file_size))
    if size not in allowed:
        want = " or ".join(f"{w}x{h}" for w, h in sorted(allowed))
        raise SequenceError(f"{where}: mask size {size[0]}x{size[1]}, expected {want} "
                            f"(the frames of {sequence.name})")


def _served(sequence, m: np.ndarray) -> np.ndarray:
    """A mask at the file size of a cropping source -> the served crop."""
    box = getattr(sequence, "box", None)
    if box is not None and (m.shape[1], m.shape[0]) == tuple(sequence.file_size):
        x0, y0, x1, y1 = box
        return m[y0:y1, x0:x1]
    return m


def mask_dir_of(sequence) -> Path:
    """Where a sequence keeps its instance masks."""
    d = getattr(sequence, "mask_dir", None)
    if d is None:
        raise SequenceError(f"{sequence.path}: this source has no mask folder")
    return Path(d)


def _frame_lookup(sequence) -> dict[str, int]:
    """Names a source may use for frame i: the file stem, its full file name, its integer."""
    out: dict[str, int] = {}
    for i, name in enumerate(sequence.frame_names):
        out[name] = i
        files = getattr(sequence, "image_files", None)
        if files is not None:
            out[Path(files[i]).name] = i
        digits = re.findall(r"\d+", name)
        if digits:
            out.setdefault(str(int(digits[-1])), i)
    return out


def _frame_of(lookup: dict[str, int], name: str) -> int | None:
    stem = Path(name).name
    for key in (stem, Path(stem).stem, re.sub(r"_leftImg8bit$", "", Path(stem).stem)):
        if key in lookup:
            return lookup[key]
    digits = re.findall(r"\d+", Path(stem).stem)
    if digits and str(int(digits[-1])) in lookup:
        return lookup[str(int(digits[-1]))]
    return None


def read_id_png(path: Path) -> np.ndarray:
    """An instance-id PNG -> int64 ids (H, W); colour-coded 8-bit gets one id per colour."""
    from vo.data.struct2depth import decode_fseg

    return decode_fseg(read_image_file(path, cv2.IMREAD_UNCHANGED), path)


def import_png_folder(src: Path, sequence, link: str = "auto") -> tuple[list, dict]:
    """PNG id images (+ class maps) -> (masks at the served size, {id: class})."""
    src = Path(src)
    pngs = sorted((p for p in src.glob("*.png") if not p.name.startswith(".")), key=natural_key)
    if not pngs:
        raise SequenceError(f"{src}: no instance PNGs")
    lookup = _frame_lookup(sequence)
    shared = src / "classes.json"
    shared_map = None
    if shared.is_file():
        try:
            shared_map = {int(k): str(v) for k, v in json.loads(shared.read_text()).items()}
        except (ValueError, AttributeError) as exc:
            raise SequenceError(f"{shared}: expected {{id: class}} ({exc})") from None
    by_frame: dict[int, tuple[np.ndarray, dict[int, str]]] = {}
    for p in pngs:
        i = _frame_of(lookup, p.name)
        if i is None:
            raise SequenceError(f"{p}: no frame of {sequence.name} is named like it "
                                f"(frames look like {sequence.frame_names[0]})")
        ids = read_id_png(p)
        _mask_size_ok(sequence, ids.shape, str(p))
        ids = _served(sequence, ids)
        per = p.with_suffix(".json")
        if per.is_file():
            try:
                cmap = {int(k): str(v) for k, v in json.loads(per.read_text()).items()}
            except (ValueError, AttributeError) as exc:
                raise SequenceError(f"{per}: expected {{id: class}} ({exc})") from None
        elif shared_map is not None:
            cmap = shared_map
        else:
            raise SequenceError(f"{p}: no class map ({shared} or {per}: {{id: class name}})")
        by_frame[i] = (ids, cmap)
    if link == "auto":
        link = "keep" if shared_map is not None and not any(
            p.with_suffix(".json").is_file() for p in pngs) else "iou"
    return _assemble(sequence, by_frame, link)


def _read_coco(path: Path) -> tuple[dict, dict, list]:
    """``(images by id, category names by id, annotations)`` of a COCO-style JSON."""
    try:
        data = json.loads(path.read_text())
        images = {int(im["id"]): im for im in data["images"]}
        cats = {int(c["id"]): str(c["name"]) for c in data.get("categories", [])}
        anns = data["annotations"]
    except FileNotFoundError:
        raise
    except (ValueError, KeyError, TypeError) as exc:
        raise SequenceError(f"{path}: not a COCO-style JSON with images, annotations and "
                            f"categories ({exc})") from None
    return images, cats, anns


def _track_id(ann: dict, where: str) -> int | None:
    """An annotation's ``track_id`` (or ``instance_id``), an integer 1..65535, or None."""
    track = ann.get("track_id", ann.get("instance_id"))
    if track is None:
        return None
    # ids go into 16-bit masks: -5 would wrap to 65531, 3.7 be truncated to 3
    if (isinstance(track, bool) or not isinstance(track, (int, float))
            or track != int(track) or not 1 <= track <= 65535):
        key = "track_id" if "track_id" in ann else "instance_id"
        raise SequenceError(f"{where}: {key} must be an integer 1..65535 (0 is the "
                            f"background), got {track!r}")
    return int(track)


def _coco_instances(path: Path, sequence, images: dict, cats: dict, anns: list,
                    frames: dict, image_frame: dict) -> dict[str, int]:
    """Every annotation of a movable class into ``frames`` (frame -> [(mask at the served
    size, class, score, track id)]); the count of annotations skipped, by category."""
    skipped: dict[str, int] = {}
    for n, ann in enumerate(anns):
        where = f"{path}: annotations[{n}]"
        try:
            im = images[int(ann["image_id"])]
            cat = int(ann["category_id"])
            name = cats.get(cat, str(ann.get("category_name", "")))
        except (KeyError, TypeError, ValueError):
            raise SequenceError(f"{where}: needs image_id and category_id of the file") from None
        if not name:  # it was dropped without a word
            raise SequenceError(f"{where}: category_id {cat} is not among the file's categories "
                                f"({', '.join(str(k) for k in sorted(cats)) or 'none'})")
        cls = canonical_class(name)
        if cls is None:
            skipped[name] = skipped.get(name, 0) + 1
            continue
        if ann.get("iscrowd", 0):
            continue
        h, w = int(im["height"]), int(im["width"])
        try:
            m = decode_segmentation(ann["segmentation"], h, w, where)
        except (KeyError, ValueError) as exc:
            raise SequenceError(f"{where}: {exc}") from None
        _mask_size_ok(sequence, m.shape, where)
        track = _track_id(ann, where)
        frames[image_frame[int(ann["image_id"])]].append(
            (_served(sequence, m), cls, float(ann.get("score", 1.0)), track))
    return skipped


def import_coco(path: Path, sequence, link: str = "auto") -> tuple[list, dict]:
    """A COCO-style JSON -> (masks at the served size, {id: class}). Ids are linked by IoU
    (``link="keep"`` trusts ``annotations[].track_id`` or ``instance_id`` when present)."""
    path = Path(path)
    images, cats, anns = _read_coco(path)
    lookup = _frame_lookup(sequence)
    frames: dict[int, list] = {}
    image_frame: dict[int, int] = {}
    for im_id, im in images.items():
        i = _frame_of(lookup, str(im.get("file_name", "")))
        if i is None:
            raise SequenceError(f"{path}: image {im.get('file_name')!r} matches no frame of "
                                f"{sequence.name}")
        image_frame[im_id] = i
        frames.setdefault(i, [])
    skipped = _coco_instances(path, sequence, images, cats, anns, frames, image_frame)
    if skipped:
        import sys

        print(f"warning: {path}: skipped {sum(skipped.values())} annotations of categories that "
              f"are not movable-object classes: " + ", ".join(
                  f"{k} ({v})" for k, v in sorted(skipped.items())), file=sys.stderr)
    if link == "keep":
        by_frame = {}
        classes_src: dict[int, str] = {}
        for i, insts in frames.items():
            ids = np.zeros(sequence.native_size[::-1], dtype=np.int64)
            for m, c, _, track in insts:
                if track is None:
                    raise SequenceError(f"{path}: link 'keep' needs track_id on every annotation")
                ids[m & (ids == 0)] = int(track)
                classes_src[int(track)] = c
            by_frame[i] = (ids, classes_src)
        return _assemble(sequence, by_frame, "keep")
    ordered = []
    for i in range(len(sequence)):
        insts = sorted(frames.get(i, []), key=lambda x: -x[2])  # higher score claims overlaps
        ordered.append([(m, c) for m, c, _, _ in insts])
    return _link_all(sequence, ordered)


def _link_all(sequence, per_frame: list[list[tuple[np.ndarray, str]]]):
    w, h = sequence.native_size
    return link_instances(per_frame, (h, w))


def _assemble(sequence, by_frame: dict[int, tuple[np.ndarray, dict[int, str]]], link: str):
    h, w = sequence.native_size[1], sequence.native_size[0]
    if link == "keep":
        masks, classes = [], {}
        for i in range(len(sequence)):
            ids, cmap = by_frame.get(i, (np.zeros((h, w), np.int64), {}))
            out = np.zeros((h, w), dtype=np.uint16)
            for inst in np.unique(ids):
                if inst == 0:
                    continue
                c = canonical_class(cmap.get(int(inst), ""))
                if c is None:
                    continue
                if inst > 65535:
                    raise SequenceError(f"instance id {inst} does not fit a 16-bit mask")
                out[ids == inst] = inst
                if classes.get(int(inst), c) != c:
                    raise SequenceError(f"instance {inst} changes class ({classes[int(inst)]} "
                                        f"-> {c}) at frame {sequence.frame_names[i]}; import "
                                        f"with link 'iou' for per-frame ids")
                classes[int(inst)] = c
            masks.append(out)
        return masks, classes
    if link != "iou":
        raise ValueError(f"link must be 'auto', 'keep' or 'iou', got {link!r}")
    per_frame = []
    for i in range(len(sequence)):
        if i in by_frame:
            ids, cmap = by_frame[i]
            per_frame.append(id_image_instances(ids, cmap))
        else:
            per_frame.append([])
    return _link_all(sequence, per_frame)


def import_masks(src: str | os.PathLike, sequence, link: str = "auto") -> dict:
    """Import instance masks from ``src`` (a PNG folder or a COCO JSON) into ``sequence``'s
    mask folder. Frames without masks in the source get empty masks. Returns a summary."""
    src = Path(src).expanduser()
    if src.is_dir():
        masks, classes = import_png_folder(src, sequence, link)
    elif src.is_file() and src.suffix.lower() == ".json":
        masks, classes = import_coco(src, sequence, link)
    else:
        raise FileNotFoundError(f"{src}: expected a folder of instance PNGs or a COCO JSON file")
    out_dir = mask_dir_of(sequence)
    write_masks(out_dir, list(sequence.frame_names), masks, classes)
    return {"frames": len(masks), "instances": len(classes), "mask_dir": str(out_dir),
            "classes": sorted(set(classes.values()))}
