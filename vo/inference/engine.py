"""The ``vo-run`` engine: a model over a whole sequence, into a run directory (``vo.cli.run`` is its
command line).

The sequence is streamed: at most ``batch + 2`` preprocessed frames are held at once, depth is
written frame by frame, so memory stays flat whatever the sequence's length.

Which of the overlapping 3-frame predictions is used: the 3-frame network predicts, for the
triplet centred at k, both ``T_k-1_k`` and ``T_k_k+1``; every inner pair ``(k, k+1)`` is thus
predicted twice, by the triplets centred at k and at k+1. Both are estimates of the same motion
from the same training objective, so by default (``--pair-motion mean``) we average them on
SE(3) (mean of the two se(3) logs, mapped back with exp), which cancels part of their noise;
``forward`` (only the triplet centred at k, whose middle-frame depth is frame k's) and
``backward`` are available (:data:`PAIR_MOTIONS`). The first and last pairs have one estimate
only.

Units: every frame's depth and motion are brought into the first frame's unit by
:class:`vo.inference.scale.ScaleChain` (``scale_chain="depth"``), each frame's depth computed once
(plain runs) or by the refined weights of its triplet (refinement).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rundir.outputs import sha256_file
from vo.common.progress import Progress, format_duration
from vo.data.instances import ID_ALIGNMENTS
from vo.data.preprocess import Preprocess
from vo.inference.options import RunOptions

__all__ = [
    "MODES",
    "OBJECT_MOTIONS",
    "PAIR_MOTIONS",
    "POSES",
    "FrameProgress",
    "ObjectLog",
    "RunError",
    "RunOptions",
    "TripletPredictor",
    "parse_frames",
    "pipeline_helps",
    "run_sequence",
    "sha256_file",
]

MODES = ("baseline", "motion", "refine", "motion+refine")
#: where each pair's ego-motion comes from: the paper's network, or geometry on its depth
POSES = ("net", "geometric")
#: how a run's per-frame units are brought into one (vo.inference.scale); auto: ground for models whose
#: depth is mean-normalised, none for the others
SCALE_CHAINS = ("auto", "ground", "depth", "none")
#: the camera height's weight in each frame's scale with scale_chain="ground" (vo.inference.scale); chosen
#: on sequences no trajectory figure is scored on (KITTI 04, synthetic test1/test2, shipped
#: checkpoint; bench/bench_scale_chain.py): full-trajectory Sim(3) ATE 0.40 / 2.69 / 3.04 m
#: against 2.74 / 3.51 / 4.35 for the ratio chain alone and 0.54 / 2.68 / 3.08 unchained
#: (anchor 0.1: 0.32 on 04; 0.5: 0.60; 1: 0.64; ``bench/bench_scale_chain.py --anchor A``)
GROUND_ANCHOR = 0.2
MAX_INSTANCES = 8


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


# ------------------------------------------------------------------ pair-motion strategies


def _se3_mean(T_a, T_b) -> np.ndarray:
    """Mean of two rigid motions on SE(3): exp of the mean of their se(3) logs."""
    import torch

    from vo.method.geometry import se3_exp, se3_log

    Ta, Tb = (torch.as_tensor(np.asarray(T), dtype=torch.float64)[None] for T in (T_a, T_b))
    return se3_exp((se3_log(Ta) + se3_log(Tb)) / 2)[0].numpy()


# ``--pair-motion``: (T_k_k+1 from the triplet centred at k, the same from centre k+1) -> T.
PAIR_MOTIONS = {
    "mean": _se3_mean,
    "forward": lambda forward, backward: forward,
    "backward": lambda forward, backward: backward,
}


class PairMotions:
    """The two estimates of each pair ``j`` (frames ``a+j``, ``a+j+1``), in the run's unit,
    until both are in; then one motion by the chosen strategy (:data:`PAIR_MOTIONS`)."""

    def __init__(self, n: int, choice: str) -> None:
        self.n, self.choose = n, PAIR_MOTIONS[choice]
        self.forward: dict[int, np.ndarray] = {}   # pair p from centre p: its T_c_c+1
        self.backward: dict[int, np.ndarray] = {}  # pair p from centre p+1: its T_c-1_c
        self.next_pair = 0

    def add(self, p: int, T_prev_c: np.ndarray, T_c_next: np.ndarray) -> None:
        """The estimates of the triplet centred at run index ``p``."""
        self.backward[p - 1] = T_prev_c
        self.forward[p] = T_c_next

    def ready(self, last_centre: int):
        """Yield every pair motion whose estimates are all in: pair j gets them from the
        centres j and j+1, clipped to the centres that exist (1 .. n-2)."""
        n = self.n
        while self.next_pair <= n - 2 and min(self.next_pair + 1, n - 2) <= last_centre:
            f = self.forward.pop(self.next_pair, None)
            bk = self.backward.pop(self.next_pair, None)
            if f is not None and bk is not None:
                yield self.choose(f, bk)
            else:
                yield f if f is not None else bk
            self.next_pair += 1


# ---------------------------------------------------------------------------- predictions


class FrameProgress(Progress):
    """A progress bar in frames and frames/s (the training bar speaks in steps)."""

    def __init__(self, total: int, label: str) -> None:
        super().__init__(total=total, every_s=10.0)
        self.label = label

    def line(self) -> str:
        frac = 0.0 if self.total <= 0 else min(1.0, self._step / self.total)
        filled = round(frac * self.width)
        bar = "#" * filled + "-" * (self.width - filled)
        return (f"{self.label}: frame {self._step}/{self.total} [{bar}] {self.rate():.2f} "
                f"frames/s | ETA {format_duration(self.eta())}")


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
            from vo.method.model import object_motions_in_camera_frames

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


def _triplet_batch(frames: FrameSource, chunk: list[int], class_of: dict, K, size,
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


def _predict(frames: FrameSource, chunk: list[int], bt: dict, predictor, refiner,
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


# -------------------------------------------------------------------------------- objects


def _mask_centroid(mask: np.ndarray, depth: np.ndarray, K: np.ndarray):
    """Pixel centroid and mean back-projected 3D point of a boolean mask (camera coords)."""
    v, u = np.nonzero(mask)
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return [float(u.mean()), float(v.mean())], [float(x.mean()), float(y.mean()), float(z.mean())]


#: where each object's motion comes from: the object-motion network, or geometry on its mask
OBJECT_MOTIONS = ("net", "geometric")


class GeometricObjects:
    """``--object-motion geometric``'s glue: each object's point transform ``P`` (X_k ->
    X_k+1, camera k -> camera k+1) from :mod:`vo.inference.geometric_objects` on the native frames kept
    by :class:`FrameSource`, while they are there (the triplet centred at k holds k and k+1);
    :class:`ObjectLog` makes ``M_k = T_k_k+1 @ P`` once the run's pair k is written."""

    def __init__(self, source: FrameSource, K_native: np.ndarray, cfg=None,
                 exact_ids: bool = True, prune: bool = False) -> None:
        from vo.inference.geometric_objects import ObjectMotionConfig, ObjectStats

        self.source, self.K = source, np.asarray(K_native, dtype=np.float64)
        self.cfg = cfg or ObjectMotionConfig()
        self.exact_ids = exact_ids  # native ids == the run's ids (--id-alignment ids)
        self.prune = prune  # no geometric pose back-end pops the native frames: we do
        self.stats = ObjectStats()

    def point_motion(self, frame: int, oid: int, mask_net: np.ndarray, depth: np.ndarray,
                     T_net: np.ndarray, M_net: np.ndarray):
        """``P`` (4, 4) of object ``oid`` over (frame, frame+1), or None (the fallback)."""
        from vo.inference.geometric import _invert
        from vo.inference.geometric_objects import native_mask, object_point_motion

        image_k, ids_k = self.source.native[frame]
        image_k1 = self.source.native[frame + 1][0]
        size = (image_k.shape[1], image_k.shape[0])
        mask = ids_k == oid if (self.exact_ids and ids_k is not None) else native_mask(
            mask_net, size)
        P, info = object_point_motion(image_k, image_k1, depth, mask, self.K,
                                      _invert(T_net) @ M_net, self.cfg)
        self.stats.add(info)
        return P

    def done_before(self, frame: int) -> None:
        if self.prune:
            for k in [k for k in list(self.source.native) if k < frame]:
                del self.source.native[k]

    def summary(self) -> dict:
        return {"source": "geometric", "config": self.cfg.to_dict(), **self.stats.to_dict()}


