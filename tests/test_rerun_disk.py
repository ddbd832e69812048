"""A full disk under the Rerun writer (vo-viz, vo-viz --ply, vo-run --rerun): one line naming
the file, exit 2, nothing left behind, never a hang or a truncated recording passed as done.

Where the tests may mount a tiny tmpfs (root), the disk is really full; elsewhere the sink's
failure is simulated at the points where rerun reports it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

rr = pytest.importorskip("rerun")
try:
    import open3d  # noqa: F401
except (ImportError, OSError) as exc:  # open3d's libusb-1.0 / GL libraries missing
    pytest.skip(f"open3d cannot load ({exc})", allow_module_level=True)

from tests.viz_fixture import make_run_dir
from viz import cli

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 40  # a recording of ~0.5 MB: several of the sink's writes, then its footer
PAGE = 4096
HANG_S = 120  # a writer that waits on a full disk fails the test instead of the suite


def _vo_viz(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "viz", *map(str, args), "-q"], check=False,
                          cwd=REPO,
                          capture_output=True, text=True, timeout=HANG_S,
                          env={**os.environ, "PYTHONPATH": str(REPO)})


def _mount_tmpfs(where: Path, size: int) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    if shutil.which("mount") is None or os.geteuid() != 0:
        return False
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          check=False, capture_output=True)
    return done.returncode == 0


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return make_run_dir(tmp_path_factory.mktemp("disk"), n_frames=N_FRAMES)


@pytest.fixture(scope="module")
def sizes(run_dir, tmp_path_factory) -> dict[str, int]:
    """Bytes of the complete recording and .ply of the run, written on an ordinary disk."""
    out = tmp_path_factory.mktemp("good")
    done = _vo_viz(run_dir, "--out", out / "r.rrd")  # --ply logs the map too: a larger file
    assert done.returncode == 0, done.stderr
    done = _vo_viz(run_dir, "--out", out / "with_map.rrd", "--ply", out / "m.ply")
    assert done.returncode == 0, done.stderr
    return {"rrd": (out / "r.rrd").stat().st_size, "ply": (out / "m.ply").stat().st_size}


@pytest.fixture
def small_disk(tmp_path):
    """``make(size)`` mounts a tmpfs of ``size`` bytes and returns it; unmounted after."""
    mounted: list[Path] = []

    def make(size: int) -> Path:
        where = tmp_path / f"disk{len(mounted)}"
        if not _mount_tmpfs(where, size):
            pytest.skip("cannot mount a tmpfs here (needs root); the simulated cases cover it")
        mounted.append(where)
        return where

    yield make
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _assert_one_line_error(done: subprocess.CompletedProcess, names: Path) -> None:
    assert done.returncode == 2, (done.returncode, done.stderr)
    ours = done.stderr.strip().splitlines()  # rerun's own log lines too would be more
    assert len(ours) == 1 and ours[0].startswith(f"vo-viz: error: {names}: "), done.stderr
    assert "No space left on device" in ours[0], ours[0]
    assert "Traceback" not in done.stderr, done.stderr


@pytest.mark.parametrize("room", [0.3, 0.8])
def test_full_disk_under_the_recording(run_dir, sizes, small_disk, room):
    """The disk fills early in the stream, or late (rerun then stalls, or only logs a lost
    footer and returns; the chunking, and so the size, varies by some per cent from run to
    run): exit 2 naming the file, and the folder as empty as it was."""
    disk = small_disk(int(room * sizes["rrd"]) // PAGE * PAGE)
    out = disk / "r.rrd"
    done = _vo_viz(run_dir, "--out", out)
    _assert_one_line_error(done, out)
    assert sorted(p.name for p in disk.iterdir()) == []


def test_folders_made_for_the_recording_go_with_it(run_dir, sizes, small_disk):
    disk = small_disk(int(0.3 * sizes["rrd"]) // PAGE * PAGE)
    out = disk / "new" / "deeper" / "r.rrd"
    done = _vo_viz(run_dir, "--out", out)
    _assert_one_line_error(done, out)
    assert sorted(p.name for p in disk.iterdir()) == []


def test_full_disk_under_the_ply(run_dir, sizes, small_disk, tmp_path):
    """--ply onto a full disk: neither the .ply nor the recording (on a roomy disk) is left."""
    disk = small_disk((sizes["ply"] // PAGE // 2) * PAGE)
    out, ply = tmp_path / "roomy" / "r.rrd", disk / "m.ply"
    out.parent.mkdir()
    done = _vo_viz(run_dir, "--out", out, "--ply", ply)
    _assert_one_line_error(done, ply)
    assert sorted(p.name for p in disk.iterdir()) == []
    assert sorted(p.name for p in out.parent.iterdir()) == []


def _run_on_a_full_disk(small_disk, run_dir: Path, sizes: dict[str, int]) -> Path:
    """A copy of the run on a small disk with room for about half its recording."""
    disk = small_disk(8 * 1024 * 1024)
    run = disk / "run"
    shutil.copytree(run_dir, run)
    free = shutil.disk_usage(disk).free
    (disk / "ballast").write_bytes(b"\0" * max(0, free - sizes["rrd"] // 2))
    return run


def test_full_disk_inside_the_run(run_dir, sizes, small_disk, tmp_path):
    """The default output, RUN_DIR/recording.rrd, on a full disk: the run is as it was (no
    temporary .rrd that a later --overwrite would refuse as foreign)."""
    run = _run_on_a_full_disk(small_disk, run_dir, sizes)
    before = sorted(p.name for p in run.iterdir())
    done = _vo_viz(run, "--data-root", run_dir.parent / "data")
    _assert_one_line_error(done, run / "recording.rrd")
    assert sorted(p.name for p in run.iterdir()) == before


def test_vo_run_rerun_on_a_full_disk_raises_a_disk_error(run_dir, sizes, small_disk):
    """vo-run --rerun calls ``write_recording(run_dir, data_root=...)`` in its own process
    (after torch); the OSError it raises is what vo-run turns into one line and exit 2."""
    from viz.recording import write_recording

    run = _run_on_a_full_disk(small_disk, run_dir, sizes)
    with pytest.raises(OSError, match="No space left on device") as err:
        write_recording(run, data_root=run_dir.parent / "data")
    assert err.value.filename == str(run / "recording.rrd")
    assert not list(run.glob(".recording.rrd.tmp-*")) and not (run / "recording.rrd").exists()


# --- simulated: no mount needed ----------------------------------------------------------


def test_a_dead_file_writer_is_an_error_not_a_hang(run_dir, tmp_path, monkeypatch, capsys):
    """rerun's flush raising (its file-writer thread gone) is one line and exit 2."""
    import errno

    def dead(self, *, timeout_sec=1e38):
        raise RuntimeError("File-writer thread shut down prematurely")

    monkeypatch.setattr(rr.RecordingStream, "flush", dead)
    monkeypatch.setattr("viz.rrdsink.free_bytes", lambda path: 0)
    out = tmp_path / "r.rrd"
    assert cli.main([str(run_dir), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"vo-viz: error: {out}: "), err
    assert os.strerror(errno.ENOSPC) in err[0]
    assert list(tmp_path.iterdir()) == []


def test_a_truncated_recording_is_never_published(run_dir, tmp_path, monkeypatch, capsys):
    """The sink reporting nothing while the file lacks its end (rerun only logs a failed
    footer): the check of the written file refuses it."""
    real_disconnect = rr.RecordingStream.disconnect

    def truncating(self):
        real_disconnect(self)
        for tmp in tmp_path.glob(".r.rrd.tmp-*"):
            with open(tmp, "r+b") as fh:
                fh.truncate(tmp.stat().st_size - 100)

    monkeypatch.setattr(rr.RecordingStream, "disconnect", truncating)
    out = tmp_path / "r.rrd"
    assert cli.main([str(run_dir), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"vo-viz: error: {out}: "), err
    assert "came out incomplete" in err[0]
    assert not list(tmp_path.glob(".r.rrd.tmp-*")) and not out.exists()


def test_a_truncated_ply_is_never_published(tmp_path):
    """open3d reports success on a short write; the size its header promises decides."""
    import numpy as np
    import open3d as o3d

    from viz.pointcloud import ply_complete

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.rand(500, 3)))
    pcd.colors = o3d.utility.Vector3dVector(np.random.rand(500, 3))
    path = tmp_path / "m.ply"
    assert o3d.io.write_point_cloud(str(path), pcd, write_ascii=False)
    assert ply_complete(path)
    data = path.read_bytes()
    path.write_bytes(data[:-1])
    assert not ply_complete(path)
    path.write_bytes(data[: len(data) // 2])
    assert not ply_complete(path)
