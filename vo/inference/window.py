"""A sliding-window bundle adjustment over the geometric back-end's tracks (``vo-run --window N``).

A pair-by-pair estimate sees two frames: its direction noise (a fraction of a degree a pair on
straight roads) cannot average out. Like ORB-SLAM's local mapping, DSO's window and DF-VO's
successors, this keeps the last ``N`` keyframes and solves their poses and the depths of the
corners tracked through them jointly:

- **Tracks** are the geometric back-end's (:class:`vo.inference.geometric.GeometricPose`):
  corners carried from pair to pair while they stay inliers, each with an id
  (:attr:`GeometricPose.last_tracks`), new corners detected only in the grid cells no live
  track occupies (``GeometricConfig.redetect="empty"``).
- **Keyframes** (:func:`is_keyframe`): a frame joins the window for good where the tracks have
  moved enough since the last keyframe (median displacement ``keyframe_parallax_px``) or too
  few of its tracks are left (``keyframe_tracked_share``); any other frame is solved once as
  the window's newest, then held at its pose relative to the keyframe before it.
- **The problem** (:func:`adjust_window`): poses of the window's keyframes (the oldest fixed:
  the gauge), one log-depth per track anchored in its first keyframe; residuals: every
  reprojection in pixels under a Huber loss, the network's depth at the anchor as a prior on
  each track's log-depth (``depth_sigma``), and each keyframe step's length as the pair
  estimates chained it (``length_sigma``: the pair-by-pair back-end's length carries the depth,
  the tracks' 3-view scale and the road plane: the window's unit). Solved by
  Levenberg-Marquardt on the analytic normal equations, the depths eliminated by their
  Schur complement (:func:`levenberg_marquardt`).
- **Release**: a motion is written once, when its frame can no longer move: when the oldest
  keyframe leaves the window, every frame up to the next keyframe is final.

Torch-free: numpy and SciPy.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from vo.common.so3 import exp_so3, hat, right_jacobian

__all__ = ["SlidingWindow", "WindowConfig", "WindowStats", "adjust_window", "is_keyframe"]


@dataclass(frozen=True)
class WindowConfig:
    """The window's knobs; defaults chosen on KITTI 04, raw drive 0005 and synthetic streets
    (bench/bench_window.py), never on a scored or held-out clip."""

    size: int = 3                       # keyframes in the window (0: off; 5 and 8 measured
    #                                     no better on 04 / raw 0005 and 8 costs 3-8x)
    huber_px: float = 1.0               # reprojection error at which the loss turns linear
    outlier_px: float = 3.0             # and beyond which a view counts for nothing (after
    #                                     the first iteration, which starts from the pairs)
    depth_sigma: float = 3.0            # the network depth's log-depth prior: weak (at 0.3,
    #                                     04's 5-frame ATE 0.0097 against 0.0077 here: the
    #                                     network's per-frame unit noise bends the window)
    length_sigma: float = 0.01          # a keyframe step's log length against the pairs'
    keyframe_parallax_px: float = 2.0   # median track displacement since the last keyframe
    keyframe_tracked_share: float = 0.5  # or fewer of its tracks left
    min_views: int = 2                  # a track enters the problem seen in this many keyframes
    max_points: int = 3000              # tracks in the problem at most (the longest first;
    #                                     400 keeps the far ones near the focus of expansion
    #                                     and loses the direction: 04's 5-frame 0.0089)
    max_nfev: int = 5                   # Levenberg-Marquardt iterations a window

    def __post_init__(self) -> None:
        if not isinstance(self.size, int) or self.size < 0 or self.size == 1:
            raise ValueError(f"window size must be 0 (off) or an integer >= 2, got "
                             f"{self.size!r}")
        for name in ("huber_px", "outlier_px", "depth_sigma", "length_sigma"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class WindowStats:
    """run.json's ``pose.window``: solves, keyframes, and the tracks the solves used."""

    solves: int = 0
    failed: int = 0  # solves that did not converge or left the poses worse: not applied
    keyframes: int = 0
    frames: int = 0
    points_median: float | None = None
    track_views_median: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class WindowProblem:
    """One window's problem: ``poses`` (n, 4, 4) world-from-camera of the keyframes (the first
    fixed); the observations ``obs_point`` / ``obs_frame`` (M,) indices and ``obs_uv`` (M, 2)
    pixels; each point's ``anchor`` keyframe (P,), its normalised ray there ``ray`` (P, 3) and
    the network's depth ``z_prior`` (P,) (NaN: none); ``lengths`` (n - 1,) each keyframe step's
    length as the pairs chained it (NaN: no prior); ``K`` 3x3."""

    poses: np.ndarray
    obs_point: np.ndarray
    obs_frame: np.ndarray
    obs_uv: np.ndarray
    anchor: np.ndarray
    ray: np.ndarray
    z_prior: np.ndarray
    lengths: np.ndarray
    K: np.ndarray


