"""Where the geometric back-end's constant direction offset comes from (issue 22): each
estimate of the translation's direction against each reference, per clip.

    python3 -m bench.bench_direction_reference [--shared ../shared/data] [--clips 04,06]
        [--raw-drive 2011_09_26_drive_0005_sync] [--synth-root DIR | --synth-seeds 102,103]
        [--synth-frames 120] [--synth-lengths 0.6,inf] [--chord 10]
        [--skip synth,raw,clips] [--json OUT.json]

Estimates (each pair k -> k+1, no network involved: the direction needs none):

- ``mono``: the back-end's own path, :func:`vo.inference.tracking.track_corners` (FAST, Lucas-
  Kanade at 640 px width) and :func:`~vo.inference.two_view.essential_motion` (5-point
  MAGSAC++, Sampson polish); ``mono_native``: the same tracked at native size; ``mono_sift``:
  SIFT matches (ratio 0.7) into the same solver: a matcher that shares nothing with LK.
- ``stereo_lk`` / ``stereo_sift``, where the clip has its rectified partner camera: metric
  depth of frame k's points from the stereo pair (LK along the row, or SIFT matches on the
  same row), then PnP + RANSAC and Levenberg-Marquardt into frame k+1: a direction of travel
  that needs no monocular epipolar geometry.

References: the ground truth (KITTI odometry poses, a raw drive's GPS/IMU poses through the
drive's calibration, the synthetic streets' exact poses) and, where there is stereo, the
stereo estimates. Each estimate's pair motions are chained with the stereo (else the ground
truth's) lengths and compared as chords over ``--chord`` frames in camera k (one pair is
noise-bound on the slow raw drive); the offset is the mean of azimuth (about y, + right) and
elevation (about x, + down) differences in degrees, with their spread.

On the synthetic streets (rendered at KITTI's 1242x375, static scenario, straight pairs of at
least 0.6 m and at most 1 deg of rotation) the estimates are also fed exact correspondences
(from the rendered depth) and exact ones with 0.3 px of noise, so the solver and the tracker
are judged apart. On clips without stereo the principal point is moved by the half-pixel
term of the 640 px resize, ``(s - 1) / 2``, and by 4 px: how large a K-convention error
would have to be.

Printed, never asserted; nothing is tuned here. 06 is a scored clip (its stereo pair is a
reference, no choice is made on it); the held-out 07 and raw drive 0009 are refused.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.common import SHARED_DATA, check_results_path, write_results

HELD_OUT = ("07", "2011_09_26_drive_0009_sync")
LK_STEREO = {"winSize": (21, 21), "maxLevel": 3}


def angles(t: np.ndarray) -> np.ndarray:
    """Azimuth and elevation (deg) of a camera-frame direction (x right, y down, z forward)."""
    return np.degrees([np.arctan2(t[0], t[2]), np.arctan2(t[1], t[2])])


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


# ----------------------------------------------------------------------------- matchers


def _lk(a: np.ndarray, b: np.ndarray, pts: np.ndarray, guess: np.ndarray | None = None,
        fb_px: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """``pts`` of ``a`` tracked into ``b`` at native size with a forward-backward check."""
    import cv2

    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 0.001)
    p = pts.astype(np.float32).reshape(-1, 1, 2)
    if guess is None:
        q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, criteria=crit, **LK_STEREO)
    else:
        q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, guess.astype(np.float32).reshape(-1, 1, 2),
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, criteria=crit,
                                            **LK_STEREO)
    r, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, q, p.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                         criteria=crit, **LK_STEREO)
    ok = ((st.ravel() == 1) & (st2.ravel() == 1)
          & (np.linalg.norm((r - p).reshape(-1, 2), axis=1) < fb_px))
    return q.reshape(-1, 2).astype(np.float64), ok


class Sift:
    """SIFT keypoints and ratio-test matches (a matcher independent of Lucas-Kanade)."""

    def __init__(self, n: int = 4000, ratio: float = 0.7) -> None:
        import cv2

        self.sift, self.bf, self.ratio = cv2.SIFT_create(n), cv2.BFMatcher(cv2.NORM_L2), ratio

    def features(self, gray: np.ndarray):
        kp, des = self.sift.detectAndCompute(gray, None)
        return np.array([k.pt for k in kp], float).reshape(-1, 2), des

    def match(self, d0, d1) -> np.ndarray:
        """(M, 2) index pairs passing the ratio test."""
        if d0 is None or d1 is None or len(d0) < 2 or len(d1) < 2:
            return np.zeros((0, 2), int)
        pairs = [m for m in self.bf.knnMatch(d0, d1, k=2) if len(m) == 2]
        return np.array([(a.queryIdx, a.trainIdx) for a, b in pairs
                         if a.distance < self.ratio * b.distance], int).reshape(-1, 2)

    def pair(self, g0, g1) -> tuple[np.ndarray, np.ndarray]:
        (p0, d0), (p1, d1) = self.features(g0), self.features(g1)
        m = self.match(d0, d1)
        return p0[m[:, 0]], p1[m[:, 1]]


def mono_matches(g0, g1, which: str, sift: Sift | None):
    """Correspondences of a pair: the back-end's tracker, the same at native size, or SIFT."""
    from vo.inference.geometric import GeometricConfig
    from vo.inference.tracking import track_corners

    if which == "sift":
        return sift.pair(g0, g1)
    cfg = GeometricConfig() if which == "tracker" else replace(GeometricConfig(), track_width=0)
    a, b, _ = track_corners(g0, g1, cfg)
    return a, b