class ObjectLog:
    """The run's ``objects.jsonl`` records, kept to chain them into ``object_tracks.json``.
    With ``geometric`` (a :class:`GeometricObjects`) each record waits in ``pending`` until the
    run's ego-motion of its pair is known (:meth:`flush`)."""

    def __init__(self, seq, K, geometric: GeometricObjects | None = None) -> None:
        self.class_map = seq.class_map
        self.K = K.cpu().double().numpy()
        self.records: list[dict] = []
        self.started = False
        self.geometric = geometric
        self.pending: list[tuple[dict, np.ndarray | None, np.ndarray]] = []  # (rec, P, M_net)

    def add(self, writer, motions: np.ndarray, centre: int, orig_ids: list[int], masks,
            depths: list[np.ndarray], ego: np.ndarray | None = None) -> None:
        """Records of the pair (centre, centre+1) and, at the run's start, (centre-1, centre).
        ``motions``: (M, 2, 4, 4) of this triplet in the run directory's convention and unit;
        ``masks`` (3, H, W) ids; ``depths`` the run-unit depth of frames centre-1 and centre;
        ``ego`` (2, 4, 4): the network's ``[T_c-1_c, T_c_c+1]`` in the run's unit (the
        geometric solver's initial guess, with ``motions``)."""
        import torch

        from vo.method.geometry import so3_log

        masks = masks.cpu().numpy()
        slots = [(1, centre, 1)]
        if not self.started:  # the run's first triplet also reports its first pair
            self.started = True
            slots.insert(0, (0, centre - 1, 0))
        for frame_slot, frame, which in slots:
            d = depths[frame_slot]
            for j, oid in enumerate(orig_ids, start=1):
                m = masks[frame_slot] == j
                if not m.any():
                    continue
                M = motions[j - 1, which]
                r = so3_log(torch.from_numpy(M[:3, :3])[None])[0]
                px, cam = _mask_centroid(m, d, self.K)
                rec = {"frame": int(frame), "id": int(oid),
                       "class": self.class_map.get(int(oid), "other"),
                       "t": [float(v) for v in M[:3, 3]], "r": [float(v) for v in r],
                       "centroid_px": px, "centroid_cam": cam, "pixels": int(m.sum())}
                if self.geometric is not None:
                    P = self.geometric.point_motion(frame, int(oid), m, d, ego[which], M)
                    self.pending.append((rec, P, M))
                    continue
                writer.add_object(rec)
                self.records.append(rec)
        if self.geometric is not None:
            self.geometric.done_before(centre)

    def flush(self, writer, poses: list[np.ndarray], first_frame: int) -> None:
        """Write the pending records whose pair's ego-motion is in ``poses`` (T_w_k of the
        run's frames so far): ``M_k = T_k_k+1 @ P``, or the network's where P is None."""
        import torch

        from vo.method.geometry import so3_log

        while self.pending and self.pending[0][0]["frame"] - first_frame + 1 < len(poses):
            rec, P, M = self.pending.pop(0)
            if P is not None:
                k = rec["frame"] - first_frame
                M = np.linalg.inv(poses[k]) @ poses[k + 1] @ P
                r = so3_log(torch.from_numpy(np.ascontiguousarray(M[:3, :3]))[None])[0]
                rec["t"], rec["r"] = [float(v) for v in M[:3, 3]], [float(v) for v in r]
            writer.add_object(rec)
            self.records.append(rec)

    def tracks(self, poses: list[np.ndarray], first_frame: int) -> list[dict]:
        """Chain each instance's per-frame motions (with the ego trajectory ``poses``, T_w_k
        of the run's frames) into world tracks.

        A track starts at the observed 3D centroid (world frame) and each next position is the
        previous one moved by the object's world-frame motion ``T_w_k @ M_k @ T_k_w``. Where an
        id disappears and comes back, the track restarts at the observed centroid; ``breaks``
        lists the indices where it did.
        """
        from scipy.spatial.transform import Rotation

        tracks: dict[int, dict] = {}
        for rec in sorted(self.records, key=lambda r: (r["id"], r["frame"])):
            k = rec["frame"] - first_frame
            if not 0 <= k < len(poses) - 1:
                continue
            T_w_k = poses[k]
            M = np.eye(4)
            M[:3, :3] = Rotation.from_rotvec(rec["r"]).as_matrix()
            M[:3, 3] = rec["t"]
            tr = tracks.setdefault(rec["id"], {"id": rec["id"], "class": rec["class"],
                                               "frames": [], "positions": [], "breaks": []})
            if not tr["frames"] or tr["frames"][-1] != rec["frame"]:
                if tr["frames"]:
                    tr["breaks"].append(len(tr["frames"]))
                c_w = T_w_k @ np.array([*rec["centroid_cam"], 1.0])
                tr["frames"].append(rec["frame"])
                tr["positions"].append([float(v) for v in c_w[:3]])
            prev = np.array([*tr["positions"][-1], 1.0])
            nxt = T_w_k @ M @ np.linalg.inv(T_w_k) @ prev
            tr["frames"].append(rec["frame"] + 1)
            tr["positions"].append([float(v) for v in nxt[:3]])
        return list(tracks.values())


