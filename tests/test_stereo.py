"""Stereo training (model.stereo, monodepth2's M+S): the other camera of a rectified pair as an
extra photometric source with the known baseline, on a tiny synthetic stereo rig."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pytest
import torch
from test_datasets_trees import RAW_C, RAW_F, RAW_SIZE, P_rect, write_raw_calib

from vo.data.dataset import TripletDataset, TripletOptions
from vo.data.kitti_raw import open_raw_sequences
from vo.method.config import ConfigError, ModelConfig
from vo.method.geometry import inverse_warp
from vo.method.model import Struct2Depth

DRIVE = "2011_09_26_drive_0001_sync"
PLANE_Z = 4.0  # metres: a fronto-parallel textured wall
BASELINE = float(P_rect(2)[0, 3] - P_rect(3)[0, 3]) / RAW_F  # 0.53 m, camera 3 right of 2
FRAMES = 4


def texture(u: np.ndarray, v: np.ndarray, k: int) -> np.ndarray:
    """Smooth RGB pattern of continuous pixel coordinates (frame k shifts it a little)."""
    u = u + 0.7 * k
    r = 0.5 + 0.4 * np.sin(u / 2.3) * np.cos(v / 3.1)
    g = 0.5 + 0.4 * np.sin(u / 3.7 + v / 5.0)
    b = 0.5 + 0.4 * np.cos(u / 1.9 - v / 4.3)
    return (np.stack([r, g, b], -1) * 255).round().astype(np.uint8)


def write_stereo_drive(root):
    """Cameras 2 and 3 of a raw drive looking at a wall PLANE_Z metres away: a wall point at
    column u of camera 2 is at column u - f b / Z of camera 3."""
    date_dir = root / "2011_09_26"
    write_raw_calib(date_dir)
    d = date_dir / DRIVE
    w, h = RAW_SIZE
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64),
                       indexing="ij")
    shift = RAW_F * BASELINE / PLANE_Z
    for cam, offset in ((2, 0.0), (3, shift)):
        for k in range(FRAMES):
            p = d / f"image_0{cam}" / "data" / f"{k:010d}.png"
            p.parent.mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(p), cv2.cvtColor(texture(u + offset, v, k), cv2.COLOR_RGB2BGR))
        stamps = [f"2011-09-26 13:02:25.{k * 100000000 + 3:09d}" for k in range(FRAMES)]
        (d / f"image_0{cam}" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    return d


class ConstantDepth(torch.nn.Module):
    """Stands in for the depth net: disparity 1 / z everywhere, at each of 4 scales."""

    def __init__(self, z: float):
        super().__init__()
        self.z = z

    def forward(self, x):
        B, _, H, W = x.shape
        return [torch.full((B, 1, H >> s, W >> s), 1.0 / self.z) for s in range(4)]


def test_partner_and_baseline_from_the_rectified_projections(tmp_path):
    write_stereo_drive(tmp_path)
    (s2, s3) = open_raw_sequences(tmp_path, [DRIVE])
    partner, T = s2.stereo_partner()
    assert partner.camera == 3 and partner.name == f"{DRIVE}_03"
    np.testing.assert_allclose(T, [[1, 0, 0, -BASELINE], [0, 1, 0, 0], [0, 0, 1, 0],
                                   [0, 0, 0, 1]], atol=1e-12)
    assert s3.stereo_partner()[0].camera == 2
    np.testing.assert_allclose(s3.stereo_partner()[1][0, 3], BASELINE, atol=1e-12)


def test_the_known_baseline_warps_the_partner_onto_the_target_at_the_true_depth(tmp_path):
    write_stereo_drive(tmp_path)
    ds = TripletDataset(open_raw_sequences(tmp_path, [f"{DRIVE}_02"]),
                        TripletOptions(size=RAW_SIZE, stereo=True))
    item = ds[0]
    assert item["stereo_image"].shape == (3, RAW_SIZE[1], RAW_SIZE[0]) and item["stereo_valid"]
    target, partner = item["images"][1][None], item["stereo_image"][None]
    T, K = item["T_stereo"][None], item["K"][None]

    def error(z):
        depth = torch.full((1, 1, RAW_SIZE[1], RAW_SIZE[0]), z)
        warped, valid = inverse_warp(partner, depth, T, K)
        return float(((warped - target).abs() * valid).sum() / (3 * valid.sum()))

    right = error(PLANE_Z)
    assert right < 0.01, right
    assert error(PLANE_Z * 2) > 5 * right and error(PLANE_Z / 2) > 5 * right
    np.testing.assert_allclose(item["K"][0, 2].item(), RAW_C[0])  # native size: K unchanged


def test_a_flip_mirrors_the_baseline(tmp_path):
    write_stereo_drive(tmp_path)
    from vo.data.dataset import augment_triplet

    seqs = open_raw_sequences(tmp_path, [f"{DRIVE}_02"])
    aug = TripletDataset(seqs, TripletOptions(size=RAW_SIZE, stereo=True, augment=True))
    signs = set()
    for epoch in range(6):
        aug.set_epoch(epoch)
        for i in range(len(aug)):
            item = aug[i]
            # the same draw on a stand-in says whether this item was flipped
            flipped = augment_triplet(torch.zeros(4, 3, 2, 2), torch.zeros(3, 2, 2), np.eye(3),
                                      None, aug.seed, epoch, i)[4]
            signs.add((flipped, float(item["T_stereo"][0, 3].sign())))
    assert signs == {(False, -1.0), (True, 1.0)}


def _batch(tmp_path, valid=True):
    write_stereo_drive(tmp_path)
    ds = TripletDataset(open_raw_sequences(tmp_path, [f"{DRIVE}_02"]),
                        TripletOptions(size=RAW_SIZE, stereo=True))
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    # temporal sources that cannot explain the target: only the stereo view can
    gen = torch.Generator().manual_seed(0)
    batch["images"][:, [0, 2]] = torch.rand(batch["images"][:, [0, 2]].shape, generator=gen)
    if not valid:
        batch["stereo_valid"][:] = False
    return batch


@pytest.mark.parametrize("auto_mask", [False, True])
def test_the_model_uses_the_stereo_view_at_the_true_depth(tmp_path, auto_mask):
    batch = _batch(tmp_path)
    l1 = {}
    for z in (PLANE_Z, 3 * PLANE_Z):
        torch.manual_seed(0)
        model = Struct2Depth(ModelConfig(stereo=True, auto_mask=auto_mask))
        model.depth_net = ConstantDepth(z)
        with torch.no_grad():
            _, terms = model(batch)
        l1[z] = float(terms["l1"])
    assert l1[PLANE_Z] < 0.5 * l1[3 * PLANE_Z], l1


def test_samples_without_a_partner_train_as_without_stereo(tmp_path):
    batch = _batch(tmp_path, valid=False)
    out = {}
    for stereo in (False, True):
        torch.manual_seed(0)
        model = Struct2Depth(ModelConfig(stereo=stereo, auto_mask=True))
        model.depth_net = ConstantDepth(PLANE_Z)
        with torch.no_grad():
            out[stereo] = float(model(batch)[1]["l1"])
    assert out[True] == pytest.approx(out[False], rel=1e-6)


def test_stereo_is_refused_with_mean_normalised_depth_and_without_its_batch_keys(tmp_path):
    with pytest.raises(ConfigError, match="stereo needs depth_normalisation='none'"):
        ModelConfig(stereo=True, depth_normalisation="mean")
    batch = _batch(tmp_path)
    del batch["T_stereo"]
    with pytest.raises(ValueError, match="T_stereo"):
        Struct2Depth(ModelConfig(stereo=True))(batch)


def test_vo_train_steps_with_stereo(tmp_path):
    from vo.cli.train import build_parser, config_from_flags
    from vo.training.trainer import train

    write_stereo_drive(tmp_path / "raw")
    out = tmp_path / "run"
    cfg, _ = config_from_flags(build_parser().parse_args([
        "--format", "kitti-raw", "--data-root", str(tmp_path / "raw"), "--size", "64x24",
        "--batch", "2", "--steps", "2", "--log-every", "1", "--device", "cpu",
        "--out", str(out), "--set", "model.stereo=true"]))
    torch.set_num_threads(1)
    assert train(cfg, stream=io.StringIO())["step"] == 2
    log = [json.loads(line) for line in (out / "metrics.jsonl").open()]
    assert all(np.isfinite(r["total"]) for r in log)


def test_kitti_odometry_layout_pairs_image_2_with_image_3(tmp_path):
    import shutil

    from test_train import write_sequence

    from vo.data.kitti import open_sequence

    seq_dir = write_sequence(tmp_path, "00", n=4, size=(64, 32))
    assert open_sequence("00", tmp_path).stereo_partner() is None  # no image_3
    shutil.copytree(seq_dir / "image_2", seq_dir / "image_3")
    calib = (seq_dir / "calib.txt").read_text().splitlines()
    p2 = calib[1].split()[1:]
    fx = float(p2[0])
    p3 = [*p2[:3], f"{-fx * 0.54}", *p2[4:]]
    (seq_dir / "calib.txt").write_text("\n".join([*calib, "P3: " + " ".join(p3)]) + "\n")
    partner, T = open_sequence("00", tmp_path).stereo_partner()
    assert partner.camera == 3 and len(partner) == 4
    np.testing.assert_allclose(T[:3, 3], [-0.54, 0, 0], atol=1e-12)
