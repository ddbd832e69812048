"""Synthetic street world with exact ground truth, written in the KITTI layout (``vo-synth``).

See :mod:`vo.synth.writer` for the file layout, :mod:`vo.synth.world` and
:mod:`vo.synth.trajectory` for the world and its coordinate frames,
:mod:`vo.synth.render` for the ray caster, and ``docs/synth.md``.
"""

from .cli import main
from .writer import (
    DEMO_NAME,
    DEMO_RECIPE,
    GENERATOR_VERSION,
    SCENARIOS,
    SequenceExistsError,
    SynthError,
    ensure_demo,
    generate,
    kitti_intrinsics,
    parse_size,
)

__all__ = [
    "DEMO_NAME",
    "DEMO_RECIPE",
    "GENERATOR_VERSION",
    "SCENARIOS",
    "SequenceExistsError",
    "SynthError",
    "ensure_demo",
    "generate",
    "kitti_intrinsics",
    "main",
    "parse_size",
]
