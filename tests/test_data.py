"""Sequence readers: real KITTI clips, generated layouts, bad input."""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

from vo.data import Preprocess, SequenceError, open_sequence, parse_calib
from vo.data.instances import align_triplet_ids, keep_common_ids, renumber
from vo.data.preprocess import flip_intrinsics, parse_size, scale_intrinsics


def make_sequence(root, name="00", n=5, size=(40, 24), camera=2, gray=False, masks=False,
                  times=True, poses=True):
    seq = root / "sequences" / name
    img_dir = seq / f"image_{camera}"
    img_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        shape = (size[1], size[0]) if gray else (size[1], size[0], 3)
        cv2.imwrite(str(img_dir / f"{i:06d}.png"), rng.integers(0, 255, shape, dtype=np.uint8))
    P = "100 0 20 0 0 100 12 0 0 0 1 0"
    (seq / "calib.txt").write_text(f"P0: {P}\nP{camera}: {P}\n")
    if times:
        (seq / "times.txt").write_text("\n".join(f"{i * 0.1:e}" for i in range(n)) + "\n")
    if poses:
        (root / "poses").mkdir(exist_ok=True)
        line = "1 0 0 0 0 1 0 0 0 0 1 0\n"
        (root / "poses" / f"{name}.txt").write_text(line * n)
    if masks:
        mdir = seq / f"instances_{camera}"
        mdir.mkdir()
        for i in range(n):
            m = np.zeros((size[1], size[0]), np.uint16)
            m[5:15, 5 + i:15 + i] = 7
            cv2.imwrite(str(mdir / f"{i:06d}.png"), m)
        (mdir / "classes.json").write_text(json.dumps({"7": "car"}))
    return seq


def test_real_clips(kitti_mini):
    s06 = open_sequence("06", kitti_mini)
    assert len(s06) == 51 and s06.native_size == (1226, 370) and s06.camera == 0
    assert s06.K_native[0, 0] == pytest.approx(707.0912)
    assert s06.poses.shape == (51, 4, 4)
    np.testing.assert_allclose(s06.poses[0], np.eye(4), atol=1e-9)
    assert s06.times.shape == (51,)
    img = s06.read_image(50)
    assert img.shape == (370, 1226, 3) and img.dtype == np.uint8
    assert np.array_equal(img[..., 0], img[..., 2])  # gray repeated
    gray = s06.read_image(50, keep_gray=True)
    assert gray.shape == (370, 1226) and np.array_equal(gray, img[..., 0])
    # resizing the one channel and repeating it gives the bytes of resizing the 3-channel copy
    for size in ((416, 128), (208, 64), (1300, 400)):
        pre = Preprocess(size, s06.native_size)
        assert np.array_equal(pre.image(gray), pre.image(img)), size
    assert Preprocess((1226, 370), s06.native_size).image(gray).shape == (370, 1226, 3)
    with pytest.warns(UserWarning, match="10 Hz"):
        s01 = open_sequence("01", kitti_mini)
    assert len(s01) == 51 and s01.native_size == (1241, 376)
    assert s01.K_native[0, 0] == pytest.approx(718.856)
    np.testing.assert_allclose(s01.times[:3], [0.0, 0.1, 0.2])
    assert s01.poses.shape == (51, 4, 4)


def test_triplets_from_real_clip(kitti_mini):
    from vo.data.dataset import TripletDataset, TripletOptions

    seq = open_sequence("06", kitti_mini)
    ds = TripletDataset([seq], TripletOptions(size=(104, 32)))
    assert len(ds) == 49
    item = ds[0]
    assert item["images"].shape == (3, 3, 32, 104)
    assert float(item["images"].min()) >= 0.0 and float(item["images"].max()) <= 1.0
    K = item["K"].numpy()
    assert K[0, 0] == pytest.approx(707.0912 * 104 / 1226, rel=1e-5)
    # frame k of triplet 0 is frame 1 of the sequence
    direct = Preprocess((104, 32), seq.native_size).image(seq.read_image(1))
    np.testing.assert_allclose(item["images"][1].permute(1, 2, 0).numpy() * 255, direct, atol=1e-3)


def test_layout_variants(tmp_path):
    make_sequence(tmp_path, "a", camera=2, gray=False)
    make_sequence(tmp_path, "b", camera=0, gray=True, times=False, poses=False)
    sa = open_sequence("a", tmp_path)
    assert sa.camera == 2 and sa.read_image(0).shape == (24, 40, 3)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        sb = open_sequence("b", tmp_path)
    assert sb.camera == 0 and sb.poses is None and sb.read_image(0).shape == (24, 40, 3)
    # poses beside the sequence are accepted too
    (tmp_path / "sequences" / "b" / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 5)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        assert open_sequence("b", tmp_path).poses.shape == (5, 4, 4)


def test_masks_and_classes(tmp_path):
    make_sequence(tmp_path, "m", masks=True)
    seq = open_sequence("m", tmp_path)
    assert seq.has_masks and seq.class_map == {7: "car"}
    assert seq.read_mask(0).dtype == np.uint16
    from vo.data.dataset import TripletDataset, TripletOptions

    item = TripletDataset([seq], TripletOptions(size=(40, 24)))[0]
    assert set(np.unique(item["masks"].numpy())) == {0, 1}
    assert item["instance_classes"][0] == 0 and item["instance_classes"][1] == -1


