"""Bad inputs and faults (issue 15): nothing lost, nothing silently wrong, no tracebacks.

Each test is a row of docs/reliability.md.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_run import GroundTruthModel, write_coded_sequence

from rundir import RunWriter
from vo.data import open_sequence
from vo.inference.engine import run_sequence
from vo.inference.options import InferenceOptions, OutputOptions, RunOptions

REPO = Path(__file__).resolve().parents[1]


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


def _model_file(tmp_path: Path) -> Path:
    import torch

    from vo.method.checkpoint import save_model_only
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    torch.manual_seed(0)
    cfg = ModelConfig(mode="baseline", activation="elu")
    path = tmp_path / "m.safetensors"
    save_model_only(Struct2Depth(cfg), {"model": cfg.to_dict()}, path)
    return path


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