def mono_motion(pts_k, pts_k1, K, cfg=None) -> np.ndarray | None:
    """``T_k_k+1`` with a unit translation from the back-end's essential-matrix solver (its
    defaults, or ``cfg``)."""
    from vo.inference.geometric import GeometricConfig
    from vo.inference.two_view import essential_motion

    est = essential_motion(np.asarray(pts_k, float), np.asarray(pts_k1, float), K,
                           cfg or GeometricConfig())
    return None if est is None else np.linalg.inv(_T(est[0], est[1]))


# ------------------------------------------------------------------------------- stereo


def triangulate_rectified(pts_l: np.ndarray, pts_r: np.ndarray, K: np.ndarray, baseline: float,
                          max_depth: float = 60.0, max_dy: float = 0.5) -> np.ndarray:
    """Camera points (N, 3) of a rectified pair's matches (left, right pixels), NaN where the
    rows disagree by more than ``max_dy`` px, the disparity is under 2 px or the depth beyond
    ``max_depth``."""
    d = pts_l[:, 0] - pts_r[:, 0]
    ok = (np.abs(pts_l[:, 1] - pts_r[:, 1]) < max_dy) & (d > 2.0)
    z = np.where(ok, K[0, 0] * baseline / np.where(ok, d, 1.0), np.nan)
    z[z > max_depth] = np.nan
    return np.c_[(pts_l[:, 0] - K[0, 2]) / K[0, 0] * z, (pts_l[:, 1] - K[1, 2]) / K[1, 1] * z, z]


def pnp_motion(X_k: np.ndarray, pts_k1: np.ndarray, K: np.ndarray,
               min_inliers: int = 30) -> np.ndarray | None:
    """``T_k_k+1`` (metric) from camera-k points and their pixels in k+1: PnP + RANSAC (1 px),
    then Levenberg-Marquardt on the inliers."""
    import cv2

    ok = np.all(np.isfinite(X_k), axis=1) & np.all(np.isfinite(pts_k1), axis=1)
    if ok.sum() < min_inliers:
        return None
    X, p = np.ascontiguousarray(X_k[ok]), np.ascontiguousarray(pts_k1[ok])
    cv2.setRNGSeed(0)
    found, rvec, tvec, idx = cv2.solvePnPRansac(X, p, K, None, iterationsCount=500,
                                                reprojectionError=1.0, confidence=0.999)
    if not found or idx is None or len(idx) < min_inliers:
        return None
    i = idx.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X[i], p[i], K, None, rvec, tvec)
    return np.linalg.inv(_T(cv2.Rodrigues(rvec)[0], tvec))


