"""vo-distill writes nothing it may not: ``--out`` and ``--export`` go through the output guard
every writer asks (never a user's file or folder, an input, the teacher, its own
``last.safetensors``); every number flag is finite and in range; a non-finite step is skipped
and too many in a row stop the run without an export; Ctrl-C is one line, exit 130, every file
whole. Each refusal is one line naming the flag, exit 2, before anything is read or written."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import torch

import vo.training.distill as distill_mod
from vo.cli.distill import build_parser, main
from vo.inference.lite import SHIPPED_CHECKPOINT
from vo.method import checkpoint as ckpt
from vo.method.networks import DepthNet
from vo.training.distill_options import DistillInputs, DistillOutputs, DistillSchedule

LITE = SHIPPED_CHECKPOINT.with_name("struct2depth_synth_lite.safetensors")


def _one_line_exit_2(argv, capsys, *needles) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from vo.synth import generate

    root = tmp_path_factory.mktemp("synth")
    generate("train1", root, frames=3, size=(64, 32), seed=5)
    return root


def _common(synth, out):
    """vo-distill's flags for a two-step run (a later flag of the same name wins)."""
    return ["--teacher", str(SHIPPED_CHECKPOINT), "--out", str(out), "--synth-root", str(synth),
            "--batch", "1", "--threads", "1", "--log-every", "1", "--ckpt-every", "1",
            "--steps", "2"]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


# ----------------------------------------------------------------------------- --export


def test_export_onto_a_users_file_is_refused(tmp_path, synth, capsys):
    mine = tmp_path / "notes.safetensors"
    mine.write_bytes(b"my own weights")
    _one_line_exit_2([*_common(synth, tmp_path / "o"), "--export", str(mine)], capsys,
                     "--export", str(mine), "did not write")
    assert mine.read_bytes() == b"my own weights" and not (tmp_path / "o").exists()


def test_export_onto_the_teacher_is_refused_also_through_a_link(tmp_path, synth, capsys):
    teacher = tmp_path / "teacher.safetensors"
    shutil.copyfile(SHIPPED_CHECKPOINT, teacher)
    before = teacher.read_bytes()
    link = tmp_path / "link.safetensors"
    link.symlink_to(teacher)
    for export in (teacher, link):
        argv = [*_common(synth, tmp_path / "o"), "--teacher", str(teacher), "--export",
                str(export)]
        _one_line_exit_2(argv, capsys, "--export", "input")
    assert teacher.read_bytes() == before and not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["last.safetensors", "log.jsonl", "distill.json",
                                  "step_100.safetensors", "export.json"])
def test_export_onto_a_file_vo_distill_keeps_in_out_is_refused(tmp_path, synth, capsys, name):
    out = tmp_path / "o"
    out.mkdir()
    (out / "distill.json").write_text(json.dumps({"format": "vo-distill", "version": 1}))
    (out / "last.safetensors").write_bytes(b"a resumable checkpoint")
    before = _snapshot(out)
    _one_line_exit_2([*_common(synth, out), "--export", str(out / name)], capsys, "--export",
                     name)
    assert _snapshot(out) == before


def test_export_onto_an_input_frame_is_refused(tmp_path, synth, capsys):
    frame = synth / "sequences" / "train1" / "image_2" / "000001.png"
    before = frame.read_bytes()
    _one_line_exit_2([*_common(synth, tmp_path / "o"), "--export", str(frame)], capsys,
                     "--export", "input folder")
    assert frame.read_bytes() == before
    new = synth / "sequences" / "train1" / "student.safetensors"  # nor a new file among them
    _one_line_exit_2([*_common(synth, tmp_path / "o"), "--export", str(new)], capsys,
                     "--export", "input folder")
    assert not new.exists()


def test_export_a_folder_and_out_a_file_are_one_line(tmp_path, synth, capsys):
    folder = tmp_path / "exports"
    folder.mkdir()
    _one_line_exit_2([*_common(synth, tmp_path / "o"), "--export", str(folder)], capsys,
                     "--export", "directory")
    afile = tmp_path / "out.txt"
    afile.write_text("mine")
    _one_line_exit_2(_common(synth, afile), capsys, "--out", "is a file")
    _one_line_exit_2(_common(synth, afile / "sub"), capsys, "--out", "not a folder")
    assert afile.read_text() == "mine"


def _groups(out: str, export: str | None = None) -> tuple[DistillInputs, DistillOutputs]:
    return DistillInputs(teacher=str(SHIPPED_CHECKPOINT)), DistillOutputs(out=out, export=export)


