"""Top-view plots (x-z plane, KITTI camera frame) of ground truth and prediction,
the prediction coloured by its position error. matplotlib with the Agg backend,
imported only when a plot is drawn."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from eval.io import PathLike
from eval.trajectory import AlignedTrajectory


def plot_top_view(aligned: AlignedTrajectory, path: PathLike, title: str = "",
                  flag: str = "--plot") -> Path:
    """Write a PNG top view of an aligned trajectory.

    Ground truth (over the predicted frames) in grey, prediction as a line
    coloured by the per-frame position error ``||t_gt - t_pred||`` (m) after
    the alignment, start marked by a circle. x to the right, z (forward of the
    first camera) up. Written atomically and recorded in the folder's ledger
    (:func:`rundir.outputs.write_owned`); a file at ``path`` that the toolkit cannot prove
    it wrote (a PNG of the user's) is refused, naming ``flag``.
    """
    from rundir.outputs import check_replaceable, write_owned

    check_replaceable(path, flag)
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    gt_xz = aligned.gt[:, [0, 2], 3]
    pred_xz = aligned.pred[:, [0, 2], 3]
    err = np.linalg.norm(aligned.gt[:, :3, 3] - aligned.pred[:, :3, 3], axis=1)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    try:
        ax.plot(gt_xz[:, 0], gt_xz[:, 1], color="0.45", lw=2.0, label="ground truth")
        segs = np.stack([pred_xz[:-1], pred_xz[1:]], axis=1)
        lc = LineCollection(segs, cmap="plasma", linewidths=2.0)
        lc.set_array(0.5 * (err[:-1] + err[1:]))
        ax.add_collection(lc)
        cbar = fig.colorbar(lc, ax=ax, fraction=0.046, pad=0.04)
        cbar.set_label("position error (m)")
        ax.plot([], [], color=plt.get_cmap("plasma")(0.6), lw=2.0, label=f"prediction ({aligned.method})")
        ax.scatter([gt_xz[0, 0]], [gt_xz[0, 1]], s=50, facecolors="none", edgecolors="k", zorder=3,
                   label=f"start (frame {int(aligned.frames[0])})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.grid(True, lw=0.3)
        ax.legend(loc="best", fontsize=8)
        rmse = float(np.sqrt(np.mean(err ** 2)))
        ax.set_title(f"{title}  ATE {rmse:.3f} m" if title else f"ATE {rmse:.3f} m", fontsize=10)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", bbox_inches="tight")
    finally:
        plt.close(fig)
    return write_owned(path, buf.getvalue(), f"vo-eval {flag}")
