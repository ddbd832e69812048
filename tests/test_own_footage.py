"""Own footage (issue 13): intrinsics from --K/--calib/--fov or an announced default, video
files streamed through OpenCV, and vo-run / vo-train on folders and videos."""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

from vo.data.intrinsics import (
    IntrinsicsError,
    IntrinsicsWarning,
    K_from_fov,
    as_K,
    resolve_intrinsics,
)

W, H = 64, 32


def _scene(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (H, W + 3 * n, 3), dtype=np.uint8), (3, 3), 0)
    return [np.ascontiguousarray(base[:, 3 * i:3 * i + W]) for i in range(n)]


def write_video(path, n: int = 12, fps: float = 10.0):
    """A tiny test clip (BGR frames); skips where OpenCV has no writer for the container."""
    fourcc = cv2.VideoWriter_fourcc(*("mp4v" if path.suffix == ".mp4" else "MJPG"))
    w = cv2.VideoWriter(str(path), fourcc, fps, (W, H))
    if not w.isOpened():
        pytest.skip(f"OpenCV cannot write {path.suffix} here")
    for f in _scene(n):
        w.write(f)
    w.release()
    return path


def write_folder(folder, n: int = 6):
    folder.mkdir(parents=True)
    for i, f in enumerate(_scene(n)):
        cv2.imwrite(str(folder / f"{i:06d}.png"), f)
    return folder


def test_K_from_every_spelling():
    K = as_K("300,301,208,64")
    np.testing.assert_allclose(K, [[300, 0, 208], [0, 301, 64], [0, 0, 1]])
    np.testing.assert_allclose(as_K([300.0, 301.0, 208.0, 64.0]), K)  # what vo-train's config holds
    np.testing.assert_allclose(as_K(K.reshape(-1).tolist()), K)
    np.testing.assert_allclose(as_K(K), K)
    with pytest.raises(IntrinsicsError, match="--K.*4 numbers"):
        as_K("1,2,3")
    with pytest.raises(IntrinsicsError, match="positive"):
        as_K("-1,2,3,4")


def test_fov_puts_the_principal_point_at_the_centre():
    K = K_from_fov(90.0, 640, 480)
    assert K[0, 0] == pytest.approx(320.0) and K[1, 1] == pytest.approx(320.0)
    assert (K[0, 2], K[1, 2]) == (319.5, 239.5)
    with pytest.raises(IntrinsicsError, match="--fov"):
        K_from_fov(180.0, 640, 480)


def test_default_K_is_announced_and_flags_exclude_each_other(tmp_path):
    with pytest.warns(IntrinsicsWarning, match="assuming a 60 degree.*--K fx,fy,cx,cy"):
        K, src = resolve_intrinsics(W, H)
    assert src.kind == "default"
    np.testing.assert_allclose(K, K_from_fov(60.0, W, H))
    with pytest.raises(IntrinsicsError, match="--K and --fov"):
        resolve_intrinsics(W, H, K="1,1,1,1", fov=50)
    calib = tmp_path / "calib.txt"
    calib.write_text("P0: 40 0 9.5 0 0 41 4.5 0 0 0 1 0\n")
    K, src = resolve_intrinsics(W, H, calib=calib)
    assert src.kind == "calib" and K[1, 1] == 41.0


