"""Nothing lost, round three (issue 24), bad numbers and inputs: one line naming the flag or
file, not a traceback nor a silent clamp. Each test is a row of docs/reliability.md.
"""

from __future__ import annotations

import errno
import json
from pathlib import Path

import numpy as np
import pytest
from fault_helpers import ok_error as _ok_error
from test_own_footage import write_folder
from test_run import write_coded_sequence

from vo.data import open_sequence

# ---------------------------------------------------------------- natural frame order

def test_frames_img0_to_img11_are_read_in_numeric_order(tmp_path):
    import cv2

    from eval.io import read_snippet_dir
    from vo.data.intrinsics import FootageOptions
    from vo.inference.footage import open_footage

    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(12):
        cv2.imwrite(str(folder / f"img{k}.png"), np.full((16, 32, 3), 20 * k, np.uint8))
    seq = open_footage(folder, FootageOptions(fov=60.0), prog="test")
    assert list(seq.frame_names) == [f"img{k}" for k in range(12)]
    assert [int(seq.read_image(k).mean()) for k in (2, 10)] == [40, 200]
    snips = tmp_path / "snips"
    snips.mkdir()
    for k in (2, 10):  # unpadded snippet names too
        (snips / f"{k}.txt").write_text("".join(f"{0.1 * j} 0 0 {j} 0 0 0 1\n" for j in range(3)))
    assert list(read_snippet_dir(snips)[0]) == [2, 10]


# ---------------------------------------------------------------- the test set-up

