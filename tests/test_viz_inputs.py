"""vo-viz on bad input a user could type: one line naming the flag or file, exit 2, no
traceback, and never a result quietly computed from something else."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")
try:
    import open3d as o3d
except (ImportError, OSError) as exc:  # open3d's libusb-1.0 / GL libraries missing
    pytest.skip(f"open3d cannot load ({exc})", allow_module_level=True)

from tests.viz_fixture import make_run_dir
from viz import cli


@pytest.fixture
def run_dir(tmp_path) -> Path:
    return make_run_dir(tmp_path, n_frames=3)


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vo-viz: error: "), err
    return err[0]


@pytest.mark.parametrize("voxel", ["1e-9", "1e-300", "0.0009"])
def test_a_voxel_too_fine_is_refused_by_the_flag(run_dir, tmp_path, capsys, voxel):
    """open3d raised "voxel_size is too small" from inside the replay (a traceback)."""
    out = tmp_path / "r.rrd"
    assert cli.main([str(run_dir), "--out", str(out), "--voxel", voxel, "-q"]) == 2
    assert "--voxel must be 0 (off) or a finite number >= 0.001" in _one_error_line(capsys)
    assert not out.exists()


def test_the_smallest_voxel_the_flag_takes_replays(run_dir, tmp_path):
    out = tmp_path / "r.rrd"
    assert cli.main([str(run_dir), "--out", str(out), "--voxel", "0.001", "-q"]) == 0
    assert out.is_file()


def test_the_map_refuses_a_grid_its_keys_cannot_hold():
    """Below the key range the fused map clipped far points into the edge voxels: a wrong
    map, silently. It says so instead, with the voxel that would do."""
    from viz.pointcloud import MapAccumulator

    pts = np.array([[0.0, 0.0, 0.0], [30.0, 1.0, 40.0]])
    acc = MapAccumulator(1e-6)
    acc.add(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    with pytest.raises(ValueError, match=r"too fine for the fused map.*voxel >= 3.8e-05"):
        acc.result()
    ok = MapAccumulator(1e-3)  # 40 m at 1 mm: within range, both points kept apart
    ok.add(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    np.testing.assert_allclose(np.asarray(ok.result().points), pts)


def test_open3d_refusing_a_voxel_is_a_value_error():
    from viz.pointcloud import backproject

    depth = np.full((4, 6), 1e6, np.float32)
    depth[0, 0] = 1.0
    rgb = np.zeros((4, 6, 3), np.uint8)
    K = np.array([[3.0, 0, 3], [0, 3.0, 2], [0, 0, 1]])
    with pytest.raises(ValueError, match=r"voxel 1e-12 \(vo-viz --voxel\) is too fine"):
        backproject(depth, K, np.eye(4), rgb, voxel=1e-12, max_depth=2e6)


def test_a_deeply_nested_run_json_is_one_line(run_dir, tmp_path, capsys):
    """json's RecursionError went up as a traceback."""
    manifest = run_dir / "run.json"
    text = manifest.read_text()
    manifest.write_text(text.rstrip()[:-1] + ', "deep": ' + "[" * 100000 + "]" * 100000 + "}")
    assert cli.main([str(run_dir), "--out", str(tmp_path / "r.rrd"), "-q"]) == 2
    line = _one_error_line(capsys)
    assert f"{manifest}: not a run manifest (JSON nested too deeply)" in line


@pytest.mark.parametrize("kind", ["fifo", "device", "folder"])
def test_gt_poses_that_is_no_file_is_refused_not_replaced(run_dir, tmp_path, capsys, kind):
    """A gt_poses naming a FIFO, a device or a folder was skipped for the data root's own
    poses, so the replay showed (and scored against) another file than run.json names."""
    if kind == "fifo":
        gt = tmp_path / "gt_fifo"
        os.mkfifo(gt)
    elif kind == "device":
        gt = Path("/dev/null")
    else:
        gt = tmp_path / "gt_folder"
        gt.mkdir()
    manifest = json.loads((run_dir / "run.json").read_text())
    manifest["gt_poses"] = str(gt)
    (run_dir / "run.json").write_text(json.dumps(manifest))
    data_root = run_dir.parent / "data"
    assert (data_root / "poses" / "09.txt").is_file()  # what it fell back to
    out = tmp_path / "r.rrd"
    assert cli.main([str(run_dir), "--data-root", str(data_root), "--out", str(out), "-q"]) == 2
    line = _one_error_line(capsys)
    assert f"{run_dir / 'run.json'}: gt_poses {gt} is not a regular file" in line
    assert not out.exists()
