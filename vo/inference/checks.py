"""vo-run's checks: every option refused by name before a frame is read (:class:`RunError`)."""

from __future__ import annotations

import math

from vo.data.instances import ID_ALIGNMENTS
from vo.inference.objects import OBJECT_MOTIONS
from vo.inference.options import RunOptions
from vo.inference.pairs import PAIR_MOTIONS
from vo.inference.pipeline import pipeline_helps

MODES = ("baseline", "motion", "refine", "motion+refine")
#: where each pair's ego-motion comes from: the paper's network, or geometry on its depth
POSES = ("net", "geometric")
#: how a run's per-frame units are brought into one (vo.inference.scale); auto: ground for models whose
#: depth is mean-normalised, none for the others
SCALE_CHAINS = ("auto", "ground", "depth", "none")


class RunError(ValueError):
    """Bad input to vo-run, with a message that says what was expected."""


def parse_frames(text: str | None, n: int, name: str) -> tuple[int, int]:
    """``A:B`` (Python slice semantics, B exclusive, either side may be empty) -> (a, b)."""
    if not text:
        a, b = 0, n
    else:
        try:
            left, right = text.split(":")
            a = int(left) if left else 0
            b = int(right) if right else n
        except ValueError:
            raise RunError(f"--frames must look like A:B (e.g. 0:100), got {text!r}") from None
        if a < 0 or b > n or a >= b:
            raise RunError(f"--frames {text} is out of bounds for sequence {name} "
                           f"({n} frames: valid is 0 <= A < B <= {n})")
    if b - a < 3:
        raise RunError(f"sequence {name} frames {a}:{b} hold {b - a} frames; vo-run needs "
                       "at least 3 (one triplet)")
    return a, b


def check_camera_height(camera_height: float, scale_chain: str) -> None:
    """Refuse a camera height that is no height in metres, or a scale chain that cannot take
    one (RunError names ``--camera-height``)."""
    if not (isinstance(camera_height, (int, float)) and math.isfinite(camera_height)
            and 0.05 <= camera_height <= 100):
        raise RunError(f"--camera-height must be the camera's height above the road in "
                       f"metres (0.05 <= H <= 100, e.g. 1.65 for KITTI), got {camera_height!r}")
    if scale_chain not in ("auto", "ground"):
        raise RunError(f"--camera-height needs --scale-chain ground (or auto), got "
                       f"--scale-chain {scale_chain}: the metre comes from the ground plane")


def check_inputs(seq, mode: str, pair_motion: str, scale_chain: str, model,
                  id_alignment: str = "ids", camera_height: float | None = None) -> str:
    """Refuse a bad mode, strategy or scale chain; returns the scale chain ``auto`` means."""
    if mode not in MODES:
        raise RunError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    if pair_motion not in PAIR_MOTIONS:
        raise RunError(f"pair_motion must be mean, forward or backward, got {pair_motion!r}")
    if mode.startswith("motion") and not seq.has_masks:
        raise RunError(f"mode {mode} needs instance masks, but {seq.path} has no "
                       f"instances_{seq.camera}/ folder (run vo-prep masks, or use --mode "
                       f"{'refine' if 'refine' in mode else 'baseline'})")
    if id_alignment not in ID_ALIGNMENTS:
        raise RunError(f"id_alignment must be one of {', '.join(ID_ALIGNMENTS)}, got "
                       f"{id_alignment!r}")
    if scale_chain not in SCALE_CHAINS:
        raise RunError(f"scale_chain must be one of {', '.join(SCALE_CHAINS)}, got "
                       f"{scale_chain!r}")
    if camera_height is not None:
        check_camera_height(camera_height, scale_chain)
        return "ground"
    if scale_chain == "auto":
        normalised = getattr(getattr(model, "config", None), "depth_normalisation", "none")
        scale_chain = "ground" if normalised == "mean" else "none"
    return scale_chain


def check_options(seq, model, o: RunOptions) -> tuple[str, bool]:
    """Refuse a bad option (RunError names its flag); ``(scale chain, pipeline)`` as ``auto``
    resolves them."""
    mode, pose, objects = o.inference.mode, o.pose, o.objects
    scale_chain = check_inputs(seq, mode, pose.pair_motion, o.scale.chain, model,
                                objects.id_alignment, o.scale.camera_height)
    if pose.source not in POSES:
        raise RunError(f"--pose must be one of {', '.join(POSES)}, got {pose.source!r}")
    if objects.motion not in OBJECT_MOTIONS:
        raise RunError(f"--object-motion must be one of {', '.join(OBJECT_MOTIONS)}, got "
                       f"{objects.motion!r}")
    if objects.motion == "geometric" and not mode.startswith("motion"):
        raise RunError(f"--object-motion geometric needs a motion mode (--mode motion or "
                       f"motion+refine: instance masks), got --mode {mode}")
    if not isinstance(pose.refine_steps, int) or pose.refine_steps < 0:
        raise RunError(f"--pose-refine must be an integer >= 0, got {pose.refine_steps!r}")
    pipeline = o.inference.pipeline
    if pipeline == "auto":
        pipeline = pipeline_helps(o.inference.device)
    return scale_chain, pipeline