# ------------------------------------------------------------------------------- the run


def _units(scale_chain: str, normalisation: str, first: int, summary: dict) -> dict:
    """run.json's statement of the unit of depth, translations, objects and tracks
    (``summary``: the scale chain's, :meth:`vo.inference.scale.ScaleChain.summary`)."""
    # the texts name vo.scale (now vo.inference.scale) as runs said it before issue 26, so a
    # run's run.json stays byte-identical
    if summary.get("camera_height") is not None:
        found = summary["first_plane_index"]
        if found is not None:
            unit = (f"metres: the camera's height above the ground plane taken as "
                    f"{summary['camera_height']:g} m (--camera-height), the depth-warp ratio "
                    "chain anchored to it (vo.scale)")
            if found > 0:
                unit += (f"; frame {first} showed no road, so frames before {first + found} "
                         "are in a unit converging to metres")
            return {"length": unit, "depth": unit, "translation": unit,
                    "scale_chain": scale_chain, "metric": True,
                    "camera_height": summary["camera_height"],
                    "metric_from_frame": first + found}
        unit = (f"mean depth of frame {first} (the run's first frame), chained: no frame showed "
                "a ground plane, so --camera-height could not make it metres")
        return {"length": unit, "depth": unit, "translation": unit, "scale_chain": scale_chain,
                "metric": False, "camera_height": summary["camera_height"],
                "metric_from_frame": None}
    if scale_chain == "depth":
        unit = (f"mean depth of frame {first} (the run's first frame): every frame's depth and "
                "motion brought to it by vo.scale's depth-warp ratio chain")
    elif scale_chain == "ground":
        unit = (f"mean depth of frame {first} (the run's first frame): every frame's depth and "
                "motion brought to it by vo.scale's depth-warp ratio chain, anchored to the "
                "camera's height above the ground plane")
    elif normalisation == "mean":
        unit = "each triplet's own middle-frame mean depth (not chained: --scale-chain none)"
    else:
        unit = "the depth network's own (monocular, up to one global scale)"
    return {"length": unit, "depth": unit, "translation": unit, "scale_chain": scale_chain,
            "metric": False}