def stereo_lk_motion(L0, R0, L1, K, baseline) -> np.ndarray | None:
    """Stereo PnP on Lucas-Kanade: FAST corners of the left frame k at native size, matched
    along the row into the right frame, tracked into the left frame k+1."""
    from vo.inference.geometric import GeometricConfig
    from vo.inference.tracking import detect_corners

    pts = detect_corners(L0, replace(GeometricConfig(), max_corners=2000))
    q, ok_s = _lk(L0, R0, pts, pts - [20.0, 0.0])
    X = triangulate_rectified(pts, q, K, baseline)
    X[~ok_s] = np.nan
    p1, ok_t = _lk(L0, L1, pts)
    X[~ok_t] = np.nan
    return pnp_motion(X, p1, K)


def stereo_sift_motion(L0, R0, L1, K, baseline, sift: Sift) -> np.ndarray | None:
    """Stereo PnP on SIFT: left k - right k matches on the row, left k - left k+1 matches."""
    (p0, d0), (q0, e0), (p1, d1) = (sift.features(g) for g in (L0, R0, L1))
    ms, mt = sift.match(d0, e0), sift.match(d0, d1)
    X0 = np.full((len(p0), 3), np.nan)
    X0[ms[:, 0]] = triangulate_rectified(p0[ms[:, 0]], q0[ms[:, 1]], K, baseline, max_dy=1.0)
    return pnp_motion(X0[mt[:, 0]], p1[mt[:, 1]], K)


# ------------------------------------------------------------------------------ offsets


def chain(motions: list, lengths: list[float]) -> np.ndarray:
    """Poses (N+1, 4, 4) of pair motions whose translations are given ``lengths``."""
    poses = [np.eye(4)]
    for T, s in zip(motions, lengths):
        T = np.array(T, float)
        T[:3, 3] *= s / max(np.linalg.norm(T[:3, 3]), 1e-12)
        poses.append(poses[-1] @ T)
    return np.array(poses)


def chord_angles(poses: np.ndarray, step: int, min_length: float = 0.2) -> np.ndarray:
    """(N - step, 2) azimuth / elevation of the motion from k to k+step in camera k (NaN
    where it is shorter than ``min_length``)."""
    out = np.full((len(poses) - step, 2), np.nan)
    for k in range(len(poses) - step):
        d = (np.linalg.inv(poses[k]) @ poses[k + step])[:3, 3]
        if np.linalg.norm(d) >= min_length:
            out[k] = angles(d)
    return out


def offset(diff: np.ndarray) -> dict:
    """Mean and spread of angle differences (N, 2), NaN rows left out."""
    d = diff[np.all(np.isfinite(diff), axis=1)]
    if not len(d):
        return {"n": 0}
    return {"n": len(d), "offset_deg": d.mean(0).round(4).tolist(),
            "median_deg": np.median(d, 0).round(4).tolist(), "sd_deg": d.std(0).round(4).tolist()}


def chord_offsets(name: str, estimates: dict, gt: np.ndarray, step: int) -> list[dict]:
    """Every estimate against the ground truth and against each stereo estimate, as chords
    over ``step`` frames; pairs where an estimate failed take the reference's motion."""
    gt_motions = [np.linalg.inv(gt[j]) @ gt[j + 1] for j in range(len(gt) - 1)]
    base = [s if s is not None else g
            for s, g in zip(estimates.get("stereo_lk", gt_motions), gt_motions)]
    lengths = [np.linalg.norm(T[:3, 3]) for T in base]
    filled = {k: [m if m is not None else b for m, b in zip(v, base)]
              for k, v in estimates.items()}
    chords = {k: chord_angles(chain(v, lengths), step) for k, v in filled.items()}
    chords["ground truth"] = chord_angles(gt, step)
    refs = ["ground truth"] + [k for k in estimates if k.startswith("stereo")]
    rows = []
    for ref in refs:
        for est, motions in estimates.items():
            if est != ref:
                rows.append({"clip": name, "estimate": est, "against": ref, "chord": step,
                             "failed_pairs": sum(m is None for m in motions),
                             **offset(chords[est] - chords[ref])})
    return rows


