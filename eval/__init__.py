"""Scoring of trajectories, pose snippets, depth maps and object motions.

``eval`` reads run directories (docs/run-directory.md) and plain pose files of
any method; it depends on numpy, scipy, evo, OpenCV and matplotlib only and
never imports torch, so it runs where the model cannot.

Modules: :mod:`eval.io` (file formats), :mod:`eval.align` (re-basing and
trajectory alignment), :mod:`eval.ate5` (the 5-frame ATE of Zhou et al. 2017
and the snippet format), :mod:`eval.kitti_odom` (KITTI segment errors, ATE and
RPE as the kitti-odom-eval tool computes them), :mod:`eval.trajectory`
(full-trajectory evaluation), :mod:`eval.summary` (everything for one run),
:mod:`eval.depth`, :mod:`eval.objects`, :mod:`eval.table`, :mod:`eval.plot`,
:mod:`eval.cli`.
"""

__all__ = ["DegenerateAlignmentError", "EvalInputError"]

from eval.errors import DegenerateAlignmentError, EvalInputError