def test_export_replaces_only_an_earlier_vo_distill_export(tmp_path):
    from rundir.outputs import OutputPathError

    student = tmp_path / "student.safetensors"
    shutil.copyfile(LITE, student)  # vo-distill's export (info.distilled_from)
    out, export = distill_mod.check_outputs(*_groups(str(tmp_path / "o"), str(student)))
    assert export == student and out == tmp_path / "o"
    full = tmp_path / "model.safetensors"
    shutil.copyfile(SHIPPED_CHECKPOINT, full)  # a weights-only file vo-distill did not write
    with pytest.raises(OutputPathError, match="did not write"):
        distill_mod.check_outputs(*_groups(str(tmp_path / "o"), str(full)))


# -------------------------------------------------------------------------------- --out


def test_out_a_users_folder_is_refused(tmp_path, synth, capsys):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("keep me")
    (folder / "student.safetensors").write_bytes(b"mine too")
    before = _snapshot(folder)
    _one_line_exit_2(_common(synth, folder), capsys, "--out", str(folder), "did not write")
    assert _snapshot(folder) == before


def test_out_holding_or_inside_an_input_is_refused(tmp_path, synth, capsys):
    teacher = tmp_path / "t" / "teacher.safetensors"
    teacher.parent.mkdir()
    shutil.copyfile(SHIPPED_CHECKPOINT, teacher)
    _one_line_exit_2([*_common(synth, teacher.parent), "--teacher", str(teacher)], capsys,
                     "--out", "input")
    inside = synth / "sequences" / "run"
    _one_line_exit_2(_common(synth, inside), capsys, "--out", "--synth-root")
    assert not inside.exists()


def test_a_folder_vo_distill_wrote_is_recognised(tmp_path):
    net = torch.nn.Conv2d(1, 1, 1)
    opt = torch.optim.Adam(net.parameters())
    legacy, train = tmp_path / "legacy", tmp_path / "train"
    ckpt.save_training_checkpoint(legacy / "last.safetensors", net, opt, 1,
                                  {"model": {}, "distill": {"width": 0.5}})
    ckpt.save_training_checkpoint(train / "last.safetensors", net, opt, 1, {"model": {}})
    assert distill_mod.owned_distill_folder(legacy)  # written before the marker existed
    assert not distill_mod.owned_distill_folder(train)  # vo-train's
    (train / "distill.json").write_text("{}")
    assert not distill_mod.owned_distill_folder(train)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a read-only folder")
