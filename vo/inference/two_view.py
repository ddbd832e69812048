"""Two-view solvers of the geometric back-ends: PnP + RANSAC on back-projected points, the
5-point essential matrix in a robust estimator with its Sampson-distance polish, the de-rotated
parallax that says which one a pair needs, and the SE(3) helpers they share."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from vo.common.so3 import exp_so3, hat

if TYPE_CHECKING:
    from vo.inference.geometric import GeometricConfig

__all__ = [
    "derotated_parallax",
    "essential_motion",
    "invert_T",
    "pose_pnp",
    "refine_essential",
    "to_T",
]



def to_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return to_T(R.T, -R.T @ t)


def pose_pnp(points_k: np.ndarray, pts_k1: np.ndarray, K: np.ndarray,
             T_init_k_k1: np.ndarray | None, cfg: GeometricConfig
             ) -> tuple[np.ndarray | None, np.ndarray]:
    """``T_k_k+1`` from 3D points of camera k (N, 3) and their pixels in k+1 (N, 2): PnP +
    RANSAC (reprojection threshold ``cfg.ransac_px``), started from ``T_init_k_k1`` where given,
    then Levenberg-Marquardt on the inliers. Returns ``(T or None, inlier mask (N,))``."""
    n = len(points_k)
    none = np.zeros(n, bool)
    if n < max(cfg.min_inliers, 6):
        return None, none
    obj = np.ascontiguousarray(points_k, dtype=np.float64)
    img = np.ascontiguousarray(pts_k1, dtype=np.float64)
    guess = T_init_k_k1 is not None
    rvec = tvec = None
    if guess:
        T_k1_k = invert_T(np.asarray(T_init_k_k1, dtype=np.float64))
        rvec = cv2.Rodrigues(T_k1_k[:3, :3])[0]
        tvec = T_k1_k[:3, 3].reshape(3, 1).copy()
    cv2.setRNGSeed(cfg.seed)
    ok, rvec, tvec, idx = cv2.solvePnPRansac(
        obj, img, K, None, rvec=rvec, tvec=tvec, useExtrinsicGuess=guess,
        iterationsCount=200, reprojectionError=cfg.ransac_px, confidence=0.999,
        flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or idx is None or len(idx) < cfg.min_inliers:
        return None, none
    inl = np.zeros(n, bool)
    inl[idx.ravel()] = True
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    T_k1_k = to_T(cv2.Rodrigues(rvec)[0], tvec)
    if not np.all(np.isfinite(T_k1_k)):
        return None, none
    return invert_T(T_k1_k), inl


def derotated_parallax(pts_k: np.ndarray, pts_k1: np.ndarray, K: np.ndarray,
                       R_k1_k: np.ndarray) -> float:
    """Median pixel displacement of the correspondences once the rotation ``R_k1_k`` is taken
    out (the parallax that carries the translation's direction)."""
    rays = np.linalg.solve(K, np.c_[pts_k, np.ones(len(pts_k))].T)
    rot = K @ (R_k1_k @ rays)
    uv = (rot[:2] / rot[2:]).T
    return float(np.median(np.linalg.norm(uv - pts_k1, axis=1))) if len(uv) else 0.0


def essential_motion(pts_k: np.ndarray, pts_k1: np.ndarray, K: np.ndarray,
                     cfg: GeometricConfig):
    """Rotation and translation direction of ``T_k+1_k`` from correspondences (N, 2) each: the
    5-point essential matrix (Nister 2004) in a robust estimator (``cfg.robust``: OpenCV's
    RANSAC, or MAGSAC++ with local optimisation, Barath et al. 2020), decomposed with the
    cheirality check. Returns ``(R_k1_k, t_unit, inliers (N,) bool, z_unit (N,))`` with
    ``z_unit`` each inlier's depth in camera k triangulated at unit baseline (NaN elsewhere),
    or None where the estimate fails."""
    n = len(pts_k)
    if n < max(cfg.min_inliers, 8):
        return None
    robust = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}[cfg.robust]
    cv2.setRNGSeed(cfg.seed)  # RANSAC's samples: the same pair gives the same pose, always
    E, emask = cv2.findEssentialMat(pts_k, pts_k1, K, method=robust, prob=0.999,
                                    threshold=cfg.ransac_px)
    if E is None or E.shape != (3, 3) or emask is None:
        return None
    inl = emask.ravel().astype(bool)
    if inl.sum() < cfg.min_inliers:
        return None
    _, R, t, pmask = cv2.recoverPose(E, pts_k[inl], pts_k1[inl], K)
    good = np.zeros(n, bool)
    good[np.flatnonzero(inl)[pmask.ravel() > 0]] = True
    if good.sum() < cfg.min_inliers:
        return None
    if cfg.refine_essential:
        R, t = refine_essential(R, t.ravel(), pts_k[good], pts_k1[good], K)
    z_unit = np.full(n, np.nan)
    X = cv2.triangulatePoints(K @ np.c_[np.eye(3), np.zeros(3)], K @ np.c_[R, t],
                              pts_k[good].T, pts_k1[good].T)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = X[2] / X[3]
    z_unit[good] = np.where(np.isfinite(z) & (z > 0), z, np.nan)
    if cfg.min_triangulation_deg > 0:  # near the epipole depth is ill conditioned: no scale
        rays_k = np.linalg.solve(K, np.c_[pts_k[good], np.ones(good.sum())].T)
        rays_k1 = R.T @ np.linalg.solve(K, np.c_[pts_k1[good], np.ones(good.sum())].T)
        cos = (rays_k * rays_k1).sum(0) / np.linalg.norm(rays_k, axis=0) / np.linalg.norm(
            rays_k1, axis=0)
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        z_good = z_unit[good]
        z_good[angle < cfg.min_triangulation_deg] = np.nan
        z_unit[good] = z_good
    return R, t.ravel(), good, z_unit


