"""Nothing lost, round three (issue 24): every command that writes protects what it did not
write. Each test is a row of docs/reliability.md; each failed before its fix.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
from test_own_footage import write_folder
from test_run import GroundTruthModel, write_coded_sequence

from vo.data import open_sequence
from vo.inference.engine import run_sequence
from vo.inference.options import InferenceOptions, OutputOptions, RunOptions


def _tree(root: Path) -> dict:
    """Every file under ``root`` with its SHA-256: what must not change."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


def _user_folder(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "thesis.tex").write_text("months of work")
    return path


def _ok_error(capsys, rc: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


# ---------------------------------------------------------------- vo-depth

@pytest.mark.parametrize("how", ["same", "dot", "symlink"])
def test_vo_depth_out_that_is_the_input_folder_is_refused(tmp_path, capsys, monkeypatch, how):
    from vo.cli.depth_cli import main

    frames = write_folder(tmp_path / "frames", n=2)
    before = _tree(tmp_path)
    if how == "dot":
        monkeypatch.chdir(frames)
        out = "."
    elif how == "symlink":
        (tmp_path / "link").symlink_to(frames)
        out = str(tmp_path / "link")
    else:
        out = str(frames)
    rc = main([str(frames), "--out", out, "--threads", "1"])
    _ok_error(capsys, rc, "--out", "input")
    assert _tree(tmp_path) == before


def test_vo_depth_out_a_folder_of_user_files_is_refused(tmp_path, capsys):
    from vo.cli.depth_cli import main

    frames = write_folder(tmp_path / "frames", n=2)
    mine = _user_folder(tmp_path / "mine")
    (mine / "000000.png").write_bytes(b"my own picture")
    before = _tree(mine)
    rc = main([str(frames), "--out", str(mine), "--threads", "1"])
    _ok_error(capsys, rc, "--out", "did not write")
    assert _tree(mine) == before
    # a folder vo-depth wrote is written again
    out = tmp_path / "depth"
    assert main([str(frames), "--out", str(out), "--threads", "1", "--no-png"]) == 0
    assert main([str(frames), "--out", str(out), "--threads", "1", "--no-png"]) == 0
    assert json.loads((out / "depth.json").read_text())["format"] == "vo-depth"


def test_vo_depth_full_disk_leaves_no_truncated_npy(tmp_path, capsys, monkeypatch):
    from vo.cli.depth_cli import main

    frames = write_folder(tmp_path / "frames", n=2)
    real_save = np.save

    def full_disk(file, arr, *a, **k):
        with open(file, "wb") as fh:
            fh.write(b"\x93NUMPY")  # the first bytes land, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device", str(file))

    monkeypatch.setattr(np, "save", full_disk)
    out = tmp_path / "depth"
    rc = main([str(frames), "--out", str(out), "--threads", "1"])
    monkeypatch.setattr(np, "save", real_save)
    _ok_error(capsys, rc, "No space left")
    assert not [p for p in out.rglob("*") if p.suffix == ".npy" or ".tmp-" in p.name]


def test_vo_depth_gt_scale_of_a_run_of_another_checkpoint_is_refused(tmp_path, capsys):
    from vo.cli.depth_cli import main

    gt = write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    run = run_sequence(seq, GroundTruthModel(gt), tmp_path / "run",
                       RunOptions(inference=InferenceOptions(size=(32, 16)),
                                  output=OutputOptions(
                                      progress=False, data_root=tmp_path,
                                      checkpoint_info={"path": "/elsewhere/other.safetensors",
                                                       "sha256": "0" * 64})))
    out = tmp_path / "depth"
    rc = main([str(seq.path / "image_2"), "--gt-scale", str(run), "--out", str(out),
               "--threads", "1"])
    _ok_error(capsys, rc, "--gt-scale", "another checkpoint")
    assert not out.exists()


# ---------------------------------------------------------------- vo-run --overwrite

def test_vo_run_overwrite_needs_a_run_that_proves_it_is_one(tmp_path):
    gt = write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    fake = _user_folder(tmp_path / "fake")
    (fake / "run.json").write_text('{"format": "vo-run"}\n')
    before = _tree(fake)
    with pytest.raises(FileExistsError, match="not a run directory"):
        run_sequence(seq, GroundTruthModel(gt), fake,
                     RunOptions(inference=InferenceOptions(size=(32, 16)),
                                output=OutputOptions(overwrite=True, progress=False)))
    assert _tree(fake) == before


def test_vo_run_overwrite_keeps_files_a_run_does_not_write(tmp_path):
    gt = write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    out = run_sequence(seq, GroundTruthModel(gt), tmp_path / "run",
                       RunOptions(inference=InferenceOptions(size=(32, 16)),
                                  output=OutputOptions(progress=False)))
    (out / "notes.txt").write_text("what I saw")
    with pytest.raises(FileExistsError, match="notes.txt"):
        run_sequence(seq, GroundTruthModel(gt), out,
                     RunOptions(inference=InferenceOptions(size=(32, 16)),
                                output=OutputOptions(overwrite=True, progress=False)))
    assert (out / "notes.txt").read_text() == "what I saw" and (out / "poses.txt").is_file()


def test_vo_run_into_an_empty_folder_needs_no_overwrite(tmp_path):
    gt = write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    (tmp_path / "empty").mkdir()
    out = run_sequence(seq, GroundTruthModel(gt), tmp_path / "empty",
                       RunOptions(inference=InferenceOptions(size=(32, 16)),
                                  output=OutputOptions(progress=False)))
    assert (out / "run.json").is_file()
    assert os.path.samefile(out, tmp_path / "empty")


# ---------------------------------------------------------------- vo-viz

@pytest.mark.parametrize("flag, target", [("--out", "poses.txt"), ("--out", "run.json"),
                                          ("--out", "depth/000000.npy"), ("--ply", "IMAGE")])
def test_vo_viz_never_writes_over_the_run_or_its_images(tmp_path, capsys, flag, target):
    pytest.importorskip("rerun")
    from tests.viz_fixture import make_run_dir
    from viz.cli import main

    run = make_run_dir(tmp_path, n_frames=3)
    image_dir = Path(json.loads((run / "run.json").read_text())["image_dir"])
    path = min(image_dir.iterdir()) if target == "IMAGE" else run / target
    before = _tree(tmp_path)
    rc = main([str(run), flag, str(path), "-q"])
    _ok_error(capsys, rc, flag)
    assert _tree(tmp_path) == before


# ---------------------------------------------------------------- vo-eval

def _eval_layout(root: Path) -> Path:
    from test_eval_cli import kitti_layout

    return kitti_layout(root / "kitti", seqs=("77",), n=12)


def test_vo_eval_table_csv_onto_the_pose_file_it_scores_is_refused(tmp_path, capsys):
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    poses = write_poses(tmp_path / "77.txt", noisy(drive(12)))
    before = _tree(tmp_path)
    for flag in ("--csv", "--json", "--latex"):
        rc = main(["table", str(poses), "--data-root", str(root), flag, str(poses)])
        _ok_error(capsys, rc, flag, "input")
    assert _tree(tmp_path) == before


def test_vo_eval_snippets_out_a_user_folder_is_refused_and_old_snippets_go(tmp_path, capsys):
    from eval.cli import main

    root = _eval_layout(tmp_path)
    gt = root / "poses" / "77.txt"
    mine = _user_folder(tmp_path / "mine")
    (mine / "000000.txt").write_text("my own notes")
    before = _tree(mine)
    rc = main(["snippets", "--gt", str(gt), "--length", "5", "--out", str(mine)])
    _ok_error(capsys, rc, "--out", "did not write")
    assert _tree(mine) == before
    out = tmp_path / "snip"
    assert main(["snippets", "--gt", str(gt), "--length", "3", "--out", str(out)]) == 0
    assert main(["snippets", "--gt", str(gt), "--length", "5", "--out", str(out)]) == 0
    left = sorted(p.name for p in out.glob("*.txt"))
    assert left == [f"{k:06d}.txt" for k in range(8)]  # not the 3-frame cut's 000008, 000009
    assert all(len(np.loadtxt(out / n)) == 5 for n in left)


def test_vo_eval_save_results_on_a_full_disk_leaves_nothing(tmp_path, capsys, monkeypatch):
    pytest.importorskip("evo")
    from evo.tools import file_interface
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    pred = write_poses(tmp_path / "pred.txt", noisy(drive(12)))

    def full_disk(path, *a, **k):
        Path(path).write_bytes(b"PK" + b"\0" * 4094)
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(file_interface, "save_res_file", full_disk)
    rc = main(["traj", "--gt", str(root / "poses" / "77.txt"), "--pred", str(pred),
               "--save-results", str(tmp_path / "r.zip")])
    _ok_error(capsys, rc, "No space left")
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".zip") or ".tmp-" in p.name]


