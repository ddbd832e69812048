"""The original struct2depth strip format: our sequence -> strips -> the same training items."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from test_datasets_trees import moving_box_masks, write_kitti_odometry, write_rgb

from vo.data import open_sequence
from vo.data.dataset import TripletDataset, TripletOptions
from vo.data.formats import build_training_dataset
from vo.data.kitti import SequenceError
from vo.data.struct2depth import (
    Struct2DepthStrips,
    decode_fseg,
    format_cam,
    parse_cam,
    write_strips,
)

SIZE = (48, 16)
CLASSES = {3: "car", 9: "person", 5: "car"}


@pytest.fixture()
def seq(tmp_path):
    write_kitti_odometry(tmp_path / "kitti", "04", frames=6, size=SIZE,
                         masks=moving_box_masks(SIZE, 6), classes=CLASSES)
    return open_sequence("04", tmp_path / "kitti")


def _same_items(a, b, image_atol=0.0):
    assert a.keys() == b.keys()
    assert torch.allclose(a["images"], b["images"], atol=image_atol)
    assert torch.allclose(a["K"], b["K"], atol=1e-5)
    assert torch.equal(a["masks"], b["masks"])
    assert torch.equal(a["instance_classes"], b["instance_classes"])
    assert torch.equal(a["index"], b["index"])


def test_round_trip_gives_the_triplet_dataset_items(seq, tmp_path):
    out = tmp_path / "strips"
    lines = write_strips(seq, out, size=(24, 8))
    assert lines == [f"04 {k:010d}" for k in range(1, 5)]  # middle frame indices
    assert (out / "train.txt").read_text().splitlines() == lines
    strip = cv2.imread(str(out / "04" / "0000000001.png"), cv2.IMREAD_UNCHANGED)
    assert strip.shape == (8, 72, 3)
    cam = (out / "04" / "0000000001_cam.txt").read_text().strip()
    assert cam.count(",") == 8 and "\n" not in cam
    fseg = cv2.imread(str(out / "04" / "0000000002-fseg.png"), cv2.IMREAD_UNCHANGED)
    assert fseg.dtype == np.uint16 and fseg.shape == (8, 72)

    ref = TripletDataset([seq], TripletOptions(size=(24, 8), augment=False))
    got = Struct2DepthStrips(out)
    assert len(got) == len(ref) == 4
    for i in range(4):
        _same_items(ref[i], got[i])
    # The one-frame blob (id 5, frame 2) is not in all three frames: dropped by alignment.
    assert set(np.unique(fseg)) <= {0, 3, 9}
    item = got[1]
    assert item["masks"].max() == 2 and item["instance_classes"][:3].tolist() == [0, 3, -1]


def test_augmented_items_match_too(seq, tmp_path):
    write_strips(seq, tmp_path / "s", size=(24, 8))
    ref = TripletDataset([seq], TripletOptions(size=(24, 8), augment=True, seed=5))
    got = build_training_dataset("struct2depth", tmp_path / "s", None,
                                 TripletOptions(size=(24, 8), augment=True, seed=5))
    for epoch in (0, 1):
        ref.set_epoch(epoch)
        got.set_epoch(epoch)
        for i in range(len(ref)):
            _same_items(ref[i], got[i], image_atol=1e-6)


def test_original_8bit_colour_fseg_reads_back_the_same_instances(seq, tmp_path):
    write_strips(seq, tmp_path / "a", size=(24, 8), fseg_bits=8)
    seg = cv2.imread(str(tmp_path / "a" / "04" / "0000000001-fseg.png"), cv2.IMREAD_UNCHANGED)
    assert seg.dtype == np.uint8 and seg.shape == (8, 72, 3)
    assert np.array_equal(seg[:, :, 0], seg[:, :, 2])
    ref = TripletDataset([seq], TripletOptions(size=(24, 8)))
    got = Struct2DepthStrips(tmp_path / "a")
    for i in range(len(ref)):
        _same_items(ref[i], got[i])


def test_reads_a_strip_folder_as_the_original_wrote_it(tmp_path):
    """No _classes.json, 3-channel fseg, numbers as Python's str(float): a foreign folder."""
    d = tmp_path / "city" / "aachen_1"
    frames = [np.full((4, 6, 3), 40 * k, np.uint8) for k in range(3)]
    write_rgb(d / "0000000001.png", np.concatenate(frames, axis=1))
    (d / "0000000001_cam.txt").write_text("5.5,0.0,2.5,0.0,6.0,1.5,0.0,0.0,1.0")
    seg = np.zeros((4, 18, 3), np.uint8)
    seg[1:3, 1:3] = seg[1:3, 7:9] = seg[1:3, 13:15] = 7
    assert cv2.imwrite(str(d / "0000000001-fseg.png"), seg)
    (tmp_path / "city" / "train.txt").write_text("aachen_1 0000000001\n")
    item = Struct2DepthStrips(tmp_path / "city")[0]
    assert item["images"].shape == (3, 3, 4, 6)
    assert item["images"][2].max().item() == pytest.approx(80 / 255)
    np.testing.assert_allclose(item["K"].numpy(), [[5.5, 0, 2.5], [0, 6, 1.5], [0, 0, 1]])
    assert item["masks"][:, 1, 1].tolist() == [1, 1, 1]
    assert item["instance_classes"][0].item() == 6  # "other": the original has no classes


