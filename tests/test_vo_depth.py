"""vo-depth (issue 13): depth of images, folders and videos (.npy/.png/.ply, metric scale), and
split lists whose predictions vo-eval depth pairs with vo-prep eigen-gt's ground truth."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from tests.test_own_footage import write_folder, write_video
from vo.cli.depth_cli import main
from vo.inference.depth_run import colourise, read_ply_vertices


def test_colour_map_uses_a_robust_range():
    depth = np.full((10, 10), 10.0, np.float32)
    depth[:, 5:] = 5.0
    depth[0, 0] = 1e-3  # one absurdly near pixel must not flatten the rest
    rgb = colourise(depth, "magma", (5, 95))
    assert rgb.shape == (10, 10, 3) and rgb.dtype == np.uint8
    assert not np.array_equal(rgb[5, 2], rgb[5, 7])
    with pytest.raises(ValueError, match="--cmap"):
        colourise(depth, "no-such-map")


def test_video_to_npy_png_ply_with_metric_scale(tmp_path, capsys):
    clip = write_video(tmp_path / "clip.mp4", n=9)
    rel, met = tmp_path / "rel", tmp_path / "met"
    assert main([str(clip), "--every", "4", "--out", str(rel), "--threads", "1"]) == 0
    err = capsys.readouterr().err
    assert "warning" not in err  # K is not needed without --ply: nothing assumed, nothing said
    assert main([str(clip), "--every", "4", "--out", str(met), "--scale", "2", "--ply",
                 "--K", "60,60,31.5,15.5", "--cmap", "viridis", "--threads", "1"]) == 0
    names = ["000000", "000004", "000008"]
    assert sorted(p.stem for p in met.glob("*.npy")) == names
    d_rel, d_met = np.load(rel / "000004.npy"), np.load(met / "000004.npy")
    assert d_met.dtype == np.float32 and d_met.ndim == 2
    np.testing.assert_allclose(d_met, 2 * d_rel, rtol=1e-5)
    png = cv2.imread(str(met / "000004.png"))
    assert png.shape == (*d_met.shape, 3)
    v = read_ply_vertices(met / "000004.ply")
    assert len(v) == d_met.size
    np.testing.assert_allclose(np.sort(v["z"]), np.sort(d_met.reshape(-1)), rtol=1e-6)
    info = json.loads((met / "depth.json").read_text())
    assert info["units"].startswith("metres") and info["scale"] == 2.0
    assert info["intrinsics_source"]["kind"] == "K" and info["frames"] == names


def test_single_image_full_res_and_folder(tmp_path):
    folder = write_folder(tmp_path / "frames", n=3)
    out = tmp_path / "one"
    assert main([str(folder / "000001.png"), "--full-res", "--no-png", "--out", str(out)]) == 0
    assert np.load(out / "000001.npy").shape == (32, 64)
    assert not (out / "000001.png").exists()
    out = tmp_path / "all"
    assert main([str(folder), str(folder / "000002.png"), "--out", str(out)]) == 0
    assert len(list((out / "frames").glob("*.npy"))) == 3  # one folder per input
    assert (out / "000002" / "000002.npy").is_file()


@pytest.mark.parametrize("argv, needle", [
    (["nowhere.mp4"], "nowhere.mp4"),
    (["IMG", "--cmap", "nope"], "--cmap"),
    (["IMG", "--range", "90,10"], "--range"),
    (["--split", "S"], "--raw"),
    (["IMG", "--checkpoint", "missing.safetensors"], "--checkpoint"),
    (["IMG", "--scale", "-1"], "--scale"),
])
def test_bad_input_exits_2_naming_it(tmp_path, capsys, argv, needle):
    write_folder(tmp_path / "f", n=1)
    subst = {"IMG": str(tmp_path / "f" / "000000.png"), "S": str(tmp_path / "split.txt")}
    rc = main([subst.get(a, a) for a in argv] + ["--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err


def test_split_predictions_pair_with_eigen_gt_on_real_kitti_raw(shared_data, tmp_path):
    """End to end on the real raw drive: split file -> vo-prep eigen-gt -> vo-depth -> vo-eval."""
    raw = shared_data / "kitti-raw-mini"
    drive = "2011_09_26/2011_09_26_drive_0009_sync"
    velo = sorted((raw / drive / "velodyne_points" / "data").glob("*.bin"))
    if not velo:
        pytest.skip(f"KITTI raw drive {drive} not found under {raw}")
    split = tmp_path / "split.txt"
    split.write_text("".join(f"{drive} {int(p.stem)} l\n" for p in velo[:3]))
    from eval.cli import main as eval_main
    from vo.cli.prep import main as prep_main

    gt, preds = tmp_path / "eigen_gt.npz", tmp_path / "preds.npz"
    assert prep_main(["eigen-gt", "--raw", str(raw), "--split", str(split), "--out", str(gt)]) == 0
    assert main(["--split", str(split), "--raw", str(raw), "--out", str(preds),
                 "--threads", "1"]) == 0
    from eval.depth import evaluate_depth

    res = evaluate_depth(gt, preds)
    # the shipped checkpoint scores 0.365 on these 3 frames (median-scaled); a constant depth
    # scores 0.44 and uniform random depth 0.55, so 0.40 tells a network from noise
    assert res["count"] == 3 and 0 < res["abs_rel"] < 0.40
    assert eval_main(["depth", "--gt", str(gt), "--pred", str(preds), "--json"]) == 0
    # metres from the camera height (each line's K from the drive's calibration): scored as
    # they are, the same order of error as median-scaled, the median ratio near 1
    metric = tmp_path / "metric.npz"
    assert main(["--split", str(split), "--raw", str(raw), "--out", str(metric),
                 "--camera-height", "1.65", "--threads", "1"]) == 0
    as_is = evaluate_depth(gt, metric, scaling="none")
    assert as_is["abs_rel"] < 0.55  # 0.485 here: metres, not a unit off by 2x
    assert 0.8 < evaluate_depth(gt, metric)["scale_median"] < 1.25  # 0.98 here


def test_a_vo_run_of_the_real_raw_drive_scores_against_eigen_gt(shared_data, tmp_path):
    """vo-run on the raw drive (51 images beside the drive's 447 oxts records) -> vo-eval depth
    of the run directory against vo-prep eigen-gt: the run's frames pair by drive frame and
    score as vo-depth's predictions of the same frames do (the same network, the same size)."""
    raw = shared_data / "kitti-raw-mini"
    drive = "2011_09_26/2011_09_26_drive_0009_sync"
    if not (raw / drive / "velodyne_points" / "data" / "0000000005.bin").is_file():
        pytest.skip(f"KITTI raw drive {drive} not found under {raw}")
    from eval.depth import evaluate_depth
    from vo.cli.prep import main as prep_main
    from vo.cli.run import main as run_main

    split = tmp_path / "split.txt"
    split.write_text(f"{drive} 0 l\n{drive} 5 l\n")
    gt, preds, run = tmp_path / "gt.npz", tmp_path / "preds.npz", tmp_path / "run"
    assert prep_main(["eigen-gt", "--raw", str(raw), "--split", str(split), "--out", str(gt)]) == 0
    assert run_main(["2011_09_26_drive_0009_sync_02", "--format", "kitti-raw", "--data-root",
                     str(raw), "--frames", "0:6", "--out", str(run), "--threads", "1"]) == 0
    manifest = json.loads((run / "run.json").read_text())
    assert manifest["source_frames"] == list(range(6))
    assert manifest["image_files"][5] == "0000000005.png"  # the viewer finds raw images
    from rundir import read_run

    assert read_run(run).image_path(5).name == "0000000005.png"
    assert main(["--split", str(split), "--raw", str(raw), "--out", str(preds),
                 "--threads", "1"]) == 0
    from_run, from_split = evaluate_depth(gt, run), evaluate_depth(gt, preds)
    assert from_run["count"] == 2 and from_run["not_paired"] == 0
    assert from_run["abs_rel"] == pytest.approx(from_split["abs_rel"], rel=0.02)


def _road_depth(unit: float) -> np.ndarray:
    """A flat road 1.65 m below the camera at the network size 416x128 (K of
    ``ROAD_K_NATIVE`` scaled from the 64x32 frames), in a unit of ``1 / unit`` metres."""
    from tests.test_scale_chain import _road

    z, _K = _road(H=128, W=416)
    return (unit * z).astype(np.float32)


ROAD_K_NATIVE = "37.12,61.44,32,16"  # _road's K (0.58 W, 1.92 H, centre) at 64x32


def test_camera_height_puts_each_frame_in_metres_by_its_ground_plane(tmp_path, monkeypatch):
    from vo.inference.depth_run import DepthPredictor

    folder = write_folder(tmp_path / "frames", n=4)
    wall = np.full((128, 416), 5.0, np.float32)
    maps = iter([wall, _road_depth(0.3), wall, _road_depth(2.0)])  # frames 0..3, in order
    monkeypatch.setattr(DepthPredictor, "__call__",
                        lambda self, images: np.stack([next(maps) for _ in images]))
    out = tmp_path / "metric"
    assert main([str(folder), "--camera-height", "1.65", "--K", ROAD_K_NATIVE, "--batch", "1",
                 "--no-png", "--out", str(out)]) == 0
    info = json.loads((out / "depth.json").read_text())
    assert info["units"].startswith("metres") and info["camera_height"] == 1.65
    src = {k: v[1] for k, v in info["scales"].items()}
    assert src == {"000000": "median", "000001": "ground", "000002": "median",
                   "000003": "ground"}
    road = _road_depth(1.0)
    bottom = slice(100, 128)  # road pixels
    for name in ("000001", "000003"):  # their own plane: metres
        np.testing.assert_allclose(np.load(out / f"{name}.npy")[bottom], road[bottom],
                                   rtol=0.02)
    # no plane: the median of the planes seen so far (frame 0 waited for frame 1's)
    f1, f3 = info["scales"]["000001"][0], info["scales"]["000003"][0]
    assert f1 == pytest.approx(1 / 0.3, rel=0.02) and f3 == pytest.approx(0.5, rel=0.02)
    assert info["scales"]["000000"][0] == pytest.approx(f1)
    assert info["scales"]["000002"][0] == pytest.approx(f1)
    np.testing.assert_allclose(np.load(out / "000000.npy"), wall * f1, rtol=1e-5)


def test_camera_height_without_any_ground_plane_writes_nothing(tmp_path, monkeypatch, capsys):
    from vo.inference.depth_run import DepthPredictor

    folder = write_folder(tmp_path / "frames", n=3)
    monkeypatch.setattr(DepthPredictor, "__call__",
                        lambda self, images: np.full((len(images), 128, 416), 5.0, np.float32))
    out = tmp_path / "never"
    assert main([str(folder), "--camera-height", "1.65", "--K", ROAD_K_NATIVE,
                 "--out", str(out)]) == 2
    assert "no frame of" in capsys.readouterr().err and not out.exists()
    for bad in ("0", "-2", "nan"):
        assert main([str(folder), "--camera-height", bad, "--out", str(out)]) == 2
        assert "--camera-height must be" in capsys.readouterr().err
    assert not out.exists()


class _FlatPredictor:
    """Stands in for DepthPredictor: a constant depth at a fixed network size."""

    size = (32, 16)

    def __init__(self, checkpoint):
        self.checkpoint = checkpoint

    def __call__(self, images):
        return np.full((len(images), 16, 32), 4.0, np.float32)


def test_the_engine_takes_a_typed_request(tmp_path):
    """vo.inference.depth_run runs without vo-depth's flags: a DepthRequest and a predictor."""
    from vo.inference.depth_run import DepthOutputs, DepthRequest, run_inputs

    folder = write_folder(tmp_path / "frames", n=3)
    out = tmp_path / "out"
    request = DepthRequest(inputs=[str(folder)], out=str(out), batch=2, scale=0.5,
                           units="metres (--scale)", outputs=DepthOutputs(png=False))
    assert run_inputs(request, _FlatPredictor(tmp_path / "ckpt")) == 3
    assert sorted(p.name for p in out.iterdir()) == [
        "000000.npy", "000001.npy", "000002.npy", "depth.json"]
    np.testing.assert_array_equal(np.load(out / "000001.npy"), np.full((16, 32), 2.0))
    info = json.loads((out / "depth.json").read_text())
    assert info["scale"] == 0.5 and info["units"] == "metres (--scale)"
    assert info["network_size"] == [32, 16] and info["full_res"] is False


def test_each_input_without_ply_leaves_K_unused(tmp_path):
    """Several INPUTs without --ply: none of them assumes a K, the second no more than the
    first (depth.json says "unused" for each)."""
    from vo.inference.depth_run import DepthRequest, run_inputs

    a, b = write_folder(tmp_path / "a", n=3), write_folder(tmp_path / "b", n=3)
    out = tmp_path / "out"
    assert run_inputs(DepthRequest(inputs=[str(a), str(b)], out=str(out)),
                      _FlatPredictor(tmp_path / "ckpt")) == 6
    kinds = [json.loads((out / n / "depth.json").read_text())["intrinsics_source"]["kind"]
             for n in ("a", "b")]
    assert kinds == ["unused", "unused"]