@pytest.mark.parametrize("flag, value", [("--rigid-tol", "nan"), ("--rigid-tol", "-1"),
                                         ("--rigid-tol", "inf")])
def test_vo_eval_numeric_flags_are_validated(tmp_path, capsys, flag, value):
    from test_eval_cli import drive

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    bent = drive(12)
    bent[:, :3, :3] *= 1.1  # not a rotation: the rigidity check must refuse it
    pred = write_poses(tmp_path / "pred.txt", bent)
    rc = main(["ate5", "--gt", str(root / "poses" / "77.txt"), "--pred", str(pred), flag, value])
    _ok_error(capsys, rc, flag)


# ---------------------------------------------------------------- vo.export

def _training_checkpoint(path: Path) -> Path:
    import torch

    from vo.method.checkpoint import save_training_checkpoint
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    cfg = ModelConfig(mode="baseline")
    model = Struct2Depth(cfg)
    save_training_checkpoint(path, model, torch.optim.Adam(model.parameters()), 3,
                             {"model": cfg.to_dict()})
    return path


def test_vo_export_never_replaces_a_training_checkpoint(tmp_path, capsys):
    from vo.cli.export import main

    src = _training_checkpoint(tmp_path / "last.safetensors")
    other = _training_checkpoint(tmp_path / "b" / "last.safetensors")
    (tmp_path / "link.safetensors").symlink_to(src)
    before = _tree(tmp_path)
    for dst in (src, tmp_path / "link.safetensors", other):
        rc = main([str(src), str(dst)])
        _ok_error(capsys, rc, str(dst))
    assert _tree(tmp_path) == before
    assert main([str(src), str(tmp_path / "ship.safetensors")]) == 0


