"""Training triplets ``(I_k-1, I_k, I_k+1)`` as torch tensors."""

from __future__ import annotations

import math
import random
from collections.abc import Sequence as Seq

import numpy as np
import torch
from torch.utils.data import Dataset

from vo.data.instances import align_triplet_ids, keep_common_ids, renumber
from vo.data.kitti import Sequence
from vo.data.preprocess import Preprocess, flip_intrinsics

CLASSES: tuple[str, ...] = ("car", "truck", "bus", "person", "bicycle", "motorcycle", "other")
CLASS_INDEX = {name: i for i, name in enumerate(CLASSES)}


def class_index(name: str) -> int:
    """Class id of a class name; unknown names map to ``other``."""
    return CLASS_INDEX.get(name, CLASS_INDEX["other"])


def color_jitter(images: torch.Tensor, rng: random.Random) -> torch.Tensor:
    """struct2depth's photometric augmentation, the same draw for all frames of a triplet.

    Brightness +-0.1, contrast and saturation in [0.85, 1.15], hue +-0.1 (of a full turn),
    each applied with probability 0.5. ``images``: (F, 3, H, W) in [0, 1].
    """
    out = images
    if rng.random() < 0.5:
        out = out + rng.uniform(-0.1, 0.1)
    if rng.random() < 0.5:
        c = rng.uniform(0.85, 1.15)
        mean = out.mean(dim=(1, 2, 3), keepdim=True)
        out = (out - mean) * c + mean
    if rng.random() < 0.5:
        s = rng.uniform(0.85, 1.15)
        gray = (0.299 * out[:, 0:1] + 0.587 * out[:, 1:2] + 0.114 * out[:, 2:3])
        out = (out - gray) * s + gray
    if rng.random() < 0.5:
        # Hue: rotate the chroma plane of YIQ by the angle of the shift.
        theta = rng.uniform(-0.1, 0.1) * 2 * math.pi
        to_yiq = torch.tensor([[0.299, 0.587, 0.114],
                               [0.596, -0.274, -0.322],
                               [0.211, -0.523, 0.312]], dtype=out.dtype)
        cos, sin = math.cos(theta), math.sin(theta)
        rot = torch.tensor([[1, 0, 0], [0, cos, -sin], [0, sin, cos]], dtype=out.dtype)
        m = torch.linalg.inv(to_yiq) @ rot @ to_yiq
        out = torch.einsum("ij,fjhw->fihw", m, out)
    return out.clamp(0.0, 1.0)


def augment_triplet(images: torch.Tensor, masks: torch.Tensor, K: np.ndarray,
                    depth: torch.Tensor | None, seed: int, epoch: int, index: int):
    """struct2depth's augmentation of one triplet: colour jitter, then a horizontal flip with
    p = 0.5 that mirrors masks, depth and the principal point. The draw depends only on
    (seed, epoch, index), so every reader augments a given triplet identically."""
    rng = random.Random(hash((seed, epoch, index)) & 0xFFFFFFFF)
    images = color_jitter(images, rng)
    if rng.random() < 0.5:
        images = images.flip(-1)
        masks = masks.flip(-1)
        if depth is not None:
            depth = depth.flip(-1)
        K = flip_intrinsics(K, images.shape[-1])
    return images, masks, K, depth


class TripletDataset(Dataset):
    """Every triplet of consecutive frames of the given sequences, at the network size.

    Each item is a dict of tensors:
      ``images`` float32 (3, 3, H, W) frames (k-1, k, k+1) in [0, 1];
      ``K`` float32 (3, 3) at the network size (mirrored with the image when flipped);
      ``masks`` int64 (3, H, W) instance ids aligned across the triplet and renumbered 1..M
      (0 = background; all zeros when the sequence has no masks);
      ``instance_classes`` int64 (max_instances,) class id (``CLASSES``) of instance j+1, -1 pad;
      ``index`` int64 (); ``depth_gt`` float32 (1, H, W) of the middle frame when the sequence
      has ``depth_2`` (metres, 0 = none), when ``with_depth``.

    ``id_alignment``: ``"iou"`` (struct2depth's greedy IoU matching, the default) or ``"ids"``
    (trust ids that are stable across the sequence, e.g. synthetic ground truth).
    """

    def __init__(self, sequences: Seq[Sequence], size: tuple[int, int] = (416, 128),
                 augment: bool = False, max_instances: int = 8, seed: int = 8964,
                 id_alignment: str = "iou", with_depth: bool = False,
                 box: tuple[int, int, int, int] | None = None):
        if not sequences:
            raise ValueError("TripletDataset needs at least one sequence")
        if id_alignment not in ("iou", "ids"):
            raise ValueError(f"id_alignment must be 'iou' or 'ids', got {id_alignment!r}")
        self.sequences = list(sequences)
        self.size = tuple(size)
        self.augment = augment
        self.max_instances = max_instances
        self.seed = seed
        self.id_alignment = id_alignment
        self.with_depth = with_depth
        self.epoch = 0
        self.pre = []
        self.items: list[tuple[int, int]] = []
        for si, seq in enumerate(self.sequences):
            if len(seq) < 3:
                raise ValueError(f"{seq.path}: {len(seq)} frames; a triplet needs at least 3")
            self.pre.append(Preprocess(self.size, seq.native_size, box))
            self.items.extend((si, k) for k in range(1, len(seq) - 1))
        self.class_maps = [
            {i: class_index(c) for i, c in seq.class_map.items()} for seq in self.sequences
        ]

    def set_epoch(self, epoch: int) -> None:
        """Reseed augmentation per epoch (deterministic given seed, epoch and index)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        si, k = self.items[index]
        seq, pre = self.sequences[si], self.pre[si]
        frames = [pre.image(seq.read_image(j)) for j in (k - 1, k, k + 1)]
        images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0
        K = pre.K(seq.K_native)
        w, h = self.size
        if seq.has_masks:
            raw = [pre.mask(seq.read_mask(j)) for j in (k - 1, k, k + 1)]
            aligned = align_triplet_ids(raw) if self.id_alignment == "iou" else keep_common_ids(raw)
            masks, classes, _ = renumber(aligned, self.class_maps[si], self.max_instances)
        else:
            masks = np.zeros((3, h, w), dtype=np.int64)
            classes = np.full(self.max_instances, -1, dtype=np.int64)
        masks_t = torch.from_numpy(masks)
        depth = None
        if self.with_depth and seq.has_depth:
            depth = torch.from_numpy(pre.depth(seq.read_depth(k))).float()[None]

        if self.augment:
            images, masks_t, K, depth = augment_triplet(images, masks_t, K, depth, self.seed,
                                                        self.epoch, index)

        item = {
            "images": images.contiguous(),
            "K": torch.from_numpy(K).float(),
            "masks": masks_t.contiguous(),
            "instance_classes": torch.from_numpy(classes),
            "index": torch.tensor(index, dtype=torch.int64),
        }
        if depth is not None:
            item["depth_gt"] = depth.contiguous()
        return item
