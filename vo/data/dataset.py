"""Training triplets ``(I_k-1, I_k, I_k+1)`` as torch tensors."""

from __future__ import annotations

import math
import random
from collections.abc import Sequence as Seq
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import ConcatDataset, Dataset

from vo.data.instances import ID_ALIGNMENTS, align_triplet, renumber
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


def randomise_domain(images: torch.Tensor, rng: random.Random) -> torch.Tensor:
    """Domain randomisation towards real cameras (not in struct2depth; for synthetic training).

    Each with its own probability, the same draw for the three frames: gray (p = 0.5: KITTI's
    odometry cameras 0/1 are gray, the rendered streets colour), exposure as a gamma in
    [0.6, 1.6] with a gain in [0.7, 1.3] (p = 0.5), a Gaussian blur of sigma 0.4-1.2 px
    (p = 0.3: real optics and motion blur; renders are sharp), sensor noise of std 0.005-0.03
    (p = 0.3). ``images``: (F, 3, H, W) in [0, 1].
    """
    out = images
    if rng.random() < 0.5:
        gray = 0.299 * out[:, 0:1] + 0.587 * out[:, 1:2] + 0.114 * out[:, 2:3]
        out = gray.expand_as(out)
    if rng.random() < 0.5:
        gamma, gain = rng.uniform(0.6, 1.6), rng.uniform(0.7, 1.3)
        out = (out.clamp_min(0.0) ** gamma) * gain
    if rng.random() < 0.3:
        sigma = rng.uniform(0.4, 1.2)
        radius = max(1, math.ceil(2 * sigma))
        x = torch.arange(-radius, radius + 1, dtype=out.dtype)
        k = torch.exp(-x * x / (2 * sigma * sigma))
        k = k / k.sum()
        F_, C, H, W = out.shape
        flat = out.reshape(F_ * C, 1, H, W)
        flat = torch.nn.functional.pad(flat, (radius, radius, 0, 0), mode="replicate")
        flat = torch.nn.functional.conv2d(flat, k.view(1, 1, 1, -1))
        flat = torch.nn.functional.pad(flat, (0, 0, radius, radius), mode="replicate")
        flat = torch.nn.functional.conv2d(flat, k.view(1, 1, -1, 1))
        out = flat.reshape(F_, C, H, W)
    if rng.random() < 0.3:
        std = rng.uniform(0.005, 0.03)
        gen = torch.Generator().manual_seed(rng.randrange(1 << 31))
        out = out + std * torch.randn(out.shape, generator=gen, dtype=out.dtype)
    return out.clamp(0.0, 1.0).contiguous()


def mirror_transform(T) -> object:
    """The motion seen in the horizontally flipped image: ``F T F`` with ``F = diag(-1,1,1,1)``.

    Works on numpy arrays and tensors of shape (..., 4, 4)."""
    sign = [-1.0, 1.0, 1.0, 1.0]
    if isinstance(T, torch.Tensor):
        f = torch.tensor(sign, dtype=T.dtype, device=T.device)
    else:
        f = np.asarray(sign, dtype=T.dtype)
    return T * f[:, None] * f[None, :]


def augment_triplet(images: torch.Tensor, masks: torch.Tensor, K: np.ndarray,
                    depth: torch.Tensor | None, seed: int, epoch: int, index: int,
                    domain_randomisation: bool = False):
    """struct2depth's augmentation of one triplet: colour jitter, then a horizontal flip with
    p = 0.5 that mirrors masks, depth and the principal point (and, with
    ``domain_randomisation``, :func:`randomise_domain` after the jitter). The draw depends only
    on (seed, epoch, index), so every reader augments a given triplet identically.
    Returns ``(images, masks, K, depth, flipped)``."""
    rng = random.Random(hash((seed, epoch, index)) & 0xFFFFFFFF)
    images = color_jitter(images, rng)
    flipped = rng.random() < 0.5
    if flipped:
        images = images.flip(-1)
        masks = masks.flip(-1)
        if depth is not None:
            depth = depth.flip(-1)
        K = flip_intrinsics(K, images.shape[-1])
    if domain_randomisation:
        images = randomise_domain(images, rng)
    return images, masks, K, depth, flipped