def test_resizing_strips_scales_intrinsics(seq, tmp_path):
    write_strips(seq, tmp_path / "s", size=(24, 8))
    ds = Struct2DepthStrips(tmp_path / "s", size=(12, 4))
    ref = TripletDataset([seq], TripletOptions(size=(12, 4)))
    np.testing.assert_allclose(ds[0]["K"].numpy(), ref[0]["K"].numpy(), atol=1e-5)
    assert ds[0]["images"].shape == (3, 3, 4, 12)


def test_colour_coded_fseg_gets_one_id_per_colour():
    seg = np.zeros((2, 3, 3), np.uint8)
    seg[0, 0] = (10, 200, 30)
    seg[1, 2] = (10, 200, 31)
    ids = decode_fseg(seg)
    assert ids[0, 0] != ids[1, 2] and ids[0, 1] == 0 and set(np.unique(ids)) == {0, 1, 2}


def test_cam_text_round_trips_and_bad_files_fail_clearly(tmp_path):
    K = np.array([[241.67446, 0, 204.16801], [0, 246.28486, 59.000832], [0, 0, 1]])
    p = tmp_path / "0000000001_cam.txt"
    p.write_text(format_cam(K))
    np.testing.assert_array_equal(parse_cam(p), K)
    p.write_text("1,2,3")
    with pytest.raises(SequenceError, match="9 numbers"):
        parse_cam(p)
    with pytest.raises(SequenceError, match="train.txt"):
        Struct2DepthStrips(tmp_path)


def test_second_sequence_appends_to_train_list(seq, tmp_path):
    write_strips(seq, tmp_path / "s", size=(24, 8))
    write_strips(seq, tmp_path / "s", size=(24, 8), folder="04_again")
    write_strips(seq, tmp_path / "s", size=(24, 8))  # rewriting 04 does not duplicate lines
    lines = (tmp_path / "s" / "train.txt").read_text().splitlines()
    assert len(lines) == 8 and len(set(lines)) == 8
    classes = json.loads((tmp_path / "s" / "04" / "0000000001_classes.json").read_text())
    assert classes == {"3": "car", "9": "person"}


def test_round_trip_on_real_kitti_frames(kitti_mini, tmp_path):
    """Real gray KITTI odometry frames (1226x370) -> 416x128 strips -> identical items."""
    seq = open_sequence("06", kitti_mini, camera=0)
    lines = write_strips(seq, tmp_path / "s", size=(416, 128), step=5)
    assert len(lines) == len(range(0, 51, 5)) - 2
    strip = cv2.imread(str(tmp_path / "s" / "06" / "0000000005.png"), cv2.IMREAD_UNCHANGED)
    assert strip.shape == (128, 1248, 3)
    K = parse_cam(tmp_path / "s" / "06" / "0000000005_cam.txt")
    assert K[0, 0] == pytest.approx(707.0912 * 416 / 1226)
    got = Struct2DepthStrips(tmp_path / "s")
    item = got[3]
    ref = TripletDataset([seq], TripletOptions(size=(416, 128)))
    # strip 3 is frames 15, 20, 25; TripletDataset item 19 is frames 19, 20, 21: compare the
    # middle frame and K, which are the same frame and camera.
    assert torch.equal(item["images"][1], ref[19]["images"][1])
    assert torch.allclose(item["K"], ref[19]["K"])
    assert item["masks"].abs().sum() == 0 and (item["instance_classes"] == -1).all()


def test_8bit_fseg_renumbers_large_ids_and_keeps_their_classes(tmp_path):
    masks = {k: m.astype(np.uint16) for k, m in moving_box_masks(SIZE, 4).items()}
    for m in masks.values():
        m[m == 3] = 300
        m[m == 9] = 7000
    write_kitti_odometry(tmp_path / "k", "05", frames=4, size=SIZE, masks=masks,
                         classes={300: "bus", 7000: "bicycle"})
    seq = open_sequence("05", tmp_path / "k")
    write_strips(seq, tmp_path / "s", size=SIZE, fseg_bits=8)
    seg = cv2.imread(str(tmp_path / "s" / "05" / "0000000001-fseg.png"), cv2.IMREAD_UNCHANGED)
    assert seg.dtype == np.uint8 and set(np.unique(seg)) == {0, 1, 2}
    classes = json.loads((tmp_path / "s" / "05" / "0000000001_classes.json").read_text())
    assert sorted(classes.values()) == ["bicycle", "bus"]
    ref = TripletDataset([seq], TripletOptions(size=SIZE))
    got = Struct2DepthStrips(tmp_path / "s")
    for i in range(len(ref)):
        _same_items(ref[i], got[i])
