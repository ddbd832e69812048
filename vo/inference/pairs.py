"""Which of the overlapping 3-frame predictions a run keeps for each pair (``--pair-motion``).

The 3-frame network predicts, for the triplet centred at k, both ``T_k-1_k`` and ``T_k_k+1``;
every inner pair ``(k, k+1)`` is thus predicted twice, by the triplets centred at k and at k+1.
Both are estimates of the same motion from the same training objective, so by default
(``mean``) we average them on SE(3) (mean of the two se(3) logs, mapped back with exp), which
cancels part of their noise; ``forward`` (only the triplet centred at k, whose middle-frame
depth is frame k's) and ``backward`` are available (:data:`PAIR_MOTIONS`). The first and last
pairs have one estimate only.
"""

from __future__ import annotations

import numpy as np


def se3_mean(T_a, T_b) -> np.ndarray:
    """Mean of two rigid motions on SE(3): exp of the mean of their se(3) logs."""
    import torch

    from vo.method.geometry import se3_exp, se3_log

    Ta, Tb = (torch.as_tensor(np.asarray(T), dtype=torch.float64)[None] for T in (T_a, T_b))
    return se3_exp((se3_log(Ta) + se3_log(Tb)) / 2)[0].numpy()


# ``--pair-motion``: (T_k_k+1 from the triplet centred at k, the same from centre k+1) -> T.
PAIR_MOTIONS = {
    "mean": se3_mean,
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
