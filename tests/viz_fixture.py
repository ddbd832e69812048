"""Fabricate a run directory and its KITTI-layout sequence folder (tests and benchmarks).

The scene is a street: a ground plane 1.65 m below the camera, walls 10 m
to each side, a far wall 60 m ahead, seen by a camera driving forward along
gentle curves; the images, masks and depth are ray-cast from it.
The "network" sees it up to scale: predicted depth and translations are the
metric ones divided by ``net_scale``. One car (instance 3) drives across.
The run directory is written by the real writer (:class:`rundir.RunWriter`:
run.json, poses.txt, motions.txt, poses_tum.txt, times.txt, depth/*.npy
float16, objects.jsonl, object_tracks.json); the sequence folder in the real
file formats (PNG images, instances_2 PNGs + classes.json, KITTI GT poses,
objects.txt).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from rundir import RunWriter, write_poses

CAMERA_HEIGHT = 1.65
WALL_X = 10.0  # walls at STREET_CX +- WALL_X
STREET_CX = 3.2
FAR_Z = 60.0
CAR_ID = 3
PARKED_ID = 4


def _pose(x: float, z: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]  # rotation about camera y (down)
    T[:3, 3] = [x, 0.0, z]
    return T


def gt_trajectory(n: int, step: float = 1.0) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses driving forward (+z) along gentle S-curves
    (yaw ``0.08 sin(i / 40)``), so the path stays within the street (x in [0, 6.4] m)."""
    poses, x, z = [], 0.0, 0.0
    for i in range(n):
        yaw = 0.08 * np.sin(i / 40.0)
        poses.append(_pose(x, z, yaw))
        x += step * np.sin(yaw)
        z += step * np.cos(yaw)
    return np.array(poses)


CAR_HALF = np.array([0.8, 0.75, 2.0])  # half extents (m): width, height, length


