"""Fabricate a run directory and its KITTI-layout sequence folder (tests and benchmarks).

The scene is a street: a ground plane 1.65 m below the camera, walls 8 m
to each side and a far wall, seen by a camera driving forward with a slow yaw.
The "network" sees it up to scale: predicted depth and translations are the
metric ones divided by ``net_scale``. One car (instance 3) drives across.
Everything is written in the real file formats (run.json, poses.txt,
motions.txt, times.txt, depth/*.npy float16, objects.jsonl,
object_tracks.json, PNG images, instances_2 PNGs + classes.json, KITTI GT
poses, objects.txt).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

CAMERA_HEIGHT = 1.65
WALL_X = 8.0
FAR_Z = 60.0
CAR_ID = 3


def _pose(x: float, z: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]  # rotation about camera y (down)
    T[:3, 3] = [x, 0.0, z]
    return T


def gt_trajectory(n: int, step: float = 1.0, yaw_rate: float = 0.01) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses of a car driving forward (+z) with a slow yaw."""
    poses, x, z, yaw = [], 0.0, 0.0, 0.0
    for _ in range(n):
        poses.append(_pose(x, z, yaw))
        x += step * np.sin(yaw)
        z += step * np.cos(yaw)
        yaw += yaw_rate
    return np.array(poses)


def street_depth(K: np.ndarray, size: tuple[int, int], T_w_c: np.ndarray) -> np.ndarray:
    """Metric depth (H, W) of the street scene seen from ``T_w_c``: nearest plane along each ray."""
    W, H = size
    u, v = np.meshgrid(np.arange(W), np.arange(H))  # pixel (u, v) at integer coordinates, as in K
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, o = T_w_c[:3, :3], T_w_c[:3, 3]
    rays_w = rays_c @ R.T  # z-depth = lambda for rays_c with unit z
    best = np.full((H, W), np.inf)
    for axis, value in ((1, CAMERA_HEIGHT), (0, WALL_X), (0, -WALL_X), (2, o[2] + FAR_Z)):
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (value - o[axis]) / rays_w[..., axis]
        lam[~np.isfinite(lam) | (lam <= 0)] = np.inf
        best = np.minimum(best, lam)
    return best