@dataclass(frozen=True)
class TripletOptions:
    """What :class:`TripletDataset` makes of its sequences (every field as its docstring says)."""

    #: network input (W, H)
    size: tuple[int, int] = (416, 128)
    augment: bool = False
    max_instances: int = 8
    seed: int = 8964
    #: iou | ids (:func:`vo.data.instances.align_triplet`); None: iou (the format's default,
    #: :func:`vo.data.formats.build_training_dataset`: ids for strips)
    id_alignment: str | None = None
    with_depth: bool = False
    #: crop (x0, y0, x1, y1) of the native frames before resizing
    box: tuple[int, int, int, int] | None = None
    with_gt: bool = False
    domain_randomisation: bool = False
    stereo: bool = False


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

    ``with_gt`` adds the ground truth the supervised losses use (:mod:`vo.method.supervision`), with
    the same keys for every item so that batches of sequences with and without it collate:
    ``depth_gt`` (1, H, W, zeros where unknown), ``ego_gt`` float32 (2, 4, 4)
    ``[T_k-1_k, T_k_k+1]`` from the poses, ``gt_valid`` bool (): the sequence has both dense
    depth and poses (synthetic data: without depth the metric translation has no unit the
    network's can be matched to), ``objects_gt`` float32 (max_instances, 2, 4, 4)
    ``[O_k-1, O_k+1]`` of instance j+1 (:mod:`vo.method.model`'s semantics) from ``objects.txt`` and
    ``objects_gt_valid`` bool (max_instances,). Flipped triplets get mirrored motions.

    ``stereo`` adds the other camera of the sequence's rectified pair at frame k (monodepth2's
    M+S training; ``model.stereo``), with the same keys for every item: ``stereo_image``
    float32 (3, H, W), ``T_stereo`` float32 (4, 4) ``T_partner_this`` in metres (the
    sequence's ``stereo_partner()``; identity without one) and ``stereo_valid`` bool ().
    The partner gets the triplet's augmentation draw; a flip mirrors ``T_stereo`` too.

    ``id_alignment``: ``"iou"`` (struct2depth's greedy IoU matching, the default) or ``"ids"``
    (trust ids that are stable across the sequence, e.g. synthetic ground truth).

    All of these are fields of ``options`` (:class:`TripletOptions`; None: its defaults).
    """

    def __init__(self, sequences: Seq[Sequence], options: TripletOptions | None = None):
        o = options if options is not None else TripletOptions()
        size, augment, max_instances, seed = o.size, o.augment, o.max_instances, o.seed
        id_alignment = o.id_alignment if o.id_alignment is not None else "iou"
        with_depth, with_gt, box = o.with_depth, o.with_gt, o.box
        domain_randomisation, stereo = o.domain_randomisation, o.stereo
        if not sequences:
            raise ValueError("TripletDataset needs at least one sequence")
        if id_alignment not in ID_ALIGNMENTS:
            raise ValueError(f"id_alignment must be 'iou' or 'ids', got {id_alignment!r}")
        self.sequences = list(sequences)
        self.size = tuple(size)
        self.augment = augment
        self.max_instances = max_instances
        self.seed = seed
        self.id_alignment = id_alignment
        self.with_depth = with_depth or with_gt
        self.with_gt = with_gt
        self.domain_randomisation = domain_randomisation
        self.stereo = stereo
        # (partner sequence, T_partner_this) of each sequence, or None
        self.partners = [self._partner_of(seq) if stereo else None for seq in sequences]
        self._object_poses: dict[int, dict[tuple[int, int], np.ndarray]] = {}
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

    @staticmethod
    def _partner_of(seq):
        find = getattr(seq, "stereo_partner", None)
        return find() if find is not None else None

    def set_epoch(self, epoch: int) -> None:
        """Reseed augmentation per epoch (deterministic given seed, epoch and index)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        si, k = self.items[index]
        seq, pre = self.sequences[si], self.pre[si]
        frames = [pre.image(seq.read_image(j, keep_gray=True)) for j in (k - 1, k, k + 1)]
        images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0
        K = pre.K(seq.K_native)
        w, h = self.size
        if seq.has_masks:
            raw = [pre.mask(seq.read_mask(j)) for j in (k - 1, k, k + 1)]
            aligned = align_triplet(raw, self.id_alignment)
            masks, classes, order = renumber(aligned, self.class_maps[si], self.max_instances)
        else:
            masks = np.zeros((3, h, w), dtype=np.int64)
            classes = np.full(self.max_instances, -1, dtype=np.int64)
            order = []
        masks_t = torch.from_numpy(masks)
        depth = None
        if self.with_depth and seq.has_depth:
            depth = torch.from_numpy(pre.depth(seq.read_depth(k))).float()[None]

        if self.with_gt and depth is None:
            depth = torch.zeros(1, h, w)
        partner = self.partners[si] if self.stereo else None
        if partner is not None:
            # the partner rides along as a fourth frame: one augmentation draw for all
            other = torch.from_numpy(pre.image(partner[0].read_image(k, keep_gray=True)))
            images = torch.cat([images, other.permute(2, 0, 1).float()[None] / 255.0])
        flipped = False
        if self.augment:
            images, masks_t, K, depth, flipped = augment_triplet(
                images, masks_t, K, depth, self.seed, self.epoch, index,
                self.domain_randomisation)
        stereo = {}
        if self.stereo:
            T = partner[1] if partner is not None else np.eye(4)
            if flipped:
                T = mirror_transform(T)
            stereo = {"stereo_image": (images[3] if partner is not None
                                       else torch.zeros(3, h, w)).contiguous(),
                      "T_stereo": torch.from_numpy(np.asarray(T)).float(),
                      "stereo_valid": torch.tensor(partner is not None)}
            images = images[:3]

        item = {
            "images": images.contiguous(),
            "K": torch.from_numpy(K).float(),
            "masks": masks_t.contiguous(),
            "instance_classes": torch.from_numpy(classes),
            "index": torch.tensor(index, dtype=torch.int64),
        }
        if depth is not None:
            item["depth_gt"] = depth.contiguous()
        if self.with_gt:
            item.update(self._ground_truth(si, k, order, flipped))
        item.update(stereo)
        return item

    def _ground_truth(self, si: int, k: int, order: list[int], flipped: bool) -> dict:
        """Ego and object motions of triplet ``k`` of sequence ``si`` (see the class docstring)."""
        seq = self.sequences[si]
        eye = np.eye(4)
        ego = np.stack([eye, eye])
        valid = bool(seq.has_depth and seq.poses is not None)
        objects = np.tile(eye, (self.max_instances, 2, 1, 1))
        obj_valid = np.zeros(self.max_instances, dtype=bool)
        if seq.poses is not None:
            P = seq.poses
            ego = np.stack([np.linalg.inv(P[k - 1]) @ P[k], np.linalg.inv(P[k]) @ P[k + 1]])
            poses = self._objects_of(si)
            T_k_w = np.linalg.inv(P[k])
            for j, oid in enumerate(order[:self.max_instances]):
                T = [poses.get((f, int(oid))) for f in (k - 1, k, k + 1)]
                if any(t is None for t in T):
                    continue
                inv_k = np.linalg.inv(T[1])
                # O_s = T_k_w T_w_o(s) inv(T_w_o(k)) T_w_k: the object's motion from k to s,
                # seen from the camera fixed at pose k
                objects[j] = [T_k_w @ T[s] @ inv_k @ P[k] for s in (0, 2)]
                obj_valid[j] = valid
        if flipped:
            ego, objects = mirror_transform(ego), mirror_transform(objects)
        return {"ego_gt": torch.from_numpy(ego).float(),
                "gt_valid": torch.tensor(valid),
                "objects_gt": torch.from_numpy(objects).float(),
                "objects_gt_valid": torch.from_numpy(obj_valid)}

    def _objects_of(self, si: int) -> dict[tuple[int, int], np.ndarray]:
        """{(frame, id): T_w_o} of sequence ``si`` (empty without ``objects.txt``), read once."""
        if si not in self._object_poses:
            objs = self.sequences[si].objects() or []
            self._object_poses[si] = {(o.frame, o.id): o.T_w_o for o in objs}
        return self._object_poses[si]


class RepeatedDataset(Dataset):
    """``base`` ``repeat`` times over (oversampling one source of a mix): item
    ``copy * len(base) + j`` is ``base[j]`` read at epoch ``epoch * repeat + copy``, so each
    copy of a triplet gets its own augmentation draw (``TripletDataset`` seeds it by
    (seed, epoch, index)) and the draws stay deterministic."""

    def __init__(self, base: Dataset, repeat: int):
        if not isinstance(repeat, int) or isinstance(repeat, bool) or repeat < 1:
            raise ValueError(f"repeat must be an int >= 1, got {repeat!r}")
        if len(base) == 0:
            raise ValueError("RepeatedDataset needs a non-empty dataset")
        self.base, self.repeat, self.epoch = base, repeat, 0
        self.sequences = list(getattr(base, "sequences", []))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.base) * self.repeat

    def __getitem__(self, index: int):
        copy, j = divmod(int(index), len(self.base))
        if not 0 <= copy < self.repeat:
            raise IndexError(f"index {index} out of range for {len(self)} items")
        if hasattr(self.base, "set_epoch"):
            self.base.set_epoch(self.epoch * self.repeat + copy)
        return self.base[j]


class MixedDataset(ConcatDataset):
    """Training triplets of several sources (``data`` and ``data.mix`` of a ``vo-train``
    config), one after the other (torch's ConcatDataset) with :meth:`set_epoch` passed to
    each. Items must carry the same keys and shapes (one network size, and ``with_gt`` for
    all or none, so that sources without ground truth collate with ``gt_valid`` false).

    ``names``: one label per source (for messages); ``sequences``: every source's sequences.
    """

    def __init__(self, parts: list[Dataset], names: list[str] | None = None):
        super().__init__(parts)
        self.names = list(names) if names is not None else [f"source {i}" for i in
                                                             range(len(parts))]
        self.sequences = [s for p in parts for s in getattr(p, "sequences", [])]

    def set_epoch(self, epoch: int) -> None:
        for part in self.datasets:
            if hasattr(part, "set_epoch"):
                part.set_epoch(epoch)

    def summary(self) -> str:
        """``name: N triplets (P %)`` per source, for the training log."""
        total = len(self)
        return "; ".join(f"{n}: {len(p)} triplets ({100.0 * len(p) / total:.1f} %)"
                         for n, p in zip(self.names, self.datasets))
