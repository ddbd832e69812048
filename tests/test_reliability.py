"""Bad inputs and faults (issue 15): nothing lost, nothing silently wrong, no tracebacks.

Each test is a row of docs/reliability.md. This file: the run directory, checkpoints and
vo-train's disk; flags and input files in tests/test_reliability_inputs.py, vo-eval, vo-viz and
the tests that could not fail in tests/test_reliability_tools.py.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fault_helpers import model_file as _model_file
from test_run import GroundTruthModel, write_coded_sequence

from rundir import RunWriter
from vo.data import open_sequence
from vo.inference.engine import run_sequence
from vo.inference.options import InferenceOptions, OutputOptions, RunOptions

# ---------------------------------------------------------------- data loss: the run directory

def _user_folder(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "thesis.tex").write_text("months of work")
    return path


def test_overwrite_refuses_a_directory_that_is_not_a_run(tmp_path):
    write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    mine = _user_folder(tmp_path / "mine")
    with pytest.raises(FileExistsError, match="not a run directory"):
        run_sequence(seq, GroundTruthModel(np.stack([np.eye(4)] * 5)), mine,
                     RunOptions(inference=InferenceOptions(size=(32, 16)),
                                output=OutputOptions(overwrite=True, progress=False)))
    assert (mine / "thesis.tex").read_text() == "months of work"
    assert not list(tmp_path.glob("mine.partial-*"))


def test_overwrite_replaces_a_previous_run(tmp_path):
    gt = write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    out = tmp_path / "run"
    run_sequence(seq, GroundTruthModel(gt), out,
                 RunOptions(inference=InferenceOptions(size=(32, 16)),
                            output=OutputOptions(progress=False)))
    # a shorter run of another sequence replaces it (a run file edited since is refused:
    # tests/test_ledger_overwrite.py)
    gt4 = write_coded_sequence(tmp_path, "d", 4)
    run_sequence(open_sequence("d", tmp_path), GroundTruthModel(gt4), out,
                 RunOptions(inference=InferenceOptions(size=(32, 16)),
                            output=OutputOptions(overwrite=True, progress=False)))
    assert len((out / "poses.txt").read_text().splitlines()) == 4 and (out / "run.json").is_file()


@pytest.mark.parametrize("where", ["sequence", "data_root", "above"])
def test_out_that_is_or_contains_the_input_is_refused(tmp_path, where):
    gt = write_coded_sequence(tmp_path / "data", "c", 5)
    root = tmp_path / "data"
    seq = open_sequence("c", root)
    out = {"sequence": seq.path, "data_root": root, "above": tmp_path}[where]
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(FileExistsError, match="input data"):
        run_sequence(seq, GroundTruthModel(gt), out,
                     RunOptions(inference=InferenceOptions(size=(32, 16)),
                                output=OutputOptions(overwrite=True, progress=False,
                                                     data_root=root)))
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_directory_appearing_during_the_run_is_not_replaced(tmp_path):
    gt = write_coded_sequence(tmp_path, "c", 5)
    seq = open_sequence("c", tmp_path)
    out = tmp_path / "run"

    class Intruder(GroundTruthModel):
        def predict_depth(self, images):
            if not out.exists():
                _user_folder(out)
            return super().predict_depth(images)

    with pytest.raises(FileExistsError, match="kept in"):
        run_sequence(seq, Intruder(gt), out,
                     RunOptions(inference=InferenceOptions(size=(32, 16)),
                                output=OutputOptions(progress=False)))
    assert (out / "thesis.tex").read_text() == "months of work"
    kept = list(tmp_path.glob("run.new-*"))
    assert len(kept) == 1 and (kept[0] / "run.json").is_file()
    assert not list(tmp_path.glob("run.partial-*"))


def test_full_disk_at_close_still_removes_the_partial_directory(tmp_path):
    writer = RunWriter(tmp_path / "run")
    writer.add_first_pose()

    class FullDisk:
        closed = False

        def close(self):
            raise OSError(errno.ENOSPC, "No space left on device")

        def flush(self):
            raise OSError(errno.ENOSPC, "No space left on device")

    writer._poses.close()
    writer._poses = FullDisk()
    with pytest.raises(OSError):
        writer.finish({})
    writer.abort()
    assert not list(tmp_path.iterdir())


def test_stale_partial_directories_of_dead_runs_are_removed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"run.partial-{dead.pid}"
    (stale / "depth").mkdir(parents=True)
    alive = tmp_path / f"run.partial-{os.getppid()}"  # a live process: leave it alone
    alive.mkdir()
    other = _user_folder(tmp_path / "run.partial-notapid")
    writer = RunWriter(tmp_path / "run")
    writer.abort()
    assert not stale.exists()
    assert alive.is_dir() and (other / "thesis.tex").is_file()


# ------------------------------------------------------------- silently wrong: checkpoints

def _rewrite_header(src: Path, dst: Path, edit) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as fh:
        meta = dict(fh.metadata())
        tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118
    edit(meta, tensors)
    save_file(tensors, str(dst), metadata=meta)


def test_checkpoint_with_an_edited_header_is_refused(tmp_path):
    from vo.method.checkpoint import HASH_KEY, CheckpointError, load_model

    good = _model_file(tmp_path)
    _, cfg, info = load_model(good)  # the untouched file loads and is verified
    assert cfg["model"]["activation"] == "elu" and info["path"] == str(good)

    def to_relu(meta, tensors):
        assert HASH_KEY in meta
        meta["config"] = meta["config"].replace('"activation": "elu"', '"activation": "relu"')

    edited = tmp_path / "edited.safetensors"
    _rewrite_header(good, edited, to_relu)
    with pytest.raises(CheckpointError, match="hash mismatch"):
        load_model(edited)

    def bump_weight(meta, tensors):
        name = next(k for k, v in tensors.items() if v.is_floating_point() and v.numel() > 10)
        tensors[name] = tensors[name].clone()
        tensors[name].view(-1)[0] += 1

    _rewrite_header(good, edited, bump_weight)
    with pytest.raises(CheckpointError, match="hash mismatch"):
        load_model(edited)


def test_checkpoint_written_before_the_hash_still_loads(tmp_path):
    from vo.method.checkpoint import HASH_KEY, load_model, read_checkpoint

    old = tmp_path / "old.safetensors"
    _rewrite_header(_model_file(tmp_path), old, lambda meta, t: meta.pop(HASH_KEY))
    load_model(old)
    assert read_checkpoint(old)[1]["content_verified"] is False


def test_export_writes_the_content_hash(tmp_path):
    import torch

    from vo.cli.export import main as export_main
    from vo.method.checkpoint import HASH_KEY, read_checkpoint, save_training_checkpoint
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    cfg = ModelConfig(mode="baseline")
    model = Struct2Depth(cfg)
    opt = torch.optim.Adam(model.parameters())
    train = tmp_path / "last.safetensors"
    save_training_checkpoint(train, model, opt, 3, {"model": cfg.to_dict()})
    assert read_checkpoint(train)[1]["content_verified"] is True
    assert export_main([str(train), str(tmp_path / "ship.safetensors")]) == 0
    _, meta = read_checkpoint(tmp_path / "ship.safetensors")
    assert meta["content_verified"] is True and len(meta[HASH_KEY]) == 64


# ------------------------------------------------------------------ data loss: vo-train disk

def test_vo_train_full_disk_names_the_file_and_the_last_good_checkpoint(tmp_path, monkeypatch):
    import io

    import safetensors.torch
    from safetensors import SafetensorError
    from test_train import resolved, standin_factory, tiny_args, write_sequence

    from vo.method.checkpoint import read_checkpoint
    from vo.training.trainer import TrainingError, train

    write_sequence(tmp_path, "00", n=6)
    cfg, _ = resolved(tiny_args(tmp_path, tmp_path / "out", "--steps", "4", "--ckpt-every", "2",
                                "--no-augment"))
    real_save = safetensors.torch.save_file
    calls = []

    def save_file(tensors, filename, metadata=None):
        calls.append(filename)
        if len(calls) == 2:  # the second checkpoint hits a full disk half-way
            Path(filename).write_bytes(b"\0" * 100)
            raise SafetensorError("Error while serializing: IoError(No space left on device)")
        return real_save(tensors, filename, metadata=metadata)

    monkeypatch.setattr(safetensors.torch, "save_file", save_file)
    with pytest.raises(TrainingError) as err:
        train(cfg, model_factory=standin_factory, stream=io.StringIO())
    msg = str(err.value)
    last = tmp_path / "out" / "last.safetensors"
    assert "step_0000004.safetensors" in msg and "No space left" in msg
    assert f"last good checkpoint is {last} (step 2)" in msg
    assert read_checkpoint(last)[1]["step"] == 2  # intact
    assert not list((tmp_path / "out").glob(".*.tmp-*"))