# -------------------------------------------------------------------------------- clips


def principal_point_variants(K: np.ndarray, width: int) -> dict:
    """K with the principal point moved by the 640 px resize's half-pixel term and by 4 px."""
    from vo.inference.geometric import GeometricConfig

    hp = (width / GeometricConfig().track_width - 1) / 2
    out = {}
    for label, dx, dy in ((f"cx+{hp:.2f}", hp, 0), (f"cx-{hp:.2f}", -hp, 0),
                          (f"cy+{hp:.2f}", 0, hp), (f"cy-{hp:.2f}", 0, -hp), ("cx+4", 4, 0)):
        K2 = K.copy()
        K2[0, 2] += dx
        K2[1, 2] += dy
        out[f"mono, {label} px"] = K2
    return out


def clip_estimates(left, right, K: np.ndarray, baseline: float | None, n: int) -> dict:
    """Each estimate's list of pair motions ``T_k_k+1`` (None where it failed)."""
    sift = Sift()
    est: dict[str, list] = {"mono": [], "mono_native": [], "mono_sift": []}
    if right is not None:
        est.update(stereo_lk=[], stereo_sift=[])
    else:
        est.update({k: [] for k in principal_point_variants(K, left(0).shape[1])})
    for j in range(n - 1):
        L0, L1 = left(j), left(j + 1)
        pts = mono_matches(L0, L1, "tracker", sift)
        est["mono"].append(mono_motion(*pts, K))
        est["mono_native"].append(mono_motion(*mono_matches(L0, L1, "native", sift), K))
        est["mono_sift"].append(mono_motion(*sift.pair(L0, L1), K))
        if right is not None:
            R0 = right(j)
            est["stereo_lk"].append(stereo_lk_motion(L0, R0, L1, K, baseline))
            est["stereo_sift"].append(stereo_sift_motion(L0, R0, L1, K, baseline, sift))
        else:
            for label, K2 in principal_point_variants(K, L0.shape[1]).items():
                est[label].append(mono_motion(*pts, K2))
    return est


def open_clip(shared: Path, name: str, raw_drive: str):
    """``(left reader, right reader or None, K, baseline, ground truth, frames)`` of an
    odometry clip (its left gray camera where it has one) or of ``raw``: the raw drive's
    gray pair 00/01."""
    from vo.data.kitti import Sequence
    from vo.data.kitti_raw import RawSequence

    if name == "raw":
        seq = RawSequence(shared / "kitti-raw-train" / raw_drive[:10] / raw_drive, 0)
    else:
        root = shared / "kitti-odometry-mini"
        cam = 0 if (root / "sequences" / name / "image_0").is_dir() else 2
        seq = Sequence(root / "sequences" / name, cam, root / "poses" / f"{name}.txt")
    partner = seq.stereo_partner()

    def reader(s):
        return lambda j: _gray(s.read_image(j, keep_gray=True))
    right, baseline = (None, None) if partner is None else (reader(partner[0]),
                                                            float(-partner[1][0, 3]))
    return (reader(seq), right, np.asarray(seq.K_native, float), baseline, seq.poses,
            len(seq))


def bench_clip(shared: Path, name: str, raw_drive: str, step: int) -> list[dict]:
    left, right, K, baseline, gt, n = open_clip(shared, name, raw_drive)
    label = raw_drive if name == "raw" else name
    return chord_offsets(label, clip_estimates(left, right, K, baseline, n), gt[:n], step)


# ---------------------------------------------------------------------------- synthetic


