"""Picture of a checkpoint's depth: held-out synthetic frames (with exact ground truth) and real
KITTI frames (raw drive 0009 with its velodyne points; odometry 06 without ground truth).

    python3 -m bench.plot_depth CKPT OUT.png [--synth ROOT] [--shared ../shared/data]

Inverse depth is drawn (near = bright), each map median-scaled to its ground truth where there
is one. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from bench.common import SHARED_DATA


def _predict(model, image: np.ndarray, size) -> np.ndarray:
    x = cv2.resize(np.ascontiguousarray(image), size, interpolation=cv2.INTER_AREA)
    t = torch.from_numpy(x).permute(2, 0, 1)[None].float() / 255.0
    with torch.no_grad():
        return model.predict_depth(t)[0, 0].numpy()


def _synthetic_rows(model, size, synth: str) -> list:
    """Held-out synthetic frames with their exact depth: (title, image, pred, gt) rows."""
    from vo.data import open_sequence

    rows = []
    for name, frame in (("test2", 60), ("test1", 90)):
        seq = open_sequence(name, synth)
        img = seq.read_image(frame)
        gt = seq.read_depth(frame)
        pred = cv2.resize(_predict(model, img, size), (gt.shape[1], gt.shape[0]))
        rows.append((f"synthetic {name} frame {frame} (held out)", img, pred, gt))
    return rows


def _kitti_raw_row(model, size, shared: str) -> tuple:
    """Raw drive 0009 frame 25 with its velodyne depth (Eigen projection)."""
    from vo.data.velodyne import eigen_ground_truth

    raw = Path(shared) / "kitti-raw-mini"
    drive = "2011_09_26/2011_09_26_drive_0009_sync"
    split = Path(os.environ.get("TMPDIR", "/tmp")) / "plot_depth_split.txt"
    split.write_text(f"{drive} 25 l\n")
    _, (gt,) = eigen_ground_truth(raw, split)
    img = cv2.imread(str(raw / drive / "image_02" / "data" / "0000000025.png"))[..., ::-1]
    pred = cv2.resize(_predict(model, img, size), (gt.shape[1], gt.shape[0]))
    return ("KITTI raw 0009 frame 25 (held out), velodyne", img, pred, gt)


def _kitti_odometry_row(model, size, shared: str) -> tuple:
    """Odometry 06 frame 30 (gray), without ground truth."""
    from vo.data import open_sequence

    seq = open_sequence("06", Path(shared) / "kitti-odometry-mini")
    img = seq.read_image(30)
    pred = cv2.resize(_predict(model, img, size), (img.shape[1], img.shape[0]))
    return ("KITTI odometry 06 frame 30 (gray), no ground truth", img, pred, None)


def _draw_row(ax, title: str, img: np.ndarray, pred: np.ndarray, gt: np.ndarray | None) -> None:
    """Image, median-scaled inverse depth (m^-1) and, where there is one, the ground truth."""
    valid = gt is not None and (gt > 0) & (gt < 80)
    if gt is not None:
        pred = pred * np.median(gt[valid]) / np.median(pred[valid])
    else:  # no ground truth: a 15 m median, KITTI's typical
        pred = pred * 15.0 / np.median(pred)
    vmax = 1.0 / 3.0
    ax[0].imshow(img)
    ax[0].set_title(title, fontsize=8)
    ax[1].imshow(1.0 / np.clip(pred, 3, 80), cmap="magma", vmin=1 / 80, vmax=vmax)
    ax[1].set_title("prediction (inverse depth, median-scaled)" if gt is not None else
                    "prediction (inverse depth, median set to 15 m)", fontsize=8)
    if gt is not None:
        shown = np.where(valid, 1.0 / np.clip(gt, 3, 80), np.nan)
        if (gt > 0).mean() < 0.2:  # sparse velodyne: thicken the points
            shown = cv2.dilate(np.nan_to_num(shown), np.ones((3, 3), np.uint8))
            shown[shown == 0] = np.nan
        ax[2].imshow(shown, cmap="magma", vmin=1 / 80, vmax=vmax)
        ax[2].set_title("ground truth", fontsize=8)
    for a in ax:
        a.axis("off")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("out")
    p.add_argument("--synth", default="/tmp/struct2depth-synth")
    p.add_argument("--shared", default=str(SHARED_DATA))
    args = p.parse_args()

    from vo.method.checkpoint import load_model

    model, cfg, info = load_model(args.checkpoint)
    size = tuple(cfg["data"]["size"])
    rows = _synthetic_rows(model, size, args.synth)  # (title, image, pred, gt or None)
    rows.append(_kitti_raw_row(model, size, args.shared))
    rows.append(_kitti_odometry_row(model, size, args.shared))

    fig, axes = plt.subplots(len(rows), 3, figsize=(15, 1.9 * len(rows)))
    for (title, img, pred, gt), ax in zip(rows, axes):
        _draw_row(ax, title, img, pred, gt)
    fig.suptitle(f"{Path(args.checkpoint).name} (step {info.get('step')})", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
