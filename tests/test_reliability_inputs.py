"""Bad inputs and faults (issue 15), flags and input files: vo-run's, vo-train's and
vo-synth's numbers, calibration, timestamps, frames and COCO masks. Each test is a row of
docs/reliability.md.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from fault_helpers import model_file as _model_file
from test_run import write_coded_sequence

from vo.data import open_sequence

# ------------------------------------------------------------ silently wrong: flags, inputs

@pytest.mark.parametrize("flags,name", [
    (["--batch", "0"], "--batch"), (["--refine-steps", "-3"], "--refine-steps"),
    (["--threads", "-1"], "--threads"), (["--refine-lr", "nan"], "--refine-lr"),
    (["--refine-continuous-steps", "0"], "--refine-continuous-steps"),
    (["--refine-min-translation", "-1"], "--refine-min-translation"),
    (["--size", "0x0"], "--size"), (["--size", "abc"], "--size"),
])
def test_vo_run_refuses_out_of_range_flags(tmp_path, capsys, flags, name):
    from vo.cli.run import main

    rc = main(["demo", "--data-root", str(tmp_path), *flags])
    err = capsys.readouterr().err
    assert rc == 2 and name in err and "Traceback" not in err
    assert not (tmp_path / "sequences").exists()  # refused before any work


def test_vo_run_without_cuda_says_so(tmp_path, capsys):
    import torch

    from vo.cli.run import main

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    rc = main(["demo", "--data-root", str(tmp_path), "--device", "cuda"])
    err = capsys.readouterr().err
    assert rc == 2 and "--device cuda" in err and "no CUDA" in err


def test_vo_run_ctrl_c_exits_130_without_a_traceback(tmp_path, capsys, monkeypatch):
    import vo.cli.run

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(vo.cli.run, "_main", interrupted)
    assert vo.cli.run.main(["demo", "--data-root", str(tmp_path)]) == 130
    assert "interrupted" in capsys.readouterr().err


def test_vo_run_value_error_is_a_message(tmp_path, capsys, monkeypatch):
    import vo.cli.run

    def bad(args):
        raise ValueError("--K must be fx,fy,cx,cy, got 'abc'")

    monkeypatch.setattr(vo.cli.run, "_main", bad)
    assert vo.cli.run.main(["demo", "--data-root", str(tmp_path)]) == 2
    assert "vo-run: error: --K must be" in capsys.readouterr().err


def test_missing_times_is_warned_and_recorded_in_run_json(tmp_path, capsys):
    from vo.cli.run import SHIPPED_CHECKPOINT, main

    write_coded_sequence(tmp_path, "c", 5, size=(64, 32))
    (tmp_path / "sequences" / "c" / "times.txt").unlink()
    rc = main(["c", "--data-root", str(tmp_path), "--checkpoint", str(SHIPPED_CHECKPOINT),
               "--size", "64x32", "--out", str(tmp_path / "run"), "--no-eval"])
    assert rc == 0
    assert "assuming 10 Hz" in capsys.readouterr().err
    manifest = json.loads((tmp_path / "run" / "run.json").read_text())
    assert any("assuming 10 Hz" in a for a in manifest["assumptions"])


def test_vo_run_out_is_the_data_root_refused_up_front(tmp_path, capsys):
    from vo.cli.run import SHIPPED_CHECKPOINT, main

    write_coded_sequence(tmp_path, "c", 5, size=(64, 32))
    before = sorted(tmp_path.rglob("*"))
    rc = main(["c", "--data-root", str(tmp_path), "--checkpoint", str(SHIPPED_CHECKPOINT),
               "--size", "64x32", "--out", str(tmp_path), "--overwrite", "--no-eval"])
    assert rc == 2 and "input data" in capsys.readouterr().err
    assert sorted(tmp_path.rglob("*")) == before


# ---------------------------------------------------------------- the readers: bad files

def _seq_dir(tmp_path: Path, n: int = 5) -> Path:
    write_coded_sequence(tmp_path, "c", n)
    return tmp_path / "sequences" / "c"


P_OK = "20 0 15.5 0 0 20 7.5 0 0 0 1 0"


@pytest.mark.parametrize("P,match", [
    ("nan 0 15.5 0 0 20 7.5 0 0 0 1 0", "finite"),
    ("20 0 15.5 0 0 inf 7.5 0 0 0 1 0", "finite"),
    ("0 0 15.5 0 0 20 7.5 0 0 0 1 0", "focal lengths must be > 0"),
    ("-20 0 15.5 0 0 20 7.5 0 0 0 1 0", "focal lengths must be > 0"),
])
def test_calib_with_nan_inf_or_nonpositive_focal_is_refused_naming_the_line(tmp_path, P, match):
    from vo.data.kitti import SequenceError

    d = _seq_dir(tmp_path)
    (d / "calib.txt").write_text(f"P0: {P_OK}\nP2: {P}\n")
    with pytest.raises(SequenceError, match=rf"calib.txt:2: .*{match}"):
        open_sequence("c", tmp_path)


@pytest.mark.parametrize("times,match", [
    ("0\n0.1\nnan\n0.3\n0.4\n", r"times.txt:3: .*finite"),
    ("0\n0.1\ninf\n0.3\n0.4\n", r"times.txt:3: .*finite"),
    ("0\n0.1\n0.2\n0.15\n0.4\n", r"times.txt:4: timestamps must not decrease"),
    ("0\n0.1\n0.2\n", r"3 timestamps but 5 frames"),
])
def test_bad_times_are_refused_naming_the_line(tmp_path, times, match):
    from vo.data.kitti import SequenceError

    d = _seq_dir(tmp_path)
    (d / "times.txt").write_text(times)
    with pytest.raises(SequenceError, match=match):
        open_sequence("c", tmp_path)


def test_times_with_more_lines_than_images_match_by_index(tmp_path):
    d = _seq_dir(tmp_path)
    (d / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(271)))
    seq = open_sequence("c", tmp_path)
    np.testing.assert_allclose(seq.times, 0.1 * np.arange(5))


def test_kitti_raw_timestamps_with_more_lines_than_images_match_by_index(tmp_path):
    from test_datasets_trees import write_raw_drive

    from vo.data.kitti_raw import RawSequence

    d = write_raw_drive(tmp_path, frames=3, cameras=(2,))
    ts = d / "image_02" / "timestamps.txt"
    ts.write_text(ts.read_text()
                  + "".join(f"2011-09-26 13:02:{30 + k}.000000003\n" for k in range(7)))
    seq = RawSequence(d, camera=2)
    assert len(seq.times) == len(seq) == 3


@pytest.mark.parametrize("kind", ["fifo", "directory", "dangling_symlink"])
def test_a_non_file_named_like_a_frame_is_refused_by_name(tmp_path, kind):
    from vo.data.kitti import SequenceError

    d = _seq_dir(tmp_path)
    bad = d / "image_2" / "000006.png"
    if kind == "fifo":
        os.mkfifo(bad)
    elif kind == "directory":
        bad.mkdir()
    else:
        bad.symlink_to(d / "nowhere.png")
    (d / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(7)))
    with pytest.raises(SequenceError, match="000006.png: named like a frame"):
        open_sequence("c", tmp_path)


@pytest.mark.parametrize("name", ["calib.txt", "times.txt", "objects.txt"])
def test_non_utf8_text_files_are_named(tmp_path, name):
    from vo.data.kitti import SequenceError

    d = _seq_dir(tmp_path)
    (d / name).write_bytes((d / name).read_bytes() + b"\xff\xfe 1 2\n" if name != "objects.txt"
                           else b"0 1 car \xff\n")
    with pytest.raises(SequenceError, match=rf"{name}:\d+: .*not UTF-8"):
        open_sequence("c", tmp_path).objects()


def test_gray_png_in_a_colour_sequence_is_converted_with_a_warning(tmp_path):
    import cv2

    d = _seq_dir(tmp_path)
    cv2.imwrite(str(d / "image_2" / "000002.png"), np.full((16, 32), 40, np.uint8))
    with pytest.warns(UserWarning, match="1 gray image.*000002.png"):
        seq = open_sequence("c", tmp_path)
    img = seq.read_image(2)
    assert img.shape == (16, 32, 3) and int(img[0, 0, 0]) == 40
    assert any("gray" in a for a in seq.assumptions)


@pytest.mark.parametrize("flags,name", [
    (["--grad-clip", "-1"], "--grad-clip"), (["--grad-clip", "0"], "--grad-clip"),
    (["--lr", "inf"], "--lr"), (["--lr", "nan"], "--lr"), (["--seed", "-1"], "--seed"),
    (["--beta1", "1.5"], "--beta1"), (["--batch", "0"], "batch"),
])
def test_vo_train_refuses_out_of_range_numbers(tmp_path, capsys, flags, name):
    from test_train import tiny_args, write_sequence

    from vo.cli.train import main

    write_sequence(tmp_path, "00", n=4)
    rc = main(tiny_args(tmp_path, tmp_path / "out", *flags))
    err = capsys.readouterr().err
    assert rc == 2 and name in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("flags,name", [(["--seed", "-1"], "--seed"),
                                        (["--frames", "2"], "--frames")])
def test_vo_synth_refuses_out_of_range_numbers(tmp_path, capsys, flags, name):
    from vo.synth.cli import main

    rc = main(["s", "--data-root", str(tmp_path), "--quiet", *flags])
    err = capsys.readouterr().err
    assert rc == 2 and name in err
    assert not (tmp_path / "sequences").exists()


def test_vo_train_resume_from_a_weights_only_file_says_so(tmp_path, capsys):
    from vo.cli.train import main

    out = tmp_path / "out"
    out.mkdir()
    _model_file(tmp_path).rename(out / "last.safetensors")
    rc = main(["--out", str(out), "--resume", "--steps", "5"])
    err = capsys.readouterr().err
    assert rc == 2 and "weights-only file cannot resume" in err


# ------------------------------------------------------------------- COCO mask import

@pytest.mark.parametrize("track", [-5, 3.7, 0, 70000, "7", True])
def test_coco_track_id_that_does_not_fit_a_16_bit_mask_is_refused(tmp_path, track):
    from test_datasets_trees import write_kitti_odometry

    from vo.data.kitti import SequenceError
    from vo.data.masks_import import import_masks

    size = (40, 16)
    write_kitti_odometry(tmp_path / "kitti", "03", frames=3, size=size)
    seq = open_sequence("03", tmp_path / "kitti")
    images = [{"id": k, "file_name": f"image_2/{k:06d}.png", "height": 16, "width": 40}
              for k in range(3)]
    anns = [{"id": k, "image_id": k, "category_id": 3, "track_id": 2 if k else track,
             "segmentation": [[3, 2, 13, 2, 13, 9, 3, 9]]} for k in range(3)]
    src = tmp_path / "coco.json"
    src.write_text(json.dumps({"images": images, "annotations": anns,
                               "categories": [{"id": 3, "name": "car"}]}))
    with pytest.raises(SequenceError, match=r"annotations\[0\]: track_id must be an integer"):
        import_masks(src, seq, link="keep")
    assert not seq.has_masks  # nothing written


def test_coco_integer_track_ids_are_kept(tmp_path):
    from test_datasets_trees import write_kitti_odometry

    from vo.data.masks_import import import_masks

    write_kitti_odometry(tmp_path / "kitti", "03", frames=3, size=(40, 16))
    images = [{"id": k, "file_name": f"image_2/{k:06d}.png", "height": 16, "width": 40}
              for k in range(3)]
    anns = [{"id": k, "image_id": k, "category_id": 3, "track_id": 4.0 if k == 1 else 4,
             "segmentation": [[3, 2, 13, 2, 13, 9, 3, 9]]} for k in range(3)]
    src = tmp_path / "coco.json"
    src.write_text(json.dumps({"images": images, "annotations": anns,
                               "categories": [{"id": 3, "name": "car"}]}))
    import_masks(src, open_sequence("03", tmp_path / "kitti"), link="keep")
    seq = open_sequence("03", tmp_path / "kitti")
    assert {int(seq.read_mask(k)[5, 8]) for k in range(3)} == {4}
