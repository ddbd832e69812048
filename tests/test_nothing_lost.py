"""Nothing lost, round three (issue 24): every command that writes protects what it did not
write. Each test is a row of docs/reliability.md; each failed before its fix. This file: the
output folders and files of vo-depth, vo-run, vo-viz, vo.export, vo-train, vo-prep and vo-synth;
vo-eval's in tests/test_nothing_lost_eval.py, bad numbers and inputs in
tests/test_nothing_lost_inputs.py.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest
from fault_helpers import eval_layout as _eval_layout
from fault_helpers import ok_error as _ok_error
from fault_helpers import training_checkpoint as _training_checkpoint
from fault_helpers import tree as _tree
from fault_helpers import user_folder as _user_folder
from test_own_footage import write_folder
from test_run import GroundTruthModel, write_coded_sequence

from vo.data import open_sequence
from vo.inference.engine import run_sequence
from vo.inference.options import InferenceOptions, OutputOptions, RunOptions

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


# ---------------------------------------------------------------- vo.export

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
