"""vo-train on a mix of sources (data.mix): synthetic kitti-layout streets with ground truth and
the four cameras of a KITTI raw drive, self-supervised; gray raw cameras."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pytest
import torch
from test_datasets_trees import RAW_SIZE, P_rect, frame_image, write_raw_drive

from vo.data.kitti_raw import TestDriveError, open_raw_sequences
from vo.method.config import ConfigError

DRIVE = "2011_09_26_drive_0001_sync"
RAW_FRAMES = 5


def _write_gray(path, img) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def write_four_camera_drive(root, drive: int = 1, frames: int = RAW_FRAMES):
    """A raw drive with colour cameras 2/3 (PNG) and gray cameras 0/1 (single-channel JPEG)."""
    d = write_raw_drive(root, drive=drive, frames=frames, cameras=(2, 3))
    for c in (0, 1):
        for k in range(frames):
            gray = cv2.cvtColor(frame_image(RAW_SIZE, k, seed=c), cv2.COLOR_RGB2GRAY)
            _write_gray(d / f"image_0{c}" / "data" / f"{k:010d}.jpg", gray)
        (d / f"image_0{c}" / "timestamps.txt").write_text(
            (d / "image_02" / "timestamps.txt").read_text())
    return d


@pytest.fixture(scope="module")
def mix_roots(tmp_path_factory):
    from vo.synth import generate

    base = tmp_path_factory.mktemp("mix")
    synth, raw = base / "synth", base / "raw"
    generate("s1", synth, frames=6, seed=4, scenario="traffic", size=(128, 64))
    write_four_camera_drive(raw)
    return synth, raw


def test_gray_camera_suffix_opens_image_00_with_p_rect_00(tmp_path):
    write_four_camera_drive(tmp_path)
    (s0,) = open_raw_sequences(tmp_path, [f"{DRIVE}_00"])
    assert s0.camera == 0 and s0.name == f"{DRIVE}_00" and s0.image_dir.parent.name == "image_00"
    np.testing.assert_allclose(s0.P, P_rect(0))
    (s1,) = open_raw_sequences(tmp_path, [f"{DRIVE}_01"])
    np.testing.assert_allclose(s1.P, P_rect(1))
    img = s0.read_image(1)
    assert img.shape == (RAW_SIZE[1], RAW_SIZE[0], 3) and img.dtype == np.uint8
    assert (img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all()
    # without a suffix: the colour pair, as before
    assert [s.camera for s in open_raw_sequences(tmp_path, [DRIVE])] == [2, 3]


def test_test_drives_are_refused_in_every_mix_source(tmp_path):
    write_raw_drive(tmp_path, frames=3, cameras=(2,))
    write_raw_drive(tmp_path, date="2011_09_30", drive=33, frames=3, cameras=(0, 2))
    with pytest.raises(TestDriveError, match="09"):
        open_raw_sequences(tmp_path, ["2011_09_30_drive_0033_sync_00"])
    from vo.data.formats import dataset_from_config
    from vo.training.train_config import default_config, normalise_mix

    cfg = default_config()
    cfg["data"].update(format="kitti-raw", data_root=str(tmp_path), size=[32, 12],
                       sequences=[f"{DRIVE}_02"])
    cfg["data"]["mix"] = normalise_mix([{"format": "kitti-raw", "data_root": str(tmp_path),
                                         "sequences": ["2011_09_30_drive_0033_sync_00"]}])
    with pytest.raises(TestDriveError, match="odometry sequence 09"):
        dataset_from_config(cfg)


def _mix_cfg(synth, raw, *extra):
    from vo.cli.train import build_parser, config_from_flags

    argv = ["--data-root", str(synth), "--sequences", "s1", "--size", "64x32", "--batch", "4",
            "--device", "cpu", "--log-every", "1", "--mode", "motion",
            "--set", "supervision.depth=1", "--set", "supervision.ego=5",
            "--set", "data.mix=" + json.dumps([{"format": "kitti-raw", "repeat": 3, "sequences":
                                                [f"{DRIVE}_0{c}" for c in range(4)]}]),
            "--mix-root", str(raw), *extra]
    return config_from_flags(build_parser().parse_args(argv))[0]


def test_mix_of_kitti_and_kitti_raw_builds_with_repeat_and_common_keys(mix_roots, tmp_path):
    from vo.data.dataset import MixedDataset
    from vo.training.train_config import build_dataset

    synth, raw = mix_roots
    cfg = _mix_cfg(synth, raw, "--out", str(tmp_path / "run"))
    e = cfg["data"]["mix"][0]
    assert e["data_root"] == str(raw.resolve()) and e["repeat"] == 3 and e["camera"] is None
    with pytest.warns(UserWarning, match="no instance masks"):
        ds = build_dataset(cfg)
    assert isinstance(ds, MixedDataset)
    n_synth, n_raw = 6 - 2, 4 * (RAW_FRAMES - 2)
    assert len(ds) == n_synth + 3 * n_raw
    assert "(4 x 3)" not in ds.summary() and f"({n_raw} x 3)" in ds.summary()
    first, real = ds[0], ds[n_synth]
    assert set(first) == set(real)
    for k in first:
        assert first[k].shape == real[k].shape and first[k].dtype == real[k].dtype, k
    assert bool(first["gt_valid"]) and not bool(real["gt_valid"])
    assert float(real["depth_gt"].abs().max()) == 0.0
    # the copies of a real triplet are the same frames with their own augmentation draw
    ds.set_epoch(0)
    a, b = ds[n_synth], ds[n_synth + n_raw]
    assert int(a["index"]) == int(b["index"])
    assert not torch.equal(a["images"], b["images"])


def test_training_steps_on_the_mix_and_resume(mix_roots, tmp_path):
    from vo.training.trainer import train

    synth, raw = mix_roots
    out = tmp_path / "run"
    cfg = _mix_cfg(synth, raw, "--out", str(out), "--steps", "2")
    torch.set_num_threads(1)
    with pytest.warns(UserWarning, match="no instance masks"):
        summary = train(cfg, stream=io.StringIO())
    assert summary["step"] == 2
    log = [json.loads(line) for line in (out / "metrics.jsonl").open()]
    assert [r["step"] for r in log] == [1, 2] and all(np.isfinite(r["total"]) for r in log)
    saved = json.loads((out / "config.json").read_text())
    assert saved["data"]["mix"][0]["repeat"] == 3
    # --resume with the same flags is the same configuration; another repeat is refused
    cfg2 = _mix_cfg(synth, raw, "--out", str(out), "--steps", "3", "--resume")
    assert cfg2["data"]["mix"] == cfg["data"]["mix"]
    with pytest.raises(ConfigError, match="data.mix"):
        _mix_cfg(synth, raw, "--out", str(out), "--steps", "3", "--resume",
                 "--set", f'data.mix=[{{"format": "kitti-raw", "sequences": ["{DRIVE}_02"]}}]')


def test_mix_config_errors_name_the_key(mix_roots, tmp_path):
    from vo.training.train_config import normalise_mix

    with pytest.raises(ConfigError, match=r"data.mix\[0\].repeat"):
        normalise_mix([{"format": "kitti-raw", "data_root": "/x", "repeat": 0}])
    with pytest.raises(ConfigError, match=r"data.mix\[0\].format"):
        normalise_mix([{"format": "struct2depth", "data_root": "/x"}])
    with pytest.raises(ConfigError, match=r"unknown keys \['size'\]"):
        normalise_mix([{"format": "kitti-raw", "data_root": "/x", "size": [1, 2]}])
    with pytest.raises(ConfigError, match="--mix-root"):
        normalise_mix([{"format": "kitti-raw"}])
    with pytest.raises(ConfigError, match="--mix-root given 2 times"):
        normalise_mix([{"format": "kitti-raw"}], ["/a", "/b"])
    two = normalise_mix([{"format": "kitti-raw"}, {"format": "kitti-raw", "data_root": "/c"}],
                        ["/a"])
    assert [e["data_root"] for e in two] == ["/a", "/c"]


def test_shipped_real_config_mixes_drive_0005s_four_cameras_at_about_a_quarter(tmp_path):
    from test_train import REPO

    from vo.cli.train import build_parser, config_from_flags

    args = build_parser().parse_args([
        "--config", str(REPO / "configs" / "shipped_real.json"), "--data-root", str(tmp_path),
        "--mix-root", str(tmp_path / "raw"), "--out", str(tmp_path / "run")])
    cfg, _ = config_from_flags(args)
    d = cfg["data"]
    assert d["size"] == [416, 128] and cfg["run"]["ckpt_every"] == 100
    assert d["sequences"] == [f"train{i}" for i in range(1, 13)]
    (e,) = d["mix"]
    assert e["format"] == "kitti-raw" and e["data_root"] == str((tmp_path / "raw").resolve())
    assert sorted(s[-3:] for s in e["sequences"]) == ["_00", "_01", "_02", "_03"]
    assert all("drive_0005_sync" in s for s in e["sequences"])
    real, synthetic = 4 * 89 * e["repeat"], 12 * 298
    assert 0.25 <= real / (real + synthetic) <= 0.30
    assert cfg["model"]["auto_mask"] and cfg["supervision"]["ego"] == 5.0
