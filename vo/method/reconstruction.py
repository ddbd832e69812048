"""Object motions and the reconstruction of the middle frame that uses them (struct2depth
Sec. 3.1); :mod:`vo.method.model` wires them into the loss.

Object motions (semantics used throughout :mod:`vo.method.model` and here): for instance ``j``
and source ``s``, ``O_s`` (4x4) maps a point of the object at time ``k``, in camera-``k``
coordinates, to where that point is at time ``s``, still in camera-``k`` coordinates (the motion
of the object from ``k`` to ``s`` as seen from a camera fixed at pose ``k``). The source camera
then sees the point at ``T_s_k @ O_s @ X``, so ``T_s_k @ O_s`` is the transform that
reconstructs the object's pixels. The object net's two 6-vectors are read like the ego net's (as
the motion of a camera relative to the object): vector 0 gives ``O_k-1`` and vector 1 gives
``inv(O_k+1)``. :func:`object_motions_in_camera_frames` converts ``O`` into the run
directory's ``M_k``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from vo.method.geometry import compose, inverse_warp_pixels, invert

__all__ = [
    "ObjectMotions",
    "ObjectPixels",
    "object_motions_in_camera_frames",
    "reconstruct_middle",
]


class ObjectMotions(NamedTuple):
    """Per-instance object motions of a batch of triplets.

    transforms (B, M, 2, 4, 4): ``[O_k-1, O_k+1]`` per instance (module docstring), identity
    where the instance is absent; ids (M,) the instance ids, column ``j`` is id ``ids[j]``;
    present (B, M) bool: the instance is in the middle frame of that sample.
    """

    transforms: torch.Tensor
    ids: torch.Tensor
    present: torch.Tensor



def object_motions_in_camera_frames(object_transforms: torch.Tensor,
                                    ego: torch.Tensor) -> torch.Tensor:
    """Convert ``[O_k-1, O_k+1]`` into the run directory's per-pair object motions.

    object_transforms (..., 2, 4, 4) as returned in :class:`ObjectMotions`; ego (..., 2, 4, 4)
    ``[T_k-1_k, T_k_k+1]`` (same leading dims, or one fewer: broadcast over instances).
    Returns (..., 2, 4, 4) ``[M_k-1, M_k]`` where ``M_i`` moves a point of the object at time
    ``i`` to its position at time ``i+1``, both in camera-``i`` coordinates
    (docs/run-directory.md):
    ``M_k = O_k+1`` and ``M_k-1 = T_k-1_k @ inv(O_k-1) @ T_k_k-1``.
    """
    if object_transforms.shape[-3:] != (2, 4, 4) or ego.shape[-3:] != (2, 4, 4):
        raise ValueError(f"expected (..., 2, 4, 4) tensors, got {tuple(object_transforms.shape)}"
                         f" and {tuple(ego.shape)}")
    if ego.dim() == object_transforms.dim() - 1:
        ego = ego.unsqueeze(-4)
    ego = ego.expand_as(object_transforms)
    lead = object_transforms.shape[:-3]
    O = object_transforms.reshape(-1, 2, 4, 4)
    E = ego.reshape(-1, 2, 4, 4)
    T_km1_k = E[:, 0]
    m_prev = compose(compose(T_km1_k, invert(O[:, 0])), invert(T_km1_k))
    return torch.stack([m_prev, O[:, 1]], dim=1).view(*lead, 2, 4, 4)


@dataclass(frozen=True)
class ObjectPixels:
    """The objects of a batch's middle frames, for :func:`reconstruct_middle`: transforms
    (N, 2, 4, 4) ``[O_k-1, O_k+1]``; masks (N, H, W) middle-frame masks; batch_index (N,) the
    sample of each object."""

    transforms: torch.Tensor
    masks: torch.Tensor
    batch_index: torch.Tensor


def reconstruct_middle(
    sources: torch.Tensor,
    ego_warped: torch.Tensor,
    background: torch.Tensor,
    depth: torch.Tensor,
    T_src_tgt: torch.Tensor,
    K: torch.Tensor,
    objects: ObjectPixels,
    object_warp: str = "double",
) -> torch.Tensor:
    """Compose the reconstruction of the middle frame from each source (struct2depth Sec. 3.1).

    Background pixels come from the ego-warped source; the pixels of object ``n`` (its mask in
    the middle frame) from warping with the object's motion: ``object_warp="double"`` (the
    paper) warps the *ego-warped* image again with ``O_s`` using the middle depth;
    ``"composed"`` warps the source once with ``T_s_k @ O_s`` (exact for rigid objects, where
    the double warp reads the intermediate image at the depth of whatever is there).

    sources, ego_warped (B, 2, 3, H, W) for sources (k-1, k+1); background (B, 2, 1, H, W) 0/1;
    depth (B, 1, H, W) middle depth; T_src_tgt (B, 2, 4, 4) ``[T_k-1_k, T_k+1_k]``; K (B, 3, 3);
    objects (:class:`ObjectPixels`) the objects' motions, masks and samples. Returns
    (B, 2, 3, H, W).
    """
    B, S, C, H, W = sources.shape
    if object_warp not in ("double", "composed"):
        raise ValueError(f"object_warp must be 'double' or 'composed', got {object_warp!r}")
    object_transforms, object_masks = objects.transforms, objects.masks
    N = object_transforms.shape[0]
    if N == 0:
        return ego_warped * background
    idx = objects.batch_index
    # Instance masks of one middle frame are disjoint: every object pixel has one motion.
    # Warping only those pixels costs in proportion to the objects' area, not N full images.
    numbers = torch.arange(1, N + 1, device=idx.device, dtype=torch.long)
    labels = torch.zeros(B, H * W, dtype=torch.long, device=idx.device).index_add(
        0, idx, object_masks.reshape(N, H * W).long() * numbers[:, None])
    b_pix, q_pix = (labels > 0).nonzero(as_tuple=True)
    n_pix = labels[b_pix, q_pix] - 1
    image = ego_warped if object_warp == "double" else sources
    batch_index, transforms = [], []
    for s in range(S):
        batch_index.append(b_pix * S + s)
        T = object_transforms[n_pix, s]
        transforms.append(T if object_warp == "double" else T_src_tgt[b_pix, s] @ T)
    batch_index = torch.cat(batch_index)
    pixel_index = q_pix.repeat(S)
    values = inverse_warp_pixels(
        image.reshape(B * S, C, H, W), depth.repeat_interleave(S, 0), batch_index, pixel_index,
        torch.cat(transforms), K.repeat_interleave(S, 0))  # S*P, C
    recon = (ego_warped * background).reshape(B * S, C, H * W).transpose(1, 2)
    recon = recon.index_put((batch_index, pixel_index), values)
    return recon.transpose(1, 2).reshape(B, S, C, H, W)
