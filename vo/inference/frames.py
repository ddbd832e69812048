"""The frames a run streams through the networks: the preprocessed frames and each frame's depth
(:class:`FrameSource`), the triplet batches (:func:`triplet_batch`) and what the model is asked
of each (:class:`TripletPredictor`, :func:`predict`)."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from vo.data.preprocess import Preprocess

#: instance slots of a triplet batch in motion modes
MAX_INSTANCES = 8


class TripletPredictor:
    """Everything vo-run asks of the model for one batch of triplets.

    ``depth_mid`` given (plain runs: every frame's depth is computed once, outside): only the
    motions. None (refinement, where the weights change per triplet): the adapted weights'
    depth of the triplet's frames in ``depth_slots`` as well (the middle one always; the run
    needs the others only at its ends: ``depth`` is (B, 3, 1, H, W) with NaN in the slots not
    computed), with the raw middle disparity (``disparity``, what the collapse guard reads)
    and the middle inverse depth in the translations' unit (``inverse_depth``, what the
    small-motion test reads). :meth:`motion` is the ego-motion alone (what
    :meth:`vo.inference.refine.Refiner.refine_and_predict` needs of the unrefined weights).
    """

    def __init__(self, use_masks: bool, depth_slots: tuple[int, ...] = (0, 1, 2)):
        if 1 not in depth_slots or not set(depth_slots) <= {0, 1, 2}:
            raise ValueError(f"depth_slots must hold the middle slot 1 and only 0-2, got "
                             f"{depth_slots!r}")
        self.use_masks = use_masks
        self.depth_slots = tuple(sorted(set(depth_slots)))

    def slots(self, depth_slots: tuple[int, ...]) -> TripletPredictor:
        """This predictor computing the depth of ``depth_slots`` only."""
        return TripletPredictor(self.use_masks, depth_slots)

    def motion(self, model, batch):
        return model.predict_ego_motion(batch["images"],
                                        masks=batch["masks"] if self.use_masks else None)

    def __call__(self, model, batch, depth_mid=None) -> dict:
        import torch

        images = batch["images"]
        masks = batch["masks"] if self.use_masks else None
        out = {}
        if depth_mid is None:
            slots = list(self.depth_slots)
            B = images.shape[0]
            disp = model.predict_disparities(images[:, slots].flatten(0, 1))[0]
            depth = model.depth_from_disparity(disp).unflatten(0, (B, len(slots)))
            disp = disp.unflatten(0, (B, len(slots)))
            mid = slots.index(1)
            depth_mid = depth[:, mid]
            depth_all = depth.new_full((B, 3, *depth.shape[2:]), float("nan"))
            depth_all[:, slots] = depth
            out.update(depth=depth_all, disparity=disp[:, mid], inverse_depth=1.0 / depth_mid)
        ego = self.motion(model, batch)
        out["ego"] = ego
        if masks is not None:
            from vo.method.reconstruction import object_motions_in_camera_frames

            ids = torch.arange(1, batch["instance_classes"].shape[1] + 1, device=images.device)
            om = model.predict_object_motions(images, depth_mid, ego, batch["K"], masks,
                                              instance_ids=ids)
            out["objects"] = object_motions_in_camera_frames(om.transforms, ego)
        return out


class FrameSource:
    """The preprocessed frames (and, in plain runs, each frame's depth, computed once) of the
    triplets being predicted; older ones are dropped as the run moves on."""

    def __init__(self, seq, pre: Preprocess, use_masks: bool, model, device: str,
                 id_alignment: str = "ids") -> None:
        self.seq, self.pre, self.use_masks = seq, pre, use_masks
        self.model, self.device = model, device
        self.reader = None  # a vo.inference.pipeline.FrameReader when frames are read ahead
        self.id_alignment = id_alignment  # how a triplet's ids are matched (vo.data.instances)
        self.cache: OrderedDict[int, tuple] = OrderedDict()
        self.depth: dict = {}
        #: native frames (image, instance ids or None) kept for the geometric pose back-end,
        #: which pops each once its pair is done; None: not kept
        self.native: dict[int, tuple] | None = None

    def read(self, j: int):
        """Frame ``j`` as (image (3, H, W) float in [0, 1], instance ids or None)."""
        import torch

        native = self.seq.read_image(j, keep_gray=True)
        # channels first in uint8 (a third of the bytes), so every later stack is a plain copy
        img = torch.from_numpy(np.ascontiguousarray(self.pre.image(native).transpose(2, 0, 1)))
        img = img.float()
        native_mask = self.seq.read_mask(j) if (self.use_masks or (
            self.native is not None and self.seq.has_masks)) else None
        mask = self.pre.mask(native_mask) if self.use_masks else None
        if self.native is not None:
            self.native[j] = (native, native_mask)
        return img.div_(255.0), mask

    def load(self, j: int):
        if j not in self.cache:
            self.cache[j] = self.reader.get(j) if self.reader is not None else self.read(j)
        return self.cache[j]

    def forget_before(self, j: int) -> None:
        for cache in (self.cache, self.depth):
            for k in [k for k in cache if k < j]:
                del cache[k]

    def depth_once(self, frames: list[int]) -> None:
        """Each frame's depth once, batched over the frames not seen yet (plain runs)."""
        import torch

        todo = [j for j in frames if j not in self.depth]
        if todo:
            with torch.no_grad():
                d = self.model.predict_depth(
                    torch.stack([self.load(j)[0] for j in todo]).to(self.device))
            for j, dj in zip(todo, d):
                self.depth[j] = dj


def triplet_batch(frames: FrameSource, chunk: list[int], class_of: dict, K, size,
                   device: str) -> tuple[dict, list]:
    """The batch of the triplets centred at ``chunk`` (model input, see vo.method.model) and, in
    motion mode, each triplet's original instance ids in column order."""
    import torch

    from vo.data.instances import align_triplet, renumber

    masks_l, classes_l, orig_ids = [], [], []
    trips = [[frames.load(j) for j in (c - 1, c, c + 1)] for c in chunk]
    # one copy of the batch's frames (each is read and converted once, in FrameSource.load)
    images = torch.stack([t[0] for trip in trips for t in trip]).unflatten(0, (len(chunk), 3))
    for trip in trips:
        if frames.use_masks:
            aligned = align_triplet([t[1] for t in trip], frames.id_alignment)
            m, cl, order = renumber(aligned, class_of, MAX_INSTANCES)
            masks_l.append(torch.from_numpy(m))
            classes_l.append(torch.from_numpy(cl))
            orig_ids.append(order)
    bt = {"images": images.to(device), "K": K.expand(len(chunk), 3, 3)}
    if frames.use_masks:
        bt["masks"] = torch.stack(masks_l).to(device)
        bt["instance_classes"] = torch.stack(classes_l).to(device)
    else:
        h, w = size[1], size[0]
        bt["masks"] = torch.zeros(len(chunk), 3, h, w, dtype=torch.int64, device=device)
        bt["instance_classes"] = torch.full((len(chunk), MAX_INSTANCES), -1,
                                            dtype=torch.int64, device=device)
    return bt, orig_ids


def predict(frames: FrameSource, chunk: list[int], bt: dict, predictor, refiner,
             ends: tuple[int, int]):
    """Predictions of one batch and ``raw_depth(i, j, c)``: frame ``j``'s depth (H, W) as the
    triplet ``i`` (centred at ``c``) saw it, in the network's unit. ``ends``: the run's first
    and last frame (the only frames besides the centres whose depth a refined run writes)."""
    import torch

    if refiner is not None:  # batch 1; the run needs frame c +- 1's depth at its ends only
        c = chunk[0]
        slots = (1,) + ((0,) if c - 1 == ends[0] else ()) + ((2,) if c + 1 == ends[1] else ())
        pred = refiner.refine_and_predict(bt, predictor.slots(slots))
        depth = pred["depth"].detach().float().cpu()

        def raw_depth(i: int, j: int, c: int) -> np.ndarray:
            return depth[i, j - c + 1, 0].numpy()
        return pred, raw_depth
    frames.depth_once(sorted({j for c in chunk for j in (c - 1, c, c + 1)}))
    mid = torch.stack([frames.depth[c] for c in chunk])
    with torch.no_grad():
        pred = predictor(frames.model, bt, depth_mid=mid)

    def raw_depth(i: int, j: int, c: int) -> np.ndarray:
        return frames.depth[j][0].float().cpu().numpy()
    return pred, raw_depth
