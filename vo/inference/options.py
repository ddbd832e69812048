"""A run's options as one typed object (issue 26): what :func:`vo.inference.engine.run_sequence`
does with a sequence and a model, grouped as the command line's flags are.

``vo-run`` builds it from its flags (:func:`vo.cli.run.run_options`); code that calls the engine
directly (bench/, tests/) builds it by group, every field defaulting to the engine's default::

    RunOptions(inference=InferenceOptions(size=(208, 64), batch=4),
               pose=PoseOptions(source="geometric"), output=OutputOptions(progress=False))

The groups are frozen: a run's options do not change while it runs; ``dataclasses.replace``
gives a variant. Values are checked where they are used (``run_sequence`` refuses a bad one
with a :class:`~vo.inference.engine.RunError` naming its flag).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the configurations' modules import torch or cv2; this one imports neither
    from vo.inference.geometric import GeometricConfig
    from vo.inference.geometric_objects import ObjectMotionConfig
    from vo.inference.refine import RefineConfig
    from vo.inference.window import WindowConfig


@dataclass(frozen=True)
class InferenceOptions:
    """How the networks run: ``--mode``, ``--size``, ``--frames``, ``--batch``, ``--device``,
    ``--pipeline``, and the online refinement's configuration (``--refine-*``)."""

    #: baseline | motion | refine | motion+refine (:data:`vo.inference.engine.MODES`)
    mode: str = "baseline"
    #: network input (width, height)
    size: tuple[int, int] = (416, 128)
    #: (A, B) run frames A..B-1; None: the whole sequence
    frames: tuple[int, int] | None = None
    #: triplets per forward pass in plain modes (refinement runs one at a time)
    batch: int = 1
    device: str = "cpu"
    #: reader and writer threads: True, False or "auto" (:func:`~vo.inference.engine.pipeline_helps`)
    pipeline: bool | str = "auto"
    #: frames the reader thread reads ahead
    read_ahead: int = 4
    #: refinement modes: a :class:`vo.inference.refine.RefineConfig`; None: its defaults
    refine: RefineConfig | None = None


@dataclass(frozen=True)
class ScaleOptions:
    """The run's unit: ``--scale-chain`` and ``--camera-height`` (:mod:`vo.inference.scale`)."""

    #: auto | ground | depth | none (:data:`vo.inference.engine.SCALE_CHAINS`)
    chain: str = "auto"
    #: metres above the road (KITTI: 1.65): the run is written in metres
    camera_height: float | None = None


@dataclass(frozen=True)
class PoseRefineOptions:
    """How ``--pose-refine`` solves each pair (:class:`vo.inference.pose_refine.PairPoseRefiner`):
    ``--pose-refine-dof`` and the solver's settings."""

    #: se3 (all six parameters) | so3 (the rotation only, the translation kept as given)
    dof: str = "se3"
    #: gn (Levenberg-Marquardt on Huber-weighted residuals) | adam
    method: str = "gn"
    #: pyramid levels, coarse to fine (1: the network's resolution only)
    levels: int = 1
    #: GN's normal equations from every stride-th pixel of every stride-th row: 2, on 04 and
    #: raw 0005 the same 5-frame ATE as every pixel at 0.65x the time
    stride: int = 2


@dataclass(frozen=True)
class PoseOptions:
    """Where each pair's ego-motion comes from: ``--pose``, ``--pose-method``, ``--pair-motion``,
    ``--pose-refine``, ``--pose-refine-dof``."""

    #: net (the ego-motion network, the paper's mode) | geometric (:mod:`vo.inference.geometric`);
    #: the engine's default is the paper's, vo-run's is geometric (vo.cli.run)
    source: str = "net"
    #: which of a pair's two overlapping network estimates (mean | forward | backward)
    pair_motion: str = "mean"
    #: ``source="geometric"``: a :class:`vo.inference.geometric.GeometricConfig`; None: defaults
    geometric: GeometricConfig | None = None
    #: ``source="geometric"``: the sliding-window bundle adjustment, a
    #: :class:`vo.inference.window.WindowConfig`; None (or size 0): pair by pair
    window: WindowConfig | None = None
    #: Gauss-Newton steps of direct photometric refinement of each pair (0: off)
    refine_steps: int = 0
    #: how the refinement solves (dof, method, levels, stride)
    refine_options: PoseRefineOptions = field(default_factory=PoseRefineOptions)


@dataclass(frozen=True)
class ObjectOptions:
    """Motion modes' objects: ``--object-motion`` and ``--id-alignment``."""

    #: net (the object-motion network) | geometric (:mod:`vo.inference.geometric_objects`)
    motion: str = "net"
    #: ``motion="geometric"``: an :class:`vo.inference.geometric_objects.ObjectMotionConfig`
    geometric: ObjectMotionConfig | None = None
    #: how each triplet's instance ids are matched (:func:`vo.data.instances.align_triplet`)
    id_alignment: str = "ids"


@dataclass(frozen=True)
class OutputOptions:
    """What the run directory records and how it is written: ``--out``'s ``--overwrite``, the
    progress bar, ``--data-root`` (protected, and recorded), the checkpoint and configuration
    that run.json records."""

    overwrite: bool = False
    progress: bool = True
    #: the data root the sequence came from (never overwritten; run.json's ``data_root``)
    data_root: Path | None = None
    #: run.json's ``checkpoint`` (path, sha256, step)
    checkpoint_info: Mapping[str, Any] | None = None
    #: run.json's ``config`` (the checkpoint's, with ``inference``); the engine adds how it ran
    config: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class RunOptions:
    """Everything :func:`vo.inference.engine.run_sequence` is told, by group."""

    inference: InferenceOptions = field(default_factory=InferenceOptions)
    scale: ScaleOptions = field(default_factory=ScaleOptions)
    pose: PoseOptions = field(default_factory=PoseOptions)
    objects: ObjectOptions = field(default_factory=ObjectOptions)
    output: OutputOptions = field(default_factory=OutputOptions)