def exact_correspondences(pts_k: np.ndarray, depth_k: np.ndarray, K: np.ndarray,
                          T_k_k1: np.ndarray, size: tuple[int, int]):
    """Integer pixels of frame k with their rendered depth, moved by the exact motion into
    frame k+1: ``(pts_k, pts_k1)`` of the points that stay in view (W, H ``size``)."""
    iu, iv = np.rint(pts_k[:, 0]).astype(int), np.rint(pts_k[:, 1]).astype(int)
    z = depth_k[iv, iu]
    ok = (z > 0.5) & (z < 200.0)
    p, z = np.c_[iu, iv][ok].astype(float), z[ok]
    X = np.c_[(p[:, 0] - K[0, 2]) / K[0, 0] * z, (p[:, 1] - K[1, 2]) / K[1, 1] * z, z]
    T_k1_k = np.linalg.inv(T_k_k1)
    uv = (X @ T_k1_k[:3, :3].T + T_k1_k[:3, 3]) @ K.T
    q = uv[:, :2] / uv[:, 2:]
    inside = (q[:, 0] >= 0) & (q[:, 0] <= size[0] - 1) & (q[:, 1] >= 0) & (q[:, 1] <= size[1] - 1)
    return p[inside], q[inside]


def synthetic_pairs(seq, max_rotation_deg: float = 1.0, lengths=(0.6, np.inf)):
    """Indices k of a synthetic sequence's straight pairs whose motion is within ``lengths``
    (m; by default at least 0.6 m: KITTI 04 / 06-like)."""
    out = []
    for k in range(len(seq) - 1):
        T = np.linalg.inv(seq.poses[k]) @ seq.poses[k + 1]
        rot = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
        if lengths[0] <= np.linalg.norm(T[:3, 3]) <= lengths[1] and rot <= max_rotation_deg:
            out.append(k)
    return out


def synthetic_errors(seq, lengths=(0.6, np.inf), noise_px: float = 0.3) -> dict:
    """Per straight pair, each estimate's direction minus the exact one (deg)."""
    import cv2

    from vo.inference.geometric import GeometricConfig
    from vo.inference.tracking import detect_corners

    K = np.asarray(seq.K_native, float)
    rng, sift, errs = np.random.default_rng(0), Sift(), {}
    solvers = {"": None, ", plain RANSAC": replace(GeometricConfig(), robust="ransac"),
               ", no Sampson polish": replace(GeometricConfig(), refine_essential=False)}
    for k in synthetic_pairs(seq, lengths=lengths):
        T = np.linalg.inv(seq.poses[k]) @ seq.poses[k + 1]
        g0, g1 = (_gray(seq.read_image(j, keep_gray=True)) for j in (k, k + 1))
        depth = cv2.imread(str(seq.path / "depth_2" / f"{k:06d}.png"),
                           cv2.IMREAD_UNCHANGED).astype(float) / 256.0
        p, q = exact_correspondences(detect_corners(g0, GeometricConfig()), depth, K, T,
                                     (g0.shape[1], g0.shape[0]))
        for label, cfg in solvers.items():
            M = mono_motion(p, q, K, cfg) if len(p) >= 30 else None
            if M is not None:
                errs.setdefault("exact" + label, []).append(angles(M[:3, 3]) - angles(T[:3, 3]))
        matches = {f"exact + {noise_px} px noise":
                   (p, q + rng.normal(0.0, noise_px, q.shape)),
                   "mono": mono_matches(g0, g1, "tracker", sift),
                   "mono_native": mono_matches(g0, g1, "native", sift),
                   "mono_sift": sift.pair(g0, g1)}
        for name, (a, b) in matches.items():
            M = mono_motion(a, b, K) if len(a) >= 30 else None
            if M is not None:
                errs.setdefault(name, []).append(angles(M[:3, 3]) - angles(T[:3, 3]))
    return errs


def render_synthetic(root: Path, seeds: list[int], frames: int) -> list[str]:
    """KITTI-size static synthetic streets (1242x375) rendered under ``root``."""
    from vo.synth.writer import generate

    names = []
    for seed in seeds:
        name = f"dirref_s{seed}"
        if not (root / "sequences" / name).is_dir():
            generate(name, root, frames=frames, seed=seed, size=(1242, 375), scenario="static")
        names.append(name)
    return names