# ---------------------------------------------------------------- vo-train --out

@pytest.mark.parametrize("kind", ["user", "vo-run"])
def test_vo_train_out_a_folder_it_did_not_write_is_refused(tmp_path, capsys, kind):
    from test_train import tiny_args, write_sequence

    from vo.cli.train import main

    write_sequence(tmp_path, "00", n=6)
    out = _user_folder(tmp_path / "mine")
    if kind == "user":
        (out / "config.json").write_text('{"my": "settings"}')
        (out / "metrics.jsonl").write_text('{"my": 1}\n')
    else:
        (out / "run.json").write_text('{"format": "vo-run", "version": 1}')
        (out / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    before = _tree(out)
    rc = main(tiny_args(tmp_path, out, "--steps", "1", "--no-augment"))
    _ok_error(capsys, rc, "--out", "did not write")
    assert _tree(out) == before


# ---------------------------------------------------------------- vo-prep, vo-synth

def test_vo_prep_import_masks_keeps_existing_masks_without_force(tmp_path, capsys):
    import cv2

    from vo.cli.prep import main
    from vo.synth.writer import generate

    seq = generate("s", tmp_path, frames=3, seed=0, size=(32, 16))
    src = tmp_path / "pngs"
    src.mkdir()
    for k in range(3):
        cv2.imwrite(str(src / f"{k:06d}.png"), np.full((16, 32), 7, np.uint16))
    (src / "classes.json").write_text(json.dumps({"7": "bus"}))
    before = _tree(seq / "instances_2")
    argv = ["import-masks", str(src), "--data-root", str(tmp_path), "--sequence", "s"]
    _ok_error(capsys, main(argv), "--force", "instances_2")
    assert _tree(seq / "instances_2") == before
    assert main([*argv, "--force"]) == 0
    assert _tree(seq / "instances_2") != before


def test_vo_synth_force_keeps_a_users_files(tmp_path):
    from vo.synth.writer import SequenceExistsError, generate

    seq = generate("s", tmp_path, frames=3, seed=0, size=(32, 16))
    (seq / "my_notes.txt").write_text("keep me")
    with pytest.raises(SequenceExistsError, match="my_notes.txt"):
        generate("s", tmp_path, frames=3, seed=1, size=(32, 16), force=True)
    assert (seq / "my_notes.txt").read_text() == "keep me"
    mine = _user_folder(tmp_path / "sequences" / "real")
    with pytest.raises(SequenceExistsError, match="not a sequence vo-synth wrote"):
        generate("real", tmp_path, frames=3, seed=1, size=(32, 16), force=True)
    assert (mine / "thesis.tex").is_file()
    (seq / "my_notes.txt").unlink()
    generate("s", tmp_path, frames=3, seed=1, size=(32, 16), force=True)  # its own: replaced


# ---------------------------------------------------------------- TUM files

def _tum_lines(n: int = 12) -> list[str]:
    return [f"{0.1 * k:.3f} {0.5 * k:.3f} 0 {1.0 * k:.3f} 0 0 0 1\n" for k in range(n)]


@pytest.mark.parametrize("fault, line", [("unsorted", 5), ("duplicate", 5), ("nan", 4),
                                         ("zero_quaternion", 7)])
def test_vo_eval_tum_file_with_bad_stamps_or_quaternion_is_refused_by_line(tmp_path, capsys,
                                                                            fault, line):
    pytest.importorskip("evo")
    from eval.cli import main

    gt = tmp_path / "gt.txt"
    gt.write_text("".join(_tum_lines()))
    lines = _tum_lines()
    if fault == "unsorted":
        lines[3], lines[4] = lines[4], lines[3]
    elif fault == "duplicate":
        lines[4] = "0.300" + lines[4][lines[4].index(" "):]  # line 4 is at 0.300 too
    elif fault == "nan":
        lines[3] = "nan" + lines[3][lines[3].index(" "):]
    else:
        lines[6] = lines[6].replace(" 0 0 0 1", " 0 0 0 0")
    pred = tmp_path / "pred.txt"
    pred.write_text("".join(lines))
    rc = main(["traj", "--gt", str(gt), "--pred", str(pred)])
    _ok_error(capsys, rc, f"{pred}:{line}")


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


def test_run_json_gt_poses_outside_any_data_root_is_named_and_never_echoed(tmp_path, capsys):
    from test_eval_cli import drive, make_run

    from eval.cli import main

    private = tmp_path / "private" / "secret.txt"
    private.parent.mkdir()
    private.write_text("password: hunter2\n")
    run = make_run(tmp_path / "run", private, drive(12))
    rc = main(["traj", "--pred", str(run)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "hunter2" not in err
    assert f"names {private} as its ground truth" in err and "gt_poses" in err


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


def test_vo_run_out_a_user_folder_says_it_is_not_a_run_without_suggesting_overwrite(tmp_path):
    gt = write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    mine = _user_folder(tmp_path / "mine")
    with pytest.raises(FileExistsError) as err:
        run_sequence(seq, GroundTruthModel(gt), mine,
                     RunOptions(inference=InferenceOptions(size=(32, 16)),
                                output=OutputOptions(progress=False)))
    assert "not a run directory" in str(err.value) and "use --overwrite" not in str(err.value)
    assert (mine / "thesis.tex").read_text() == "months of work"


@pytest.mark.parametrize("flag", ["--csv", "--json", "--latex"])
def test_vo_eval_table_output_that_is_a_folder_is_refused_before_any_work(tmp_path, capsys,
                                                                          flag):
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    poses = write_poses(tmp_path / "77.txt", noisy(drive(12)))
    (tmp_path / "adir").mkdir()
    rc = main(["table", str(poses), "--data-root", str(root), flag, str(tmp_path / "adir")])
    out, err = capsys.readouterr()
    assert rc == 2 and f"{flag} {tmp_path / 'adir'} is a directory" in err
    assert "Traceback" not in err and out == ""  # refused before the table was printed


def test_binary_split_and_strip_list_files_are_named(tmp_path):
    from vo.data.kitti import SequenceError
    from vo.data.struct2depth import read_train_list
    from vo.data.velodyne import parse_split

    (tmp_path / "train.txt").write_bytes(bytes(range(256)))
    with pytest.raises(SequenceError, match="train.txt:.*not UTF-8"):
        parse_split(tmp_path / "train.txt")
    with pytest.raises(SequenceError, match="train.txt:.*not UTF-8"):
        read_train_list(tmp_path)


def test_vo_eval_may_write_its_results_into_a_run_but_not_over_its_files(tmp_path, capsys):
    from test_eval_cli import drive, make_run

    from eval.cli import main

    root = _eval_layout(tmp_path)
    run = make_run(tmp_path / "run", root / "poses" / "77.txt", drive(12))
    assert main(["table", str(run), "--csv", str(run / "table.csv")]) == 0
    assert (run / "table.csv").is_file()
    capsys.readouterr()
    rc = main(["table", str(run), "--csv", str(run / "poses.txt")])
    _ok_error(capsys, rc, "--csv", "file of the run directory")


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


# ---------------------------------------------------------------- issue 24b: leftovers

def test_onnx_export_on_a_full_disk_leaves_no_truncated_onnx(tmp_path, capsys, monkeypatch):
    """A disk that fills after 64 bytes of any file under the output folder: the export is one
    line, exit 2, and leaves no .onnx (nor a temp file); it left a 64-byte depth.onnx."""
    pytest.importorskip("onnx", reason="ONNX export needs onnx (pip install '.[onnx]')")
    import builtins

    from vo.cli.export import main

    out = tmp_path / "onnx"
    real_open = builtins.open

    class FullDisk:
        def __init__(self, fh):
            self.fh, self.n = fh, 0

        def write(self, data):
            room = max(0, 64 - self.n)
            self.fh.write(bytes(data[:room]))
            self.n += min(room, len(data))
            if len(data) > room:
                raise OSError(errno.ENOSPC, "No space left on device", self.fh.name)
            return len(data)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def __getattr__(self, name):
            return getattr(self.fh, name)

    def full_open(file, mode="r", *a, **k):
        fh = real_open(file, mode, *a, **k)
        if "w" in mode and str(out) in os.path.abspath(os.fspath(file)):
            return FullDisk(fh)
        return fh

    monkeypatch.setattr(builtins, "open", full_open)
    rc = main(["--onnx", str(out), "--size", "64x32"])
    monkeypatch.setattr(builtins, "open", real_open)
    _ok_error(capsys, rc, "No space left")
    assert not [p.name for p in out.iterdir()], "a truncated file was left"


def _png(path: Path, data: bytes = b"\x89PNG\r\n\x1a\n my own figure") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("command", ["traj", "table"])
def test_vo_eval_plot_never_overwrites_a_png_it_did_not_write(tmp_path, capsys, command):
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    pred = write_poses(tmp_path / "77.txt", noisy(drive(12)))
    plots = tmp_path / "figs"
    argv = (["traj", "--gt", str(root / "poses" / "77.txt"), "--pred", str(pred)]
            if command == "traj" else ["table", str(pred), "--data-root", str(root)])
    argv += ["--plot", str(plots)]
    assert main(argv) == 0  # the toolkit's own PNG: written, then written again
    assert main(argv) == 0
    (png,) = plots.glob("*.png")
    capsys.readouterr()
    _png(png)  # now the user's figure under the same name
    before = _tree(plots)
    _ok_error(capsys, main(argv), "--plot", "the toolkit did not write it")
    assert _tree(plots) == before


def _run_with_eval_outputs(tmp_path: Path):
    from test_eval_cli import drive, make_run

    from eval.cli import main

    root = _eval_layout(tmp_path)
    run = make_run(tmp_path / "run", root / "poses" / "77.txt", drive(12))
    assert main(["table", str(run), "--csv", str(run / "table.csv"),
                 "--json", str(run / "table.json"), "--plot", str(run)]) == 0
    pytest.importorskip("evo")
    assert main(["traj", "--pred", str(run), "--save-results", str(run / "ape.zip"),
                 "--plot", str(run)]) == 0
    return run


def test_vo_run_overwrite_removes_vo_eval_outputs_it_can_prove_and_keeps_the_rest(tmp_path):
    """vo-eval's tables, ape.zip and plots in a run are recorded (name + SHA-256) in the run's
    ledger: --overwrite replaces the run with them; a file edited since, or a user's file of
    the same kind, is refused by name (both were refused as foreign before)."""
    from rundir.outputs import check_run_overwrite, written_by_toolkit

    run = _run_with_eval_outputs(tmp_path)
    names = {p.name for p in run.iterdir()}
    assert {"table.csv", "table.json", "ape.zip", ".vo-written.json"} <= names
    assert all(written_by_toolkit(run / n) for n in ("table.csv", "ape.zip"))
    check_run_overwrite(run)  # all of it may go with the run
    (run / "table.csv").write_text((run / "table.csv").read_text() + "my note\n")
    with pytest.raises(ValueError, match="table.csv"):
        check_run_overwrite(run)
    (run / "table.csv").unlink()
    (run / "my.csv").write_text("a,b\n")
    with pytest.raises(ValueError, match="my.csv"):
        check_run_overwrite(run)


def test_vo_run_overwrite_of_a_run_with_vo_eval_outputs_replaces_it(tmp_path):
    from eval.cli import main

    gt = write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    out = run_sequence(seq, GroundTruthModel(gt), tmp_path / "run",
                       RunOptions(inference=InferenceOptions(size=(32, 16)),
                                  output=OutputOptions(progress=False, data_root=tmp_path)))
    assert main(["table", str(out), "--data-root", str(tmp_path), "--csv",
                 str(out / "table.csv")]) == 0
    run_sequence(seq, GroundTruthModel(gt), out,
                 RunOptions(inference=InferenceOptions(size=(32, 16)),
                            output=OutputOptions(overwrite=True, progress=False,
                                                 data_root=tmp_path)))
    assert not (out / "table.csv").exists() and (out / "poses.txt").is_file()
    # a forged ledger proves nothing: the recorded hash must be the file's
    (out / "mine.csv").write_text("mine")
    (out / ".vo-written.json").write_text(json.dumps(
        {"format": "vo-written", "version": 1, "files": {"mine.csv": {"sha256": "0" * 64}}}))
    with pytest.raises(FileExistsError, match="mine.csv"):
        run_sequence(seq, GroundTruthModel(gt), out,
                     RunOptions(inference=InferenceOptions(size=(32, 16)),
                                output=OutputOptions(overwrite=True, progress=False,
                                                     data_root=tmp_path)))
    assert (out / "mine.csv").read_text() == "mine"


@pytest.mark.parametrize("flag, name", [("--csv", "notes.csv"), ("--json", "table.json"),
                                        ("--latex", "paper.tex"), ("--save-results", "ape.zip"),
                                        ("--csv", "TIMES")])
def test_vo_eval_output_flags_never_overwrite_a_users_file(tmp_path, capsys, flag, name):
    """An existing file at an output flag is replaced only when the toolkit wrote it (the
    folder's ledger proves its bytes); a user's file of that name was overwritten, exit 0
    (also the sequence's times.txt under --data-root)."""
    if flag == "--save-results":
        pytest.importorskip("evo")
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    pred = write_poses(tmp_path / "77.txt", noisy(drive(12)))
    if name == "TIMES":
        target = root / "sequences" / "77" / "times.txt"
    else:
        target = tmp_path / "mine" / name
        target.parent.mkdir()
        target.write_bytes(b"PK\x05\x06" + b"\0" * 18 if name.endswith(".zip") else b"mine\n")
    if flag == "--save-results":
        argv = ["traj", "--gt", str(root / "poses" / "77.txt"), "--pred", str(pred)]
    else:
        argv = ["table", str(pred), "--data-root", str(root)]
    before = _tree(tmp_path)
    _ok_error(capsys, main([*argv, flag, str(target)]), flag, "the toolkit did not write it")
    assert _tree(tmp_path) == before
    # its own file is written again, a second time too
    own = tmp_path / "out" / (name if name != "TIMES" else "t.csv")
    assert main([*argv, flag, str(own)]) == 0
    assert main([*argv, flag, str(own)]) == 0


def test_vo_export_dst_never_overwrites_a_users_file(tmp_path, capsys):
    from vo.cli.export import main

    src = _training_checkpoint(tmp_path / "last.safetensors")
    mine = tmp_path / "model.safetensors"
    mine.write_bytes(b"my weights")
    _ok_error(capsys, main([str(src), str(mine)]), "DST", "the toolkit did not write it")
    assert mine.read_bytes() == b"my weights"
    ship = tmp_path / "ship.safetensors"
    assert main([str(src), str(ship)]) == 0
    assert main([str(src), str(ship)]) == 0  # a weights-only export is replaced


@pytest.mark.parametrize("flag, name", [("--out", "scene.rrd"), ("--ply", "cloud.ply")])
def test_vo_viz_never_overwrites_a_users_recording_or_cloud(tmp_path, capsys, flag, name):
    pytest.importorskip("rerun")
    from tests.viz_fixture import make_run_dir
    from viz.cli import main

    run = make_run_dir(tmp_path, n_frames=3)
    mine = tmp_path / "mine" / name
    mine.parent.mkdir()
    mine.write_bytes(b"my own " + name.encode())
    rc = main([str(run), flag, str(mine), "-q"])
    _ok_error(capsys, rc, flag, "the toolkit did not write it")
    assert mine.read_bytes() == b"my own " + name.encode()
    own = tmp_path / "out" / name
    assert main([str(run), flag, str(own), "-q"]) == 0
    assert main([str(run), flag, str(own), "-q"]) == 0  # its own file: written again
    assert main([str(run), "-q"]) == 0 and main([str(run), "-q"]) == 0  # RUN/recording.rrd


def test_vo_prep_import_masks_from_the_sequences_own_mask_folder_is_refused(tmp_path, capsys):
    from vo.cli.prep import main
    from vo.synth.writer import generate

    seq = generate("s", tmp_path, frames=3, seed=0, size=(32, 16))
    before = _tree(seq)
    rc = main(["import-masks", str(seq / "instances_2"), "--data-root", str(tmp_path),
               "--sequence", "s", "--force"])
    _ok_error(capsys, rc, "SRC", "own mask folder")
    assert _tree(seq) == before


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
