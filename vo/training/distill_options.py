"""The settings of a vo-distill run in typed groups (:mod:`vo.cli.distill` builds them from the
flags; :mod:`vo.training.distill` reads them), each default the flag's."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class DistillInputs:
    """What is read: the teacher, an optional student to start from, the frame roots and the
    share of each batch drawn from the real drive."""

    teacher: str
    init: str | None = None
    synth_root: str | None = None
    raw_root: str | None = None
    real_fraction: float = 0.4


@dataclass(frozen=True)
class StudentShape:
    """The student's channel widths and whether batch norm runs on its running statistics."""

    width: float = 0.5
    decoder_width: float | None = None
    freeze_bn: bool = False


@dataclass(frozen=True)
class DistillSchedule:
    """The optimisation: its length and stops, batch, learning rate, loss weight, seed and
    how often the log and the checkpoint are written."""

    steps: int = 2000
    stop_at: int | None = None
    batch: int = 4
    lr: float = 5e-4
    grad_weight: float = 1.0
    seed: int = 0
    log_every: int = 20
    ckpt_every: int = 100
    time_limit_s: float = 0.0
    keep_steps: bool = False
    max_nonfinite: int = 10


@dataclass(frozen=True)
class DistillOutputs:
    """What is written: the training folder, the export (None: OUT/student.safetensors) and
    whether only the export is written."""

    out: str
    export: str | None = None
    export_only: bool = False


@dataclass(frozen=True)
class DistillOptions:
    """One vo-distill run's settings, the four groups together."""

    inputs: DistillInputs
    outputs: DistillOutputs
    shape: StudentShape = field(default_factory=StudentShape)
    schedule: DistillSchedule = field(default_factory=DistillSchedule)


def shares_encoder(shape: StudentShape) -> bool:
    """Whether the student keeps the teacher's encoder (width 1, a slimmer decoder): it is
    then frozen, and each batch's features are computed once for both."""
    return shape.width == 1.0 and shape.decoder_width is not None


__all__ = ["DistillInputs", "DistillOptions", "DistillOutputs", "DistillSchedule",
           "StudentShape", "shares_encoder"]
