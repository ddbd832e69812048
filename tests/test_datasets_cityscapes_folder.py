"""Cityscapes sequences with the seed paper's crop, and folders of a user's own frames."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_datasets_trees import frame_image, write_cityscapes, write_rgb

from vo.data.cityscapes import crop_box, open_cityscapes, read_camera_json
from vo.data.dataset import TripletDataset, TripletOptions
from vo.data.formats import build_training_dataset, open_sequences
from vo.data.image_folder import open_image_folder, parse_K
from vo.data.intrinsics import FootageOptions
from vo.data.kitti import SequenceError


def test_crop_box_of_full_cityscapes_frames_is_the_seed_papers():
    # 2048x1024: middle half of the rows, then 416:128 of width centred -> x 192..1856.
    assert crop_box((2048, 1024)) == (192, 256, 1856, 768)
    x0, y0, x1, y1 = crop_box((2048, 1024))
    assert (x1 - x0) / (y1 - y0) == pytest.approx(416 / 128)


def test_cityscapes_sequence_serves_the_crop_with_exact_intrinsics(tmp_path):
    write_cityscapes(tmp_path, frames=7, size=(64, 32), intrinsic=(50.0, 51.0, 31.0, 16.5))
    (seq,) = open_cityscapes(tmp_path)
    assert seq.name == "aachen_000003"
    # every second frame, as the original: 0, 2, 4, 6
    assert [p.name for p in seq.image_files] == [f"aachen_000003_{k:06d}_leftImg8bit.png"
                                                  for k in (0, 2, 4, 6)]
    np.testing.assert_allclose(seq.times, np.array([0, 2, 4, 6]) / 17.0)
    box = crop_box((64, 32))  # rows 8..24, width round(16 * 3.25) = 52 -> x 6..58
    assert box == (6, 8, 58, 24) and seq.native_size == (52, 16)
    np.testing.assert_array_equal(seq.read_image(1), frame_image((64, 32), 2, 3)[8:24, 6:58])
    np.testing.assert_allclose(seq.K_native, [[50, 0, 25], [0, 51, 8.5], [0, 0, 1]])
    # A scene point keeps its pixel: project with the full-frame K, subtract the offset.
    X = np.array([0.3, -0.1, 2.0])
    full = read_camera_json(next((tmp_path / "camera").rglob("*.json"))) @ X
    crop = seq.K_native @ X
    np.testing.assert_allclose(crop[:2] / crop[2], full[:2] / full[2] - [6, 8])


def test_cityscapes_trains_at_416x128_aspect_and_runs_split_into_sequences(tmp_path):
    write_cityscapes(tmp_path, seq="000003", first=0, frames=6)
    write_cityscapes(tmp_path, seq="000003", first=20, frames=6)  # a second run, same SEQ
    write_cityscapes(tmp_path, city="bochum", seq="000011", frames=5)
    seqs = open_sequences("cityscapes", tmp_path, None, frame_step=1)
    assert [s.name for s in seqs] == ["aachen_000003_000000", "aachen_000003_000020",
                                      "bochum_000011"]
    ds = build_training_dataset("cityscapes", tmp_path, ["bochum_000011"],
                                TripletOptions(size=(26, 8), augment=False))
    assert len(ds) == 1  # 5 frames at step 2 -> 3 frames -> one triplet
    item = ds[0]
    assert item["images"].shape == (3, 3, 8, 26)
    # 52x16 served crop scaled by 1/2 exactly (pixel-centre convention)
    np.testing.assert_allclose(item["K"].numpy()[0], [25.0, 0, (25 + 0.5) / 2 - 0.5], atol=1e-5)


def test_cityscapes_errors_name_what_is_missing(tmp_path):
    with pytest.raises(SequenceError, match="leftImg8bit_sequence"):
        open_cityscapes(tmp_path)
    write_cityscapes(tmp_path)
    with pytest.raises(SequenceError, match="zurich_000001"):
        open_cityscapes(tmp_path, ["zurich_000001"])
    for f in (tmp_path / "camera").rglob("*.json"):
        f.write_text(json.dumps({"extrinsic": {}}))
    with pytest.raises(SequenceError, match="intrinsic"):
        open_cityscapes(tmp_path)


def test_cityscapes_masks_at_file_size_are_cropped(tmp_path):
    write_cityscapes(tmp_path, frames=6)
    (seq,) = open_cityscapes(tmp_path)
    seq.mask_dir.mkdir(parents=True)
    for _k, name in enumerate(seq.frame_names):
        m = np.zeros((32, 64), np.uint16)
        m[10:14, 20:30] = 4
        assert cv2.imwrite(str(seq.mask_dir / f"{name}.png"), m)
    (seq.mask_dir / "classes.json").write_text('{"4": "car"}')
    m = seq.read_mask(0)
    assert m.shape == (16, 52) and m[2, 14] == 4 and m[0, 0] == 0
    item = TripletDataset([seq], TripletOptions(size=(52, 16)))[0]
    assert item["masks"].max() == 1 and item["instance_classes"][0] == 0


# --- folder ---------------------------------------------------------------------------------

def _frames(folder, n=4, size=(20, 10)):
    for k in range(n):
        write_rgb(folder / f"frame_{k:03d}.jpg" if k % 2 else folder / f"frame_{k:03d}.png",
                  frame_image(size, k))


def test_folder_with_K_option_and_fps(tmp_path):
    _frames(tmp_path / "walk")
    seq = open_image_folder(tmp_path / "walk", K="30,31,9.5,4.5", fps=5)
    assert len(seq) == 4 and seq.name == "walk" and seq.native_size == (20, 10)
    np.testing.assert_allclose(seq.K_native, [[30, 0, 9.5], [0, 31, 4.5], [0, 0, 1]])
    np.testing.assert_allclose(seq.times, [0, 0.2, 0.4, 0.6])
    np.testing.assert_array_equal(seq.read_image(0), frame_image((20, 10), 0))
    assert seq.read_image(1).shape == (10, 20, 3)  # jpg frames mix with png
    ds = build_training_dataset("folder", tmp_path / "walk", None,
                                TripletOptions(size=(10, 5), augment=False),
                                footage=FootageOptions(K="30,31,9.5,4.5"))
    assert len(ds) == 2


def test_folder_calibration_files(tmp_path):
    d = tmp_path / "v"
    _frames(d)
    P = "P0: 30 0 9.5 0 0 30 4.5 0 0 0 1 0\nP2: 40 0 9.5 1 0 40 4.5 0 0 0 1 0\n"
    (d / "calib.txt").write_text(P)
    assert open_image_folder(d).K_native[0, 0] == 40.0  # P2 preferred, as the colour camera
    (d / "calib.txt").unlink()
    (d / "K.txt").write_text("35 0 9.5\n0 36 4.5\n0 0 1\n")
    np.testing.assert_allclose(open_image_folder(d).K_native[1, 1], 36.0)
    (d / "K.txt").unlink()
    # no intrinsics anywhere: a 60 degree field of view is assumed, and the warning says so
    with pytest.warns(UserWarning, match="--K fx,fy,cx,cy"):
        seq = open_image_folder(d)
    assert seq.K_source["kind"] == "default"
    np.testing.assert_allclose(seq.K_native[0, 2], (seq.native_size[0] - 1) / 2)
    with pytest.raises(ValueError, match="4 numbers"):
        parse_K("1,2,3")


def test_folder_root_of_several_videos(tmp_path):
    _frames(tmp_path / "a")
    _frames(tmp_path / "b", n=3)
    seqs = open_sequences("folder", tmp_path, None, footage=FootageOptions(K="30,30,9.5,4.5"))
    assert [s.name for s in seqs] == ["a", "b"] and [len(s) for s in seqs] == [4, 3]
    (seq,) = open_sequences("folder", tmp_path, ["b"], footage=FootageOptions(K="30,30,9.5,4.5"))
    assert len(seq) == 3


def test_folder_frame_of_another_size_fails_clearly(tmp_path):
    _frames(tmp_path / "a")
    write_rgb(tmp_path / "a" / "frame_009.png", frame_image((22, 10), 9))
    seq = open_image_folder(tmp_path / "a", K="30,30,9.5,4.5")
    with pytest.raises(SequenceError, match="frame_009.png: size 22x10"):
        seq.read_image(4)


def test_trainer_config_builder_for_other_formats(tmp_path):
    from vo.data.formats import dataset_from_config

    write_cityscapes(tmp_path, frames=6)
    cfg = {"data": {"format": "cityscapes", "data_root": str(tmp_path), "sequences": [],
                    "size": [26, 8], "augment": False, "max_instances": 4,
                    "id_alignment": "iou"},
           "train": {"seed": 1}, "model": {"mode": "baseline"}}
    ds = dataset_from_config(cfg)
    assert len(ds) == 1 and ds[0]["instance_classes"].shape == (4,)
    cfg["model"]["mode"] = "motion"
    with pytest.raises(ValueError, match="vo-prep masks"):
        dataset_from_config(cfg)
