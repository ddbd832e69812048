"""Everything about one prediction: load it (run directory, pose file or snippet
folder), find its ground truth, and compute every trajectory metric.

The keys of the returned dicts are the ``--json`` keys of ``vo-eval``
(units in docs/eval.md).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from eval.ate5 import ate_snippet_files, ate_snippets
from eval.errors import EvalFileNotFoundError, EvalInputError
from eval.geometry import RIGID_TOL
from eval.io import (
    PathLike,
    associate_stamps,
    is_run_dir,
    read_pose_stamps,
    read_poses,
    read_poses_indexed,
    read_run,
    read_snippet_dir,
    read_times,
    select_frames,
    sibling_times,
)
from eval.trajectory import align_to_gt, trajectory_metrics

ENV_GT_DIR = "VO_KITTI_GT"
ENV_SHARED = "VO_SHARED_DATA"


def default_gt_dir() -> Path:
    """Folder with the KITTI odometry ground truth (``poses/00.txt`` .. ``10.txt``).

    ``VO_KITTI_GT``, else ``$VO_SHARED_DATA/kitti-odometry-gt``, else
    ``../shared/data/kitti-odometry-gt`` relative to the repository root.
    """
    env = os.environ.get(ENV_GT_DIR)
    if env:
        return Path(env).expanduser()
    shared = os.environ.get(ENV_SHARED)
    if shared:
        return Path(shared).expanduser() / "kitti-odometry-gt"
    return Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti-odometry-gt"


def _sequence_from_name(path: Path) -> str | None:
    stem = path.stem if path.is_file() else path.name
    return stem if stem.isdigit() else None


def load_prediction(pred: PathLike, gt_path: PathLike | None = None, data_root: PathLike | None = None,
                    gt_dir: PathLike | None = None, rigid_tol: float | None = RIGID_TOL) -> dict:
    """Load a prediction and its ground truth.

    ``pred`` is a run directory (``run.json``), a KITTI pose file (12 or 13
    columns) or a folder of ``%06d.txt`` snippet files. The ground truth is
    ``gt_path`` if given, else the run's ``gt_poses``, else ``poses/SEQ.txt``
    under ``data_root`` or ``gt_dir`` (SEQ from the manifest or the file name).

    Returns:
        dict with ``kind`` (``run``/``poses``/``snippets``), ``name``, ``sequence``,
        ``frames``, ``poses``, ``motions`` (or ``None``), ``snippets`` (for
        snippet folders: ``(starts, positions)``), ``gt_frames_all``,
        ``gt_poses_all``, ``gt_path``.
    """
    pred = Path(pred)
    if not pred.exists():
        raise EvalFileNotFoundError(f"{pred}: prediction not found (a run directory, pose file or snippet folder)")
    out: dict = {"path": str(pred), "motions": None, "snippets": None, "manifest": None}
    if is_run_dir(pred):
        return _load_run(out, pred, gt_path, data_root, gt_dir, rigid_tol)
    _refuse_unfinished_run(pred)
    sequence = _sequence_from_name(pred)
    if pred.is_dir():
        starts, xyz, _ = read_snippet_dir(pred)
        out.update(kind="snippets", name=pred.name, sequence=None, frames=None, poses=None,
                   snippets=(starts, xyz))
    else:
        frames, poses = read_poses(pred, rigid_tol=rigid_tol)
        out.update(kind="poses", name=pred.parent.name or pred.stem, sequence=sequence,
                   frames=frames, poses=poses)
    gt_file = _find_gt_file(pred, gt_path, sequence, data_root, gt_dir)
    gf, gp = read_poses_indexed(gt_file, rigid_tol=rigid_tol)
    out.update(gt_frames_all=gf, gt_poses_all=gp, gt_path=str(gt_file))
    if out["kind"] == "poses" and out["frames"] is None:
        _match_by_time(out, pred, gt_file, gf)
    if out["kind"] == "poses" and out["frames"] is None:
        _match_by_count(out, pred, gt_file, gf, gp)
    return out


def _load_run(out: dict, pred: Path, gt_path, data_root, gt_dir, rigid_tol) -> dict:
    """``out`` filled from the run directory ``pred`` (its ground truth looked up, then in
    ``gt_dir`` by the manifest's sequence)."""
    run = read_run(pred, gt_path=gt_path, data_root=data_root, rigid_tol=rigid_tol)
    if run.gt_pose_file is None and gt_dir is not None:
        run = read_run(pred, gt_path=_gt_in_dir(gt_dir, run.manifest.get("sequence")),
                       data_root=data_root, rigid_tol=rigid_tol)
    out.update(kind="run", name=pred.name, sequence=run.manifest.get("sequence"),
               frames=run.frames, poses=run.poses, motions=run.motions,
               gt_frames_all=run.gt_frames_all, gt_poses_all=run.gt_poses_all,
               gt_path=None if run.gt_pose_file is None else str(run.gt_pose_file),
               manifest=run.manifest)
    return out


def _refuse_unfinished_run(pred: Path) -> None:
    """EvalInputError for vo-run's working folders (``RUN.partial-PID``, ``RUN.new-PID``)."""
    if pred.is_dir() and re.search(r"\.(partial|new)-\d+$", pred.name):
        kind = "partial" if ".partial-" in pred.name else "new"
        raise EvalInputError(
            f"{pred}: an interrupted run (vo-run writes RUN.partial-PID while it runs and renames "
            f"it when it finishes); score the finished run directory instead"
            if kind == "partial" else
            f"{pred}: a finished run vo-run could not move into place (a directory appeared at "
            f"its name); rename it to a run directory name first")


def _find_gt_file(pred: Path, gt_path, sequence: str | None, data_root, gt_dir) -> Path:
    """``gt_path``, else ``poses/SEQ.txt`` under ``data_root`` then ``gt_dir``; EvalInputError
    when there is none."""
    gt_file = Path(gt_path) if gt_path else None
    if gt_file is None and sequence is not None:
        for root in (data_root, gt_dir):
            if root is not None:
                gt_file = _gt_in_dir(root, sequence)
                if gt_file is not None:
                    break
    if gt_file is None:
        raise EvalInputError(f"{pred}: no ground truth given (use --gt POSES)")
    return gt_file


def _match_by_count(out: dict, pred: Path, gt_file: Path, gt_frames: np.ndarray,
                    gt_poses: np.ndarray) -> None:
    """A 12-column pose file without times: its lines are the ground truth's frames, one to
    one (EvalInputError when the counts differ)."""
    poses = out["poses"]
    if poses.shape[0] != gt_poses.shape[0]:
        raise EvalInputError(
            f"{pred}: {poses.shape[0]} poses but {gt_file} has {gt_poses.shape[0]}; files of "
            "12 columns must cover the same frames (add a frame-index column otherwise)"
        )
    out["frames"] = gt_frames.copy()


def _match_by_time(out: dict, pred: Path, gt_file: Path, gt_frames: np.ndarray) -> None:
    """A timestamped prediction (TUM/EuRoC) against timestamped ground truth (TUM/EuRoC, or
    KITTI with a times.txt beside it): pair poses by time as evo does (nearest within 10 ms)
    and keep the pairs."""
    pred_t = read_pose_stamps(pred)
    if pred_t is None:
        return
    gt_t = read_pose_stamps(gt_file)
    if gt_t is None:
        times = sibling_times(gt_file)
        if times is None:
            return
        gt_t = read_times(times)
        if gt_t.shape[0] != gt_frames.shape[0]:
            return
    ia, ib = associate_stamps(pred_t, gt_t)
    if len(ia) < 2:
        raise EvalInputError(f"{pred}: fewer than 2 of its {len(pred_t)} timestamps match "
                             f"{gt_file} within 10 ms ({pred_t[0]:.3f}..{pred_t[-1]:.3f} s vs "
                             f"{gt_t[0]:.3f}..{gt_t[-1]:.3f} s)")
    out["poses"] = out["poses"][ia]
    out["frames"] = gt_frames[ib].copy()
    out["stamps"] = pred_t[ia]


def _gt_in_dir(root: PathLike, sequence: str | None) -> Path | None:
    if sequence is None:
        return None
    for cand in (Path(root) / "poses" / f"{sequence}.txt", Path(root) / "sequences" / str(sequence) / "poses.txt",
                 Path(root) / f"{sequence}.txt"):
        if cand.is_file():
            return cand
    return None


def ate5_of(pred: dict, length: int = 5) -> dict:
    """Snippet ATE of a loaded prediction (:func:`load_prediction`)."""
    if pred["gt_poses_all"] is None:
        raise EvalInputError(f"{pred['path']}: no ground truth found for the snippet ATE (use --gt)")
    if pred["kind"] == "snippets":
        starts, xyz = pred["snippets"]
        if xyz.shape[1] != length:
            raise EvalInputError(f"{pred['path']}: snippets have {xyz.shape[1]} frames, --length is {length}")
        return ate_snippet_files(pred["gt_frames_all"], pred["gt_poses_all"], starts, xyz, pred["path"])
    gt = select_frames(pred["gt_frames_all"], pred["gt_poses_all"], pred["frames"], pred["path"])
    return ate_snippets(gt, pred["poses"], length=length, frames=pred["frames"], pred_motions=pred["motions"])


def ate5_keys(res: dict) -> dict:
    """JSON keys of a snippet ATE result."""
    return {"ate5_mean": res["mean"], "ate5_std": res["std"], "ate5_count": res["count"],
            "ate5_length": res["length"]}


def evaluate_prediction(pred: dict, align: str = "sim3", length: int = 5, keep_arrays: bool = False) -> dict:
    """All trajectory metrics of a loaded prediction: snippet ATE and full-trajectory metrics."""
    out = {"name": pred["name"], "sequence": pred["sequence"], "path": pred["path"],
           "gt_path": pred["gt_path"]}
    try:
        out.update(ate5_keys(ate5_of(pred, length)))
    except EvalInputError:
        short = pred["kind"] != "snippets" and len(pred["frames"]) < length
        if pred.get("stamps") is None and not short:
            raise
        # fewer poses than one snippet: the full-trajectory metrics still apply
        # matched by time (TUM/EuRoC): a subsampled trajectory may have no consecutive snippet
        out.update(ate5_mean=float("nan"), ate5_std=float("nan"), ate5_count=0,
                   ate5_length=length)
    if pred["kind"] != "snippets":
        aligned = align_to_gt(pred["gt_frames_all"], pred["gt_poses_all"], pred["frames"], pred["poses"],
                              align, pred["path"])
        out.update(trajectory_metrics(aligned))
        if keep_arrays:
            out["_aligned"] = aligned
    return out


def evaluate_run(run_dir: PathLike, gt_path: PathLike | None = None, align: str = "sim3",
                 length: int = 5, data_root: PathLike | None = None) -> dict:
    """Every trajectory metric of a run directory (or pose file), as ``vo-eval --json`` prints it.

    Keys: ``ate5_mean``, ``ate5_std`` (m), ``ate5_count``, ``ate5_length``,
    ``ate`` (m), ``rpe_trans`` (m), ``rpe_rot`` (deg), ``t_err`` (%),
    ``r_err`` (deg/100 m), ``segment_count``, ``align``, ``align_scale``,
    ``frame_count``, ``first_frame``, ``last_frame``, ``sequence``, ``gt_path``.
    The ground truth is ``gt_path``, else the run's manifest, else
    :func:`default_gt_dir`.
    """
    pred = load_prediction(run_dir, gt_path=gt_path, data_root=data_root, gt_dir=default_gt_dir())
    return evaluate_prediction(pred, align=align, length=length)


def jsonable(obj):
    """Convert numpy scalars/arrays (and NaN) in nested dicts to JSON-friendly values."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
