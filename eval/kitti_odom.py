"""Full-trajectory metrics as the kitti-odom-eval tool (Zhan et al., DF-VO) computes them.

* KITTI odometry segment errors (Geiger et al. 2012 development kit): start
  frames every 10 frames of the ground-truth file; for each length 100..800 m
  of ground-truth path, the end frame is the first whose path distance exceeds
  start + length; the error of a segment is
  ``inv(inv(P_first) P_last) @ inv(G_first) G_last``, its rotation angle and
  translation norm divided by the length; a segment counts only if the
  prediction has both its start and end frame.
* ATE: RMSE of the position differences over the predicted frames.
* RPE: over consecutive frames, the *mean* (not RMSE) translation norm and
  rotation angle of ``inv(G_rel) @ P_rel``.

All functions take already re-based and aligned poses; see
:mod:`eval.trajectory` for the whole protocol.
"""

from __future__ import annotations

import numpy as np

from eval.geometry import inverse, relative, rotation_angle

SEGMENT_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
SEGMENT_STEP = 10


def path_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length (m) along ``(N, 4, 4)`` poses, 0 at the first."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def ate_rmse(gt: np.ndarray, pred: np.ndarray) -> tuple[float, np.ndarray]:
    """ATE: ``sqrt(mean ||t_gt - t_pred||^2)`` of ``(N, 4, 4)`` poses; also the per-frame errors (m)."""
    err = np.linalg.norm(gt[:, :3, 3] - pred[:, :3, 3], axis=1)
    return float(np.sqrt(np.mean(err ** 2))), err


def rpe_consecutive(gt: np.ndarray, pred: np.ndarray, frames: np.ndarray
                    ) -> tuple[float, float, int]:
    """RPE over pairs of consecutive frame indices ``(i, i+1)`` that are both present.

    Returns ``(mean translation error (m), mean rotation error (deg), pair count)``;
    NaNs when no pair exists.
    """
    pair = np.flatnonzero(np.diff(frames) == 1)
    if pair.size == 0:
        return float("nan"), float("nan"), 0
    gt_rel = relative(gt[pair], gt[pair + 1])
    pred_rel = relative(pred[pair], pred[pair + 1])
    err = inverse(gt_rel) @ pred_rel
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    rot = rotation_angle(err)
    return float(trans.mean()), float(np.degrees(rot.mean())), int(pair.size)


def segment_errors(gt_all: np.ndarray, gt_frames_all: np.ndarray, pred: np.ndarray,
                   pred_frames: np.ndarray, lengths: tuple[float, ...] = SEGMENT_LENGTHS,
                   step: int = SEGMENT_STEP) -> np.ndarray:
    """KITTI odometry segment errors.

    Args:
        gt_all: ``(M, 4, 4)`` ground truth of the whole file (path distances are
            measured along it, including frames the prediction lacks).
        gt_frames_all: ``(M,)`` frame indices of ``gt_all`` (ascending).
        pred: ``(N, 4, 4)`` aligned predicted poses.
        pred_frames: ``(N,)`` their frame indices (ascending, a subset of ``gt_frames_all``).
        lengths: segment lengths (m).
        step: start frames are every ``step``-th row of the ground truth.

    Returns:
        ``(K, 4)`` rows ``[first_frame, length, rot_err (rad/m), trans_err (m/m)]``.
    """
    dist = path_distances(gt_all)
    starts = np.arange(0, gt_all.shape[0], step)
    pred_pos = {int(f): i for i, f in enumerate(pred_frames)}
    rows_first, rows_last, rows_len = [], [], []
    for length in lengths:
        last = np.searchsorted(dist, dist[starts] + length, side="right")
        ok = last < gt_all.shape[0]
        for s, e in zip(starts[ok], last[ok]):
            f_s, f_e = int(gt_frames_all[s]), int(gt_frames_all[e])
            if f_s in pred_pos and f_e in pred_pos:
                rows_first.append((s, pred_pos[f_s], f_s))
                rows_last.append((e, pred_pos[f_e]))
                rows_len.append(length)
    if not rows_len:
        return np.zeros((0, 4))
    first = np.asarray(rows_first)
    last = np.asarray(rows_last)
    seg_len = np.asarray(rows_len)
    delta_gt = relative(gt_all[first[:, 0]], gt_all[last[:, 0]])
    delta_pred = relative(pred[first[:, 1]], pred[last[:, 1]])
    err = inverse(delta_pred) @ delta_gt
    r_err = rotation_angle(err) / seg_len
    t_err = np.linalg.norm(err[:, :3, 3], axis=1) / seg_len
    out = np.stack([first[:, 2].astype(np.float64), seg_len, r_err, t_err], axis=1)
    return out[np.lexsort((out[:, 1], out[:, 0]))]


def summarise_segments(seg: np.ndarray) -> dict:
    """Mean segment errors: ``t_err`` (%), ``r_err`` (deg/100 m), per length too.

    NaNs (and count 0) when the trajectory is shorter than the shortest segment.
    """
    out = {"segment_count": int(seg.shape[0])}
    if seg.shape[0] == 0:
        out.update(t_err=float("nan"), r_err=float("nan"))
        return out
    out["t_err"] = float(seg[:, 3].mean() * 100.0)
    out["r_err"] = float(np.degrees(seg[:, 2].mean()) * 100.0)
    per_length = {}
    for length in np.unique(seg[:, 1]):
        sel = seg[:, 1] == length
        per_length[str(int(length))] = {
            "t_err": float(seg[sel, 3].mean() * 100.0),
            "r_err": float(np.degrees(seg[sel, 2].mean()) * 100.0),
            "count": int(sel.sum()),
        }
    out["segments_by_length"] = per_length
    return out