def make_run_dir(root: str | Path, n_frames: int = 5, size: tuple[int, int] = (32, 16),
                 native: tuple[int, int] = (64, 32), net_scale: float = 4.0,
                 first_frame: int = 0, sequence: str = "09", objects: bool = True,
                 seed: int = 0) -> Path:
    """Write ``root/data`` (KITTI layout) and ``root/run`` (a vo-run run directory); return the run.

    Frames ``first_frame .. first_frame + n_frames - 1`` of a sequence of
    ``first_frame + n_frames + 1`` frames. Predicted poses are the GT's with
    translations divided by ``net_scale`` (so scale alignment recovers
    ``net_scale`` exactly), depth likewise.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    W, H = size
    Wn, Hn = native
    n_seq = first_frame + n_frames + 1
    K = np.array([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1.0]])

    seq_dir = root / "data" / "sequences" / sequence
    img_dir = seq_dir / "image_2"
    img_dir.mkdir(parents=True, exist_ok=True)
    (root / "data" / "poses").mkdir(parents=True, exist_ok=True)
    gt_world = gt_trajectory(n_seq)
    # The sequence's world is its frame 0; the run starts at first_frame.
    gt_file = root / "data" / "poses" / f"{sequence}.txt"
    np.savetxt(gt_file, gt_world[:, :3, :4].reshape(-1, 12), fmt="%.9e")
    (seq_dir / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n_seq)))

    # Car: drives along +x in front of the camera, 10 m ahead of the run's first frame.
    car_T = []
    for i in range(n_seq):
        T = np.eye(4)
        T[:3, 3] = [-3.0 + 0.5 * i, CAMERA_HEIGHT - 0.8, gt_world[first_frame, 2, 3] + 10.0]
        car_T.append(T)
    if objects:
        with open(seq_dir / "objects.txt", "w") as f:
            for i, T in enumerate(car_T):
                f.write(f"{i} {CAR_ID} car " + " ".join(f"{v:.9e}" for v in T[:3, :4].ravel())
                        + "\n")
        mask_dir = seq_dir / "instances_2"
        mask_dir.mkdir(exist_ok=True)
        (mask_dir / "classes.json").write_text(json.dumps({str(CAR_ID): "car"}))

    base = rng.integers(40, 200, size=(Hn, Wn, 3)).astype(np.float32)
    base = cv2.GaussianBlur(base, (0, 0), 3)
    for i in range(n_seq):
        shift = np.roll(base, i * 2, axis=1)
        cv2.imwrite(str(img_dir / f"{i:06d}.png"), shift.astype(np.uint8))
        if objects:
            m = np.zeros((Hn, Wn), np.uint16)
            m[Hn // 2: Hn // 2 + Hn // 4, Wn // 3: Wn // 3 + Wn // 5] = CAR_ID
            cv2.imwrite(str(seq_dir / "instances_2" / f"{i:06d}.png"), m)

    run = root / "run"
    (run / "depth").mkdir(parents=True, exist_ok=True)
    frames = list(range(first_frame, first_frame + n_frames))
    G = np.linalg.inv(gt_world[first_frame]) @ gt_world[frames]  # re-based metric truth
    pred = G.copy()
    pred[:, :3, 3] /= net_scale
    np.savetxt(run / "poses.txt", pred[:, :3, :4].reshape(-1, 12), fmt="%.9e")
    motions = np.linalg.inv(pred[:-1]) @ pred[1:]
    np.savetxt(run / "motions.txt", motions[:, :3, :4].reshape(-1, 12), fmt="%.9e")
    (run / "times.txt").write_text("".join(f"{0.1 * f:.6e}\n" for f in frames))
    for k, f in enumerate(frames):
        d = street_depth(K, size, G[k]) / net_scale
        np.save(run / "depth" / f"{f:06d}.npy", d.astype(np.float16))

    if objects:
        from scipy.spatial.transform import Rotation

        T_r_w = np.linalg.inv(gt_world[first_frame])  # run world <- sequence world
        lines = []
        # The last frame of the run has no pair (k, k+1) inside the run: no line for it.
        for k, f in enumerate(frames[:-1]):
            T_w_k = G[k]
            o_k, o_k1 = T_r_w @ car_T[f], T_r_w @ car_T[f + 1]
            M_k = np.linalg.inv(T_w_k) @ o_k1 @ np.linalg.inv(o_k) @ T_w_k
            c_cam = (np.linalg.inv(T_w_k) @ o_k[:, 3])[:3]
            lines.append(json.dumps({
                "frame": f, "id": CAR_ID, "class": "car",
                "t": (M_k[:3, 3] / net_scale).tolist(),
                "r": Rotation.from_matrix(M_k[:3, :3]).as_rotvec().tolist(),
                "centroid_px": [float(W / 2), float(H / 2)],
                "centroid_cam": (c_cam / net_scale).tolist(), "pixels": 12}))
        track_pos = [((T_r_w @ car_T[f])[:3, 3] / net_scale).tolist() for f in frames]
        (run / "objects.jsonl").write_text("\n".join(lines) + "\n")
        (run / "object_tracks.json").write_text(json.dumps(
            {"tracks": [{"id": CAR_ID, "class": "car", "frames": frames, "positions": track_pos}]}))

    manifest = {
        "format": "vo-run", "version": 1, "sequence": sequence,
        "data_root": str(root / "data"), "camera": 2, "image_dir": str(img_dir),
        "mode": "motion", "first_frame": first_frame, "frame_count": n_frames,
        "image_size": [W, H], "native_size": [Wn, Hn], "preprocess": {"kind": "resize"},
        "intrinsics": K.tolist(), "checkpoint": {"path": "synthetic", "sha256": "0" * 64},
        "config": {}, "gt_poses": str(gt_file), "has_objects": objects,
        "timings": {"total_s": 0.0, "frames_per_s": 0.0},
        "versions": {"vo": "0.1.0"}, "motion_source": "synthetic",
    }
    (run / "run.json").write_text(json.dumps(manifest, indent=1))
    return run