def _sampson_batch(R: np.ndarray, t: np.ndarray, x_k: np.ndarray, x_k1: np.ndarray
                   ) -> np.ndarray:
    """Sampson distances (B, N) of normalised correspondences (N, 3) each under one of the
    models ``E = [t]x R``, ``R`` (B, 3, 3), ``t`` (B, 3)."""
    E = hat(t) @ R
    Ex = x_k @ np.transpose(E, (0, 2, 1))  # E x_k, (B, N, 3)
    Etx = x_k1 @ E                          # E^T x_k1
    num = (x_k1[None] * Ex).sum(2)
    den = Ex[..., 0] ** 2 + Ex[..., 1] ** 2 + Etx[..., 0] ** 2 + Etx[..., 1] ** 2
    return num / np.sqrt(np.maximum(den, 1e-300))


def refine_essential(R: np.ndarray, t: np.ndarray, pts_k: np.ndarray, pts_k1: np.ndarray,
                     K: np.ndarray, max_nfev: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` polished on the inliers: least squares of their Sampson distances (Hartley &
    Zisserman eq. 11.9) over the rotation and the unit translation's direction (5 dof), with a
    Huber loss at about one pixel; the robust estimator's model is fitted to a minimal sample
    and only locally optimised. Gauss-Newton with Huber's weights (iteratively reweighted,
    a step kept only where the robust cost falls, halved otherwise), the Jacobian by central
    differences of all five parameters in one batched evaluation: SciPy's trust-region
    least squares gave the same polish at 5-10x the cost a pair."""
    Kinv = np.linalg.inv(K)
    x_k = np.c_[pts_k, np.ones(len(pts_k))] @ Kinv.T
    x_k1 = np.c_[pts_k1, np.ones(len(pts_k1))] @ Kinv.T
    t = t / np.linalg.norm(t)
    # the direction as a rotation of t by a 2-vector in the plane orthogonal to it
    a = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(t, a)
    R0 = np.asarray(R, dtype=np.float64)

    def models(P):  # (B, 5) -> (B, 3, 3), (B, 3): rotation about R's frame, t turned
        d = t + P[:, 3:4] * a + P[:, 4:5] * b
        return exp_so3(P[:, :3]) @ R0, d / np.linalg.norm(d, axis=1, keepdims=True)

    f_scale = 1.0 / K[0, 0]  # about a pixel, in normalised coordinates

    def cost(r):
        q = np.abs(r) / f_scale
        return float(np.where(q <= 1.0, q ** 2, 2.0 * q - 1.0).sum())

    p = np.zeros(5)
    r = _sampson_batch(*models(p[None]), x_k, x_k1)[0]
    c0 = cost(r)
    h = 1e-6
    for _ in range(max_nfev):
        steps = np.r_[np.eye(5) * h, -np.eye(5) * h] + p
        rs = _sampson_batch(*models(steps), x_k, x_k1)
        J = ((rs[:5] - rs[5:]) / (2 * h)).T  # (N, 5)
        q = np.abs(r) / f_scale
        w = np.where(q <= 1.0, 1.0, 1.0 / np.maximum(q, 1e-12))
        H = J.T @ (J * w[:, None])
        try:
            dp = -np.linalg.solve(H + 1e-12 * np.trace(H) * np.eye(5), J.T @ (w * r))
        except np.linalg.LinAlgError:
            break
        for _halve in range(5):
            r_new = _sampson_batch(*models((p + dp)[None]), x_k, x_k1)[0]
            c_new = cost(r_new)
            if c_new < c0:
                break
            dp = dp / 2
        else:
            break
        done = c0 - c_new < 1e-5 * c0
        p, r, c0 = p + dp, r_new, c_new
        if done:
            break
    R1, t1 = models(p[None])
    return R1[0], t1[0]