def check_camera_height(camera_height: float, scale_chain: str) -> None:
    """Refuse a camera height that is no height in metres, or a scale chain that cannot take
    one (RunError names ``--camera-height``)."""
    if not (isinstance(camera_height, (int, float)) and math.isfinite(camera_height)
            and 0 < camera_height <= 100):
        raise RunError(f"--camera-height must be the camera's height above the road in "
                       f"metres (0 < H <= 100, e.g. 1.65 for KITTI), got {camera_height!r}")
    if scale_chain not in ("auto", "ground"):
        raise RunError(f"--camera-height needs --scale-chain ground (or auto), got "
                       f"--scale-chain {scale_chain}: the metre comes from the ground plane")


def _check_inputs(seq, mode: str, pair_motion: str, scale_chain: str, model,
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


class _Run:
    """The state of one run between batches: the scale chain, the pair estimates, the
    trajectory in memory and the object log, written to ``writer`` as they complete."""

    def __init__(self, writer, chain, a: int, b: int, pair_motion: str, objects,
                 geometric=None, pose_refine=None) -> None:
        self.writer, self.chain, self.a, self.b = writer, chain, a, b
        self.pairs = PairMotions(b - a, pair_motion)
        self.objects = objects  # an ObjectLog in motion mode, else None
        self.geometric = geometric  # a GeometricPairs with --pose geometric, else None
        self.pose_refine = pose_refine  # a vo.inference.pose_refine.PairPoseRefiner, else None
        #: run-unit depth of each frame whose outgoing pair is not written yet (what the
        #: geometric back-end and the pose refinement read); None: neither runs
        self.pair_depth: dict[int, np.ndarray] | None = (
            {} if geometric is not None or pose_refine is not None else None)
        self.fwd_raw: dict[int, np.ndarray] = {}  # T_c_c+1 of centre c in frame c's own unit
        self.prev_scaled_depth = None
        self.poses = [np.eye(4)]  # T_w_k, chained as the writer chains them

    def add_triplet(self, i: int, c: int, ego: np.ndarray, pred: dict, raw_depth, masks,
                    orig_ids) -> None:
        """Depth, pair estimates and object records of triplet ``i`` (centred at ``c``)."""
        from vo.inference.scale import scaled_translation

        p, writer, chain = c - self.a, self.writer, self.chain
        if p == 1:
            d_first = raw_depth(i, self.a, c)
            d_first = (d_first * chain.start(d_first)).astype(np.float32)  # g_0: 1 or metres
            self.prev_scaled_depth = d_first
            writer.add_depth(self.a, d_first)
            if self.pair_depth is not None:
                self.pair_depth[self.a] = d_first
        d_c = raw_depth(i, c, c)
        g_c = chain.step(d_c, T_fwd=self.fwd_raw.pop(c - 1, None), T_bwd=ego[i, 0])
        scaled_c = (d_c * g_c).astype(np.float32)
        writer.add_depth(c, scaled_c)
        if self.pair_depth is not None:
            self.pair_depth[c] = scaled_c
        ego_c = scaled_translation(ego[i], g_c)  # [T_c-1_c, T_c_c+1] in the run's unit
        self.pairs.add(p, ego_c[0], ego_c[1])
        self.fwd_raw[c] = ego[i, 1]
        if self.objects is not None and "objects" in pred:
            objects_c = scaled_translation(pred["objects"][i].detach().double().cpu().numpy(),
                                           g_c)
            self.objects.flush(writer, self.poses, self.a)  # pairs written since
            self.objects.add(writer, objects_c, c, orig_ids[i], masks[i],
                             [self.prev_scaled_depth, scaled_c], ego=ego_c)
        self.prev_scaled_depth = scaled_c
        if p == self.b - self.a - 2:
            d_last = raw_depth(i, self.b - 1, c)
            g_last = chain.step(d_last, T_fwd=self.fwd_raw.pop(c, None), T_bwd=None)
            writer.add_depth(self.b - 1, (d_last * g_last).astype(np.float32))

    def emit_pairs(self, last_centre: int) -> None:
        for T in self.pairs.ready(last_centre):
            T = np.asarray(T)
            if self.pair_depth is not None:  # frame k = the pair about to be written
                k = self.a + len(self.poses) - 1
                depth_k = self.pair_depth.pop(k)
                if self.geometric is not None:
                    plane = self.chain.take_plane(k - self.a)
                    T = self.geometric.pair(k, T, depth_k, plane)
                if self.pose_refine is not None:  # after the motion is chosen
                    T = self.pose_refine.pair(k, T, depth_k)
            self.writer.add_motion(T)
            self.poses.append(self.poses[-1] @ np.asarray(T, dtype=np.float64))


class GeometricPairs:
    """``--pose geometric``'s glue: each pair's motion from :mod:`vo.inference.geometric` on the native
    frames (kept by :class:`FrameSource`) and frame k's depth in the run's unit, with the
    network's pair motion as the initial guess and the fallback."""

    def __init__(self, backend, source: FrameSource, K_native: np.ndarray, chain=None) -> None:
        self.backend, self.source = backend, source
        self.K = np.asarray(K_native, dtype=np.float64)
        self.chain = chain  # the ScaleChain: the camera's height in the run's unit, once known

    def pair(self, k: int, T_net: np.ndarray, depth_k: np.ndarray, plane=None) -> np.ndarray:
        """``T_k_k+1`` of frames k, k+1 (both read) from frame k's depth in the run's unit
        (``plane``: its ground plane in that unit where the scale chain measured it)."""
        image_k, ids_k = self.source.native.pop(k)
        image_k1 = self.source.native[k + 1][0]
        exclude = ids_k > 0 if ids_k is not None else None
        height = getattr(self.chain, "ref_height", None)
        T, _info = self.backend.estimate(image_k, image_k1, depth_k, self.K, T_net, exclude,
                                         camera_height=height, ground=plane)
        return T

    def summary(self) -> dict:
        return {"backend": "geometric", "config": self.backend.cfg.to_dict(),
                **self.backend.stats.to_dict()}


def _gt_poses(seq, writer) -> str | None:
    """Where the run's ground truth is: the sequence's pose file, or a copy in the run."""
    if getattr(seq, "pose_file", None):
        return str(Path(seq.pose_file).resolve())
    if getattr(seq, "poses", None) is not None:
        # e.g. KITTI raw poses from GPS/IMU: keep a copy so the run stays self-contained
        from vo.data.kitti import write_kitti_poses

        write_kitti_poses(writer.tmp / "gt_poses.txt", seq.poses)
        return str(writer.out / "gt_poses.txt")
    return None


def _source_frames(seq, a: int, n: int) -> list[int] | None:
    """Run frame k is source frame ``source_frames[k - first_frame]``: a video's frame number
    (``--every``, ``--fps``), a KITTI raw drive's (its image file's number, what the Eigen split
    names); None where the two are the same numbering."""
    if getattr(seq, "video_path", None) is not None:
        return [int(i) for i in seq.indices[a:a + n]]
    numbers = getattr(seq, "frame_numbers", None)
    if numbers is not None:
        return [int(i) for i in numbers[a:a + n]]
    return None


def _image_files(seq, a: int, n: int) -> list[str] | None:
    """The file names of the run's frames in ``image_dir`` where they are not ``NNNNNN.ext``
    of the run frame (a KITTI raw drive's ``0000000007.png``, an image folder's own names), so
    that readers (vo-viz) find each frame's image and mask; None where they are."""
    files = getattr(seq, "image_files", None)
    if not files:
        return None
    names = [Path(f).name for f in files[a:a + n]]
    if all(Path(name).stem == f"{a + i:06d}" for i, name in enumerate(names)):
        return None
    return names


def _manifest(seq, model, o: RunOptions, s: _Setup, gt_poses: str | None,
              elapsed: float) -> dict:
    """run.json (docs/run-directory.md)."""
    a, n, mode, pair_motion = s.a, s.b - s.a, o.inference.mode, o.pose.pair_motion
    chain_summary = s.chain.summary()
    data_root = o.output.data_root
    manifest = {
        "sequence": seq.name,
        "data_root": str(Path(data_root).resolve()) if data_root else str(seq.path.parent.parent),
        "camera": seq.camera,
        "image_dir": str(seq.image_dir.resolve()),
        "mode": mode,
        "first_frame": a,
        "frame_count": n,
        "image_size": list(o.inference.size),
        "native_size": list(seq.native_size),
        "preprocess": s.pre.to_dict(),
        "intrinsics": s.K.cpu().double().tolist(),
        "intrinsics_source": getattr(seq, "K_source", None),
        "source_frames": _source_frames(seq, a, n),
        "image_files": _image_files(seq, a, n),
        "checkpoint": dict(o.output.checkpoint_info or {}),
        "config": {**s.config, "pair_motion": pair_motion,
                   "refine": s.refiner.cfg.to_dict() if s.refiner is not None else None},
        "gt_poses": gt_poses,
        "assumptions": list(getattr(seq, "assumptions", None) or []),
        "has_objects": bool(s.use_masks),
        "id_alignment": o.objects.id_alignment if s.use_masks else None,
        "timings": {"total_s": elapsed, "frames_per_s": n / elapsed if elapsed else None},
        "motion_source": f"pair_motion={pair_motion}: see vo.run docstring",
        "units": _units(s.scale_chain, getattr(getattr(model, "config", None),
                                               "depth_normalisation", "none"), a, chain_summary),
        "scale_chain": chain_summary,
    }
    if s.refiner is not None:
        manifest["refinement"] = s.refiner.stats.to_dict()
    return manifest


def pipeline_helps(device: str = "cpu") -> bool:
    """Whether the reader and writer threads pay: on a GPU, or where torch's threads leave a
    CPU core free. Where the networks' threads take every core, the threads only preempt them
    (each preemption stalls the whole parallel region at its next barrier): on 2 cores with 2
    torch threads the pipelined loop measured 1.1-1.4x slower than the serial one
    (bench/bench_run.py), with 1 thread it was up to 5 % faster."""
    import os

    import torch

    if str(device).startswith("cuda"):
        return True
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return torch.get_num_threads() < cores


# ------------------------------------------------------------------ run_sequence, step by step


def _check_options(seq, model, o: RunOptions) -> tuple[str, bool]:
    """Refuse a bad option (RunError names its flag); ``(scale chain, pipeline)`` as ``auto``
    resolves them."""
    mode, pose, objects = o.inference.mode, o.pose, o.objects
    scale_chain = _check_inputs(seq, mode, pose.pair_motion, o.scale.chain, model,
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


@dataclass
class _Setup:
    """What :func:`run_sequence` builds before its first frame."""

    a: int  # the run's frames: a .. b-1
    b: int
    use_masks: bool  # motion modes
    scale_chain: str  # as auto resolved it
    pipeline: bool
    batch: int  # 1 in refinement modes
    refiner: object  # a Refiner in refinement modes, else None
    config: dict  # run.json's config, with how the loop runs
    pre: Preprocess
    K: object  # 3x3 tensor, pixels of the network input
    class_of: dict  # instance id -> class index
    predictor: TripletPredictor
    chain: object  # the ScaleChain
    source: FrameSource
    geometric: GeometricPairs | None = None  # --pose geometric
    geo_objects: GeometricObjects | None = None  # --object-motion geometric
    refine_pose: object = None  # --pose-refine: a PairPoseRefiner


def _setup(seq, model, o: RunOptions, scale_chain: str, pipeline: bool) -> _Setup:
    """The frames, the refiner, preprocessing, K, the scale chain and the frame source."""
    import torch

    from vo.data.dataset import class_index
    from vo.inference.refine import RefineConfig, Refiner
    from vo.inference.scale import ScaleChain

    inf = o.inference
    a, b = inf.frames if inf.frames else parse_frames(None, len(seq), seq.name)
    use_masks = inf.mode.startswith("motion")
    refiner = Refiner(model, inf.refine or RefineConfig()) if "refine" in inf.mode else None
    batch = 1 if refiner is not None else inf.batch
    config = dict(o.output.config or {})  # run.json records how the loop ran, as decided here
    config["inference"] = {**config.get("inference", {}), "batch": batch,
                           "pipeline": bool(pipeline), "threads": torch.get_num_threads()}
    pre = Preprocess(tuple(inf.size), seq.native_size)
    K = torch.tensor(pre.K(seq.K_native), dtype=torch.float32, device=inf.device)
    chain = ScaleChain(K.cpu().double().numpy(), enabled=scale_chain in ("depth", "ground"),
                       ground_anchor=GROUND_ANCHOR if scale_chain == "ground" else 0.0,
                       camera_height=o.scale.camera_height)
    s = _Setup(a, b, use_masks, scale_chain, pipeline, batch, refiner, config, pre, K,
               {i: class_index(c) for i, c in seq.class_map.items()},
               TripletPredictor(use_masks), chain,
               FrameSource(seq, pre, use_masks, model, inf.device, o.objects.id_alignment))
    _pair_stages(seq, o, s)
    return s


def _pair_stages(seq, o: RunOptions, s: _Setup) -> None:
    """The stages that read native frames or the run's depth: ``--pose geometric``,
    ``--object-motion geometric``, ``--pose-refine``."""
    if o.pose.source == "geometric":
        from vo.inference.geometric import GeometricPose

        s.source.native = {}
        s.geometric = GeometricPairs(GeometricPose(o.pose.geometric), s.source, seq.K_native,
                                     s.chain)
        s.chain.keep_planes = True  # the road's warp starts from the plane the anchor fitted
    if o.objects.motion == "geometric":
        if s.source.native is None:
            s.source.native = {}
        s.geo_objects = GeometricObjects(s.source, seq.K_native, o.objects.geometric,
                                         exact_ids=o.objects.id_alignment == "ids",
                                         prune=s.geometric is None)
    if o.pose.refine_steps:
        from vo.inference.pose_refine import PairPoseRefiner

        s.refine_pose = PairPoseRefiner(s.source, s.K, o.pose.refine_steps,
                                        **dict(o.pose.refine_options or {}))


def _open_writer(seq, out: Path, o: RunOptions, s: _Setup):
    """The run's writer (complete or absent), threaded with a frame reader when pipelined."""
    from rundir import RunWriter

    writer = RunWriter(out, overwrite=o.output.overwrite,
                       protect=(o.output.data_root, seq.path, getattr(seq, "image_dir", None)))
    if s.pipeline:
        from vo.inference.pipeline import FrameReader, ThreadedWriter

        writer = ThreadedWriter(writer)
        s.source.reader = FrameReader(s.source.read, range(s.a, s.b), ahead=o.inference.read_ahead)
    writer.first_frame = s.a
    return writer


def _stream(seq, o: RunOptions, s: _Setup, writer, bar) -> _Run:
    """Every triplet through the networks, batch by batch; depth, motions and objects written
    as they complete."""
    a, b = s.a, s.b
    writer.write_times(seq.times[a:b])
    writer.add_first_pose()
    run = _Run(writer, s.chain, a, b, o.pose.pair_motion,
               ObjectLog(seq, s.K, s.geo_objects) if s.use_masks else None, s.geometric,
               s.refine_pose)
    centres = list(range(a + 1, b - 1))
    for start in range(0, len(centres), s.batch):
        chunk = centres[start:start + s.batch]
        s.source.forget_before(chunk[0] - 1)
        bt, orig_ids = _triplet_batch(s.source, chunk, s.class_of, s.K, o.inference.size,
                                      o.inference.device)
        pred, raw_depth = _predict(s.source, chunk, bt, s.predictor, s.refiner, (a, b - 1))
        ego = pred["ego"].detach().double().cpu().numpy()
        for i, c in enumerate(chunk):
            run.add_triplet(i, c, ego, pred, raw_depth, bt["masks"], orig_ids)
        run.emit_pairs(chunk[-1] - a)
        if bar:  # frames whose depth is written
            bar.update(chunk[-1] - a + 1 + (1 if chunk[-1] == b - 2 else 0))
    if run.pairs.next_pair != b - a - 1:
        raise RuntimeError(f"internal error: wrote {run.pairs.next_pair} motions for {b - a} "
                           "frames")
    if s.pipeline:
        s.source.reader.close()
        writer.flush()
    return run


def _finish(seq, model, o: RunOptions, s: _Setup, writer, run: _Run, elapsed: float) -> dict:
    """run.json's manifest, the pose back-ends' and the objects' summaries; the object log and
    its tracks written."""
    manifest = _manifest(seq, model, o, s, _gt_poses(seq, writer), elapsed)
    manifest["pose"] = s.geometric.summary() if s.geometric is not None else {"backend": "net"}
    manifest["pose"]["refine"] = s.refine_pose.summary() if s.refine_pose is not None else None
    if s.use_masks:
        run.objects.flush(writer, run.poses, s.a)
        manifest["object_motion"] = (s.geo_objects.summary() if s.geo_objects is not None
                                     else {"source": "net"})
        writer.write_json("object_tracks.json", {"tracks": run.objects.tracks(run.poses, s.a)})
    return manifest


def run_sequence(seq, model, out: Path, options: RunOptions | None = None) -> Path:
    """Run the model over ``seq`` and write the run directory ``out`` (see docs/run-directory.md)
    as ``options`` say (:class:`vo.inference.options.RunOptions`; None: every default).

    The steps: the options checked (:func:`_check_options`), the run's parts built
    (:func:`_setup`: frames, refiner, preprocessing, scale chain, frame source, the pair stages
    of ``--pose geometric``, ``--object-motion geometric`` and ``--pose-refine``), the writer
    opened (:func:`_open_writer`; reader and writer threads with ``pipeline``, the outputs the
    serial loop's), the triplets streamed (:func:`_stream`), run.json assembled
    (:func:`_finish`) and the directory published whole. On any error nothing is left under
    ``out``; the caller's model leaves as it came (continuous refinement adapts it)."""
    o = options if options is not None else RunOptions()
    scale_chain, pipeline = _check_options(seq, model, o)
    s = _setup(seq, model, o, scale_chain, pipeline)
    writer = _open_writer(seq, out, o, s)
    t0 = time.perf_counter()
    bar = (FrameProgress(total=s.b - s.a, label=f"vo-run {seq.name} {o.inference.mode}")
           if o.output.progress else None)
    try:
        run = _stream(seq, o, s, writer, bar)
        manifest = _finish(seq, model, o, s, writer, run, time.perf_counter() - t0)
        if bar:
            bar.close()
        return writer.finish(manifest)
    except BaseException:
        if s.source.reader is not None:
            s.source.reader.close()
        writer.abort()
        raise
    finally:
        if s.refiner is not None:  # the caller's model leaves as it came (continuous adapts it)
            s.refiner.restore()
