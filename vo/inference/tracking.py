"""Correspondences for the geometric back-ends: corners detected over a grid (FAST, bucketed) or
by Shi-Tomasi, tracked by pyramidal Lucas-Kanade (frames wider than ``track_width`` tracked
resized, answered in the frames' pixels), the network's depth sampled at them and
back-projected; and the per-frame gray and resized images a run computes once
(:class:`FrameCache`). :mod:`vo.inference.geometric` (ego-motion) and
:mod:`vo.inference.geometric_objects` (objects) solve on them."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import cv2
import numpy as np

from vo.common.camera import backproject
from vo.data.preprocess import resize_gray

if TYPE_CHECKING:
    from vo.inference.geometric import GeometricConfig

__all__ = [
    "FrameCache",
    "backproject_points",
    "detect_corners",
    "gray_image",
    "sample_depth",
    "track_corners",
]



def gray_image(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W) from a gray or RGB uint8 image."""
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    raise ValueError(f"image must be (H, W) or (H, W, 3) uint8, got shape {image.shape}")


def detect_corners(gray: np.ndarray, cfg: GeometricConfig,
                   allowed: np.ndarray | None = None) -> np.ndarray:
    """Corners (N, 2) of a gray uint8 image where ``allowed`` (uint8, 0 = no) permits:
    Shi-Tomasi (``cfg.detector="gftt"``), or FAST corners bucketed over a grid of
    ``cfg.min_distance * 4`` pixel cells, the strongest ``max_corners / cells`` of each, so
    that the whole image contributes (``"fast"``: several times cheaper at native size)."""
    if cfg.detector == "gftt":
        c = cv2.goodFeaturesToTrack(gray, cfg.max_corners, cfg.quality, cfg.min_distance,
                                    mask=allowed, blockSize=7)
        return np.zeros((0, 2)) if c is None else c.reshape(-1, 2).astype(np.float64)
    kps = cv2.FastFeatureDetector_create(cfg.fast_threshold, True).detect(gray, allowed)
    if not kps:
        return np.zeros((0, 2))
    xy = np.array([k.pt for k in kps], dtype=np.float64)
    response = np.array([k.response for k in kps])
    cell = cfg.min_distance * 4
    h, w = gray.shape
    cols = -(-w // cell)
    cell_id = (xy[:, 1] // cell).astype(int) * cols + (xy[:, 0] // cell).astype(int)
    order = np.lexsort((-response, cell_id))  # by cell, strongest first
    cid = cell_id[order]
    first = np.r_[0, np.flatnonzero(np.diff(cid)) + 1]
    rank = np.arange(len(cid)) - np.repeat(first, np.diff(np.r_[first, len(cid)]))
    per_cell = max(1, cfg.max_corners // (cols * -(-h // cell)))
    return xy[order[rank < per_cell]]


def track_corners(image_k: np.ndarray, image_k1: np.ndarray, cfg: GeometricConfig,
                  exclude: np.ndarray | None = None, seeds: np.ndarray | None = None,
                  predict=None, resized=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners of ``image_k`` tracked into ``image_k1`` (both (H, W) or (H, W, 3) uint8, the
    same size): ``(pts_k, pts_k1, seed_index)``, the points (N, 2) float64 pixel coordinates.
    ``exclude`` (H, W) bool: where no corner may be detected and no seed is kept
    (possibly-moving objects), grown by ``cfg.mask_dilate_px``. ``seeds`` (M, 2): points of
    frame k tracked too (the previous pair's tracks), before the new corners; ``seed_index``
    (N,) is each output's row in ``seeds``, -1 for a new corner. ``predict``: a function of
    points of frame k (N, 2) -> where they should be in frame k+1 (N, 2), Lucas-Kanade's
    starting guess (the network's motion and depth: fast motion stays in the pyramid's reach).
    ``resized``: the gray pair already resized to ``cfg.track_width`` (:func:`resize_gray`),
    where the frames are wider (a run resizes each frame once, not once a pair and stage)."""
    g0, g1 = gray_image(image_k), gray_image(image_k1)
    if g0.shape != g1.shape:
        raise ValueError(f"frames k and k+1 differ in size: {g0.shape} vs {g1.shape}")
    if 0 < cfg.track_width < g0.shape[1]:  # track a resized pair, answer in the frames' pixels
        return _track_resized(g0, g1, cfg, exclude, seeds, predict, resized)
    detect = None
    if exclude is not None:
        if exclude.shape != g0.shape:
            raise ValueError(f"exclude mask must be {g0.shape}, got {exclude.shape}")
        bad = exclude.astype(np.uint8)
        if cfg.mask_dilate_px > 0 and bad.any():
            k = 2 * cfg.mask_dilate_px + 1
            bad = cv2.dilate(bad, np.ones((k, k), np.uint8))
        detect = np.where(bad > 0, 0, 255).astype(np.uint8)
    seed_pts = np.zeros((0, 2)) if seeds is None else np.asarray(seeds, float).reshape(-1, 2)
    seed_idx = np.arange(len(seed_pts))
    if len(seed_pts) and detect is not None:
        iu = np.clip(np.rint(seed_pts[:, 0]).astype(int), 0, g0.shape[1] - 1)
        iv = np.clip(np.rint(seed_pts[:, 1]).astype(int), 0, g0.shape[0] - 1)
        keep = detect[iv, iu] > 0
        seed_pts, seed_idx = seed_pts[keep], seed_idx[keep]
    if cfg.redetect == "empty" and len(seed_pts):
        detect = _free_cells(g0.shape, seed_pts, cfg.min_distance * 4, detect)
    corners = detect_corners(g0, cfg, detect)
    empty = np.zeros((0, 2))
    if len(corners) + len(seed_pts) == 0:
        return empty, empty, np.zeros(0, int)
    p0 = np.concatenate([seed_pts, corners]).astype(np.float32).reshape(-1, 1, 2)
    index = np.concatenate([seed_idx, np.full(len(corners), -1)])
    return _lucas_kanade(g0, g1, p0, index, cfg, predict)


def _free_cells(shape: tuple[int, int], pts: np.ndarray, cell: int,
                allowed: np.ndarray | None) -> np.ndarray:
    """``allowed`` (uint8, 0 = no; None: everywhere) without the ``cell``-pixel grid cells that
    hold one of ``pts`` (N, 2): where a new corner may still be detected."""
    h, w = shape
    rows, cols = -(-h // cell), -(-w // cell)
    occupied = np.zeros((rows, cols), bool)
    cu = np.clip((pts[:, 0] // cell).astype(int), 0, cols - 1)
    cv = np.clip((pts[:, 1] // cell).astype(int), 0, rows - 1)
    occupied[cv, cu] = True
    free = np.repeat(np.repeat(~occupied, cell, 0), cell, 1)[:h, :w]
    out = np.where(free, 255, 0).astype(np.uint8)
    return out if allowed is None else np.minimum(out, allowed)


def _track_resized(g0, g1, cfg: GeometricConfig, exclude, seeds, predict, resized=None):
    """:func:`track_corners` on the pair resized to ``cfg.track_width``, in the frames' pixels."""
    small = resized or [resize_gray(g, cfg.track_width) for g in (g0, g1)]
    size = (small[0].shape[1], small[0].shape[0])
    sx, sy = size[0] / g0.shape[1], size[1] / g0.shape[0]
    ex = None if exclude is None else cv2.resize(exclude.astype(np.uint8), size,
                                                 interpolation=cv2.INTER_NEAREST) > 0
    sd = None if seeds is None else (np.asarray(seeds, float).reshape(-1, 2) + 0.5) * [
        sx, sy] - 0.5
    back, fwd = np.array([1 / sx, 1 / sy]), np.array([sx, sy])
    small_predict = None if predict is None else (
        lambda p: (predict((p + 0.5) * back - 0.5) + 0.5) * fwd - 0.5)
    p0, p1, idx = track_corners(small[0], small[1], replace(cfg, track_width=0), ex, sd,
                                small_predict)
    return (p0 + 0.5) * back - 0.5, (p1 + 0.5) * back - 0.5, idx


def _lucas_kanade(g0, g1, p0, index, cfg: GeometricConfig, predict):
    """Points ``p0`` (N, 1, 2) float32 of ``g0`` tracked into ``g1`` (from ``predict``'s guess
    where given), kept where tracked inside the frame (and back home with ``fb_max_px``)."""
    lk = {"winSize": (cfg.lk_window, cfg.lk_window), "maxLevel": cfg.lk_levels,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    h, w = g0.shape
    guess = None
    if predict is not None:
        guess = np.asarray(predict(p0.reshape(-1, 2).astype(np.float64)), dtype=np.float64)
        bad = ~np.all(np.isfinite(guess), axis=1)
        guess[bad] = p0.reshape(-1, 2)[bad]  # no prediction: start where it was
        guess = np.clip(guess, 0, [w - 1, h - 1]).astype(np.float32).reshape(-1, 1, 2)
    if guess is not None:
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, guess.copy(),
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    else:
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, **lk)
    q = p1.reshape(-1, 2)
    ok = ((st1.ravel() == 1) & (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0)
          & (q[:, 1] <= h - 1))
    if cfg.fb_max_px > 0:  # the backward track must come home
        p0b, st0, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, **lk)
        ok &= (st0.ravel() == 1) & (np.linalg.norm((p0 - p0b).reshape(-1, 2), axis=1)
                                    < cfg.fb_max_px)
    return p0.reshape(-1, 2)[ok].astype(np.float64), q[ok].astype(np.float64), index[ok]


def sample_depth(depth: np.ndarray, pts: np.ndarray, native_size: tuple[int, int]) -> np.ndarray:
    """The depth map (h, w) of the network image at native pixels ``pts`` (N, 2) of an image
    of ``native_size`` (W, H) squeezed to (w, h) (vo.data.preprocess's resize; pixel centres on
    integers, so ``u_net = (u + 0.5) w / W - 0.5``), bilinear; (N,) float64."""
    if depth.ndim != 2:
        raise ValueError(f"depth must be (h, w), got shape {depth.shape}")
    h, w = depth.shape
    W, H = native_size
    u = (pts[:, 0] + 0.5) * (w / W) - 0.5
    v = (pts[:, 1] + 0.5) * (h / H) - 0.5
    u = np.clip(u, 0, w - 1)
    v = np.clip(v, 0, h - 1)
    u0 = np.minimum(np.floor(u).astype(int), w - 2)
    v0 = np.minimum(np.floor(v).astype(int), h - 2)
    a, b = u - u0, v - v0
    d = depth.astype(np.float64)
    return ((1 - a) * (1 - b) * d[v0, u0] + a * (1 - b) * d[v0, u0 + 1]
            + (1 - a) * b * d[v0 + 1, u0] + a * b * d[v0 + 1, u0 + 1])


def backproject_points(pts: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) at depths (N,) -> camera points (N, 3) (``K`` the pixels' 3x3)."""
    return backproject(pts[:, 0], pts[:, 1], z, K)


class FrameCache:
    """Each frame's gray and resized versions, computed once: frame k+1 of one pair is frame k
    of the next, and the tracker and the road plane both read them. Holds the last two frames
    (by identity; the entry keeps the frame alive, so its id cannot be reused meanwhile)."""

    def __init__(self) -> None:
        self._items: list[tuple[np.ndarray, np.ndarray, dict]] = []

    def _entry(self, image: np.ndarray):
        for entry in self._items:
            if entry[0] is image:
                return entry
        entry = (image, gray_image(image), {})
        self._items = [*self._items, entry][-2:]
        return entry

    def gray(self, image: np.ndarray) -> np.ndarray:
        return self._entry(image)[1]

    def resized(self, image: np.ndarray, width: int) -> np.ndarray:
        _, gray, by_width = self._entry(image)
        if width not in by_width:
            by_width[width] = resize_gray(gray, width)
        return by_width[width]