def bench_synthetic(root: Path, names: list[str], lengths=(0.6, np.inf)) -> list[dict]:
    from vo.data import open_sequence

    pooled: dict[str, list] = {}
    for name in names:
        for est, e in synthetic_errors(open_sequence(name, root), lengths).items():
            pooled.setdefault(est, []).extend(e)
    label = f"synthetic {'+'.join(names)}, pairs of {lengths[0]}-{lengths[1]} m"
    return [{"clip": label, "estimate": est, "against": "exact poses", "chord": 1,
             **offset(np.array(e)),
             "sem_deg": (np.std(e, axis=0) / np.sqrt(len(e))).round(4).tolist()}
            for est, e in pooled.items()]


# ---------------------------------------------------------------------------------- main


def print_table(rows: list[dict]) -> None:
    print("\n| clip | estimate | against | chord (frames) | n | offset az / el (deg) "
          "| median az / el | spread az / el | offset's standard error |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if not r.get("n"):
            print(f"| {r['clip']} | {r['estimate']} | {r['against']} | {r['chord']} | 0 | | | | |")
            continue
        o, m, s = r["offset_deg"], r["median_deg"], r["sd_deg"]
        e = r.get("sem_deg")  # pairs are independent on the synthetic streets only
        sem = f"{e[0]:.3f} / {e[1]:.3f}" if e else "(overlapping chords)"
        print(f"| {r['clip']} | {r['estimate']} | {r['against']} | {r['chord']} | {r['n']} | "
              f"{o[0]:+.3f} / {o[1]:+.3f} | {m[0]:+.3f} / {m[1]:+.3f} | "
              f"{s[0]:.3f} / {s[1]:.3f} | {sem} |")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=SHARED_DATA)
    ap.add_argument("--clips", default="04,06", help="odometry clips (07 is refused)")
    ap.add_argument("--raw-drive", default="2011_09_26_drive_0005_sync")
    ap.add_argument("--synth-root", type=Path, default=None,
                    help="data root of KITTI-size synthetic sequences to use (else rendered)")
    ap.add_argument("--synth-seqs", default=None, help="their names (with --synth-root)")
    ap.add_argument("--synth-seeds", default="102,103")
    ap.add_argument("--synth-frames", type=int, default=120)
    ap.add_argument("--synth-lengths", default="0.6,inf", metavar="MIN,MAX",
                    help="the synthetic pairs' motion (m): 0.6,inf is KITTI 04 / 06's speed; "
                         "0.2,0.6 raw drive 0005's")
    ap.add_argument("--chord", type=int, default=10)
    ap.add_argument("--skip", default="", help="comma list of synth, raw, clips")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    try:
        lengths = tuple(float(v) for v in args.synth_lengths.split(","))
    except ValueError:
        lengths = ()
    if len(lengths) != 2 or not 0 <= lengths[0] < lengths[1]:
        ap.exit(2, f"bench_direction_reference: --synth-lengths {args.synth_lengths!r}: "
                   f"expected MIN,MAX in metres with 0 <= MIN < MAX\n")
    args.synth_lengths = lengths
    bad = [c for c in args.clips.split(",") + [args.raw_drive] if c in HELD_OUT]
    if bad:
        ap.exit(2, f"bench_direction_reference: --clips / --raw-drive: {bad[0]} is held out "
                   f"(scored only at the very end, never analysed here)\n")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    check_results_path(args.json)
    import cv2

    cv2.setNumThreads(1)
    skip, rows = set(args.skip.split(",")), []
    if "synth" not in skip:
        with tempfile.TemporaryDirectory() as tmp:
            root = args.synth_root or Path(tmp)
            names = (args.synth_seqs.split(",") if args.synth_seqs else render_synthetic(
                root, [int(s) for s in args.synth_seeds.split(",")], args.synth_frames))
            rows += bench_synthetic(root, names, args.synth_lengths)
            print_table(rows)
    clips = ([] if "raw" in skip else ["raw"]) + ([] if "clips" in skip else
                                                   args.clips.split(","))
    for name in clips:
        rows += bench_clip(args.shared, name, args.raw_drive, args.chord)
        print_table([r for r in rows if r["chord"] == args.chord and r["clip"] in (
            name, args.raw_drive)])
    print_table(rows)
    write_results(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