class _Residuals:
    """Residuals and their normal equations at a parameter vector ``[dr, dt] * (n - 1)`` (the
    keyframes after the first, ``R = R0 exp(dr)``, ``t = t0 + dt``) ``+ log z * P``."""

    def __init__(self, pb: WindowProblem, cfg: WindowConfig) -> None:
        self.pb, self.cfg = pb, cfg
        self.n, self.P = len(pb.poses), len(pb.anchor)
        keep = pb.obs_frame != pb.anchor[pb.obs_point]  # the anchor's view defines the ray
        self.op, self.of, self.uv = pb.obs_point[keep], pb.obs_frame[keep], pb.obs_uv[keep]
        self.oa = pb.anchor[self.op]
        self.prior = np.flatnonzero(np.isfinite(pb.z_prior) & (pb.z_prior > 0))
        self.steps = np.flatnonzero(np.isfinite(pb.lengths) & (pb.lengths > 1e-9))

    def unpack(self, x: np.ndarray):
        n, pb = self.n, self.pb
        d = np.zeros((n, 6))
        d[1:] = x[:6 * (n - 1)].reshape(n - 1, 6)
        R = pb.poses[:, :3, :3] @ exp_so3(d[:, :3])
        t = pb.poses[:, :3, 3] + d[:, 3:]
        return R, t, x[6 * (n - 1):]

    def x0(self) -> np.ndarray:
        z = np.where(np.isfinite(self.pb.z_prior) & (self.pb.z_prior > 0), self.pb.z_prior,
                     np.nan)
        return np.r_[np.zeros(6 * (self.n - 1)), np.log(z)]

    def _geometry(self, x):
        R, t, logz = self.unpack(x)
        z = np.exp(logz)
        X_a = self.pb.ray * z[:, None]  # (P, 3) in the anchor keyframe
        Ra, ta = R[self.oa], t[self.oa]
        Rj, tj = R[self.of], t[self.of]
        Y = np.einsum("mij,mj->mi", Ra, X_a[self.op]) + ta  # world
        Xj = np.einsum("mji,mj->mi", Rj, Y - tj)  # in keyframe j
        return R, t, logz, X_a, Xj

    def residuals(self, x: np.ndarray) -> np.ndarray:
        R, t, logz, _X_a, Xj = self._geometry(x)
        K = self.pb.K
        Z = np.where(Xj[:, 2] > 1e-6, Xj[:, 2], 1e-6)
        u = K[0, 0] * Xj[:, 0] / Z + K[0, 2]
        v = K[1, 1] * Xj[:, 1] / Z + K[1, 2]
        r_proj = (np.c_[u, v] - self.uv).ravel() / self.cfg.huber_px
        r_depth = (logz[self.prior] - np.log(self.pb.z_prior[self.prior])) / self.cfg.depth_sigma
        a, b = self.steps, self.steps + 1
        t_ab = np.einsum("mji,mj->mi", R[a], t[b] - t[a])
        L = np.linalg.norm(t_ab, axis=1)
        r_len = (np.log(np.maximum(L, 1e-12)) - np.log(self.pb.lengths[a])) / self.cfg.length_sigma
        return np.r_[r_proj, r_depth, r_len]

    def weights(self, r: np.ndarray, truncate: bool) -> np.ndarray:
        """IRLS weights of residuals ``r``: Huber's (threshold 1: each residual is in units of
        its sigma), and none for a reprojection beyond ``outlier_px`` where ``truncate``."""
        a = np.abs(r)
        w = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
        if truncate:
            cut = self.cfg.outlier_px / self.cfg.huber_px
            n = 2 * len(self.op)
            w[:n][a[:n] > cut] = 0.0
        return w

    def cost(self, r: np.ndarray, truncate: bool) -> float:
        """The robust cost the weights minimise (twice Huber's; a truncated view costs what it
        would at ``outlier_px``)."""
        a = np.abs(r)
        rho = np.where(a <= 1.0, a ** 2, 2.0 * a - 1.0)
        if truncate:
            cut = self.cfg.outlier_px / self.cfg.huber_px
            n = 2 * len(self.op)
            rho[:n] = np.minimum(rho[:n], 2.0 * cut - 1.0)
        return float(rho.sum())

    def normal_equations(self, x: np.ndarray, r: np.ndarray, truncate: bool = False):
        """``(H_cc, H_cp, h_pp, g)`` of the robust (IRLS, :meth:`weights`) normal equations
        ``J^T W J`` and ``J^T W r`` at ``x`` with residuals ``r``, built block by block (each
        reprojection touches two keyframes and one depth), without the Jacobian as a matrix;
        the first keyframe's rows and columns left out (fixed)."""
        R, t, _logz, X_a, Xj = self._geometry(x)
        n = self.n
        w = self.weights(r, truncate)
        d = np.zeros((n, 3))
        d[1:] = x[:6 * (n - 1)].reshape(n - 1, 6)[:, :3]
        Jr = right_jacobian(d)
        J, J_z = self._projection_jacobian(R, X_a, Xj, Jr)
        H, Hcp, hpp, g = self._accumulate(J, J_z, w, r)
        # the depth prior: one residual per prior point, d/dlogz = 1/sigma
        r0, sigma = 2 * len(self.op), self.cfg.depth_sigma
        rd, wd = r[r0:r0 + len(self.prior)], w[r0:r0 + len(self.prior)]
        hpp[self.prior] += wd / sigma ** 2
        g[6 * n + self.prior] += wd * rd / sigma
        r0 += len(self.prior)
        for i, row in enumerate(self._length_rows(R, t, Jr)):
            H += w[r0 + i] * np.outer(row, row)
            g[:6 * n] += w[r0 + i] * row * r[r0 + i]
        keep = slice(6, 6 * n)
        return H[keep, keep], Hcp[keep], hpp, np.r_[g[keep], g[6 * n:]]

    def _projection_jacobian(self, R, X_a, Xj, Jr):
        """Each reprojection's Jacobian: ``(M, 2, 12)`` over its anchor keyframe's rotation and
        translation then its view's, and ``(M, 2)`` over its point's log-depth."""
        K = self.pb.K
        M = len(self.op)
        Z = np.where(Xj[:, 2] > 1e-6, Xj[:, 2], 1e-6)
        dpi = np.zeros((M, 2, 3))
        dpi[:, 0, 0] = K[0, 0] / Z
        dpi[:, 0, 2] = -K[0, 0] * Xj[:, 0] / Z ** 2
        dpi[:, 1, 1] = K[1, 1] / Z
        dpi[:, 1, 2] = -K[1, 1] * Xj[:, 1] / Z ** 2
        dpi /= self.cfg.huber_px
        Ra, RjT = R[self.oa], np.transpose(R[self.of], (0, 2, 1))
        Xa_obs = X_a[self.op]
        J_a = np.concatenate([dpi @ (-RjT @ Ra @ hat(Xa_obs) @ Jr[self.oa]), dpi @ RjT], 2)
        J_j = np.concatenate([dpi @ (hat(Xj) @ Jr[self.of]), dpi @ -RjT], 2)
        J_z = (dpi @ (RjT @ Ra @ Xa_obs[:, :, None]))[:, :, 0]
        return np.concatenate([J_a, J_j], 2), J_z

    def _accumulate(self, J, J_z, w, r):
        """The reprojections' share of ``(H (6n, 6n), H_cp (6n, P), h_pp (P,), g)``."""
        n, P, M = self.n, self.P, len(self.op)
        wp, rp = w[:2 * M].reshape(M, 2), r[:2 * M].reshape(M, 2)
        WJ = J * wp[:, :, None]
        # each observation's 12 x 12 block, summed per (anchor, view) pair of keyframes
        code = self.oa * n + self.of
        order = np.argsort(code, kind="stable")
        starts = np.r_[0, np.flatnonzero(np.diff(code[order])) + 1]
        BB = np.add.reduceat(np.einsum("mik,mil->mkl", WJ[order], J[order]), starts, axis=0)
        H = np.zeros((6 * n, 6 * n))
        for c, B in zip(code[order][starts], BB):
            i, j = divmod(int(c), n)
            for (fi, si), (fj, sj) in (((i, 0), (i, 0)), ((i, 0), (j, 6)), ((j, 6), (i, 0)),
                                       ((j, 6), (j, 6))):
                H[6 * fi:6 * fi + 6, 6 * fj:6 * fj + 6] += B[si:si + 6, sj:sj + 6]
        cp = np.einsum("mik,mi->mk", WJ, J_z)
        gc = np.einsum("mik,mi->mk", WJ, rp)
        rows = np.c_[6 * self.oa[:, None] + np.arange(6), 6 * self.of[:, None] + np.arange(6)]
        Hcp = np.bincount((rows * P + self.op[:, None]).ravel(), cp.ravel(),
                          minlength=6 * n * P).reshape(6 * n, P)
        g = np.zeros(6 * n + P)
        g[:6 * n] = np.bincount(rows.ravel(), gc.ravel(), minlength=6 * n)
        hpp = np.bincount(self.op, (wp * J_z ** 2).sum(1), minlength=P).astype(np.float64)
        g[6 * n:] = np.bincount(self.op, (wp * J_z * rp).sum(1), minlength=P)
        return H, Hcp, hpp, g

    def _length_rows(self, R, t, Jr) -> list[np.ndarray]:
        """The length priors' Jacobian rows (6n,): ``d log |t_ab| / sigma`` of each step."""
        n, rows = self.n, []
        a, b = self.steps, self.steps + 1
        t_ab = np.einsum("mji,mj->mi", R[a], t[b] - t[a])
        L2 = np.maximum((t_ab ** 2).sum(1), 1e-24)
        gl = t_ab / L2[:, None] / self.cfg.length_sigma
        for i, (ai, bi) in enumerate(zip(a, b)):
            row = np.zeros(6 * n)
            RaT = R[ai].T
            row[6 * ai:6 * ai + 3] = gl[i] @ hat(t_ab[i:i + 1])[0] @ Jr[ai]
            row[6 * ai + 3:6 * ai + 6] = -(gl[i] @ RaT)
            row[6 * bi + 3:6 * bi + 6] = gl[i] @ RaT
            rows.append(row)
        return rows