def test_errors_name_the_file(tmp_path):
    with pytest.raises(SequenceError, match="not found.*available"):
        open_sequence("zz", tmp_path)
    seq = make_sequence(tmp_path, "e")
    # pose count mismatch
    (tmp_path / "poses" / "e.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3)
    with pytest.raises(SequenceError, match=r"e\.txt: 3 poses but 5 frames"):
        open_sequence("e", tmp_path)
    # malformed pose files name the line (rundir's reader); a frame-index column is refused
    for text, msg in (("1 0 0 0 0 1 0 0 0 0 1 0\n" * 4 + "1 0 0 0 0 1 0 0 0 0 1 x\n",
                       r"e\.txt:5: not a number"),
                      ("1 0 0 0 0 1 0 0 0 0 1 nan\n" * 5, r"e\.txt:1: NaN or inf"),
                      ("".join(f"{i} 1 0 0 0 0 1 0 0 0 0 1 0\n" for i in range(5)),
                       r"e\.txt: expected 12 numbers per line, got 13")):
        (tmp_path / "poses" / "e.txt").write_text(text)
        with pytest.raises(SequenceError, match=msg):
            open_sequence("e", tmp_path)
    (tmp_path / "poses" / "e.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 5)
    # malformed calib
    (seq / "calib.txt").write_text("P2: 1 2 3\n")
    with pytest.raises(SequenceError, match="calib.txt:1: P2 must have 12 numbers"):
        open_sequence("e", tmp_path)
    (seq / "calib.txt").write_text("P0: " + " ".join(["1"] * 12) + "\n")
    with pytest.raises(SequenceError, match="needs P2"):
        open_sequence("e", tmp_path)
    (seq / "calib.txt").write_text("P2: " + " ".join(["1"] * 12) + "\n")
    # a frame of another size
    cv2.imwrite(str(seq / "image_2" / "000003.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(SequenceError, match="000003.png: image size 10x10 differs"):
        open_sequence("e", tmp_path)
    cv2.imwrite(str(seq / "image_2" / "000003.png"), np.zeros((24, 40, 3), np.uint8))
    # truncated PNG
    p = seq / "image_2" / "000004.png"
    p.write_bytes(p.read_bytes()[:-30])
    s = open_sequence("e", tmp_path)
    with pytest.raises(SequenceError, match="000004.png: truncated"):
        s.read_image(4)
    # no images
    empty = tmp_path / "sequences" / "x" / "image_0"
    empty.mkdir(parents=True)
    with pytest.raises(SequenceError, match="no images"):
        open_sequence("x", tmp_path)


def test_calib_parser_subset(tmp_path):
    f = tmp_path / "calib.txt"
    f.write_text("P1: " + " ".join(["2"] * 12) + "\nTr: " + " ".join(["0"] * 12) + "\n")
    c = parse_calib(f)
    assert set(c) == {"P1", "Tr"} and c["P1"].shape == (3, 4)


def test_intrinsics_follow_resize_crop_flip():
    K = np.array([[100.0, 0, 49.5], [0, 100, 19.5], [0, 0, 1]])
    K2 = scale_intrinsics(K, 0.5, 0.5)
    # the image centre stays the image centre: (49.5 + 0.5) * 0.5 - 0.5 = 24.5
    assert K2[0, 2] == 24.5 and K2[1, 2] == 9.5 and K2[0, 0] == 50
    pre = Preprocess((50, 20), (100, 40), box=(0, 0, 100, 40))
    np.testing.assert_allclose(pre.K(K), K2)
    # an off-centre principal point (at the centre, cx = (W-1)/2, a flip changes nothing):
    # column u of the flipped image is column W-1-u of the original
    K_off = np.array([[100.0, 0, 30.0], [0, 100, 19.5], [0, 0, 1]])
    flipped = flip_intrinsics(K_off, 100)
    assert flipped[0, 2] == 69.0 and flipped[0, 0] == 100 and flipped[1, 2] == 19.5
    X = np.array([0.7, -0.2, 4.0])  # a point, and its mirror x -> -x
    u = (K_off @ X)[0] / X[2]
    u_mirror = (flipped @ (X * [-1, 1, 1]))[0] / X[2]
    assert u_mirror == pytest.approx(100 - 1 - u)
    np.testing.assert_array_equal(flip_intrinsics(flipped, 100), K_off)
    assert parse_size("416x128") == (416, 128)
    with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
        parse_size("416")


def test_id_alignment_greedy_iou():
    a = np.zeros((20, 20), np.int64)
    b, c = a.copy(), a.copy()
    a[2:8, 2:8] = 5
    b[2:8, 3:9] = 9   # same object, new id
    c[2:8, 4:10] = 4
    a[12:18, 12:18] = 6   # vanishes in frame 3 -> background
    b[12:18, 12:18] = 2
    out = align_triplet_ids([a, b, c])
    assert set(np.unique(out[0])) == {0, 5}
    assert (out[1] == 5).sum() == 36 and (out[2] == 5).sum() == 36
    # low overlap (IoU <= 0.3) is not matched
    d = np.zeros_like(a)
    d[2:8, 7:13] = 1
    assert not align_triplet_ids([a, d, d])[0].any()
    e = np.where(a == 6, 0, a)
    common = keep_common_ids([a, a, e])
    assert set(np.unique(common[0])) == {0, 5}
    masks, classes, order = renumber(out, {5: 3}, max_instances=4)
    assert order == [5] and classes.tolist() == [3, -1, -1, -1] and masks.max() == 1