def test_a_read_only_target_is_one_line(tmp_path, synth, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        _one_line_exit_2(_common(synth, ro / "o"), capsys, "--out", "cannot write")
        _one_line_exit_2([*_common(synth, tmp_path / "o"), "--export",
                          str(ro / "s.safetensors")], capsys, "--export", "cannot write")
    finally:
        ro.chmod(0o700)


def test_a_disk_error_while_writing_is_one_line(tmp_path, synth, capsys, monkeypatch):
    def refuse(self, *a, **k):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(distill_mod, "_setup", lambda opts, last: (None,) * 6 + (0,))
    monkeypatch.setattr(Path, "mkdir", refuse)
    _one_line_exit_2(_common(synth, tmp_path / "o"), capsys, "Permission denied",
                     str(tmp_path / "o"))


# -------------------------------------------------------------------- numbers in range


@pytest.mark.parametrize("flag, value", [
    ("--grad-weight", "nan"), ("--grad-weight", "inf"), ("--grad-weight", "-1"),
    ("--lr", "0"), ("--lr", "nan"), ("--lr", "-0.5"), ("--lr", "inf"), ("--lr", "5"),
    ("--time-limit-s", "-5"), ("--time-limit-s", "nan"), ("--time-limit-s", "inf"),
    ("--threads", "0"), ("--threads", "-2"), ("--width", "nan"), ("--real-fraction", "nan"),
    ("--max-nonfinite", "0"), ("--seed", "-1"), ("--steps", "0"),
])
def test_every_number_flag_is_finite_and_in_range(tmp_path, synth, capsys, flag, value):
    _one_line_exit_2([*_common(synth, tmp_path / "o"), flag, value], capsys, flag, value)
    assert not (tmp_path / "o").exists()


def test_decoder_width_nan_is_refused(tmp_path, synth, capsys):
    _one_line_exit_2([*_common(synth, tmp_path / "o"), "--width", "1", "--decoder-width",
                      "nan"], capsys, "--decoder-width")


def test_the_parser_knows_max_nonfinite():
    args = build_parser().parse_args(["--teacher", "t", "--out", "o"])
    assert args.max_nonfinite == 10 and args.time_limit_s == 0.0


# ------------------------------------------------------------------------ non-finite steps


def _tiny_step_setup():
    torch.manual_seed(0)
    teacher = DepthNet(scales=4, activation="elu").eval()
    student = DepthNet(scales=4, activation="elu", width=0.25).train()
    opt = torch.optim.Adam(student.parameters(), lr=1e-3)
    args = DistillSchedule(steps=10, lr=1e-3, grad_weight=1.0)
    return teacher, student, opt, args


def _state(net):
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


def _nan_gradient_loss(pred, target, grad_weight):
    """A finite loss (0) whose gradient is NaN (sqrt at 0 times |x|' at 0)."""
    u = (pred[0] - pred[0].detach()).abs().sum()
    return torch.sqrt(u), {"log_l1": 0.0, "grad_l1": 0.0}


@pytest.mark.parametrize("bad_loss", [
    lambda pred, target, w: (pred[0].sum() * float("nan"), {"log_l1": 0.0, "grad_l1": 0.0}),
    _nan_gradient_loss,
])
def test_a_non_finite_step_changes_nothing(monkeypatch, bad_loss):
    teacher, student, opt, args = _tiny_step_setup()
    x = torch.rand(2, 3, 64, 64)
    before = _state(student)
    monkeypatch.setattr(distill_mod, "distillation_loss", bad_loss)
    assert distill_mod._distill_step(args, teacher, student, opt, x, 0, False) is None
    after = _state(student)
    for k, v in before.items():  # weights and batch-norm statistics as before the step
        assert torch.equal(after[k], v), k
    assert not opt.state  # Adam never stepped
    monkeypatch.undo()
    terms = distill_mod._distill_step(args, teacher, student, opt, x, 0, False)
    assert terms is not None and set(terms) == {"loss", "log_l1", "grad_l1"}
    assert any(not torch.equal(_state(student)[k], v) for k, v in before.items())


def test_persistent_non_finite_losses_stop_without_an_export(tmp_path, synth, capsys,
                                                             monkeypatch):
    monkeypatch.setattr(distill_mod, "distillation_loss",
                        lambda pred, target, w: (pred[0].sum() * float("nan"), {}))
    out = tmp_path / "o"
    assert main([*_common(synth, out), "--steps", "5", "--max-nonfinite", "2"]) == 2
    *warnings, err = capsys.readouterr().err.strip().splitlines()
    assert len(warnings) == 2 and all("warning: step" in w and "skipped" in w for w in warnings)
    assert err.startswith("vo-distill: error: 2 consecutive steps (up to step 2)")
    assert "non-finite" in err and "without an export" in err
    assert not (out / "student.safetensors").exists()
    if (out / "last.safetensors").exists():  # what was saved is finite (load checks it)
        ckpt.read_checkpoint(out / "last.safetensors")


# ------------------------------------------------------------------------------ Ctrl-C


def test_ctrl_c_is_one_line_exit_130_and_every_file_whole(tmp_path, synth, capsys,
                                                          monkeypatch):
    """Interrupted while writing the second checkpoint: the first is intact, no temporary is
    left, and the same command resumes from it with each step logged once; a temporary a
    killed run left is removed, a user's hidden file is not."""
    import safetensors.torch

    real = safetensors.torch.save_file
    calls = []

    def interrupt_second(tensors, filename, metadata=None):
        calls.append(filename)
        if len(calls) == 2:
            Path(filename).write_bytes(b"half a checkpoint")
            raise KeyboardInterrupt
        return real(tensors, filename, metadata=metadata)

    monkeypatch.setattr(safetensors.torch, "save_file", interrupt_second)
    out = tmp_path / "o"
    common = [*_common(synth, out), "--steps", "3"]
    assert main(common) == 130
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "interrupted" in err and "(step 1)" in err, err
    assert sorted(p.name for p in out.iterdir()) == ["distill.json", "last.safetensors",
                                                     "log.jsonl"]
    assert ckpt.read_checkpoint(out / "last.safetensors")[1]["step"] == 1
    assert [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines()] == [1, 2]
    monkeypatch.undo()
    stale = out / f".last.safetensors.tmp-{2**22 + 17}-abcdef"  # a pid no process has
    stale.write_bytes(b"left by kill -9")
    users = out / ".notes.tmp-1-abcdef"
    users.write_text("mine")
    assert main(common) == 0
    assert [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines()] == \
        [1, 2, 3]
    assert not stale.exists() and users.read_text() == "mine"
    assert ckpt.load_model(out / "student.safetensors")[2]["step"] == 3
