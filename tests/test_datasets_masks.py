"""Instance masks from other tools: COCO RLE and polygons, PNG id images, IoU linking,
and the segmenter wiring with a stand-in model."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_datasets_trees import box_mask, write_kitti_odometry

from vo.data import open_sequence
from vo.data.kitti import SequenceError
from vo.data.masks_import import (
    counts_to_rle_string,
    decode_segmentation,
    import_masks,
    link_instances,
    mask_to_counts,
    polygons_to_mask,
    rle_decode_counts,
    rle_string_to_counts,
)
from vo.data.segmenter import SegmenterUnavailable, load_segmenter, segment_sequence

SIZE = (40, 16)


# --- RLE ----------------------------------------------------------------------------------

@pytest.mark.parametrize("text,counts", [
    ("123", [1, 2, 3]),            # one 5-bit group each
    ("1232", [1, 2, 3, 4]),        # 4th count stored as 4 - 2
    ("512O", [5, 1, 2, 0]),        # delta -1: group 31 with the sign bit
    ("T3", [100]),                 # 100 = 4 + 3*32: continuation bit on the first group
])
def test_compressed_rle_by_hand(text, counts):
    assert rle_string_to_counts(text) == counts
    assert counts_to_rle_string(counts) == text


def test_rle_is_column_major_background_first():
    # 3x2 image (H=3, W=2): column 0 = [0, 1, 1], column 1 = [1, 0, 0]
    m = rle_decode_counts([1, 3, 2], (3, 2))
    np.testing.assert_array_equal(m, [[0, 1], [1, 0], [1, 0]])
    assert mask_to_counts(m) == [1, 3, 2]
    full = np.ones((2, 2), bool)
    assert mask_to_counts(full) == [0, 4]
    with pytest.raises(ValueError, match="sum to"):
        rle_decode_counts([1, 2], (3, 2))


def test_random_masks_round_trip_through_compressed_rle():
    rng = np.random.default_rng(3)
    for _ in range(20):
        m = rng.random((13, 17)) < rng.random()
        text = counts_to_rle_string(mask_to_counts(m))
        seg = {"size": [13, 17], "counts": text}
        np.testing.assert_array_equal(decode_segmentation(seg, 13, 17), m)


def test_polygon_rasterises_pixel_centres_inside():
    # The square [2, 6] x [1, 4] in COCO coordinates covers pixel columns 2..5, rows 1..3.
    m = polygons_to_mask([[2, 1, 6, 1, 6, 4, 2, 4]], (6, 8))
    expected = np.zeros((6, 8), bool)
    expected[1:4, 2:6] = True
    np.testing.assert_array_equal(m, expected)


def test_polygon_diagonal_edge_by_pixel_centres():
    # Triangle (0,0), (8,0), (0,8): centre (c+.5, r+.5) inside iff c + r < 7.
    m = polygons_to_mask([[0, 0, 8, 0, 0, 8]], (8, 8))
    r, c = np.mgrid[0:8, 0:8]
    np.testing.assert_array_equal(m, (c + r) < 7)
    assert m.sum() == 28


# --- linking and import -------------------------------------------------------------------

def test_linking_keeps_ids_across_frames_and_classes_apart():
    car = [box_mask(SIZE, [(2 + k, 2, 12 + k, 8, 1)]) > 0 for k in range(3)]
    ped = [box_mask(SIZE, [(20, 4, 26, 14, 1)]) > 0 for _ in range(3)]
    frames = [[(car[0], "car"), (ped[0], "person")],
              [(ped[1], "person"), (car[1], "car")],   # per-frame order differs
              [(car[2], "car")]]
    masks, classes = link_instances(frames, (SIZE[1], SIZE[0]))
    assert classes == {1: "car", 2: "person"}
    assert [int(m[5, 8]) for m in masks] == [1, 1, 1]
    assert [int(m[10, 22]) for m in masks] == [2, 2, 0]
    # A person where the car was is a new instance, not the car.
    _, c2 = link_instances([[(car[0], "car")], [(car[0], "person")]], (SIZE[1], SIZE[0]))
    assert c2 == {1: "car", 2: "person"}


@pytest.fixture()
def seq_root(tmp_path):
    write_kitti_odometry(tmp_path / "kitti", "03", frames=4, size=SIZE)
    return tmp_path / "kitti"


def test_png_folder_with_per_frame_ids_is_linked(seq_root, tmp_path):
    src = tmp_path / "maskrcnn"
    src.mkdir()
    for k in range(4):
        # per-frame ids: the car is 1 in even frames, 2 in odd ones; a tree (not movable) is 7
        car_id = 1 + k % 2
        m = box_mask(SIZE, [(3 + k, 2, 13 + k, 9, car_id), (30, 0, 36, 6, 7)])
        assert cv2.imwrite(str(src / f"{k:06d}.png"), m)
        (src / f"{k:06d}.json").write_text(json.dumps({str(car_id): "car", "7": "tree"}))
    summary = import_masks(src, open_sequence("03", seq_root))
    assert summary["instances"] == 1 and summary["classes"] == ["car"]
    seq = open_sequence("03", seq_root)
    assert seq.has_masks and seq.class_map == {1: "car"}
    for k in range(4):
        m = seq.read_mask(k)
        assert m.dtype == np.uint16 and m[5, 8] == 1 and m[2, 32] == 0


def test_png_folder_with_one_class_map_keeps_ids(seq_root, tmp_path):
    src = tmp_path / "ids"
    src.mkdir()
    for k in range(4):
        # named by index; 8-bit PNG; ids 300+ would not fit 8 bits so use 16-bit for one frame
        m = box_mask(SIZE, [(3, 2, 13, 9, 4), (20, 2, 26, 12, 11)])
        path = src / f"{k}.png"
        assert cv2.imwrite(str(path), m.astype(np.uint8) if k else m)
    (src / "classes.json").write_text(json.dumps({"4": "Motorbike", "11": "pedestrian"}))
    import_masks(src, open_sequence("03", seq_root))
    seq = open_sequence("03", seq_root)
    assert seq.class_map == {4: "motorcycle", 11: "person"}
    assert seq.read_mask(2)[5, 5] == 4 and seq.read_mask(2)[5, 22] == 11


def test_coco_json_with_rle_polygons_and_compressed_rle(seq_root, tmp_path):
    h, w = SIZE[1], SIZE[0]
    images = [{"id": 10 + k, "file_name": f"image_2/{k:06d}.png", "height": h, "width": w}
              for k in range(4)]
    anns = []
    for k in range(4):
        car = box_mask(SIZE, [(3 + k, 2, 13 + k, 9, 1)]) > 0
        seg = ({"size": [h, w], "counts": mask_to_counts(car)} if k % 2 else
               {"size": [h, w], "counts": counts_to_rle_string(mask_to_counts(car))})
        anns.append({"id": 100 + k, "image_id": 10 + k, "category_id": 3, "segmentation": seg,
                     "score": 0.9})
        anns.append({"id": 200 + k, "image_id": 10 + k, "category_id": 1, "score": 0.8,
                     "segmentation": [[25, 3, 31, 3, 31, 13, 25, 13]]})
        anns.append({"id": 300 + k, "image_id": 10 + k, "category_id": 64, "score": 0.99,
                     "segmentation": [[0, 0, 4, 0, 4, 4, 0, 4]]})  # potted plant: dropped
    coco = {"images": images, "annotations": anns,
            "categories": [{"id": 1, "name": "person"}, {"id": 3, "name": "car"},
                           {"id": 64, "name": "potted plant"}]}
    src = tmp_path / "coco.json"
    src.write_text(json.dumps(coco))
    summary = import_masks(src, open_sequence("03", seq_root))
    assert summary == {"frames": 4, "instances": 2, "mask_dir": summary["mask_dir"],
                       "classes": ["car", "person"]}
    seq = open_sequence("03", seq_root)
    cars = {int(seq.read_mask(k)[5, 9]) for k in range(4)}
    people = {int(seq.read_mask(k)[8, 28]) for k in range(4)}
    assert len(cars) == 1 and len(people) == 1 and cars != people and 0 not in cars | people
    assert seq.read_mask(0)[1, 1] == 0


def test_import_errors_name_the_file(seq_root, tmp_path):
    src = tmp_path / "bad"
    src.mkdir()
    assert cv2.imwrite(str(src / "000000.png"), np.zeros((5, 5), np.uint16))
    (src / "classes.json").write_text("{}")
    with pytest.raises(SequenceError, match=r"000000.png: mask size 5x5, expected 40x16"):
        import_masks(src, open_sequence("03", seq_root))
    (src / "000000.png").rename(src / "unrelated.png")
    with pytest.raises(SequenceError, match="unrelated.png: no frame"):
        import_masks(src, open_sequence("03", seq_root))
    bad = tmp_path / "x.json"
    bad.write_text('{"images": 3}')
    with pytest.raises(SequenceError, match="COCO-style"):
        import_masks(bad, open_sequence("03", seq_root))


# --- segmenter wiring ---------------------------------------------------------------------

class RedBoxSegmenter:
    """A stand-in: red pixels are a car, green ones a person, blue ones a traffic light."""

    def predict(self, image):
        out = []
        for channel, name in ((0, "car"), (1, "person"), (2, "traffic light")):
            others = [c for c in range(3) if c != channel]
            m = (image[:, :, channel] > 200) & (image[:, :, others].max(axis=2) < 50)
            if m.any():
                out.append((m, name, 0.9))
        return out


def test_segment_sequence_with_a_stand_in_model(tmp_path):
    root = tmp_path / "kitti"
    write_kitti_odometry(root, "07", frames=3, size=SIZE)
    img_dir = root / "sequences" / "07" / "image_2"
    for k in range(3):
        img = np.full((SIZE[1], SIZE[0], 3), 90, np.uint8)
        img[2:10, 4 + k:14 + k] = (255, 0, 0)     # a car moving right
        img[3:12, 25:30] = (0, 255, 0)            # a standing person
        img[12:16, 34:40] = (0, 0, 255)           # not movable
        assert cv2.imwrite(str(img_dir / f"{k:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    summary = segment_sequence(open_sequence("07", root), RedBoxSegmenter())
    assert summary["instances"] == 2
    seq = open_sequence("07", root)
    assert sorted(seq.class_map.values()) == ["car", "person"]
    car_ids = {int(seq.read_mask(k)[5, 8 + k]) for k in range(3)}
    assert len(car_ids) == 1 and seq.class_map[car_ids.pop()] == "car"
    assert all(seq.read_mask(k)[14, 36] == 0 for k in range(3))


def test_no_segmenter_says_what_to_install(monkeypatch):
    monkeypatch.delenv("VO_MASKRCNN_WEIGHTS", raising=False)
    with pytest.raises(SegmenterUnavailable, match="torchvision"):
        load_segmenter(None)
    with pytest.raises(SegmenterUnavailable, match="import-masks"):
        load_segmenter("/no/such/weights.pth")
