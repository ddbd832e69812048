"""Instance masks: id alignment across a triplet and per-triplet renumbering."""

from __future__ import annotations

import numpy as np

IOU_THRESHOLD = 0.3


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.count_nonzero(a & b)
    if inter == 0:
        return 0.0
    return inter / np.count_nonzero(a | b)


def _best_unused(ref: np.ndarray, mask: np.ndarray, ids: np.ndarray, used: set[int],
                 threshold: float) -> tuple[int | None, np.ndarray | None]:
    """The id of ``mask`` not in ``used`` with the best IoU against ``ref``, and its pixels;
    (None, None) when no IoU exceeds ``threshold``."""
    best, best_iou = None, 0.0
    for i in ids:
        if int(i) in used:
            continue
        v = _iou(ref, mask == i)
        if v > best_iou:
            best, best_iou = int(i), v
    if best is None or best_iou <= threshold:
        return None, None
    return best, mask == best


def align_triplet_ids(masks: list[np.ndarray], threshold: float = IOU_THRESHOLD) -> list[np.ndarray]:
    """Greedy IoU alignment of instance ids across three frames (struct2depth's procedure).

    For each id of the first frame, take the not-yet-used id of the second frame with the best
    IoU, then the not-yet-used id of the third frame with the best IoU against that one; the
    instance is kept only when both IoUs exceed ``threshold`` and is written with the first
    frame's id in all three frames. Unmatched instances become background (0).

    Args: three (H, W) integer arrays. Returns three (H, W) arrays of the same dtype.
    """
    if len(masks) != 3:
        raise ValueError(f"expected 3 masks, got {len(masks)}")
    shapes = {m.shape for m in masks}
    if len(shapes) != 1:
        raise ValueError(f"masks of a triplet must share one shape, got {sorted(shapes)}")
    out = [np.zeros_like(m) for m in masks]
    ids = [np.unique(m[m > 0]) for m in masks]
    used1: set[int] = set()
    used2: set[int] = set()
    for i0 in ids[0]:
        m0 = masks[0] == i0
        best1, m1 = _best_unused(m0, masks[1], ids[1], used1, threshold)
        if best1 is None:
            continue
        best2, m2 = _best_unused(m1, masks[2], ids[2], used2, threshold)
        if best2 is None:
            continue
        used1.add(int(best1))
        used2.add(int(best2))
        out[0][m0] = i0
        out[1][m1] = i0
        out[2][m2] = i0
    return out


def keep_common_ids(masks: list[np.ndarray]) -> list[np.ndarray]:
    """Trust stored ids (stable across a sequence): keep ids present in all three frames."""
    common = set(np.unique(masks[0])) & set(np.unique(masks[1])) & set(np.unique(masks[2]))
    common.discard(0)
    keep = np.array(sorted(common), dtype=np.int64)
    return [np.where(np.isin(m, keep), m, 0).astype(m.dtype) for m in masks]


ID_ALIGNMENTS = ("iou", "ids")


def align_triplet(masks: list[np.ndarray], id_alignment: str) -> list[np.ndarray]:
    """A triplet's instance masks aligned as training saw them (and vo-run must see them):
    ``"iou"`` :func:`align_triplet_ids` (struct2depth's greedy IoU matching, for ids that are
    per frame), ``"ids"`` :func:`keep_common_ids` (ids stable across the sequence)."""
    if id_alignment == "iou":
        return align_triplet_ids(masks)
    if id_alignment == "ids":
        return keep_common_ids(masks)
    raise ValueError(f"id_alignment must be 'iou' or 'ids', got {id_alignment!r}")


def renumber(masks: list[np.ndarray], class_of: dict[int, int], max_instances: int
             ) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Renumber aligned ids to 1..M (largest instances in the middle frame first).

    Returns (masks (3, H, W) int64, classes (max_instances,) int64 with -1 padding,
    original ids in the new order). Instances beyond ``max_instances`` become background.
    """
    stack = np.stack(masks).astype(np.int64)
    ids, counts = np.unique(stack[1][stack[1] > 0], return_counts=True)
    order = [int(i) for i in ids[np.argsort(-counts, kind="stable")]][:max_instances]
    lut = {old: new for new, old in enumerate(order, start=1)}
    out = np.zeros_like(stack)
    for old, new in lut.items():
        out[stack == old] = new
    classes = np.full(max_instances, -1, dtype=np.int64)
    for old, new in lut.items():
        classes[new - 1] = class_of.get(old, -1)
    return out, classes, order