def test_setup_installs_the_extras_of_every_shipped_feature():
    """scripts/setup.sh (what CI runs) installs every optional extra but the benchmark's, so
    the ONNX export and backend tests run instead of skipping."""
    import re
    import tomllib

    repo = Path(__file__).resolve().parents[1]
    extras = tomllib.loads((repo / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    m = re.search(r'pip install -q -e "\.\[([^\]]*)\]"', (repo / "scripts" / "setup.sh").read_text())
    assert m, "setup.sh no longer installs the package"
    installed = {e.strip() for e in m.group(1).split(",")}
    assert set(extras) - {"bench"} <= installed


# ---------------------------------------------------------------- weak: one line, not a traceback

def test_vo_run_full_or_read_only_disk_is_one_line(tmp_path, capsys, monkeypatch):
    import vo.cli.run

    def full_disk(args):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run" / "x.npy"))

    monkeypatch.setattr(vo.cli.run, "_main", full_disk)
    rc = vo.cli.run.main(["demo", "--data-root", str(tmp_path)])
    _ok_error(capsys, rc, "No space left", "x.npy")


def test_vo_run_negative_frame_range_is_named_not_an_argparse_puzzle(tmp_path, capsys):
    from vo.cli.run import main

    write_coded_sequence(tmp_path, "c", 5)
    rc = main(["c", "--data-root", str(tmp_path), "--frames", "-3:8",
               "--out", str(tmp_path / "run")])
    _ok_error(capsys, rc, "--frames -3:8")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("case", ["step0", "out_file", "eigen_out_dir"])
def test_vo_prep_bad_outputs_and_steps_are_named(tmp_path, capsys, case):
    from vo.cli.prep import main

    write_coded_sequence(tmp_path, "c", 5)
    (tmp_path / "afile").write_text("mine")
    (tmp_path / "adir").mkdir()
    argv = {"step0": ["strips", "c", "--data-root", str(tmp_path), "--out",
                      str(tmp_path / "s"), "--step", "0"],
            "out_file": ["strips", "c", "--data-root", str(tmp_path), "--out",
                         str(tmp_path / "afile")],
            "eigen_out_dir": ["eigen-gt", "--raw", str(tmp_path), "--out",
                              str(tmp_path / "adir")]}[case]
    flag = "--step" if case == "step0" else "--out"
    _ok_error(capsys, main(argv), flag)
    assert (tmp_path / "afile").read_text() == "mine" and not (tmp_path / "s").exists()


def _frames(folder: Path, n: int = 4, size=(64, 32)) -> Path:
    import cv2

    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for k in range(n):
        cv2.imwrite(str(folder / f"{k:06d}.png"),
                    rng.integers(0, 255, (size[1], size[0], 3)).astype(np.uint8))
    return folder


@pytest.mark.parametrize("case, needle", [
    ("size_7x3", "--size"), ("size_huge", "GiB"), ("tiny_frames", "1x1 pixels"),
    ("pp_far", "principal point"), ("f_tiny", "field of view"), ("calib_binary", "calib.bin")])
def test_vo_run_implausible_sizes_and_intrinsics_are_refused(tmp_path, capsys, case, needle):
    from vo.cli.run import main

    frames = _frames(tmp_path / "f", size=(1, 1) if case == "tiny_frames" else (64, 32))
    (tmp_path / "calib.bin").write_bytes(bytes(range(256)))
    extra = {"size_7x3": ["--size", "7x3"], "size_huge": ["--size", "2000000x200000"],
             "tiny_frames": ["--fov", "60"], "pp_far": ["--K", "50,50,5000,16"],
             "f_tiny": ["--K", "1e-30,1e-30,32,16"],
             "calib_binary": ["--calib", str(tmp_path / "calib.bin")]}[case]
    rc = main([str(frames), "--format", "folder", "--out", str(tmp_path / "run"), "--no-eval",
               *extra])
    _ok_error(capsys, rc, needle)
    assert not (tmp_path / "run").exists()


def test_calib_and_times_with_a_utf8_bom_are_read(tmp_path):
    write_coded_sequence(tmp_path, "c", 5)
    for name in ("calib.txt", "times.txt"):
        f = tmp_path / "sequences" / "c" / name
        f.write_bytes(b"\xef\xbb\xbf" + f.read_bytes())
    seq = open_sequence("c", tmp_path)
    assert seq.K_native[0, 0] > 0 and len(seq.times) == 5


# ---------------------------------------------------------------- vo-train numbers and --init

@pytest.mark.parametrize("config, needle", [
    ('{"model": {"ssim_weight": NaN}}', "ssim_weight"),
    ('{"supervision": {"depth": NaN}}', "supervision.depth"),
    ('{"train": {"batch": true}}', "train.batch"),
    ('{"run": {"steps": 0}}', "run.steps")])
def test_vo_train_refuses_nan_weights_boolean_counts_and_zero_steps(tmp_path, capsys, config,
                                                                     needle):
    from test_train import tiny_args, write_sequence

    from vo.cli.train import main

    write_sequence(tmp_path, "00", n=6)
    (tmp_path / "c.json").write_text(config)
    argv = tiny_args(tmp_path, tmp_path / "out", "--config", str(tmp_path / "c.json"))
    i = argv.index("--batch")
    del argv[i:i + 2]  # the config's batch, not the flag's
    if "steps" not in config:
        argv += ["--steps", "1"]
    rc = main(argv)
    _ok_error(capsys, rc, needle)
    assert not (tmp_path / "out").exists()


def test_vo_train_init_from_another_activation_says_so(tmp_path, capsys):
    import torch

    from vo.method.checkpoint import save_training_checkpoint
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth
    from vo.training.trainer import _init_weights

    theirs = ModelConfig(mode="baseline", activation="elu")
    model = Struct2Depth(theirs)
    src = tmp_path / "elu.safetensors"
    save_training_checkpoint(src, model, torch.optim.Adam(model.parameters()), 1,
                             {"model": theirs.to_dict()})
    ours = ModelConfig(mode="baseline", activation="relu")
    _init_weights(Struct2Depth(ours), str(src), ours.to_dict())
    err = capsys.readouterr().err
    assert "model.activation='elu'" in err and "'relu'" in err


def test_coco_unknown_category_is_refused_and_other_classes_are_counted(tmp_path, capsys):
    from test_datasets_trees import write_kitti_odometry

    from vo.data.kitti import SequenceError
    from vo.data.masks_import import import_masks

    write_kitti_odometry(tmp_path / "kitti", "03", frames=3, size=(40, 16))
    seq = open_sequence("03", tmp_path / "kitti")
    images = [{"id": k, "file_name": f"image_2/{k:06d}.png", "height": 16, "width": 40}
              for k in range(3)]

    def coco(cat_of_first):
        anns = [{"id": k, "image_id": k, "category_id": cat_of_first if k == 0 else 3,
                 "track_id": 2, "segmentation": [[3, 2, 13, 2, 13, 9, 3, 9]]} for k in range(3)]
        src = tmp_path / "coco.json"
        src.write_text(json.dumps({"images": images, "annotations": anns, "categories": [
            {"id": 3, "name": "car"}, {"id": 50, "name": "potted plant"}]}))
        return src

    with pytest.raises(SequenceError, match=r"annotations\[0\]: category_id 99 is not among"):
        import_masks(coco(99), seq, link="keep")
    assert not seq.has_masks
    import_masks(coco(50), seq, link="keep")
    assert "skipped 1 annotations" in capsys.readouterr().err


@pytest.mark.parametrize("name, outcome", [("09", "refused"),
                                           ("2011_09_26_drive_0002_sync_02", "warned")])
def test_training_on_strips_of_a_test_drive_is_refused_or_warned(tmp_path, name, outcome):
    from vo.data.dataset import TripletOptions
    from vo.data.formats import build_training_dataset
    from vo.data.kitti_raw import TestDriveError
    from vo.data.struct2depth import write_strips

    write_coded_sequence(tmp_path / "data", name, 5)
    write_strips(open_sequence(name, tmp_path / "data"), tmp_path / "s", size=(24, 8))
    if outcome == "refused":
        with pytest.raises(TestDriveError, match="09"):
            build_training_dataset("struct2depth", tmp_path / "s", None,
                                   TripletOptions(size=(24, 8), augment=True))
        with pytest.warns(UserWarning, match="pose test sequence"):
            build_training_dataset("struct2depth", tmp_path / "s", None,
                                   TripletOptions(size=(24, 8), augment=True),
                                   allow_test_drives=True)
    else:
        with pytest.warns(UserWarning, match="Eigen depth test split"):
            build_training_dataset("struct2depth", tmp_path / "s", None,
                                   TripletOptions(size=(24, 8), augment=True))


def test_training_on_a_raw_eigen_test_drive_is_warned(shared_data):
    from vo.data.kitti_raw import open_raw_sequences

    raw = shared_data / "kitti-raw-mini"
    if not (raw / "2011_09_26" / "2011_09_26_drive_0009_sync").is_dir():
        pytest.skip(f"{raw}: the Eigen test drive 2011_09_26_drive_0009 is not there")
    with pytest.warns(UserWarning, match="Eigen depth test split"):
        open_raw_sequences(raw, ["2011_09_26_drive_0009_sync_02"])


def test_binary_split_and_strip_list_files_are_named(tmp_path):
    from vo.data.kitti import SequenceError
    from vo.data.struct2depth import read_train_list
    from vo.data.velodyne import parse_split

    (tmp_path / "train.txt").write_bytes(bytes(range(256)))
    with pytest.raises(SequenceError, match="train.txt:.*not UTF-8"):
        parse_split(tmp_path / "train.txt")
    with pytest.raises(SequenceError, match="train.txt:.*not UTF-8"):
        read_train_list(tmp_path)


def test_vo_train_read_only_out_is_one_line(tmp_path, capsys, monkeypatch):
    from test_train import tiny_args, write_sequence

    import vo.cli.train

    write_sequence(tmp_path, "00", n=6)

    def read_only(*a, **k):
        raise PermissionError(13, "Permission denied", str(tmp_path / "out"))

    monkeypatch.setattr(vo.cli.train, "train", read_only)
    rc = vo.cli.train.main(tiny_args(tmp_path, tmp_path / "out", "--steps", "1"))
    _ok_error(capsys, rc, "Permission denied", str(tmp_path / "out"))


@pytest.mark.parametrize("flag, value", [("--batch", "0"), ("--threads", "-1"), ("--every", "0"),
                                         ("--fps", "nan"), ("--fov", "0")])
def test_vo_depth_numeric_flags_are_refused_not_clamped(tmp_path, capsys, flag, value):
    from vo.cli.depth_cli import main

    frames = write_folder(tmp_path / "frames", n=2)
    rc = main([str(frames), "--out", str(tmp_path / "o"), flag, value])
    _ok_error(capsys, rc, flag)
    assert not (tmp_path / "o").exists()


def test_vo_synth_full_disk_is_one_line_and_leaves_no_sequence(tmp_path, capsys, monkeypatch):
    import vo.synth.writer
    from vo.synth.cli import main

    def full_disk(path, array):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(vo.synth.writer, "_write_png", full_disk)
    rc = main(["s", "--data-root", str(tmp_path), "--frames", "3", "--size", "32x16", "--quiet"])
    _ok_error(capsys, rc, "No space left")
    assert not (tmp_path / "sequences" / "s").exists()
    assert not [p for p in (tmp_path / "sequences").iterdir() if ".tmp-" in p.name]


@pytest.mark.parametrize("case, needle", [
    ("snippets_length_huge", "--length 1000000000"), ("rigid_tol_huge", "--rigid-tol"),
    ("prep_size", "--size"), ("prep_score_nan", "--score"), ("synth_size_huge", "--size"),
    ("synth_frames_huge", "--frames"), ("export_size", "--size"), ("export_size_huge", "GiB")])
def test_sweep_weak_numbers_are_refused_by_flag(tmp_path, capsys, case, needle):
    """bench/sweep_outputs.py's weak cases: --length 1e9 looped a billion times, --rigid-tol
    1e300 accepted any matrix, vo-synth --size 100000x100000 and vo.export --size
    100000x100000 were allocator tracebacks, --frames 1e9 rendered until the disk filled,
    --score nan was named only after the segmenter, --size 0x16 did not name the flag."""
    from test_eval_cli import drive

    from eval.cli import main as vo_eval
    from eval.io import write_poses
    from vo.cli.export import main as vo_export
    from vo.cli.prep import main as vo_prep
    from vo.synth.cli import main as vo_synth

    gt = write_poses(tmp_path / "gt.txt", drive(6))
    write_coded_sequence(tmp_path, "c", 5)
    synth = ["x", "--data-root", str(tmp_path), "--quiet"]
    rc = {"snippets_length_huge": lambda: vo_eval(["snippets", "--gt", str(gt), "--length",
                                                   "1000000000", "--out", str(tmp_path / "sn")]),
          "rigid_tol_huge": lambda: vo_eval(["ate5", "--pred", str(gt), "--gt", str(gt),
                                             "--rigid-tol", "1e300"]),
          "prep_size": lambda: vo_prep(["strips", "c", "--data-root", str(tmp_path), "--out",
                                        str(tmp_path / "st"), "--size", "0x16"]),
          "prep_score_nan": lambda: vo_prep(["masks", "c", "--data-root", str(tmp_path),
                                             "--score", "nan"]),
          "synth_size_huge": lambda: vo_synth([*synth, "--size", "100000x100000"]),
          "synth_frames_huge": lambda: vo_synth([*synth, "--frames", "1000000000"]),
          "export_size": lambda: vo_export(["--onnx", str(tmp_path / "on"), "--size", "0x0"]),
          "export_size_huge": lambda: vo_export(["--onnx", str(tmp_path / "on"), "--size",
                                                 "100000x100000"])}[case]()
    _ok_error(capsys, rc, needle)
    assert not (tmp_path / "sn").exists() and not (tmp_path / "sequences" / "x").exists()


@pytest.mark.parametrize("flag, value", [("--max-nonfinite", "-1"), ("--workers", "-1"),
                                         ("--keep-periodic", "-1"), ("--time-limit-s", "nan"),
                                         ("--w-l1", "-1"), ("--w-ssim", "nan"),
                                         ("--w-smooth", "inf")])
def test_vo_train_number_errors_name_the_flag(tmp_path, capsys, flag, value):
    """They named only the config key (run.workers, ModelConfig.l1_weight)."""
    from test_train import tiny_args, write_sequence

    from vo.cli.train import main

    write_sequence(tmp_path, "00", n=6)
    rc = main(tiny_args(tmp_path, tmp_path / "out", "--steps", "1", flag, value))
    _ok_error(capsys, rc, flag)
    assert not (tmp_path / "out").exists()
