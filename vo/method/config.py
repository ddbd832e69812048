"""Configuration of the struct2depth model (networks and training losses)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from vo.data.dataset import CLASSES

# Typical heights (metres) of the classes of vo.data.CLASSES, used only to set the *ratios* of the
# per-class height priors at initialisation (see ModelConfig.initial_height_priors).
TYPICAL_CLASS_HEIGHT_M = {
    "car": 1.5, "truck": 3.0, "bus": 3.2, "person": 1.7, "bicycle": 1.6, "motorcycle": 1.5,
    "other": 1.5,
}

MOTION_SCALING = {
    # (translation, rotation) multipliers on the motion networks' raw outputs
    "intended": (0.001, 0.01),  # what the original code meant to apply
    "original": (0.001, 0.001),  # what it applied (the scaling hit all six components)
}


class ConfigError(ValueError):
    """An invalid configuration: a model field, or a ``vo-train`` configuration (file, flag,
    resume), the one class for both (``vo.training.trainer.ConfigError`` and ``vo.training.train_config.ConfigError``
    are this class)."""


@dataclass
class ModelConfig:
    """Everything that defines a :class:`vo.method.model.Struct2Depth` and its training losses.

    Defaults are the original implementation's (REFERENCE.md), except ``motion_scaling`` which
    defaults to the intended rather than the buggy scaling, and ``size_prior`` which defaults to
    the paper's per-class priors rather than the code's single global scalar.

    ``size_prior_init`` is the prior of a car, in the code's units (``D_approx = f_y * prior /
    h``; the original's global scalar starts at 0.1). With ``size_prior="per_class"`` the other
    classes start at ``size_prior_init * height_c / height_car`` using
    :data:`TYPICAL_CLASS_HEIGHT_M`: depth is up to scale, so only the ratios between classes carry
    information at initialisation, and real-world height ratios are the best guess of them.
    """

    mode: str = "baseline"  # "baseline" | "motion"
    l1_weight: float = 0.85
    ssim_weight: float = 0.15
    smooth_weight: float = 0.04
    size_weight: float = 0.0005
    size_prior: str = "per_class"  # "per_class" (paper) | "global" (original code)
    size_prior_init: float = 0.1
    num_classes: int = len(CLASSES)
    scales: int = 4
    depth_upsampling: bool = True
    motion_scaling: str = "intended"  # "intended" | "original" | "custom"
    translation_scale: float | None = None  # only with motion_scaling="custom"
    rotation_scale: float | None = None
    rotation: str = "euler"  # "euler" (R = Rx Ry Rz, original) | "axis_angle"
    activation: str = "relu"  # decoder activation: "relu" (original) | "elu"
    object_warp: str = "double"  # "double" (paper: re-warp the ego-warped image) | "composed"
    # "none" (original) | "mean": the losses and predict_depth use depth / its per-image mean
    # (Wang et al. 2018), which takes the global scale out of the depth net's hands.
    depth_normalisation: str = "none"
    # None (PyTorch default: disparity ~5 at the start) | the disparity the heads' bias starts at
    initial_disparity: float | None = None
    mask_threshold: float = 0.5
    # monodepth2's auto-masking of pixels that the unwarped sources explain better (off: paper)
    auto_mask: bool = False
    # SC-SfMLearner's depth (geometry) consistency between frame k and its sources, weight
    # (0 = off: the paper); see vo.method.losses.depth_consistency_loss
    depth_consistency_weight: float = 0.0
    # monodepth2's M+S: the other camera of a rectified pair (known baseline, metres) as an
    # extra source of frame k's photometric loss. Needs depth_normalisation="none": the
    # baseline's length in a mean-normalised depth's unit is b / (the image's mean depth in
    # metres), which the normalisation takes away (see Struct2Depth._stereo_inputs)
    stereo: bool = False
    # the depth net's channel multiplier (vo.networks.DepthNet width): 1 = the paper's
    # ResNet-18 U-Net; below 1 a slimmer net of the same topology, e.g. 0.5 for the student
    # distilled from the shipped model (vo.training.distill). Stored in a checkpoint's config only when
    # not 1, so every older checkpoint and training run reads as width 1, as it was trained.
    depth_width: float = 1.0
    # the depth decoder's own channel multiplier (None: depth_width's): a full-width encoder
    # with a slimmer decoder, the student that keeps the teacher's encoder (vo.training.distill
    # --decoder-width). Stored only when set.
    depth_decoder_width: float | None = None
    class_names: tuple[str, ...] = field(default_factory=lambda: tuple(CLASSES))

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first invalid field."""
        self._check_choices()
        self._check_numbers()
        self._check_motion_scaling()
        self._check_switches()

    def _check_choices(self) -> None:
        choices = {
            "mode": ("baseline", "motion"), "size_prior": ("per_class", "global"),
            "motion_scaling": ("intended", "original", "custom"),
            "rotation": ("euler", "axis_angle"), "activation": ("relu", "elu"),
            "object_warp": ("double", "composed"),
            "depth_normalisation": ("none", "mean"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"ModelConfig.{name} must be one of {allowed}, "
                                  f"got {getattr(self, name)!r}")

    def _check_numbers(self) -> None:
        for name in ("l1_weight", "ssim_weight", "smooth_weight", "size_weight",
                     "depth_consistency_weight"):
            value = getattr(self, name)
            if (not isinstance(value, (int, float)) or isinstance(value, bool)
                    or not math.isfinite(value) or value < 0):  # NaN skipped every step
                raise ConfigError(f"ModelConfig.{name} must be a finite number >= 0, got "
                                  f"{value!r}")
        if (not isinstance(self.size_prior_init, (int, float))
                or not math.isfinite(self.size_prior_init) or self.size_prior_init <= 0):
            raise ConfigError(f"ModelConfig.size_prior_init must be > 0, got "
                              f"{self.size_prior_init!r}")
        if not isinstance(self.scales, int) or not 1 <= self.scales <= 4:
            raise ConfigError(f"ModelConfig.scales must be an integer in 1..4, got "
                              f"{self.scales!r}")
        if not isinstance(self.num_classes, int) or self.num_classes < 1:
            raise ConfigError(f"ModelConfig.num_classes must be a positive integer, got "
                              f"{self.num_classes!r}")
        self.class_names = tuple(self.class_names)
        if len(self.class_names) != self.num_classes:
            raise ConfigError(f"ModelConfig.class_names has {len(self.class_names)} names but "
                              f"num_classes is {self.num_classes}")

    def _check_motion_scaling(self) -> None:
        if self.motion_scaling == "custom":
            for name in ("translation_scale", "rotation_scale"):
                if (not isinstance(getattr(self, name), (int, float))
                        or not math.isfinite(getattr(self, name)) or getattr(self, name) <= 0):
                    raise ConfigError(f"ModelConfig.{name} must be set (a number) when "
                                      f"motion_scaling='custom'")
        elif self.translation_scale is not None or self.rotation_scale is not None:
            raise ConfigError("ModelConfig.translation_scale/rotation_scale are only used with "
                              f"motion_scaling='custom', got motion_scaling="
                              f"{self.motion_scaling!r}")

    def _check_switches(self) -> None:
        if self.initial_disparity is not None and (
                not isinstance(self.initial_disparity, (int, float))
                or not 0.01 < self.initial_disparity < 10.01):
            raise ConfigError(f"ModelConfig.initial_disparity must be None or a number in "
                              f"(0.01, 10.01), got {self.initial_disparity!r}")
        if not isinstance(self.auto_mask, bool):
            raise ConfigError(f"ModelConfig.auto_mask must be true or false, got "
                              f"{self.auto_mask!r}")
        if not isinstance(self.stereo, bool):
            raise ConfigError(f"ModelConfig.stereo must be true or false, got {self.stereo!r}")
        if self.stereo and self.depth_normalisation != "none":
            raise ConfigError(
                "ModelConfig.stereo needs depth_normalisation='none' (got "
                f"{self.depth_normalisation!r}): mean-normalised depth is in units of each "
                "image's mean depth, so the stereo baseline b metres is b / mean depth (m) in "
                "that unit, and the mean depth in metres is what the normalisation removes")
        if (not isinstance(self.depth_width, (int, float)) or isinstance(self.depth_width, bool)
                or not 0.0 < self.depth_width <= 1.0):
            raise ConfigError(f"ModelConfig.depth_width must be a number in (0, 1], got "
                              f"{self.depth_width!r}")
        self.depth_width = float(self.depth_width)
        w = self.depth_decoder_width
        if w is not None:
            if not isinstance(w, (int, float)) or isinstance(w, bool) or not 0.0 < w <= 1.0:
                raise ConfigError(f"ModelConfig.depth_decoder_width must be a number in (0, 1] "
                                  f"or null, got {w!r}")
            self.depth_decoder_width = float(w)
        if not 0.0 < self.mask_threshold < 1.0:
            raise ConfigError(f"ModelConfig.mask_threshold must be in (0, 1), got "
                              f"{self.mask_threshold!r}")

    @property
    def motion_scales(self) -> tuple[float, float]:
        """(translation, rotation) output multipliers of the motion networks."""
        if self.motion_scaling == "custom":
            return float(self.translation_scale), float(self.rotation_scale)
        return MOTION_SCALING[self.motion_scaling]

    def initial_height_priors(self) -> list[float]:
        """Initial values of the height priors: one per class, or a single global one."""
        if self.size_prior == "global":
            return [float(self.size_prior_init)]
        car = TYPICAL_CLASS_HEIGHT_M["car"]
        return [float(self.size_prior_init) * TYPICAL_CLASS_HEIGHT_M.get(name, car) / car
                for name in self.class_names]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict (tuples become lists)."""
        d = asdict(self)
        d["class_names"] = list(self.class_names)
        if d["depth_width"] == 1.0:  # the full-width net: configs as before the field existed
            del d["depth_width"]
        if d["depth_decoder_width"] is None:
            del d["depth_decoder_width"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (they usually are typos)."""
        if not isinstance(d, dict):
            raise ConfigError(f"model configuration must be a mapping, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown model configuration keys {unknown}; known: "
                              f"{sorted(known)}")
        return cls(**d)
