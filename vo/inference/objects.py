"""A run's object motions: ``objects.jsonl`` records, their world tracks
(``object_tracks.json``), and ``--object-motion geometric``'s glue."""

from __future__ import annotations

import numpy as np

from vo.common.camera import backproject
from vo.inference.frames import FrameSource


def mask_centroid(mask: np.ndarray, depth: np.ndarray, K: np.ndarray):
    """Pixel centroid and mean back-projected 3D point of a boolean mask (camera coords)."""
    v, u = np.nonzero(mask)
    X = backproject(u, v, depth[v, u].astype(np.float64), K)
    means = [float(np.ascontiguousarray(X[:, i]).mean()) for i in range(3)]  # as 1-D sums
    return [float(u.mean()), float(v.mean())], means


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
        from vo.inference.geometric_objects import native_mask, object_point_motion
        from vo.inference.two_view import invert_T

        image_k, ids_k = self.source.native[frame]
        image_k1 = self.source.native[frame + 1][0]
        size = (image_k.shape[1], image_k.shape[0])
        mask = ids_k == oid if (self.exact_ids and ids_k is not None) else native_mask(
            mask_net, size)
        P, info = object_point_motion(image_k, image_k1, depth, mask, self.K,
                                      invert_T(T_net) @ M_net, self.cfg)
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
                px, cam = mask_centroid(m, d, self.K)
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
