"""Results in evo's own format (``evo.core.result.Result`` in a ``.zip``), so ``evo_res``
compares our runs with any other method's (``vo-eval traj --save-results FILE.zip``).

The trajectories are first aligned as ``vo-eval`` aligns them (``--align``); evo's APE
(translation part, metres) is then computed on the aligned pair, so ``stats.rmse`` is the
``ate`` key of ``vo-eval traj --json``. The other vo-eval metrics are kept in the result's
``info["vo_eval"]``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from eval.errors import EvalInputError


def ape_result(aligned, est_name: str, ref_name: str, align: str,
               stamps: np.ndarray | None = None, extra: dict | None = None):
    """evo ``Result`` of the APE of an :class:`eval.trajectory.AlignedTrajectory`.

    ``stamps``: seconds of the aligned frames (default ``frames / 10``, KITTI's 10 Hz).
    """
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    frames = np.asarray(aligned.frames)
    t = np.asarray(stamps, dtype=np.float64) if stamps is not None else frames * 0.1
    if t.shape[0] != frames.shape[0]:
        raise EvalInputError(f"{est_name}: {t.shape[0]} timestamps for {frames.shape[0]} poses")
    ref = PoseTrajectory3D(poses_se3=list(np.asarray(aligned.gt)), timestamps=t)
    est = PoseTrajectory3D(poses_se3=list(np.asarray(aligned.pred)), timestamps=t)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    res = ape.get_result(ref_name, est_name)
    res.info["title"] = f"{ape}\n(aligned by vo-eval: {align})"
    if extra:
        res.info["vo_eval"] = {k: (None if isinstance(v, float) and math.isnan(v) else v)
                               for k, v in extra.items()
                               if isinstance(v, (int, float, str)) or v is None}
    res.add_trajectory(ref_name, ref)
    res.add_trajectory(est_name, est)
    res.add_np_array("seconds_from_start", t - t[0])
    res.add_np_array("timestamps", t)
    res.add_np_array("distances_from_start", ref.distances)
    res.add_np_array("distances", est.distances)
    return res


def save_results(path: str | Path, result) -> Path:
    """Write ``result`` with ``evo.tools.file_interface.save_res_file`` (a zip)."""
    from evo.tools import file_interface

    path = Path(path)
    if path.suffix != ".zip":
        raise EvalInputError(f"--save-results {path}: evo result files end in .zip")
    from rundir.atomic import atomic_path

    # all or nothing: a full disk left a 4 kB file that is not a zip
    with atomic_path(path, suffix=".zip") as tmp:
        file_interface.save_res_file(str(tmp), result, confirm_overwrite=False)
    from rundir.outputs import record_written

    record_written(path, "vo-eval traj --save-results")  # the ledger: a rerun may replace it
    return path