def test_video_is_streamed_and_subsampled(tmp_path):
    from vo.data.video import VideoSequence

    path = write_video(tmp_path / "clip.mp4", n=12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # --K given: no intrinsics warning
        seq = VideoSequence(path, K="60,60,31.5,15.5", frames="2:11", every=3)
    assert len(seq) == 3 and seq.frame_names == ["000002", "000005", "000008"]
    np.testing.assert_allclose(seq.times, [0.2, 0.5, 0.8])
    assert seq.native_size == (W, H) and seq.K_source["kind"] == "K"
    forward = [seq.read_image(i) for i in range(len(seq))]
    assert forward[0].shape == (H, W, 3) and forward[0].dtype == np.uint8
    np.testing.assert_array_equal(seq.read_image(0), forward[0])  # a jump back seeks
    assert seq.read_image(-1).shape == (H, W, 3)
    at5 = VideoSequence(path, fov=70, fps=5)  # 10 fps source -> every 2nd frame
    assert at5.frame_names[:3] == ["000000", "000002", "000004"]
    assert at5.K_source["kind"] == "fov"
    assert seq.assumptions == [] and at5.assumptions == []  # the clip stores its 10 fps


def test_a_video_without_a_frame_rate_is_assumed_30_fps_loudly(tmp_path, monkeypatch):
    from vo.data.video import FALLBACK_FPS, VideoSequence

    path = write_video(tmp_path / "clip.mp4", n=6)
    real = cv2.VideoCapture

    class NoRate:  # a container that stores no frame rate
        def __init__(self, *args):
            self._cap = real(*args)

        def get(self, prop):
            return 0.0 if prop == cv2.CAP_PROP_FPS else self._cap.get(prop)

        def __getattr__(self, name):
            return getattr(self._cap, name)

    monkeypatch.setattr(cv2, "VideoCapture", NoRate)
    with pytest.warns(UserWarning, match="stores no frame rate"):
        seq = VideoSequence(path, K="60,60,31.5,15.5")
    assert FALLBACK_FPS == 30.0
    np.testing.assert_allclose(seq.times, np.arange(6) / 30.0)
    assert len(seq.assumptions) == 1 and "assuming 30 fps" in seq.assumptions[0]


def test_vo_run_folder_with_K_flag(tmp_path, capsys):
    """The bug of the issue: vo-run's --K reached the folder reader as a (4,) list."""
    from vo.cli.run import main

    root = tmp_path / "myvid"
    write_folder(root / "clip", n=5)
    out = tmp_path / "runs" / "clip"
    # a K of these 64x32 frames (208,64 was a 416x128 principal point: now refused, issue 24)
    rc = main(["clip", "--format", "folder", "--data-root", str(root), "--K", "300,300,32,16",
               "--out", str(out), "--no-eval", "--threads", "1"])
    err = capsys.readouterr().err
    assert rc == 0, err
    m = json.loads((out / "run.json").read_text())
    assert m["intrinsics_source"]["kind"] == "K"
    # no times.txt and no --fps: 10 Hz, warned and recorded like KITTI's missing times.txt
    assert "vo-run: warning:" in err and "assuming 10 Hz" in err
    assert any("assuming 10 Hz" in a for a in m["assumptions"])
    np.testing.assert_allclose(m["intrinsics_source"]["K_native"],
                               [[300, 0, 32], [0, 300, 16], [0, 0, 1]])
    tum = np.loadtxt(out / "poses_tum.txt")
    times = np.loadtxt(out / "times.txt")
    assert tum.shape == (5, 8)
    np.testing.assert_allclose(tum[:, 0], times, atol=1e-6)
    np.testing.assert_allclose(tum[0, 1:], [0, 0, 0, 0, 0, 0, 1], atol=1e-9)


def test_a_folder_of_own_names_keeps_each_frames_image_for_the_viewer(tmp_path, capsys):
    # frames named as a camera names them, not NNNNNN.png: run.json image_files says which
    # file each run frame is, and the run reader (vo-viz) finds the image of each frame
    from rundir import read_run
    from vo.cli.run import main

    root = tmp_path / "myvid"
    write_folder(root / "clip", n=5)
    for i in range(5):
        (root / "clip" / f"{i:06d}.png").rename(root / "clip" / f"IMG_{7 + 2 * i:04d}.png")
    out = tmp_path / "runs" / "clip"
    assert main(["clip", "--format", "folder", "--data-root", str(root), "--frames", "1:5",
                 "--out", str(out), "--no-eval", "--threads", "1"]) == 0, capsys.readouterr().err
    m = json.loads((out / "run.json").read_text())
    assert m["image_files"] == [f"IMG_{7 + 2 * i:04d}.png" for i in range(1, 5)]
    run = read_run(out)
    assert run.image_path(1) == (root / "clip" / "IMG_0009.png").resolve()
    assert run.image_path(4) == (root / "clip" / "IMG_0015.png").resolve()
    assert run.image_path(5) is None


def test_vo_run_video_assumes_K_loudly(tmp_path, capsys):
    from vo.cli.run import main

    clip = write_video(tmp_path / "clip.mp4", n=10)
    out = tmp_path / "run"
    rc = main([str(clip), "--every", "2", "--out", str(out), "--no-eval", "--threads", "1"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "vo-run: warning:" in err and "assuming a 60 degree" in err
    m = json.loads((out / "run.json").read_text())
    assert m["frame_count"] == 5 and m["intrinsics_source"]["kind"] == "default"
    assert m["image_dir"] == str(clip.resolve())


@pytest.mark.parametrize("argv, needle", [
    (["clip", "--format", "folder", "--K", "1,2,3"], "--K"),
    (["09", "--K", "300,300,208,64"], "--format folder or video"),
    (["missing.mp4", "--format", "video"], "missing.mp4"),
    (["clip", "--format", "folder", "--K", "1,1,1,1", "--fov", "60"], "--K and --fov"),
    (["clip.mp4", "--frames", "5:3"], "--frames"),
])
def test_vo_run_bad_footage_flags_exit_2(tmp_path, capsys, argv, needle):
    from vo.cli.run import main

    write_folder(tmp_path / "clip", n=4)
    write_video(tmp_path / "clip.mp4", n=6)
    argv = [str(tmp_path / a) if a in ("clip.mp4",) else a for a in argv]
    rc = main(argv + ["--data-root", str(tmp_path), "--out", str(tmp_path / "o"), "--no-eval"])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err


def test_vo_train_reads_video_and_folder_configs(tmp_path):
    """vo-train's flags land in data.* and build a triplet dataset (K as a 4-list)."""
    from vo.cli.train import build_parser, config_from_flags
    from vo.training.train_config import build_dataset

    clip = write_video(tmp_path / "clip.mp4", n=9)
    write_folder(tmp_path / "frames" / "a", n=5)
    for fmt, root, extra in (("video", clip, ["--every", "2", "--frames", "0:9"]),
                             ("folder", tmp_path / "frames", ["--every", "1"])):
        args = build_parser().parse_args(
            ["--format", fmt, "--data-root", str(root), "--K", "60,60,31.5,15.5",
             "--size", "64x32", "--out", str(tmp_path / f"t-{fmt}"), *extra])
        cfg, _ = config_from_flags(args)
        assert cfg["data"]["K"] == [60.0, 60.0, 31.5, 15.5]
        ds = build_dataset(cfg)
        item = ds[0]
        assert tuple(item["images"].shape) == (3, 3, 32, 64)


def test_vo_viz_shows_the_frames_of_a_video_run(tmp_path):
    """A video run's images come from the video itself, frame by source frame number."""
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError) as exc:
        pytest.skip(f"open3d cannot load ({exc})")
    from rerun.chunk import RrdReader

    from rundir import read_run
    from viz.recording import write_recording
    from vo.cli.run import main

    clip = write_video(tmp_path / "clip.avi", n=12)
    out = tmp_path / "run"
    assert main([str(clip), "--every", "2", "--K", "60,60,32,16", "--out", str(out),
                 "--no-eval", "--threads", "1"]) == 0
    m = json.loads((out / "run.json").read_text())
    assert m["source_frames"] == [0, 2, 4, 6, 8, 10]
    run = read_run(out)
    assert run.image_video == clip.resolve() and run.source_frame(3) == 6
    rrd = write_recording(out)
    frames, blobs = [], []
    for ch in RrdReader(rrd).stream():
        if ch.entity_path == "/world/camera/image" and not ch.is_static:
            rb = ch.to_record_batch()
            frames += rb.column("frame").to_pylist()
            col = next(c for c in rb.schema.names if c.endswith("blob"))
            blobs += [bytes(np.asarray(b[0], dtype=np.uint8)) for b in rb.column(col).to_pylist()]
    assert sorted(frames) == list(range(6))
    shown = cv2.imdecode(np.frombuffer(blobs[frames.index(3)], np.uint8), cv2.IMREAD_COLOR)
    size = tuple(m["image_size"])
    cap = cv2.VideoCapture(str(clip))
    decoded = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        decoded.append(cv2.resize(f, size, interpolation=cv2.INTER_AREA).astype(float))
    errors = [np.abs(shown.astype(float) - d).mean() for d in decoded]
    assert int(np.argmin(errors)) == 6  # run frame 3 is source frame 6


def test_calib_that_is_a_folder_or_missing_names_the_flag(tmp_path):
    from vo.data.intrinsics import IntrinsicsError, resolve_intrinsics

    with pytest.raises(IntrinsicsError, match=r"^--calib .*: a folder; expected a calibration"):
        resolve_intrinsics(416, 128, calib=str(tmp_path))
    with pytest.raises(IntrinsicsError, match=r"^--calib .*: not found; expected a calibration"):
        resolve_intrinsics(416, 128, calib=str(tmp_path / "calib.txt"))
