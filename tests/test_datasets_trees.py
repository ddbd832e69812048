"""Small generated trees in each real layout, shared by the dataset and vo-prep tests.

Calibration files are written in the real formats (with the text fields KITTI and Cityscapes
put in them); images are tiny and carry a per-frame pattern so that frame order is checkable.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

# A KITTI-like rig, small: 64 x 24 pixels.
RAW_SIZE = (64, 24)
RAW_F = 40.0
RAW_C = (31.5, 11.5)
# Velodyne (x forward, y left, z up) -> camera 0 (x right, y down, z forward).
R_VELO_CAM = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_VELO_CAM = np.array([0.0, -0.08, -0.27])
BASELINE_02 = 0.06  # metres; P_rect_02[0, 3] = f * 0.06 (camera 2 sits left of camera 0)


def frame_image(size: tuple[int, int], k: int, seed: int = 0) -> np.ndarray:
    """uint8 (H, W, 3) RGB pattern that differs per frame k (textured, for resizing)."""
    w, h = size
    rng = np.random.default_rng(1000 * seed + k)
    base = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    base[:, :, 0] = (np.arange(w)[None, :] * 4 + 7 * k) % 256
    return base


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def box_mask(size: tuple[int, int], boxes: list[tuple[int, int, int, int, int]]) -> np.ndarray:
    """uint16 (H, W) with ``id`` inside each ``(x0, y0, x1, y1, id)``."""
    w, h = size
    m = np.zeros((h, w), dtype=np.uint16)
    for x0, y0, x1, y1, i in boxes:
        m[y0:y1, x0:x1] = i
    return m


def P_rect(camera: int) -> np.ndarray:
    tx = {0: 0.0, 1: -0.54, 2: BASELINE_02, 3: -0.47}[camera]
    return np.array([[RAW_F, 0.0, RAW_C[0], RAW_F * tx],
                     [0.0, RAW_F, RAW_C[1], 0.0],
                     [0.0, 0.0, 1.0, 0.0]])


def _nums(a) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(a, dtype=np.float64).reshape(-1))


def write_raw_calib(date_dir: Path, R_rect: np.ndarray | None = None) -> None:
    """calib_cam_to_cam.txt and calib_velo_to_cam.txt in the KITTI raw format."""
    date_dir.mkdir(parents=True, exist_ok=True)
    R_rect = np.eye(3) if R_rect is None else R_rect
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for c in range(4):
        lines += [f"S_0{c}: 1.392000e+03 5.120000e+02",
                  f"K_0{c}: {_nums(np.eye(3) * 700)}",
                  f"D_0{c}: {_nums(np.zeros(5))}",
                  f"R_0{c}: {_nums(np.eye(3))}",
                  f"T_0{c}: {_nums(np.zeros(3))}",
                  f"S_rect_0{c}: {RAW_SIZE[0]:.6e} {RAW_SIZE[1]:.6e}",
                  f"R_rect_0{c}: {_nums(R_rect if c == 0 else np.eye(3))}",
                  f"P_rect_0{c}: {_nums(P_rect(c))}"]
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(
        "calib_time: 15-Mar-2012 11:37:16\n"
        f"R: {_nums(R_VELO_CAM)}\nT: {_nums(T_VELO_CAM)}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n")


def write_raw_drive(root: Path, date: str = "2011_09_26", drive: int = 1, frames: int = 5,
                    cameras=(2, 3), velodyne: dict[int, np.ndarray] | None = None,
                    R_rect: np.ndarray | None = None) -> Path:
    """A KITTI raw drive: images, timestamps, optional velodyne scans. Returns the drive dir."""
    date_dir = root / date
    if not (date_dir / "calib_cam_to_cam.txt").is_file():
        write_raw_calib(date_dir, R_rect)
    d = date_dir / f"{date}_drive_{drive:04d}_sync"
    for c in cameras:
        for k in range(frames):
            write_rgb(d / f"image_0{c}" / "data" / f"{k:010d}.png",
                      frame_image(RAW_SIZE, k, seed=c))
        stamps = [f"{date.replace('_', '-')} 13:02:{25 + k // 10:02d}.{(k % 10) * 100000000 + 3:09d}"
                  for k in range(frames)]
        (d / f"image_0{c}" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    for k, pts in (velodyne or {}).items():
        p = d / "velodyne_points" / "data" / f"{k:010d}.bin"
        p.parent.mkdir(parents=True, exist_ok=True)
        np.asarray(pts, dtype=np.float32).tofile(p)
    return d


def velo_points_for_pixels(pixels: list[tuple[int, int]], x_velo: float,
                           R_rect: np.ndarray | None = None) -> np.ndarray:
    """Velodyne points on the plane x_velo = const that land on the given (col, row) pixels
    of camera 2 under the Eigen rule ``pixel = round(u) - 1``: aim at u = col + 1, v = row + 1."""
    R_rect = np.eye(3) if R_rect is None else R_rect
    P = P_rect(2)
    out = []
    for col, row in pixels:
        u, v = col + 1.0, row + 1.0
        # Solve P @ R_rect @ (R p + T) ~ (u, v, 1) with p_x = x_velo: 2 equations, 2 unknowns.
        M = P @ np.block([[R_rect @ R_VELO_CAM, (R_rect @ T_VELO_CAM)[:, None]],
                          [np.zeros((1, 3)), np.ones((1, 1))]])
        # rows: a_i . (x, y, z, 1); want a0 - u a2 = 0, a1 - v a2 = 0
        A = np.stack([M[0] - u * M[2], M[1] - v * M[2]])
        lhs = A[:, 1:3]
        rhs = -(A[:, 0] * x_velo + A[:, 3])
        y, z = np.linalg.solve(lhs, rhs)
        out.append([x_velo, y, z, 0.5])
    return np.array(out, dtype=np.float32)


def write_kitti_odometry(root: Path, name: str = "04", frames: int = 5,
                         size: tuple[int, int] = (48, 16), masks: dict | None = None,
                         classes: dict | None = None) -> Path:
    """ROOT/sequences/NAME with image_2, calib.txt (P0..P3), times.txt, optional masks."""
    d = root / "sequences" / name
    for k in range(frames):
        write_rgb(d / "image_2" / f"{k:06d}.png", frame_image(size, k, seed=7))
    P = np.array([[30.0, 0, 23.5, 0], [0, 30.0, 7.5, 0], [0, 0, 1, 0]])
    (d / "calib.txt").write_text("".join(f"P{c}: {_nums(P)}\n" for c in range(4)))
    (d / "times.txt").write_text("".join(f"{k * 0.1:.6e}\n" for k in range(frames)))
    if masks:
        md = d / "instances_2"
        md.mkdir(parents=True, exist_ok=True)
        for k, m in masks.items():
            assert cv2.imwrite(str(md / f"{k:06d}.png"), m.astype(np.uint16))
        (md / "classes.json").write_text(json.dumps({str(k): v for k, v in (classes or {}).items()}))
    return d


def moving_box_masks(size, frames: int) -> dict[int, np.ndarray]:
    """Two boxes per frame moving right by 1 px a frame (ids 3 = car, 9 = person), plus a
    one-frame blob (id 5) that the triplet alignment must drop."""
    out = {}
    for k in range(frames):
        boxes = [(4 + k, 3, 16 + k, 11, 3), (28 + k, 2, 34 + k, 14, 9)]
        if k == 2:
            boxes.append((40, 10, 46, 15, 5))
        out[k] = box_mask(size, boxes)
    return out


def write_cityscapes(root: Path, city: str = "aachen", seq: str = "000003", first: int = 0,
                     frames: int = 7, size: tuple[int, int] = (64, 32),
                     intrinsic=(50.0, 51.0, 31.0, 16.5), split: str = "train") -> None:
    """leftImg8bit_sequence + camera JSON (as Cityscapes ships it: one per annotated frame)."""
    img_dir = root / "leftImg8bit_sequence" / split / city
    for k in range(first, first + frames):
        write_rgb(img_dir / f"{city}_{seq}_{k:06d}_leftImg8bit.png", frame_image(size, k, 3))
    cam = {"extrinsic": {"baseline": 0.209313, "pitch": 0.038, "roll": 0.0, "x": 1.7,
                         "y": 0.1, "yaw": -0.0195, "z": 1.22},
           "intrinsic": dict(zip(("fx", "fy", "u0", "v0"), intrinsic))}
    cam_dir = root / "camera" / split / city
    cam_dir.mkdir(parents=True, exist_ok=True)
    (cam_dir / f"{city}_{seq}_{first + frames // 2:06d}_camera.json").write_text(
        json.dumps(cam, indent=4))


def test_planted_velodyne_points_aim_at_their_pixels():
    pts = velo_points_for_pixels([(10, 5), (0, 0)], 8.0)
    homog = np.c_[pts[:, :3], np.ones(2)]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_VELO_CAM, T_VELO_CAM
    proj = (P_rect(2) @ T @ homog.T).T
    np.testing.assert_allclose(proj[:, 0] / proj[:, 2], [11.0, 1.0], atol=1e-4)
    np.testing.assert_allclose(proj[:, 1] / proj[:, 2], [6.0, 1.0], atol=1e-4)


REPO_ROOT = Path(__file__).resolve().parents[1]