def render_street(K: np.ndarray, size: tuple[int, int], T_w_c: np.ndarray,
                  car_T_w_o: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast the street scene from ``T_w_c`` (sequence world): metric depth (H, W),
    BGR image (H, W, 3) uint8 and instance mask (H, W) uint16 (the car is ``CAR_ID``).

    Pixel (u, v) looks along ``K^-1 [u, v, 1]`` (integer pixel coordinates, as
    open3d and the networks back-project). The ground is a checkerboard with
    lane marks, the walls are striped, the far wall is plain.
    """
    W, H = size
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    R, o = T_w_c[:3, :3], T_w_c[:3, 3]
    rays_w = rays_c @ R.T  # a ray of unit camera-z: its parameter is the depth
    best = np.full((H, W), np.inf)
    which = np.zeros((H, W), np.int8)
    for i, (axis, value) in enumerate(((1, CAMERA_HEIGHT), (0, STREET_CX + WALL_X), (0, STREET_CX - WALL_X),
                                       (2, o[2] + FAR_Z)), start=1):
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (value - o[axis]) / rays_w[..., axis]
        lam[~np.isfinite(lam) | (lam <= 0)] = np.inf
        closer = lam < best
        best[closer], which[closer] = lam[closer], i
    if car_T_w_o is not None:  # slab test against the car's box, in the car's frame
        Ro, to = car_T_w_o[:3, :3], car_T_w_o[:3, 3]
        o_o, d_o = Ro.T @ (o - to), rays_w @ Ro
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-CAR_HALF - o_o) / d_o, (CAR_HALF - o_o) / d_o
        t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (t_near <= t_far) & (t_near > 0) & (t_near < best)
        best[hit], which[hit] = t_near[hit], 5
    X = o + rays_w * best[..., None]
    img = np.zeros((H, W, 3), np.float32)
    ground = which == 1
    chk = ((np.floor(X[..., 0] / 2) + np.floor(X[..., 2] / 2)) % 2)[ground]
    img[ground] = np.stack([90 + 25 * chk] * 3, -1)
    lane = ground & (np.abs(X[..., 0] - STREET_CX) < 0.12) & ((X[..., 2] % 6) < 3)
    img[lane] = (230, 230, 230)
    for i, base in ((2, (60, 90, 170)), (3, (150, 110, 70))):
        m = which == i
        stripe = ((X[..., 2][m] % 4) < 2)[:, None]
        img[m] = np.where(stripe, np.array(base, np.float32), np.array(base, np.float32) * 0.7)
    img[which == 4] = (200, 170, 140)
    img[which == 5] = (40, 40, 210)
    mask = np.where(which == 5, CAR_ID, 0).astype(np.uint16)
    return best, img.clip(0, 255).astype(np.uint8), mask


def car_pose(i: int, cam_z: float) -> np.ndarray:
    """``T_w_o`` of the car at frame i: it weaves in the street 12-15 m ahead, without turning."""
    T = np.eye(4)
    T[:3, 3] = [STREET_CX + 3.0 * np.sin(0.07 * i), CAMERA_HEIGHT - CAR_HALF[1],
                cam_z + 12.0 + 3.0 * np.sin(0.05 * i)]
    return T


def make_run_dir(root: str | Path, n_frames: int = 5, size: tuple[int, int] = (32, 16),
                 native: tuple[int, int] = (64, 32), net_scale: float = 4.0,
                 first_frame: int = 0, sequence: str = "09", objects: bool = True,
                 yaw_drift: float = 0.0) -> Path:
    """Write ``root/data`` (KITTI layout) and ``root/run`` (a vo-run run directory); return the run.

    Frames ``first_frame .. first_frame + n_frames - 1`` of a sequence of
    ``first_frame + n_frames + 1`` frames. Predicted poses are the GT's,
    re-based to the run's first frame, with translations divided by
    ``net_scale`` (so alignment recovers ``net_scale`` exactly) and an extra
    ``yaw_drift`` (rad) per frame; depth is the true one divided by
    ``net_scale``. Object lines follow docs/run-directory.md: ``centroid_cam``
    is the mean of the back-projected mask pixels, tracks chain ``M_k``.
    """
    root = Path(root)
    W, H = size
    Wn, Hn = native
    n_seq = first_frame + n_frames + 1
    K = np.array([[0.58 * W, 0, W / 2], [0, 0.58 * W * (H / W) * (Wn / Hn), H / 2], [0, 0, 1.0]])
    K_native = np.diag([Wn / W, Hn / H, 1.0]) @ K

    seq_dir = root / "data" / "sequences" / sequence
    img_dir = seq_dir / "image_2"
    img_dir.mkdir(parents=True, exist_ok=True)
    (root / "data" / "poses").mkdir(parents=True, exist_ok=True)
    gt_world = gt_trajectory(n_seq)  # the sequence's world is its frame 0, as in KITTI
    gt_file = root / "data" / "poses" / f"{sequence}.txt"
    write_poses(gt_file, gt_world)
    (seq_dir / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n_seq)))
    car_T = [car_pose(i, gt_world[i, 2, 3]) for i in range(n_seq)] if objects else None
    if objects:
        _write_gt_objects(seq_dir, car_T, n_seq)

    frames = list(range(first_frame, first_frame + n_frames))
    depth_m, masks_net = _render_sequence(seq_dir, K, K_native, size, native, gt_world, car_T,
                                          frames)
    motions = _predicted_motions(gt_world, first_frame, frames, net_scale, yaw_drift)
    manifest = {
        "sequence": sequence, "data_root": str(root / "data"), "camera": 2,
        "image_dir": str(img_dir), "mode": "motion", "first_frame": first_frame,
        "frame_count": n_frames, "image_size": [W, H], "native_size": [Wn, Hn],
        "preprocess": {"kind": "resize"}, "intrinsics": K.tolist(),
        "checkpoint": {"path": "synthetic", "sha256": "0" * 64}, "config": {},
        "gt_poses": str(gt_file), "has_objects": objects,
        "timings": {"total_s": 0.0, "frames_per_s": 0.0}, "motion_source": "synthetic",
    }
    # overwrite: a second call on the same root replaces the run, as writing in place did
    writer = RunWriter(root / "run", overwrite=True, protect=(root / "data",))
    try:
        pred = _write_trajectory_and_depth(writer, motions, frames, depth_m, net_scale)
        if objects:
            writer.write_json("object_tracks.json",
                              _object_records(writer, frames, masks_net, depth_m, gt_world, car_T,
                                              pred, K, size, net_scale))
        return writer.finish(manifest)
    except BaseException:
        writer.abort()
        raise


def _write_gt_objects(seq_dir: Path, car_T: list[np.ndarray], n_seq: int) -> None:
    """instances_2/classes.json and objects.txt: the moving car, and a parked car behind the
    left wall (never seen), as vo-synth lists every object."""
    mask_dir = seq_dir / "instances_2"
    mask_dir.mkdir(exist_ok=True)
    (mask_dir / "classes.json").write_text(json.dumps({str(CAR_ID): "car"}))
    with open(seq_dir / "objects.txt", "w") as f:
        f.writelines(f"{i} {CAR_ID} car " + " ".join(f"{v:.9e}" for v in T[:3, :4].ravel())
                     + "\n" for i, T in enumerate(car_T))
        parked = " ".join(f"{v:.9e}" for v in np.eye(4)[:3, :4].ravel()).split()
        parked[3], parked[11] = f"{STREET_CX - WALL_X - 5:.3f}", "20.0"
        f.writelines(f"{i} {PARKED_ID} car " + " ".join(parked) + "\n" for i in range(n_seq))


def _render_sequence(seq_dir: Path, K: np.ndarray, K_native: np.ndarray, size: tuple[int, int],
                     native: tuple[int, int], gt_world: np.ndarray,
                     car_T: list[np.ndarray] | None, frames: list[int]) -> tuple[dict, dict]:
    """Write every frame's image_2 PNG (and instances_2 PNG with objects) at ``native`` size;
    return the run's frames' metric depth (H, W) and instance masks at the network ``size``."""
    masks_net, depth_m = {}, {}
    for i in range(len(gt_world)):
        car = car_T[i] if car_T is not None else None
        _, img, mask = render_street(K_native, native, gt_world[i], car)
        cv2.imwrite(str(seq_dir / "image_2" / f"{i:06d}.png"), img)
        if car_T is not None:
            cv2.imwrite(str(seq_dir / "instances_2" / f"{i:06d}.png"), mask)
        if i in frames:
            d, _, m = render_street(K, size, gt_world[i], car)
            depth_m[i], masks_net[i] = d, m
    return depth_m, masks_net


def _predicted_motions(gt_world: np.ndarray, first_frame: int, frames: list[int],
                       net_scale: float, yaw_drift: float) -> np.ndarray:
    """The "network's" motions M_k (n - 1, 4, 4): the true ones with translations divided by
    ``net_scale``, then an extra yaw of ``yaw_drift`` rad each."""
    from scipy.spatial.transform import Rotation

    G = np.linalg.inv(gt_world[first_frame]) @ gt_world[frames]  # re-based metric truth
    drift = np.eye(4)
    drift[:3, :3] = Rotation.from_rotvec([0.0, yaw_drift, 0.0]).as_matrix()
    motions = np.linalg.inv(G[:-1]) @ G[1:]
    motions[:, :3, 3] /= net_scale
    return motions @ drift


def _write_trajectory_and_depth(writer: RunWriter, motions: np.ndarray, frames: list[int],
                                depth_m: dict, net_scale: float) -> np.ndarray:
    """Poses (chained by the writer), depth in network units and times; return the
    predicted poses T_w_k (n, 4, 4)."""
    writer.add_first_pose()
    pred = [writer.T_w_k.copy()]
    for M in motions:  # the writer chains T_w_k+1 = T_w_k @ M_k
        pred.append(writer.add_motion(M).copy())
    for f in frames:
        writer.add_depth(f, depth_m[f] / net_scale)
    writer.write_times(0.1 * np.asarray(frames, dtype=np.float64))
    return np.array(pred)


def _object_records(writer: RunWriter, frames: list[int], masks_net: dict, depth_m: dict,
                    gt_world: np.ndarray, car_T: list[np.ndarray], pred: np.ndarray,
                    K: np.ndarray, size: tuple[int, int], net_scale: float) -> dict:
    """Add the car's ``objects.jsonl`` records to ``writer``; return ``object_tracks.json``.

    Lines follow docs/run-directory.md: ``centroid_cam`` is the mean of the back-projected
    mask pixels, the track chains ``M_k`` from the first observed centroid.
    """
    from scipy.spatial.transform import Rotation

    W, H = size
    track_frames, track_pos = [], []
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    for k, f in enumerate(frames[:-1]):  # pairs (k, k+1) inside the run
        m = masks_net[f] == CAR_ID
        if not m.any():
            continue
        T_w_k = gt_world[f]
        M_k = np.linalg.inv(T_w_k) @ car_T[f + 1] @ np.linalg.inv(car_T[f]) @ T_w_k
        d = depth_m[f][m] / net_scale
        pts = np.stack([(u[m] - K[0, 2]) / K[0, 0] * d, (v[m] - K[1, 2]) / K[1, 1] * d, d], -1)
        c_cam = pts.mean(0)
        writer.add_object({
            "frame": f, "id": CAR_ID, "class": "car",
            "t": (M_k[:3, 3] / net_scale).tolist(),
            "r": Rotation.from_matrix(M_k[:3, :3]).as_rotvec().tolist(),
            "centroid_px": [float(u[m].mean()), float(v[m].mean())],
            "centroid_cam": c_cam.tolist(), "pixels": int(m.sum())})
        M_net = M_k.copy()
        M_net[:3, 3] /= net_scale
        if not track_pos:
            track_frames.append(f)
            track_pos.append(pred[k] @ np.append(c_cam, 1.0))
        if track_frames[-1] == f:  # the track continues while the car stays in view
            track_frames.append(f + 1)
            track_pos.append(pred[k] @ M_net @ np.linalg.inv(pred[k]) @ track_pos[-1])
    return {"tracks": [{"id": CAR_ID, "class": "car", "frames": track_frames,
                        "positions": [p[:3].tolist() for p in track_pos]}] if track_pos else []}
