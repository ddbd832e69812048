"""Snippet ATE of Zhou et al. 2017 ("Unsupervised learning of depth and ego-motion
from video", the SfMLearner odometry protocol), and the TUM-style snippet files.

For every window of L consecutive frames k..k+L-1 (start frames 0..N-L, so
1587 snippets on sequence 09 with L = 5) the ground-truth positions are those
of ``inv(T_w_k) @ T_w_k+j`` and the predicted ones likewise; then

    pred += gt[0] - pred[0]
    s = sum(gt * pred) / sum(pred ** 2)
    error = sqrt(sum ||s * pred - gt||^2) / L

The table reports the mean and the population standard deviation (``np.std``)
of the errors of a sequence. Note the ``/ L`` outside the root: this is not an
RMSE (which would be ``sqrt(sum / L)``); it is what the published tables use.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np

from eval.errors import EvalInputError
from eval.geometry import as_pose_stack, inverse, matrix_to_quaternion_xyzw
from eval.io import PathLike, format_snippet, write_text_atomic
from rundir.outputs import LEDGER, record_many, unproven_files, written_by_toolkit


def snippet_starts(frames: np.ndarray | None, count: int, length: int) -> np.ndarray:
    """Row indices k at which L rows k..k+L-1 are L consecutive frames.

    ``frames=None`` means rows are frames ``0..count-1`` (all ``count - L + 1`` starts).
    """
    if length < 2:
        raise EvalInputError(f"snippet length must be at least 2, got {length}")
    if count < length:
        return np.zeros(0, dtype=np.int64)
    starts = np.arange(count - length + 1)
    if frames is None:
        return starts
    frames = np.asarray(frames)
    return starts[frames[starts + length - 1] - frames[starts] == length - 1]


def snippet_positions_from_poses(poses: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
    """``(M, L, 3)`` positions of ``inv(T_w_k) @ T_w_k+j`` for each start row k and j < L."""
    poses = as_pose_stack(poses)
    inv_first = inverse(poses[starts])
    out = np.empty((starts.shape[0], length, 3))
    for j in range(length):
        rel = inv_first @ poses[starts + j]
        out[:, j] = rel[:, :3, 3]
    return out


def snippet_positions_from_motions(motions: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
    """``(M, L, 3)`` snippet positions by chaining motions ``T_k_k+1`` (``(N-1, 4, 4)``).

    ``T_k_k+j = T_k_k+1 @ ... @ T_k+j-1_k+j``; row k of ``motions`` is the motion
    from frame row k to k+1.
    """
    motions = as_pose_stack(motions, "motions")
    acc = np.tile(np.eye(4), (starts.shape[0], 1, 1))
    out = np.zeros((starts.shape[0], length, 3))
    for j in range(1, length):
        acc = acc @ motions[starts + j - 1]
        out[:, j] = acc[:, :3, 3]
    return out


def snippet_errors(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> np.ndarray:
    """Per-snippet ATE (m) of ``(M, L, 3)`` positions, Zhou et al. 2017.

    A snippet whose prediction does not move (``sum(pred**2) == 0`` after the
    offset, e.g. the zero-motion baseline) gets scale 0: its error is then
    ``sqrt(sum ||gt - gt[0]||^2) / L`` whatever the scale.
    """
    gt_xyz = np.asarray(gt_xyz, dtype=np.float64)
    pred_xyz = np.asarray(pred_xyz, dtype=np.float64)
    if gt_xyz.shape != pred_xyz.shape or gt_xyz.ndim != 3 or gt_xyz.shape[2] != 3:
        raise EvalInputError(f"snippet positions must both be (M, L, 3): gt {gt_xyz.shape}, pred {pred_xyz.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        pred = pred_xyz + (gt_xyz[:, :1] - pred_xyz[:, :1])
        num = np.sum(gt_xyz * pred, axis=(1, 2))
        den = np.sum(pred ** 2, axis=(1, 2))
        bad = ~(np.isfinite(num) & np.isfinite(den))
        if bad.any():
            # an overflowed sum (1e300 m translations) would give scale 0 and a finite, wrong
            # error: refuse it
            k = int(np.nonzero(bad)[0][0])
            raise EvalInputError(f"5-frame ATE: the least-squares scale of snippet {k} is not "
                                 f"finite (sum pred^2 = {den[k]:g}); its positions are too large "
                                 f"to score (max |pred| = {float(np.max(np.abs(pred_xyz[k]))):g})")
        scale = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
        resid = scale[:, None, None] * pred - gt_xyz
        errors = np.sqrt(np.sum(resid ** 2, axis=(1, 2))) / gt_xyz.shape[1]
    if not np.all(np.isfinite(errors)):
        raise EvalInputError("5-frame ATE: an error is not finite (positions too large to score)")
    return errors


def summarise(errors: np.ndarray, length: int, starts: np.ndarray | None = None) -> dict:
    """``dict(mean, std, count, errors, length[, starts])``; ``std`` is the population std."""
    errors = np.asarray(errors, dtype=np.float64)
    if errors.size == 0:
        raise EvalInputError(f"no complete {length}-frame snippet to score")
    out = {"mean": float(errors.mean()), "std": float(errors.std()), "count": int(errors.size),
           "errors": errors, "length": int(length)}
    if starts is not None:
        out["starts"] = np.asarray(starts)
    return out


def ate_snippets(gt_poses: np.ndarray, pred_poses: np.ndarray | None, length: int = 5,
                 frames: np.ndarray | None = None, pred_motions: np.ndarray | None = None) -> dict:
    """5-frame (or L-frame) ATE of a predicted trajectory against ground truth.

    Args:
        gt_poses: ``(N, 4, 4)`` ground-truth ``T_w_k`` of the same frames as the prediction.
        pred_poses: ``(N, 4, 4)`` predicted ``T_w_k`` (may be ``None`` if ``pred_motions`` given).
        length: snippet length L (5 in the published tables, 3 also common).
        frames: ``(N,)`` frame indices when frames may be missing; only windows of L
            consecutive frames are scored.
        pred_motions: ``(N-1, 4, 4)`` ``T_k_k+1``; if given the snippets are chained
            from them (as a run directory stores them) instead of from the poses.

    Returns:
        ``dict(mean, std, count, errors (M,), length, starts)``; ``starts`` are the
        first frame indices of the snippets.
    """
    gt_poses = as_pose_stack(gt_poses, "ground truth")
    n = gt_poses.shape[0]
    if pred_poses is not None:
        pred_poses = as_pose_stack(pred_poses, "prediction")
        if pred_poses.shape[0] != n:
            raise EvalInputError(f"prediction has {pred_poses.shape[0]} poses, ground truth {n}")
    if pred_motions is not None:
        pred_motions = as_pose_stack(pred_motions, "motions")
        if pred_motions.shape[0] != n - 1:
            raise EvalInputError(f"{pred_motions.shape[0]} motions for {n} ground-truth poses; expected {n - 1}")
        if frames is not None and np.any(np.diff(frames) != 1):
            raise EvalInputError("motions of consecutive frames cannot have gaps in the frame indices")
    if pred_poses is None and pred_motions is None:
        raise EvalInputError("ate_snippets needs pred_poses or pred_motions")
    starts = snippet_starts(frames, n, length)
    gt_xyz = snippet_positions_from_poses(gt_poses, starts, length)
    if pred_motions is not None:
        pred_xyz = snippet_positions_from_motions(pred_motions, starts, length)
    else:
        pred_xyz = snippet_positions_from_poses(pred_poses, starts, length)
    first = starts if frames is None else np.asarray(frames)[starts]
    return summarise(snippet_errors(gt_xyz, pred_xyz), length, first)


def mean_snippet(gt_trajectories: list[np.ndarray], length: int = 5) -> np.ndarray:
    """The "mean odometry" baseline of Zhou et al. 2017: ``(L, 3)`` mean of all
    ground-truth snippets (in their first camera's frame) of the given sequences
    (the training sequences 00-08 in the published table)."""
    chunks = []
    for poses in gt_trajectories:
        poses = as_pose_stack(poses)
        starts = snippet_starts(None, poses.shape[0], length)
        chunks.append(snippet_positions_from_poses(poses, starts, length))
    if not chunks:
        raise EvalInputError("mean odometry needs at least one ground-truth trajectory")
    return np.concatenate(chunks).mean(axis=0)


def ate_constant_snippet(gt_poses: np.ndarray, snippet_xyz: np.ndarray, frames: np.ndarray | None = None
                         ) -> dict:
    """Snippet ATE when every snippet is predicted as the same ``(L, 3)`` positions
    (zero motion: all zeros; mean odometry: :func:`mean_snippet`)."""
    snippet_xyz = np.asarray(snippet_xyz, dtype=np.float64)
    length = snippet_xyz.shape[0]
    gt_poses = as_pose_stack(gt_poses)
    starts = snippet_starts(frames, gt_poses.shape[0], length)
    gt_xyz = snippet_positions_from_poses(gt_poses, starts, length)
    pred = np.broadcast_to(snippet_xyz, gt_xyz.shape)
    first = starts if frames is None else np.asarray(frames)[starts]
    return summarise(snippet_errors(gt_xyz, pred), length, first)


def ate_snippet_files(gt_frames: np.ndarray, gt_poses: np.ndarray, starts: np.ndarray,
                      pred_xyz: np.ndarray, what: str = "snippets") -> dict:
    """Snippet ATE of predicted snippet files (``starts (M,)``, ``pred_xyz (M, L, 3)``)
    against ground-truth poses ``(G, 4, 4)`` with frame indices ``gt_frames``."""
    length = pred_xyz.shape[1]
    pos = np.searchsorted(gt_frames, starts)
    ok = pos + length - 1 < gt_frames.shape[0]
    ok[ok] = (gt_frames[pos[ok]] == starts[ok]) & (gt_frames[pos[ok] + length - 1] == starts[ok] + length - 1)
    if not ok.all():
        raise EvalInputError(
            f"{what}: no ground truth for the {length} frames from {int(starts[~ok][0])}"
        )
    gt_xyz = snippet_positions_from_poses(as_pose_stack(gt_poses), pos, length)
    return summarise(snippet_errors(gt_xyz, pred_xyz), length, starts)


def write_snippets(poses: np.ndarray, times: np.ndarray, length: int, out_dir: PathLike,
                   frames: np.ndarray | None = None) -> list[Path]:
    """Write L-frame snippets of a trajectory in the SfMLearner/TUM format.

    File ``%06d.txt`` (first frame index) holds L lines
    ``timestamp tx ty tz qx qy qz qw`` (``%f``) of ``inv(T_w_k) @ T_w_k+j``;
    timestamps are those of the frames (``times`` indexed like ``poses``).
    Rotations are projected on SO(3) before conversion (KITTI's are not exactly
    orthonormal).

    Args:
        poses: ``(N, 4, 4)`` ``T_w_k``.
        times: ``(N,)`` seconds.
        length: L.
        out_dir: created if missing; each file is written atomically and recorded (its
            SHA-256) in the folder's ledger ``.vo-written.json``. A folder holding a file the
            ledger does not record with its present bytes is refused, so a rerun overwrites
            and removes only the snippets an earlier cut wrote there, unchanged.
        frames: ``(N,)`` frame indices (default ``0..N-1``); only complete windows are written.

    Returns:
        The paths written.
    """
    poses = as_pose_stack(poses)
    times = np.asarray(times, dtype=np.float64)
    if times.shape[0] != poses.shape[0]:
        raise EvalInputError(f"{times.shape[0]} timestamps for {poses.shape[0]} poses")
    starts = snippet_starts(frames, poses.shape[0], length)
    inv_first = inverse(poses[starts])
    rel = np.stack([inv_first @ poses[starts + j] for j in range(length)], axis=1)
    quats = matrix_to_quaternion_xyzw(rel.reshape(-1, 4, 4)).reshape(-1, length, 4)
    names = starts if frames is None else np.asarray(frames)[starts]
    out_dir = Path(out_dir)
    foreign = unproven_files(out_dir) if out_dir.is_dir() else []
    if foreign:
        raise EvalInputError(f"{out_dir} holds files vo-eval snippets did not write or that "
                             f"changed since ({', '.join(foreign[:3])}"
                             f"{', ...' if len(foreign) > 3 else ''}: its {LEDGER} does not "
                             f"record them); give a new or empty folder")
    previous = set(_snippet_names(out_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    written, hashes = [], {}
    for m, k in enumerate(starts):
        text = format_snippet(times[k:k + length], rel[m, :, :3, 3], quats[m])
        path = out_dir / f"{int(names[m]):06d}.txt"
        written.append(write_text_atomic(path, text))
        hashes[path.name] = hashlib.sha256(text.encode("utf-8")).hexdigest()
    # the folder holds this cut only: the snippets of an earlier cut that this one did not
    # rewrite are removed, each only while the ledger still proves it one of ours
    stale = sorted(n for n in previous - set(hashes) if written_by_toolkit(out_dir / n))
    for name in stale:
        (out_dir / name).unlink(missing_ok=True)
    marker = json.dumps({"format": SNIPPET_FORMAT, "length": int(length),
                         "files": [p.name for p in written]}, indent=1) + "\n"
    write_text_atomic(out_dir / SNIPPET_MARKER, marker)
    hashes[SNIPPET_MARKER] = hashlib.sha256(marker.encode("utf-8")).hexdigest()
    record_many(out_dir, hashes, SNIPPETS_BY, removed=stale)
    return written


#: ``snippets.json`` marks a folder ``vo-eval snippets`` wrote (the files it holds).
SNIPPET_MARKER = "snippets.json"
SNIPPET_FORMAT = "vo-eval-snippets"
_SNIPPET_NAME = re.compile(r"^\d{6}\.txt$")


#: The ``by`` of the ledger entries of the files ``vo-eval snippets`` writes.
SNIPPETS_BY = "vo-eval snippets"


def _snippet_names(folder: Path) -> list[str]:
    """The snippet files of an earlier cut: those the folder's ledger records as written by
    ``vo-eval snippets`` (a name alone proves nothing)."""
    try:
        data = json.loads((folder / LEDGER).read_text(encoding="utf-8"))
        files = data.get("files") if isinstance(data, dict) else None
    except (OSError, ValueError):
        return []
    if not isinstance(files, dict):
        return []
    return [n for n, e in files.items() if isinstance(n, str) and _SNIPPET_NAME.match(n)
            and isinstance(e, dict) and e.get("by") == SNIPPETS_BY]


def owned_snippet_folder(folder: Path) -> bool:
    """A folder ``vo-eval snippets`` may write into: every file in it (hidden ones aside) is
    one the folder's ledger records with its present bytes. NNNNNN.txt files or a
    ``snippets.json`` the ledger does not record are someone else's."""
    return not unproven_files(folder)
