"""KITTI raw drives as training sequences; Eigen ground truth from velodyne; split hygiene."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from test_datasets_trees import (
    RAW_SIZE,
    P_rect,
    frame_image,
    velo_points_for_pixels,
    write_raw_drive,
)

from vo.data.dataset import TripletOptions
from vo.data.formats import build_training_dataset, open_sequences, open_training_sequences
from vo.data.kitti import SequenceError
from vo.data.kitti_raw import TestDriveError, open_raw_sequences, read_timestamps
from vo.data.velodyne import (
    default_split_file,
    eigen_ground_truth,
    parse_split,
    project_depth,
    read_depth_npz,
    velo_to_image,
    write_depth_npz,
)


def test_drive_gives_both_colour_cameras_with_rectified_intrinsics(tmp_path):
    write_raw_drive(tmp_path, frames=4)
    seqs = open_raw_sequences(tmp_path, ["2011_09_26/2011_09_26_drive_0001_sync"])
    assert [s.name for s in seqs] == ["2011_09_26_drive_0001_sync_02",
                                      "2011_09_26_drive_0001_sync_03"]
    for s, cam in zip(seqs, (2, 3)):
        assert len(s) == 4 and s.native_size == RAW_SIZE and s.camera == cam
        np.testing.assert_allclose(s.K_native, P_rect(cam)[:, :3])
        np.testing.assert_array_equal(s.read_image(2), frame_image(RAW_SIZE, 2, seed=cam))
        # 13:02:25.000000003, .100000003, ...: differences exact to the nanosecond digit
        np.testing.assert_allclose(s.times, [0.0, 0.1, 0.2, 0.3], atol=1e-9)
        assert s.poses is None and not s.has_masks and s.read_mask(0) is None
    one = open_raw_sequences(tmp_path, ["2011_09_26_drive_0001_sync_03"])
    assert [s.camera for s in one] == [3]


def test_raw_drives_train_through_the_triplet_dataset(tmp_path):
    write_raw_drive(tmp_path, frames=4)
    ds = build_training_dataset("kitti-raw", tmp_path, None,
                                TripletOptions(size=(32, 12), augment=False))
    assert len(ds) == 2 * 2  # two cameras x two triplets
    item = ds[0]
    assert item["images"].shape == (3, 3, 12, 32)
    np.testing.assert_allclose(item["K"][0, 0].item(), RAW_F_HALF, rtol=1e-6)


RAW_F_HALF = 20.0


def test_bad_names_and_timestamps_give_clear_errors(tmp_path):
    write_raw_drive(tmp_path, frames=3)
    with pytest.raises(SequenceError, match="not a KITTI raw drive name"):
        open_raw_sequences(tmp_path, ["drive_1"])
    with pytest.raises(SequenceError, match="not found"):
        open_raw_sequences(tmp_path, ["2011_09_26_drive_0002_sync"])
    bad = tmp_path / "ts.txt"
    bad.write_text("yesterday at noon\n")
    with pytest.raises(SequenceError, match="ts.txt:1"):
        read_timestamps(bad)


def test_odometry_test_drives_are_refused_in_training_unless_overridden(tmp_path):
    write_raw_drive(tmp_path, date="2011_09_30", drive=33, frames=3, cameras=(2,))
    write_raw_drive(tmp_path, date="2011_09_30", drive=28, frames=3, cameras=(2,))
    with pytest.raises(TestDriveError, match="odometry sequence 09"):
        open_training_sequences("kitti-raw", tmp_path, ["2011_09_30_drive_0033_sync"])
    with pytest.raises(TestDriveError, match="--allow-test-drives"):
        build_training_dataset("kitti-raw", tmp_path, ["2011_09_30/2011_09_30_drive_0033_sync"],
                               TripletOptions(augment=True))
    with pytest.warns(UserWarning, match="WARNING: .*0033"):
        seqs = open_training_sequences("kitti-raw", tmp_path, ["2011_09_30_drive_0033_sync_02"],
                                       allow_test_drives=True)
    assert [s.name for s in seqs] == ["2011_09_30_drive_0033_sync_02"]
    # All drives: the test drive is left out, loudly.
    with pytest.warns(UserWarning, match="skipping the odometry test drives"):
        seqs = open_training_sequences("kitti-raw", tmp_path, None)
    assert [s.name for s in seqs] == ["2011_09_30_drive_0028_sync_02"]
    # Inference and preparation may open it without complaint.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(open_sequences("kitti-raw", tmp_path, ["2011_09_30_drive_0033_sync"])) == 1


def test_odometry_layout_09_and_10_are_refused_too(tmp_path):
    from test_datasets_trees import write_kitti_odometry

    write_kitti_odometry(tmp_path, "09", frames=3)
    write_kitti_odometry(tmp_path, "05", frames=3)
    with pytest.raises(TestDriveError, match="sequence 09"):
        open_training_sequences("kitti", tmp_path, ["09"])
    with pytest.warns(UserWarning, match="skipping the odometry test sequences"):
        seqs = open_training_sequences("kitti", tmp_path, None)
    assert [s.name for s in seqs] == ["05"]


# --- Eigen ground truth --------------------------------------------------------------------

def test_plane_projects_to_its_depth_at_the_planted_pixels(tmp_path):
    pixels = [(0, 0), (10, 5), (63, 23), (31, 12)]
    near = velo_points_for_pixels(pixels, 10.0)
    far = velo_points_for_pixels([(10, 5)], 25.0)  # same pixel, farther: must lose
    behind = near.copy()
    behind[:, 0] *= -1  # x < 0: dropped before projection
    outside = velo_points_for_pixels([(70, 5), (5, 30)], 10.0)  # beyond the 64x24 image
    scan = np.concatenate([far, near, behind, outside])
    d = write_raw_drive(tmp_path, frames=1, cameras=(2,), velodyne={0: scan})
    P, size = velo_to_image(d.parent, 2)
    assert size == RAW_SIZE
    depth = project_depth(scan, P, size)
    assert depth.shape == (24, 64) and depth.dtype == np.float32
    expected = np.zeros((24, 64), np.float32)
    for col, row in pixels:
        expected[row, col] = 10.0
    np.testing.assert_array_equal(depth, expected)
    # The projected camera depth instead of velodyne x: z_cam = x_velo + T_z = 10 - 0.27.
    zdepth = project_depth(scan, P, size, vel_depth=False)
    np.testing.assert_allclose(zdepth[5, 10], 9.73, atol=1e-5)


def test_rectifying_rotation_enters_the_projection(tmp_path):
    a = np.deg2rad(2.0)
    R_rect = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    pts = velo_points_for_pixels([(20, 7)], 12.0, R_rect=R_rect)
    d = write_raw_drive(tmp_path, frames=1, cameras=(2,), velodyne={0: pts}, R_rect=R_rect)
    depth = project_depth(pts, *velo_to_image(d.parent, 2))
    assert depth[7, 20] == pytest.approx(12.0) and np.count_nonzero(depth) == 1


def test_eigen_npz_in_split_order_loads_without_pickle(tmp_path):
    raw = tmp_path / "raw"
    scans = {3: velo_points_for_pixels([(4, 4)], 7.0), 8: velo_points_for_pixels([(9, 2)], 30.0)}
    write_raw_drive(raw, frames=1, cameras=(2,), velodyne=scans)
    split = tmp_path / "split.txt"
    split.write_text("2011_09_26/2011_09_26_drive_0001_sync 0000000008 l\n"
                     "2011_09_26/2011_09_26_drive_0001_sync 3 l\n")
    names, depths = eigen_ground_truth(raw, split)
    out = tmp_path / "gt" / "eigen.npz"
    write_depth_npz(out, names, depths)
    with np.load(out, allow_pickle=False) as z:
        assert sorted(z.files) == ["depth_0000", "depth_0001", "names"]
        assert z["depth_0000"][2, 9] == pytest.approx(30.0)
        assert z["depth_0001"][4, 4] == pytest.approx(7.0)
        assert z["depth_0000"].dtype == np.float32
    names2, depths2 = read_depth_npz(out)
    assert len(depths2) == 2 and depths2[1][4, 4] == pytest.approx(7.0)
    assert names2 == ["2011_09_26/2011_09_26_drive_0001_sync 0000000008 l",
                      "2011_09_26/2011_09_26_drive_0001_sync 0000000003 l"]
    assert not list(out.parent.glob(".*tmp*"))


def test_missing_scans_are_counted_and_the_first_named(tmp_path):
    raw = tmp_path / "raw"
    write_raw_drive(raw, frames=1, cameras=(2,), velodyne={0: velo_points_for_pixels([(1, 1)], 5)})
    split = tmp_path / "split.txt"
    split.write_text("2011_09_26/2011_09_26_drive_0001_sync 0 l\n"
                     "2011_09_26/2011_09_26_drive_0001_sync 1 l\n"
                     "2011_09_26/2011_09_26_drive_0005_sync 2 l\n")
    with pytest.raises(SequenceError, match=r"2 of 3 velodyne scans .* first: .*0000000001\.bin"):
        eigen_ground_truth(raw, split)
    bad = tmp_path / "bad.txt"
    bad.write_text("2011_09_26/2011_09_26_drive_0001_sync zero l\n")
    with pytest.raises(SequenceError, match="bad.txt:1"):
        parse_split(bad)


def test_default_split_is_the_697_eigen_test_frames(shared_data, monkeypatch):
    monkeypatch.setenv("VO_SHARED_DATA", str(shared_data))
    split = parse_split(default_split_file())
    assert len(split) == 697
    assert split[0] == ("2011_09_26/2011_09_26_drive_0002_sync", 69, "l")


def test_absent_default_split_says_how_to_give_one(tmp_path, monkeypatch):
    monkeypatch.setenv("VO_SPLITS_DIR", str(tmp_path))
    with pytest.raises(FileNotFoundError, match="--split FILE"):
        default_split_file("no_such_split.txt")


# --- oxts ground truth poses ---------------------------------------------------------------

def _write_oxts(drive, records):
    d = drive / "oxts" / "data"
    d.mkdir(parents=True)
    for k, rec in enumerate(records):
        rest = [0.0] * 24 + [4, 10, 4, 4, 4]  # velocities, accelerations, accuracies, modes
        (d / f"{k:010d}.txt").write_text(" ".join(f"{v:.12g}" for v in list(rec) + rest))
    (drive.parent / "calib_imu_to_velo.txt").write_text(
        "calib_time: 25-May-2012 16:47:16\nR: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")


def test_oxts_poses_drive_forward_and_turn_in_camera_coordinates(tmp_path):
    drive = write_raw_drive(tmp_path, frames=4, cameras=(2,))
    lat = 49.0
    metre_deg = np.rad2deg(1.0 / (np.cos(np.deg2rad(lat)) * 6378137.0))
    # heading east (yaw 0) at 1 m a frame for frames 0..2, then turn left 30 degrees in place
    recs = [(lat, 8.4 + k * metre_deg, 110.0, 0.0, 0.0, 0.0) for k in range(3)]
    recs.append((lat, 8.4 + 2 * metre_deg, 110.0, 0.0, 0.0, np.deg2rad(30)))
    _write_oxts(drive, recs)
    (seq,) = open_raw_sequences(tmp_path, ["2011_09_26_drive_0001_sync_02"])
    assert seq.poses.shape == (4, 4, 4)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)
    # IMU forward is camera z: 1 m per frame along +z, no sideways motion.
    np.testing.assert_allclose(seq.poses[:3, :3, 3], [[0, 0, 0], [0, 0, 1], [0, 0, 2]],
                               atol=1e-6)
    # Turning left (yaw +30 deg, about the up axis = -y_cam): forward becomes (-sin, 0, cos).
    fwd = seq.poses[3, :3, :3] @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(fwd, [-0.5, 0.0, np.sqrt(3) / 2], atol=1e-9)
    # Turning in place rotates about the IMU, which sits at o = T_VELO_CAM + baseline offset
    # (0.06, -0.08, -0.27) in camera 2 coordinates (identity IMU-to-velodyne): it stays put.
    o = np.array([0.06, -0.08, -0.27, 1.0])
    np.testing.assert_allclose(seq.poses[3] @ o, o + [0, 0, 2, 0], atol=1e-6)
    np.testing.assert_allclose(seq.poses[2] @ o, o + [0, 0, 2, 0], atol=1e-6)
    assert np.linalg.norm(seq.poses[3, :3, 3] - [0, 0, 2]) > 0.1  # the camera swung round


def test_oxts_frames_without_a_record_are_named(tmp_path):
    drive = write_raw_drive(tmp_path, frames=3, cameras=(2,))
    _write_oxts(drive, [(49.0, 8.4, 110.0, 0, 0, 0)] * 2)
    with pytest.raises(SequenceError, match="2 oxts records, none for frame 2"):
        open_raw_sequences(tmp_path, ["2011_09_26_drive_0001_sync"])


def test_oxts_of_a_longer_recording_match_the_images_by_frame_number(tmp_path):
    # A clip copied out of a drive keeps the whole drive's oxts (and timestamps): each image
    # takes the record of its own frame number, as the first 51 frames of 0009 in shared data.
    drive = write_raw_drive(tmp_path, frames=4, cameras=(2,))
    lat = 49.0
    metre_deg = np.rad2deg(1.0 / (np.cos(np.deg2rad(lat)) * 6378137.0))
    _write_oxts(drive, [(lat, 8.4 + k * k * metre_deg, 110.0, 0.0, 0.0, 0.0)
                        for k in range(9)])  # frame k at k^2 m east
    ts = drive / "image_02" / "timestamps.txt"
    ts.write_text(ts.read_text()
                  + "".join(f"2011-09-26 13:02:{30 + k}.000000003\n" for k in range(5)))
    (seq,) = open_raw_sequences(tmp_path, ["2011_09_26_drive_0001_sync_02"])
    np.testing.assert_allclose(seq.poses[:, 2, 3], [0, 1, 4, 9], atol=1e-6)
    # the same drive without its frame 1: frames 0, 2, 3 keep their own records and times
    times = seq.times.copy()
    (drive / "image_02" / "data" / "0000000001.png").unlink()
    (seq,) = open_raw_sequences(tmp_path, ["2011_09_26_drive_0001_sync_02"])
    np.testing.assert_allclose(seq.poses[:, 2, 3], [0, 4, 9], atol=1e-6)
    np.testing.assert_allclose(seq.times, times[[0, 2, 3]])


def test_the_shared_raw_clip_reads_with_its_drives_oxts(shared_data):
    # 51 images of drive 0009 beside the drive's 447 oxts records and timestamps
    root = shared_data / "kitti-raw-mini"
    if not (root / "2011_09_26" / "2011_09_26_drive_0009_sync").is_dir():
        pytest.skip(f"raw drive 0009 not found under {root}")
    (seq,) = open_raw_sequences(root, ["2011_09_26_drive_0009_sync_02"], check_split=False)
    assert len(seq) == 51 and seq.poses.shape == (51, 4, 4) and seq.times.shape == (51,)
    step = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
    assert np.all(step > 0.3) and np.all(step < 3.0)  # a car at 3-30 m/s, 10 Hz
    assert seq.poses[-1, 2, 3] > 10  # forward is camera +z
    np.testing.assert_allclose(np.diff(seq.times), 0.1, atol=0.01)
