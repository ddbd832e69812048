"""``vo-prep``: each subcommand end to end on small generated trees."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from test_datasets_trees import (
    REPO_ROOT,
    moving_box_masks,
    velo_points_for_pixels,
    write_kitti_odometry,
    write_raw_drive,
)

from vo.cli.prep import main
from vo.data import open_sequence
from vo.data.struct2depth import Struct2DepthStrips


def test_module_and_subcommand_help(capsys):
    out = subprocess.run([sys.executable, "-m", "vo.prep", "--help"], cwd=REPO_ROOT,
                         capture_output=True, text=True, check=False, env={"PYTHONPATH": str(REPO_ROOT),
                                                              "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0 and "eigen-gt" in out.stdout and "import-masks" in out.stdout
    for cmd in ("strips", "eigen-gt", "masks", "import-masks"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
    assert "--allow" not in capsys.readouterr().err


def test_strips_from_kitti_layout(tmp_path, capsys):
    size = (48, 16)
    write_kitti_odometry(tmp_path / "k", "04", frames=5, size=size,
                         masks=moving_box_masks(size, 5), classes={3: "car", 9: "person"})
    rc = main(["strips", "04", "--data-root", str(tmp_path / "k"), "--out", str(tmp_path / "s"),
               "--size", "24x8"])
    assert rc == 0 and "wrote 3 strips" in capsys.readouterr().out
    ds = Struct2DepthStrips(tmp_path / "s")
    assert len(ds) == 3 and ds[0]["images"].shape == (3, 3, 8, 24)


def test_strips_from_a_raw_drive_write_both_cameras(tmp_path):
    write_raw_drive(tmp_path / "raw", frames=4)
    rc = main(["strips", "2011_09_26_drive_0001_sync", "--format", "kitti-raw",
               "--data-root", str(tmp_path / "raw"), "--out", str(tmp_path / "s"),
               "--size", "32x12"])
    assert rc == 0
    folders = sorted({ln.split()[0] for ln in (tmp_path / "s" / "train.txt").read_text()
                      .splitlines()})
    assert folders == ["2011_09_26_drive_0001_sync_02", "2011_09_26_drive_0001_sync_03"]


def test_eigen_gt_command(tmp_path, capsys):
    raw = tmp_path / "raw"
    write_raw_drive(raw, frames=1, cameras=(2,),
                    velodyne={5: velo_points_for_pixels([(3, 3), (7, 1)], 12.5)})
    split = tmp_path / "split.txt"
    split.write_text("2011_09_26/2011_09_26_drive_0001_sync 0000000005 l\n")
    out = tmp_path / "gt.npz"
    assert main(["eigen-gt", "--raw", str(raw), "--split", str(split), "--out", str(out)]) == 0
    assert "1 depth maps (2 points)" in capsys.readouterr().out
    with np.load(out, allow_pickle=False) as z:
        assert z["depth_0000"][3, 3] == pytest.approx(12.5)
    split.write_text("2011_09_26/2011_09_26_drive_0001_sync 0000000006 l\n")
    assert main(["eigen-gt", "--raw", str(raw), "--split", str(split), "--out", str(out)]) == 2
    assert "1 of 1 velodyne scans" in capsys.readouterr().err


def test_masks_command_with_a_plugged_in_segmenter(tmp_path, monkeypatch, capsys):
    size = (40, 16)
    write_kitti_odometry(tmp_path / "k", "02", frames=3, size=size)
    plugin = tmp_path / "plug" / "standin_seg.py"
    plugin.parent.mkdir()
    plugin.write_text(textwrap.dedent("""
        import numpy as np

        class Bright:
            def predict(self, image):
                m = image.mean(axis=2) > 0  # everything: one big 'car'
                m[:, :5] = False
                return [(m, "car", 0.95), (~m, "sky", 0.99)]

        def make():
            return Bright()
    """))
    monkeypatch.syspath_prepend(str(plugin.parent))
    rc = main(["masks", "02", "--data-root", str(tmp_path / "k"), "--model", "standin_seg:make"])
    assert rc == 0, capsys.readouterr().err
    seq = open_sequence("02", tmp_path / "k")
    assert seq.class_map == {1: "car"} and seq.read_mask(2)[0, 10] == 1
    assert seq.read_mask(2)[0, 2] == 0


def test_masks_command_without_segmenter_says_what_to_install(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("VO_MASKRCNN_WEIGHTS", raising=False)
    write_kitti_odometry(tmp_path / "k", "02", frames=3)
    assert main(["masks", "02", "--data-root", str(tmp_path / "k")]) == 2
    err = capsys.readouterr().err
    assert "pip install torchvision" in err and "--model" in err


def test_import_masks_command(tmp_path, capsys):
    size = (40, 16)
    write_kitti_odometry(tmp_path / "k", "02", frames=3, size=size)
    src = tmp_path / "pngs"
    src.mkdir()
    import cv2

    for k in range(3):
        m = np.zeros((16, 40), np.uint16)
        m[2:9, 3 + k:12 + k] = 2
        assert cv2.imwrite(str(src / f"{k:06d}.png"), m)
    (src / "classes.json").write_text(json.dumps({"2": "bus"}))
    rc = main(["import-masks", str(src), "--data-root", str(tmp_path / "k"), "--sequence", "02"])
    assert rc == 0 and "1 instances (bus)" in capsys.readouterr().out
    assert open_sequence("02", tmp_path / "k").read_mask(1)[4, 6] == 2
    assert main(["import-masks", str(tmp_path / "nope"), "--data-root", str(tmp_path / "k"),
                 "--sequence", "02"]) == 2
    assert "expected a folder of instance PNGs" in capsys.readouterr().err
