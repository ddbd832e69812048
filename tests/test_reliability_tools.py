"""Bad inputs and faults (issue 15), vo-eval and vo-viz, and the tests that could not fail.

Each test is a row of docs/reliability.md.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------ vo-eval

def _eval_files(tmp_path: Path, n: int = 40, scale: float = 1.0):
    from test_eval_cli import drive, noisy

    from eval.io import write_poses

    gt, pred = tmp_path / "gt.txt", tmp_path / "pred.txt"
    write_poses(gt, drive(n))
    p = noisy(drive(n, seed=2))
    p[:, :3, 3] *= scale
    write_poses(pred, p)
    return gt, pred


@pytest.mark.parametrize("argv", [["ate5"], ["traj", "--align", "sim3"],
                                  ["traj", "--align", "scale"]])
def test_vo_eval_overflowing_scale_is_refused_not_scored(tmp_path, capsys, argv):
    from eval.cli import main

    gt, pred = _eval_files(tmp_path, scale=1e300)
    rc = main([*argv, "--gt", str(gt), "--pred", str(pred), "--json"])
    captured = capsys.readouterr()
    assert rc == 2 and "not finite" in captured.err and captured.out == ""


def test_vo_eval_traj_on_four_poses_scores_the_full_trajectory(tmp_path, capsys):
    from eval.cli import main

    gt, pred = _eval_files(tmp_path, n=4)
    assert main(["traj", "--gt", str(gt), "--pred", str(pred), "--align", "scale", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frame_count"] == 4 and out["ate"] > 0 and out["ate5_count"] == 0


def test_vo_eval_on_a_partial_run_directory_says_interrupted(tmp_path, capsys):
    from test_eval_cli import drive, make_run, noisy

    from eval.cli import main

    gt, _ = _eval_files(tmp_path)
    run = make_run(tmp_path / "runs" / f"r.partial-{os.getpid()}", gt, noisy(drive(40)))
    (run / "run.json").unlink()  # written last: a partial directory has none
    rc = main(["traj", "--pred", str(run)])
    assert rc == 2 and "an interrupted run" in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"garbage", b"PK\x03\x04 truncated zip"])
def test_vo_eval_depth_unreadable_npz_names_the_file(tmp_path, capsys, content):
    from eval.cli import main

    bad = tmp_path / "gt.npz"
    bad.write_bytes(content)
    pickled = tmp_path / "pred.npy"
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    for argv in (["--gt", str(bad), "--pred", str(pickled)], ["--gt", str(pickled), "--pred", str(bad)]):
        rc = main(["depth", *argv])
        err = capsys.readouterr().err
        assert rc == 2 and "not a readable NumPy" in err
        assert str(bad) in err or str(pickled) in err


# ------------------------------------------------------------------------- vo-viz

def _viz_main(argv):
    from viz.cli import main

    return main(argv)


def test_vo_viz_out_that_is_a_directory_is_refused_before_any_work(tmp_path, capsys,
                                                                     monkeypatch):
    # checked before the run directory is even read (the run does not exist here)
    import viz.cli

    monkeypatch.setattr(viz.cli, "_port_free", lambda port: True)
    (tmp_path / "existing").mkdir()
    for flag in ("--out", "--ply"):
        rc = _viz_main([str(tmp_path / "run"), flag, str(tmp_path / "existing")])
        err = capsys.readouterr().err
        assert rc == 2 and f"{flag} {tmp_path / 'existing'} is a directory" in err


def test_vo_viz_serve_on_a_taken_port_is_refused(tmp_path, capsys):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc = _viz_main([str(tmp_path / "run"), "--serve", "--web-port", str(port)])
    err = capsys.readouterr().err
    assert rc == 2 and f"--web-port {port}: the port is already in use" in err


@pytest.mark.parametrize("flags", [["--every", "0"], ["--voxel", "-1"], ["--max-depth", "nan"],
                                   ["--jpeg-quality", "0"], ["--web-port", "70000"]])
def test_vo_viz_refuses_out_of_range_numbers(tmp_path, capsys, flags):
    rc = _viz_main([str(tmp_path / "run"), *flags])
    assert rc == 2 and flags[0] in capsys.readouterr().err


def test_vo_viz_serve_child_failing_is_an_error(tmp_path, monkeypatch):
    try:
        import viz.recording
    except (ImportError, OSError) as exc:  # open3d without libusb
        pytest.skip(f"viz.recording cannot load: {exc}")

    monkeypatch.setattr(viz.recording, "_rerun_cli", lambda: sys.executable)

    class Exits3:
        def __init__(self, cmd, **kwargs):
            self.returncode = 3

        def wait(self, timeout=None):
            return 3

        def poll(self):
            return 3

    monkeypatch.setattr(viz.recording.subprocess, "Popen", Exits3)
    with pytest.raises(OSError, match="exited with status 3"):
        viz.recording.serve_web(tmp_path / "x.rrd", web_port=1, grpc_port=2)


# ------------------------------------------------------------- tests that could not fail

def test_viz_tests_skip_with_the_reason_when_open3d_cannot_load(tmp_path):
    fake = tmp_path / "fake" / "open3d"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(
        'raise OSError("libusb-1.0.so.0: cannot open shared object file")\n')
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(tmp_path / "fake"), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                           str(REPO / "tests" / "test_viz.py")], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=300, check=False)
    out = proc.stdout + proc.stderr
    # a module-level skip (pytest's 5: nothing collected), not a collection error (2)
    assert proc.returncode in (0, 5), out
    assert "1 skipped" in out and "libusb-1.0" in out and "error" not in out.lower()


def test_a_broken_vo_model_import_fails_the_model_tests_instead_of_skipping(tmp_path):
    code = ("import sys, pytest; sys.modules['vo.method.model'] = None; "  # import vo.method.model now raises
            "sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', sys.argv[1], '-k', "
            "'load_model_builds or torchrun or loss_decreases']))")
    for name in ("test_checkpoint.py", "test_ddp.py", "test_train.py"):
        proc = subprocess.run([sys.executable, "-c", code, str(REPO / "tests" / name)],
                              capture_output=True, text=True, cwd=tmp_path, timeout=300,
                              check=False)
        out = proc.stdout + proc.stderr
        assert proc.returncode != 0 and "skipped" not in out, (name, out[-2000:])


def test_image_folder_with_a_fifo_named_like_a_frame_is_refused_by_name(tmp_path):
    import cv2

    from vo.data.image_folder import list_images
    from vo.data.kitti import SequenceError

    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i:06d}.png"), np.zeros((8, 8, 3), np.uint8))
    os.mkfifo(tmp_path / "000003.png")
    with pytest.raises(SequenceError, match="000003.png: named like a frame"):
        list_images(tmp_path)


def test_vo_viz_serve_child_does_not_outlive_a_killed_vo_viz(tmp_path):
    import signal
    import time

    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux-only")
    try:
        import viz.recording  # noqa: F401
    except (ImportError, OSError) as exc:
        pytest.skip(f"viz.recording cannot load: {exc}")
    pidfile = tmp_path / "child.pid"
    fake = tmp_path / "fake_rerun"
    fake.write_text(f"#!{sys.executable}\nimport os, time\n"
                    f"open({str(pidfile)!r}, 'w').write(str(os.getpid()))\ntime.sleep(120)\n")
    fake.chmod(0o755)
    code = ("import sys, viz.recording as r; r._rerun_cli = lambda: sys.argv[1]; "
            "r.serve_web(r.Path('x.rrd'), web_port=1, grpc_port=2)")
    parent = subprocess.Popen([sys.executable, "-c", code, str(fake)], cwd=tmp_path,
                              stderr=subprocess.DEVNULL)
    try:
        for _ in range(600):
            if pidfile.is_file() and pidfile.read_text():
                break
            time.sleep(0.05)
        child = int(pidfile.read_text())
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        for _ in range(200):
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            os.kill(child, signal.SIGKILL)
            pytest.fail("the server child outlived vo-viz killed by SIGKILL")
    finally:
        if parent.poll() is None:
            parent.kill()