def adjust_window(pb: WindowProblem, cfg: WindowConfig) -> tuple[np.ndarray, np.ndarray, bool]:
    """``(poses (n, 4, 4), depths (P,), ok)``: the keyframes' poses (the first as given) and
    the tracks' depths in their anchor keyframes after the adjustment; ``ok`` False where the
    solver failed (the given poses are returned)."""
    res = _Residuals(pb, cfg)
    x0 = res.x0()
    if len(pb.poses) < 2 or not np.all(np.isfinite(x0)):
        return pb.poses.copy(), np.exp(x0[6 * (res.n - 1):]), False
    x = levenberg_marquardt(res, x0, cfg.max_nfev)
    if x is None:
        return pb.poses.copy(), np.exp(x0[6 * (res.n - 1):]), False
    R, t, logz = res.unpack(x)
    poses = np.tile(np.eye(4), (res.n, 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = R, t
    return poses, np.exp(logz), True


def levenberg_marquardt(res: _Residuals, x0: np.ndarray, iterations: int,
                        lam: float = 1e-4) -> np.ndarray | None:
    """Robust Levenberg-Marquardt on a window's problem ``res``: Huber's loss in the first
    iteration, then with the views beyond ``outlier_px`` left out (iteratively reweighted).
    The poses come first and each later parameter is a point's single depth, so the points'
    block of the normal equations is diagonal: each step solves the poses' Schur complement
    (dense, a few dozen square), then the depths one by one. Returns the parameters, or None
    where the start is not finite."""
    x = np.asarray(x0, dtype=np.float64).copy()
    r = res.residuals(x)
    if not np.all(np.isfinite(r)):
        return None
    for it in range(iterations):
        truncate = it > 0
        cost = res.cost(r, truncate)
        Hcc, Hcp, hpp, g = res.normal_equations(x, r, truncate)
        n_cam = len(Hcc)
        improved = done = False
        for _retry in range(6):
            damp_p = hpp * (1.0 + lam) + 1e-12
            S = Hcc + lam * np.diag(np.diag(Hcc)) - (Hcp / damp_p) @ Hcp.T
            rhs = g[:n_cam] - Hcp @ (g[n_cam:] / damp_p)
            try:
                dc = np.linalg.solve(S + 1e-12 * np.eye(n_cam), rhs)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            dp = (g[n_cam:] - Hcp.T @ dc) / damp_p
            x_new = x - np.r_[dc, dp]
            r_new = res.residuals(x_new)
            cost_new = res.cost(r_new, truncate) if np.all(np.isfinite(r_new)) else np.inf
            if cost_new < cost:
                done = it > 0 and cost - cost_new < 1e-4 * cost
                x, r, lam = x_new, r_new, max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 8.0
        if (not improved and it > 0) or done:
            break
    return x


def is_keyframe(parallax_px: float, tracked_share: float, cfg: WindowConfig) -> bool:
    """The keyframe rule: the tracks moved ``keyframe_parallax_px`` (median, pixels) since the
    last keyframe, or no more than ``keyframe_tracked_share`` of its tracks are left."""
    return parallax_px >= cfg.keyframe_parallax_px or tracked_share <= cfg.keyframe_tracked_share


def _invert(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


class SlidingWindow:
    """The window over a run's frames, streamed: :meth:`add` each pair's motion and inlier
    tracks in order; it returns the motions that became final (pair order); :meth:`finish`
    the rest.

    Frame poses are world-from-camera in the run's unit, the run's first frame the origin.
    """

    def __init__(self, cfg: WindowConfig, K: np.ndarray) -> None:
        self.cfg, self.K = cfg, np.asarray(K, dtype=np.float64)
        self.Kinv = np.linalg.inv(self.K)
        self.stats = WindowStats()
        self.kf: list[int] = [0]           # the window's keyframes (frame numbers from 0)
        self.pose: dict[int, np.ndarray] = {0: np.eye(4)}  # the window's frames' T_w_c
        self.rel: dict[int, tuple[int, np.ndarray]] = {}  # non-keyframe: (its keyframe, T_kf_c)
        self.obs: dict[int, dict[int, tuple[float, float]]] = {0: {}}  # frame -> id -> uv
        self.z: dict[int, dict[int, float]] = {0: {}}  # frame -> id -> network depth
        #: frame -> the pairs' motion chained from the window's frame before it
        self.chain: dict[int, np.ndarray] = {}
        self.next_release = 0  # the motions written: T_i_i+1 for i < next_release
        self.released_pose: dict[int, np.ndarray] = {0: np.eye(4)}
        self.last = 0  # the newest frame
        self._points: list[int] = []
        self._views: list[int] = []

    # --------------------------------------------------------------------- streaming

    def add(self, T_pair: np.ndarray, tracks: tuple | None) -> list[np.ndarray]:
        """Frame ``last + 1`` with the pair's motion ``T_last_last+1`` (the pair-by-pair
        estimate) and its inlier tracks ``(ids, uv_k, uv_k1, z_k)`` (None: none)."""
        k, k1 = self.last, self.last + 1
        T_pair = np.asarray(T_pair, dtype=np.float64)
        self.pose[k1] = self.pose[k] @ T_pair
        self.chain[k1] = T_pair
        self.obs[k1], self.z[k1] = {}, {}
        if tracks is not None:
            ids, uv_k, uv_k1, z_k = tracks
            for i, a, b, z in zip(ids.tolist(), uv_k.tolist(), uv_k1.tolist(), z_k.tolist()):
                self.obs[k].setdefault(i, (a[0], a[1]))
                if np.isfinite(z) and z > 0:
                    self.z[k].setdefault(i, z)
                self.obs[k1][i] = (b[0], b[1])
        self.last = k1
        self.stats.frames += 1
        if k != self.kf[-1]:  # the previous newest was not kept: it goes, held to its keyframe
            self._drop_frame(k)
        self._solve()
        out = []
        if self._keyframe(k1):
            self.kf.append(k1)
            self.stats.keyframes += 1
            while len(self.kf) > self.cfg.size:
                out += self._retire_oldest()
        return out

    def finish(self) -> list[np.ndarray]:
        """Every motion not yet written, at the window's final estimate."""
        out = []
        for f in range(self.next_release + 1, self.last + 1):
            out.append(self._release_to(f))
        return out

    # ---------------------------------------------------------------------- internals

    def _world(self, f: int) -> np.ndarray:
        if f in self.rel:
            kf, T = self.rel[f]
            return self._world(kf) @ T
        if f in self.released_pose:
            return self.released_pose[f]
        return self.pose[f]

    def _release_to(self, f: int) -> np.ndarray:
        """T_f-1_f, frame f's pose final."""
        T_w = self._world(f)
        T = _invert(self.released_pose[f - 1]) @ T_w
        self.released_pose[f] = T_w
        self.next_release = f
        return T

    def _drop_frame(self, f: int) -> None:
        """A non-keyframe leaves the window: held at its pose relative to the keyframe before
        it; its observations go, but a track seen there carries its next view on."""
        kf = self.kf[-1]
        self.rel[f] = (kf, _invert(self.pose[kf]) @ self.pose[f])
        self.chain[f + 1] = self.chain.pop(f) @ self.chain[f + 1]
        self.obs.pop(f, None)
        self.z.pop(f, None)
        self.pose.pop(f, None)

    def _retire_oldest(self) -> list[np.ndarray]:
        old, new_old = self.kf[0], self.kf[1]
        self.kf.pop(0)
        out = [self._release_to(f) for f in range(self.next_release + 1, new_old + 1)]
        for f in list(self.rel):
            if f < new_old:
                del self.rel[f]
        self.obs.pop(old, None)
        self.z.pop(old, None)
        self.pose.pop(old, None)
        self.chain.pop(new_old, None)  # the fixed keyframe's step is no longer solved
        for f in [f for f in self.released_pose if f < old]:
            del self.released_pose[f]
        return out

    def _keyframe(self, f: int) -> bool:
        ref = self.obs.get(self.kf[-1], {})
        cur = self.obs.get(f, {})
        common = [i for i in cur if i in ref]
        share = len(common) / max(1, len(ref))
        if not common:
            return True
        d = np.array([cur[i] for i in common]) - np.array([ref[i] for i in common])
        return is_keyframe(float(np.median(np.linalg.norm(d, axis=1))), share, self.cfg)

    def _frames(self) -> list[int]:
        frames = list(self.kf)
        if self.last != self.kf[-1]:
            frames.append(self.last)
        return frames

    def _problem(self, frames: list[int]) -> WindowProblem | None:
        index = {f: j for j, f in enumerate(frames)}
        seen: dict[int, list[int]] = {}
        for f in frames:
            for i in self.obs.get(f, {}):
                seen.setdefault(i, []).append(f)
        ids = [i for i, fs in seen.items() if len(fs) >= self.cfg.min_views
               and any(i in self.z.get(f, {}) for f in fs[:1])]
        if not ids:
            return None
        ids.sort(key=lambda i: -len(seen[i]))
        ids = ids[:self.cfg.max_points]
        anchor = np.array([index[seen[i][0]] for i in ids])
        uv_a = np.array([self.obs[seen[i][0]][i] for i in ids], dtype=np.float64)
        ray = np.c_[uv_a, np.ones(len(ids))] @ self.Kinv.T
        z_prior = np.array([self.z[seen[i][0]][i] for i in ids])
        op, of, uv = [], [], []
        for p, i in enumerate(ids):
            for f in seen[i]:
                op.append(p)
                of.append(index[f])
                uv.append(self.obs[f][i])
        lengths = np.array([np.linalg.norm(self.chain[f][:3, 3]) if f in self.chain else np.nan
                            for f in frames[1:]])
        self._points.append(len(ids))
        self._views.append(float(np.median([len(seen[i]) for i in ids])))
        return WindowProblem(np.stack([self.pose[f] for f in frames]), np.array(op),
                             np.array(of), np.array(uv, dtype=np.float64), anchor, ray,
                             z_prior, lengths, self.K)

    def _solve(self) -> None:
        frames = self._frames()
        if len(frames) < 2:
            return
        pb = self._problem(frames)
        if pb is None:
            return
        poses, _z, ok = adjust_window(pb, self.cfg)
        self.stats.solves += 1
        if not ok:
            self.stats.failed += 1
            return
        for f, T in zip(frames, poses):
            self.pose[f] = T

    def summary(self) -> dict:
        out = {"config": self.cfg.to_dict(), **self.stats.to_dict()}
        if self._points:
            out["points_median"] = float(np.median(self._points))
            out["track_views_median"] = float(np.median(self._views))
        return out
