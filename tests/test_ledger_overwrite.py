"""Only the ledger proves a file the toolkit's: ``vo-eval snippets --out`` and
``vo-run --overwrite`` overwrite or remove nothing else, and a file that appears while a run
is being replaced stays (docs/reliability.md)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from fault_helpers import ok_error as _one_line
from fault_helpers import tree as _tree
from test_run import GroundTruthModel, write_coded_sequence

from rundir.outputs import LEDGER
from vo.data import open_sequence
from vo.inference.engine import run_sequence
from vo.inference.options import InferenceOptions, OutputOptions, RunOptions

# ---------------------------------------------------------------- vo-eval snippets --out

def _gt(tmp_path: Path) -> Path:
    from test_eval_cli import kitti_layout

    return kitti_layout(tmp_path / "kitti", seqs=("77",), n=12) / "poses" / "77.txt"


def test_snippets_out_a_folder_of_only_users_snippet_files_is_refused(tmp_path, capsys):
    """A folder holding only NNNNNN.txt files the user wrote was taken for one of ours: its
    000000.txt overwritten, its 000099.txt deleted."""
    from eval.cli import main

    gt = _gt(tmp_path)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "000000.txt").write_text("my own snippet\n")
    (mine / "000099.txt").write_text("another of mine\n")
    before = _tree(mine)
    rc = main(["snippets", "--gt", str(gt), "--length", "5", "--out", str(mine)])
    _one_line(capsys, rc, "--out", str(mine), "did not write")
    assert _tree(mine) == before


def test_snippets_out_a_folder_with_a_hand_made_marker_is_refused(tmp_path, capsys):
    """snippets.json is a name anyone can write: without the ledger it proves nothing."""
    from eval.cli import main

    gt = _gt(tmp_path)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "000000.txt").write_text("my own snippet\n")
    (mine / "snippets.json").write_text(json.dumps(
        {"format": "vo-eval-snippets", "length": 5, "files": ["000000.txt"]}))
    before = _tree(mine)
    rc = main(["snippets", "--gt", str(gt), "--length", "5", "--out", str(mine)])
    _one_line(capsys, rc, "--out", "did not write")
    assert _tree(mine) == before


def test_snippets_ledger_records_each_file_and_a_rerun_keeps_an_edited_one(tmp_path, capsys):
    from eval.ate5 import write_snippets
    from eval.cli import main
    from eval.errors import EvalInputError

    gt = _gt(tmp_path)
    out = tmp_path / "snip"
    assert main(["snippets", "--gt", str(gt), "--length", "3", "--out", str(out)]) == 0
    files = json.loads((out / LEDGER).read_text())["files"]
    snippets = sorted(p.name for p in out.glob("*.txt"))
    assert len(snippets) == 10 and set(snippets) | {"snippets.json"} == set(files)
    for name, entry in files.items():
        assert entry["sha256"] == hashlib.sha256((out / name).read_bytes()).hexdigest()
    # the user edits one snippet and adds one of their own: a rerun touches neither
    (out / "000001.txt").write_text("edited by hand\n")
    (out / "000042.txt").write_text("mine\n")
    before = _tree(out)
    rc = main(["snippets", "--gt", str(gt), "--length", "5", "--out", str(out)])
    err = _one_line(capsys, rc, "--out")
    assert _tree(out) == before, err
    # the writer itself refuses too (it is called from Python, past the command's check)
    import numpy as np

    with pytest.raises(EvalInputError, match="000001.txt"):
        write_snippets(np.tile(np.eye(4), (12, 1, 1)), np.arange(12) * 0.1, 5, out)
    assert _tree(out) == before
    # with the user's files gone, the rerun replaces the whole cut
    (out / "000001.txt").unlink()
    (out / "000042.txt").unlink()
    assert main(["snippets", "--gt", str(gt), "--length", "5", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.glob("*.txt")) == [f"{k:06d}.txt" for k in range(8)]
    assert set(json.loads((out / LEDGER).read_text())["files"]) == \
        {f"{k:06d}.txt" for k in range(8)} | {"snippets.json"}


# ---------------------------------------------------------------- vo-run --overwrite

def _opts(overwrite: bool = False) -> RunOptions:
    return RunOptions(inference=InferenceOptions(size=(32, 16)),
                      output=OutputOptions(overwrite=overwrite, progress=False))


def _run(tmp_path: Path, name: str = "run", copy_gt: bool = False):
    gt = write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    if copy_gt:  # ground truth without a pose file (KITTI raw's GPS/IMU): the run keeps a copy
        seq.pose_file = None
    return seq, gt, run_sequence(seq, GroundTruthModel(gt), tmp_path / name, _opts())


def test_the_run_ledger_records_every_file_the_run_wrote(tmp_path):
    _, _, out = _run(tmp_path, copy_gt=True)
    files = json.loads((out / LEDGER).read_text())["files"]
    on_disk = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()} - {LEDGER}
    assert "gt_poses.txt" in on_disk and "depth/000000.npy" in on_disk
    # run.json proves itself (a vo-run manifest); its timings left out, two runs the same
    # byte for byte have the same ledger
    assert set(files) == on_disk - {"run.json"}
    for rel, entry in files.items():
        assert entry["by"] == "vo-run"
        assert entry["sha256"] == hashlib.sha256((out / rel).read_bytes()).hexdigest()


def _users_gt_poses(out: Path) -> None:
    (out / "gt_poses.txt").write_text((out / "poses.txt").read_text())  # a pose file, not ours


def _folder_named_objects(out: Path) -> None:
    (out / "objects.jsonl").mkdir()
    (out / "objects.jsonl" / "mine.txt").write_text("mine")


def _folder_named_times(out: Path) -> None:
    (out / "times.txt").unlink()
    (out / "times.txt").mkdir()
    (out / "times.txt" / "mine.txt").write_text("mine")


def _text_named_recording(out: Path) -> None:
    (out / "recording.rrd").write_text("my notes on the recording")


USERS = {"gt_poses.txt": _users_gt_poses, "objects.jsonl": _folder_named_objects,
         "times.txt": _folder_named_times, "recording.rrd": _text_named_recording}


@pytest.mark.parametrize("ledger", ["ledger", "no ledger"])
@pytest.mark.parametrize("name", sorted(USERS))
def test_overwrite_never_removes_a_users_file_under_a_run_files_name(tmp_path, name, ledger):
    """A run that never wrote gt_poses.txt (its ground truth is the sequence's pose file), a
    folder named objects.jsonl or times.txt, a text file named recording.rrd: the user's, all
    of them, refused by name. Without a ledger (a run written before it) the type and the
    content decide."""
    seq, gt, out = _run(tmp_path)
    assert json.loads((out / "run.json").read_text())["gt_poses"] != str(out / "gt_poses.txt")
    if ledger == "no ledger":
        (out / LEDGER).unlink(missing_ok=True)
    USERS[name](out)
    before = _tree(out)
    with pytest.raises(FileExistsError, match=name):
        run_sequence(seq, GroundTruthModel(gt), out, _opts(overwrite=True))
    assert _tree(out) == before


@pytest.mark.parametrize("ledger", ["ledger", "no ledger"])
def test_overwrite_replaces_a_run_that_wrote_its_gt_poses(tmp_path, capsys, ledger):
    seq, gt, out = _run(tmp_path, copy_gt=True)
    if ledger == "no ledger":
        (out / LEDGER).unlink(missing_ok=True)
    capsys.readouterr()
    run_sequence(seq, GroundTruthModel(gt), out, _opts(overwrite=True))
    assert (out / "gt_poses.txt").is_file() and (out / LEDGER).is_file()
    assert not list(tmp_path.glob("run.old-*"))
    assert "note" not in capsys.readouterr().err  # nothing kept, nothing to report


@pytest.mark.parametrize("name", ["poses.txt", "depth/000002.npy"])
def test_overwrite_keeps_a_run_file_changed_since_the_run_wrote_it(tmp_path, name):
    seq, gt, out = _run(tmp_path)
    (out / name).write_bytes((out / name).read_bytes() + b"# my note\n")
    before = _tree(out)
    with pytest.raises(FileExistsError, match=name):
        run_sequence(seq, GroundTruthModel(gt), out, _opts(overwrite=True))
    assert _tree(out) == before


# ---------------------------------------------------------------- the check-then-delete race

def _late(monkeypatch, act) -> None:
    """Run ``act(out)`` right after the writer's last check of the old run, before it is
    replaced: what another process may do in between."""
    from rundir import writer

    real = writer.check_out_dir
    calls = []

    def check_then_act(out, overwrite, protect=()):
        real(out, overwrite, protect)
        calls.append(out)
        if len(calls) == 2:  # the check in finish(); the first is the writer's opening one
            act(Path(out))

    monkeypatch.setattr(writer, "check_out_dir", check_then_act)


def test_a_file_added_while_the_run_is_replaced_is_not_deleted(tmp_path, monkeypatch, capsys):
    seq, gt, out = _run(tmp_path)
    _late(monkeypatch, lambda o: (o / "late.txt").write_text("written meanwhile"))
    run_sequence(seq, GroundTruthModel(gt), out, _opts(overwrite=True))
    assert (out / "late.txt").read_text() == "written meanwhile"  # moved back where it was
    assert not list(tmp_path.glob("run.old-*"))
    assert "late.txt" in capsys.readouterr().err


def test_a_run_file_changed_while_the_run_is_replaced_is_kept_aside(tmp_path, monkeypatch,
                                                                    capsys):
    seq, gt, out = _run(tmp_path)
    edited = (out / "poses.txt").read_text() + "# edited meanwhile\n"

    def act(o: Path) -> None:
        (o / "poses.txt").write_text(edited)
        (o / "depth" / "notes.txt").write_text("mine")

    _late(monkeypatch, act)
    run_sequence(seq, GroundTruthModel(gt), out, _opts(overwrite=True))
    old = list(tmp_path.glob("run.old-*"))
    assert len(old) == 1, "the changed files are kept beside the new run"
    assert (old[0] / "poses.txt").read_text() == edited
    assert (old[0] / "depth" / "notes.txt").read_text() == "mine"
    assert not (old[0] / "motions.txt").exists(), "the old run's own files are gone"
    assert (out / "poses.txt").read_text() != edited and (out / "run.json").is_file()
    err = capsys.readouterr().err
    assert str(old[0]) in err and "poses.txt" in err
