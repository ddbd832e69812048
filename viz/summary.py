"""The alignment a recording shows (the prediction put on the ground truth) and the run summary
of its text view: what was run, how it is aligned, how good it is (:mod:`viz.recording`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eval.align import AlignmentChoice, choose_alignment, fit_alignment, rebase
from eval.errors import DegenerateAlignmentError
from eval.kitti_odom import ate_rmse
from rundir.format import describe_pose

from .geometry import Similarity
from .runreader import Run

log = logging.getLogger("viz.recording")  # the recording's warnings, under one name

SIM3_ALIGN = "sim3"  # vo-eval's default (kitti-odom-eval 7dof)


@dataclass
class Alignment:
    """How the prediction was put on the ground truth (or not)."""

    choice: AlignmentChoice | None  # None without ground truth
    sim3: Similarity
    poses: np.ndarray  # aligned T_w_k (N, 4, 4)
    gt: np.ndarray | None  # re-based GT (N, 4, 4)
    T_gt0_inv: np.ndarray | None  # inv(G_first): re-bases GT-world quantities (objects.txt)

    @property
    def method(self) -> str:
        return self.choice.method if self.choice is not None else "none"

    def describe(self) -> str:
        return self.choice.describe() if self.choice is not None else "none (no ground truth)"


def align_run(run: Run, method: str = SIM3_ALIGN) -> Alignment:
    """Re-base GT to the run's first frame and align the prediction to it.

    :func:`eval.align.choose_alignment`: vo-eval's fit, falling back to first
    pose + scale where the path does not determine the rotation (said in the
    recording). The similarity is kept so depth, clouds and object motion
    follow the trajectory.
    """
    if run.gt_poses is None:
        return Alignment(None, Similarity(), rebase(run.poses), None, None)
    gt, pred = rebase(run.gt_poses), rebase(run.poses)
    choice = choose_alignment(gt, pred, method)
    if choice.fell_back:
        log.warning("alignment: %s", choice.describe())
    sim3 = Similarity(choice.scale, np.asarray(choice.rotation, float),
                      np.asarray(choice.translation, float))
    return Alignment(choice, sim3, sim3.poses(pred), gt, np.linalg.inv(run.gt_poses[0]))

def resolve_align(run: Run, align: str | None) -> str:
    """The alignment to show: ``align`` if given; for a run written in metres
    (``vo-run --camera-height``) ``se3``, the metres as written; else vo-eval's default."""
    if align not in (None, "auto"):
        return align
    units = run.manifest.get("units") if isinstance(run.manifest.get("units"), dict) else {}
    return "se3" if units.get("metric") else SIM3_ALIGN

def _summary_markdown(run: Run, al: Alignment, units: str, arrow_note: str,
                      cloud_note: str) -> str:
    """The run summary shown in the text view: what was run, how it is aligned, how good it is."""
    m = run.manifest
    ck = m.get("checkpoint") or {}
    ck_text = (f"`{Path(str(ck.get('path', '?'))).name}`"
               + (f" (sha256 {str(ck['sha256'])[:12]}" if ck.get("sha256") else "")
               + (f", step {ck['step']}" if ck.get("step") is not None else "")
               + (")" if ck.get("sha256") else "")) if isinstance(ck, dict) else f"`{ck}`"
    frames = run.frames
    run_units = m.get("units") if isinstance(m.get("units"), dict) else {}
    metric = bool(run_units.get("metric"))
    lines = [f"## {m.get('sequence', '?')} · {m.get('mode', '?')}", "",
             f"- **checkpoint** {ck_text}",
             f"- **pose** {describe_pose(m.get('pose'), quote='`')}",
             f"- **frames** {int(frames[0])}..{int(frames[-1])} ({len(frames)})"]
    if metric:
        shown_as_written = al.choice is not None and al.choice.requested == "se3"
        lines.append(f"- **written in metres** (camera {run_units.get('camera_height', '?')} m "
                     "above the road, `vo-run --camera-height`)"
                     + ("" if shown_as_written else "; `--align se3` shows them as they are"))
    if al.gt is not None:
        ate, _ = ate_rmse(al.gt, al.poses)
        lines += [f"- **alignment** {al.describe()}; scale {al.sim3.s:.4g}",
                  f"- **ATE** {ate:.3f} m (this alignment)"]
        lines += _other_ates(run, al, metric)
    else:
        lines.append("- **no ground truth**: poses and depth in "
                     + ("metres" if metric else "network units (up to scale)"))
    lines += ["", "### Legend", "",
              "- orange line + frustum: **prediction**; blue line + dot: **ground truth**",
              "- each object its own colour; its ground truth a lighter shade",
              f"- arrows: {arrow_note}",
              f"- clouds: {cloud_note}",
              (f"- plots: aligned position error ({units}), error of each frame-to-frame step "
               f"(translation {units}, rotation deg); 0 at the first frame")]
    return "\n".join(lines) + "\n"


def _fitted_ate(run: Run, gt: np.ndarray, method: str) -> float | None:
    """ATE (m) of vo-eval's ``method`` fit, without the fallback; None where it is degenerate."""
    try:
        R, t, s = fit_alignment(gt, rebase(run.poses), method)
    except DegenerateAlignmentError:
        return None
    return float(ate_rmse(gt, Similarity(s, R, t).poses(rebase(run.poses)))[0])


def _other_ates(run: Run, al: Alignment, metric: bool) -> list[str]:
    """Summary lines beside the shown alignment: what vo-eval's fits report."""
    lines, requested = [], al.choice.requested
    if metric and requested == "se3":
        lines.append("- SE(3), the default for a run written in metres: the paths as written, "
                     "no scale fitted (`--align sim3` fits one)")
    if al.choice.fell_back and requested in ("sim3", "se3"):
        ate = _fitted_ate(run, al.gt, requested)
        if ate is not None:
            lines.append(f"- vo-eval `--align {requested}` fits it anyway: ATE {ate:.3f} m")
    if requested != SIM3_ALIGN:
        ate = _fitted_ate(run, al.gt, SIM3_ALIGN)
        if ate is not None:
            lines.append(f"- **Sim(3) ATE** {ate:.3f} m (vo-eval's default `--align sim3`)")
    return lines
