"""The pose back-ends of a run, behind one small protocol: each pair's motion goes in as the
run's pair estimates become ready (:class:`PairInput`), and the back-end releases the final
motions in pair order, as many as it has settled (one a pair for a pair-by-pair back-end, a
window's oldest ones for a windowed adjustment), the rest at :meth:`PoseStage.finish`.

The engine writes each released motion once, so a run directory stays streamable whatever the
back-end. Which back-end runs is ``--pose`` (:data:`vo.inference.checks.POSES`); each records
itself in run.json's ``pose`` (:meth:`PoseStage.summary`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PairInput:
    """What a back-end is given of pair ``(k, k+1)``: the network's motion ``T_k_k+1`` in the
    run's unit, frame k's depth in that unit, and the ground plane the scale chain fitted to it
    (None where it fitted none)."""

    k: int
    T_net: np.ndarray
    depth: np.ndarray
    plane: object = None


class PoseStage:
    """The protocol, and the pair-by-pair behaviour: :meth:`estimate` each pair, refined by
    ``--pose-refine``'s photometric steps where asked (``refine``: a
    :class:`vo.inference.pose_refine.PairPoseRefiner`, which reads the frames while the run
    holds them), released at once."""

    name = "base"

    def __init__(self, refine=None) -> None:
        self.refine = refine

    def estimate(self, pair: PairInput) -> np.ndarray:
        raise NotImplementedError

    def push(self, pair: PairInput) -> list[np.ndarray]:
        """The motions settled once pair ``pair.k`` is known, in pair order."""
        T = np.asarray(self.estimate(pair), dtype=np.float64)
        if self.refine is not None:  # after the motion is chosen
            T = np.asarray(self.refine.pair(pair.k, T, pair.depth), dtype=np.float64)
        return self.release(pair, T)

    def release(self, pair: PairInput, T: np.ndarray) -> list[np.ndarray]:
        return [T]

    def finish(self) -> list[np.ndarray]:
        """The motions still held at the run's end, in pair order."""
        return []

    def summary(self) -> dict:
        out = {"backend": self.name}
        out["refine"] = self.refine.summary() if self.refine is not None else None
        return out


class NetPairs(PoseStage):
    """``--pose net``, the paper's mode: each pair's motion is the ego-motion network's."""

    name = "net"

    def estimate(self, pair: PairInput) -> np.ndarray:
        return pair.T_net


class GeometricPairs(PoseStage):
    """``--pose geometric``: each pair's motion from :mod:`vo.inference.geometric` on the native
    frames (kept by :class:`vo.inference.frames.FrameSource`) and frame k's depth in the run's
    unit, with the network's pair motion as the initial guess and the fallback."""

    name = "geometric"

    def __init__(self, backend, source, K_native: np.ndarray, chain=None, refine=None) -> None:
        super().__init__(refine)
        self.backend, self.source = backend, source
        self.K = np.asarray(K_native, dtype=np.float64)
        self.chain = chain  # the ScaleChain: the camera's height in the run's unit, once known

    def estimate(self, pair: PairInput) -> np.ndarray:
        image_k, ids_k = self.source.native.pop(pair.k)
        image_k1 = self.source.native[pair.k + 1][0]
        exclude = ids_k > 0 if ids_k is not None else None
        height = getattr(self.chain, "ref_height", None)
        T, _info = self.backend.estimate(image_k, image_k1, pair.depth, self.K, pair.T_net,
                                         exclude, camera_height=height, ground=pair.plane)
        return T

    def summary(self) -> dict:
        out = {"backend": self.name, "config": self.backend.cfg.to_dict(),
               **self.backend.stats.to_dict()}
        out.update(super().summary())  # run.json's pose keys in their order: refine last
        out["window"] = None
        return out


class WindowedPairs(GeometricPairs):
    """``--pose geometric --window N``: the geometric back-end's pairs, bundle-adjusted over a
    sliding window of keyframes (:mod:`vo.inference.window`) with the corners it tracked; a
    motion is released once its frame has left the window, the rest at the run's end."""

    def __init__(self, backend, source, K_native: np.ndarray, window_cfg, chain=None,
                 refine=None) -> None:
        from vo.inference.window import SlidingWindow

        super().__init__(backend, source, K_native, chain, refine)
        self.window = SlidingWindow(window_cfg, self.K)

    def release(self, pair: PairInput, T: np.ndarray) -> list[np.ndarray]:
        return self.window.add(T, self.backend.last_tracks)

    def finish(self) -> list[np.ndarray]:
        return self.window.finish()

    def summary(self) -> dict:
        out = super().summary()
        out["window"] = self.window.summary()
        return out
