"""Off-the-shelf instance segmentation of a sequence into our mask layout.

A segmenter is anything with ``predict(image) -> list[(mask, class_name, score)]``:
``image`` uint8 (H, W, 3) RGB, ``mask`` bool (H, W), ``class_name`` in the segmenter's own
vocabulary (mapped with :func:`vo.data.masks_import.canonical_class`; non-movable classes are
dropped), ``score`` in [0, 1]. The seed paper used Mask R-CNN; :class:`TorchvisionMaskRCNN`
wraps torchvision's COCO model when torchvision and local weights are installed. Instances of
consecutive frames are linked by greedy IoU so ids are stable across the sequence.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

import numpy as np

from vo.data.masks_import import canonical_class, link_instances, mask_dir_of, write_masks

#: COCO category ids of torchvision's detection models -> names (movable classes only).
COCO_MOVABLE = {1: "person", 2: "bicycle", 3: "car", 4: "motorcycle", 6: "bus", 8: "truck"}
ENV_WEIGHTS = "VO_MASKRCNN_WEIGHTS"
INSTALL_HINT = (
    "no instance segmenter available. Install torchvision (pip install torchvision, matching "
    "your torch) and put COCO Mask R-CNN weights on this machine, e.g. "
    "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth from the torchvision model zoo, then pass "
    "--model PATH (or set VO_MASKRCNN_WEIGHTS). Alternatively run any segmenter elsewhere and "
    "bring its output with `vo-prep import-masks` (PNGs of instance ids + classes.json, or "
    "COCO JSON with RLE/polygons).")


class SegmenterUnavailable(RuntimeError):
    """No usable segmenter on this machine; the message says what to install."""


class Segmenter(Protocol):
    def predict(self, image: np.ndarray) -> list[tuple[np.ndarray, str, float]]:
        """uint8 (H, W, 3) RGB -> [(bool mask (H, W), class name, score)]."""
        ...


class TorchvisionMaskRCNN:
    """torchvision's ``maskrcnn_resnet50_fpn`` (or ``_v2``) with weights from a local file.

    Weights load with ``torch.load(weights_only=True)`` (or safetensors); nothing is downloaded.
    Masks are the model's soft masks thresholded at ``mask_threshold``.
    """

    def __init__(self, weights: str | os.PathLike, device: str = "cpu",
                 mask_threshold: float = 0.5, v2: bool | None = None):
        try:
            import torch
            from torchvision.models import detection
        except ImportError as exc:
            raise SegmenterUnavailable(f"torchvision is not importable ({exc}); " + INSTALL_HINT
                                       ) from None
        path = Path(weights).expanduser()
        if not path.is_file():
            raise SegmenterUnavailable(f"{path}: weights file not found; " + INSTALL_HINT)
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
        if v2 is None:
            v2 = "v2" in path.name
        build = detection.maskrcnn_resnet50_fpn_v2 if v2 else detection.maskrcnn_resnet50_fpn
        model = build(weights=None, weights_backbone=None, num_classes=91)
        missing, unexpected = model.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise SegmenterUnavailable(
                f"{path}: not COCO Mask R-CNN weights for {build.__name__} "
                f"({len(missing)} missing, {len(unexpected)} unexpected keys)")
        self.model = model.eval().to(device)
        self.device = device
        self.mask_threshold = mask_threshold
        self.torch = torch

    def predict(self, image: np.ndarray) -> list[tuple[np.ndarray, str, float]]:
        t = self.torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0
        with self.torch.no_grad():
            out = self.model([t.to(self.device)])[0]
        result = []
        for m, label, score in zip(out["masks"], out["labels"], out["scores"]):
            name = COCO_MOVABLE.get(int(label))
            if name is None:
                continue
            result.append(((m[0] >= self.mask_threshold).cpu().numpy(), name, float(score)))
        return result


def load_segmenter(model: str | None = None, device: str = "cpu") -> Segmenter:
    """The segmenter for ``--model``.

    ``model`` is a weights file for :class:`TorchvisionMaskRCNN` (default
    ``$VO_MASKRCNN_WEIGHTS``), or ``package.module:factory`` naming an importable callable that
    returns an object with ``predict`` (a plug-in for any other segmenter). Raises
    :class:`SegmenterUnavailable` with what to install when none can be built.
    """
    model = model or os.environ.get(ENV_WEIGHTS)
    if not model:
        raise SegmenterUnavailable(INSTALL_HINT)
    if ":" in model and not Path(model).expanduser().exists():
        import importlib

        module_name, _, attr = model.partition(":")
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as exc:
            raise SegmenterUnavailable(f"cannot import segmenter factory {model!r} ({exc})"
                                       ) from None
        seg = factory()
        if not callable(getattr(seg, "predict", None)):
            raise SegmenterUnavailable(f"{model!r} returned {type(seg).__name__}, which has no "
                                       f"predict(image) method")
        return seg
    return TorchvisionMaskRCNN(model, device=device)


def segment_sequence(sequence, segmenter: Segmenter, score_threshold: float = 0.5,
                     min_pixels: int = 20, progress=None) -> dict:
    """Run ``segmenter`` on every frame, keep movable classes above ``score_threshold`` and
    ``min_pixels``, link ids across frames by IoU, and write the sequence's masks
    (``mask_dir``, uint16 PNGs + classes.json). Returns a summary."""
    w, h = sequence.native_size
    per_frame = []
    for i in range(len(sequence)):
        image = sequence.read_image(i)
        insts = []
        for mask, name, score in segmenter.predict(image):
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (h, w):
                raise ValueError(f"segmenter returned a {mask.shape} mask for a {h}x{w} frame")
            cls = canonical_class(name)
            if cls is None or score < score_threshold or np.count_nonzero(mask) < min_pixels:
                continue
            insts.append((float(score), mask, cls))
        insts.sort(key=lambda x: -x[0])  # higher scores claim overlapping pixels
        per_frame.append([(m, c) for _, m, c in insts])
        if progress is not None:
            progress(i + 1, len(sequence))
    masks, classes = link_instances(per_frame, (h, w))
    out_dir = mask_dir_of(sequence)
    write_masks(out_dir, list(sequence.frame_names), masks, classes)
    return {"frames": len(masks), "instances": len(classes), "mask_dir": str(out_dir),
            "classes": sorted(set(classes.values()))}
