"""Issue 25: vo-run's default path on a CPU without native bf16 (ONNX Runtime fp32) keeps its
cache sound and its writes in place; the frames' reading is the same serial or pipelined, and a
bad frame stops either with its file's name. No timings are asserted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.test_fast_inference import (
    H,
    W,
    _frames,
    _model,
    _write_sequence,
    assert_ego_motion_close,
)
from vo.inference.backends import InferenceModel, _state_key

REPO = Path(__file__).resolve().parents[1]


def _onnx():
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")


@pytest.mark.parametrize("damage", ["garbage", "truncated", "foreign graph", "empty"])
def test_a_damaged_cache_file_is_rebuilt(tmp_path, damage):
    """A cached depth.onnx that does not load, or is another graph, is exported again, and the
    session computes the model's depth (within fp32 rounding of torch's)."""
    _onnx()
    model = _model()
    x = _frames(2, 5)
    with torch.no_grad():
        want = model.predict_depth(x)
    InferenceModel(model, "onnx", "fp32", onnx_dir=tmp_path, size=(W, H))  # fills the cache
    d = tmp_path / _state_key(model, (W, H))
    good = (d / "depth.onnx").read_bytes()
    bad = {"garbage": b"not an onnx file" * 10, "truncated": good[: len(good) // 3],
           "foreign graph": (d / "ego_motion.onnx").read_bytes(), "empty": b""}[damage]
    (d / "depth.onnx").write_bytes(bad)
    m = InferenceModel(model, "onnx", "fp32", onnx_dir=tmp_path, size=(W, H))
    torch.testing.assert_close(m.predict_depth(x), want, rtol=1e-3, atol=1e-4)
    assert (d / "depth.onnx").read_bytes() != bad


def test_a_missing_ego_file_is_exported_again(tmp_path):
    _onnx()
    model = _model()
    InferenceModel(model, "onnx", "fp32", onnx_dir=tmp_path, size=(W, H))
    d = tmp_path / _state_key(model, (W, H))
    (d / "ego_motion.onnx").unlink()
    frames = torch.stack([_frames(3, s) for s in (1, 2)])
    with torch.no_grad():
        want = model.predict_ego_motion(frames)
    m = InferenceModel(model, "onnx", "fp32", onnx_dir=tmp_path, size=(W, H))
    assert_ego_motion_close(m.predict_ego_motion(frames), want)


_DEFAULT_RUN = """
import sys
import vo.inference.backends as backends
backends.cpu_supports_bf16 = lambda: False  # a CPU without native bf16
from vo.cli.run import main
raise SystemExit(main(sys.argv[1:]))
"""


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


def test_default_run_writes_only_its_run_dir_and_the_onnx_cache(tmp_path):
    """The default run without native bf16 (ONNX Runtime fp32, exported on its first run) in a
    fresh HOME, from a fresh working directory: every new file is under the run directory or
    the ONNX cache (onnxruntime's telemetry would write ~/.cache/Microsoft otherwise); run.json
    records the backend and why."""
    _onnx()
    data, home, cwd = tmp_path / "data", tmp_path / "home", tmp_path / "cwd"
    _write_sequence(data, 5)
    home.mkdir()
    cwd.mkdir()
    before = _tree(tmp_path)
    env = {k: v for k, v in os.environ.items()
           if k not in ("XDG_CACHE_HOME", "ORT_DISABLE_TELEMETRY")}
    env.update(HOME=str(home), PYTHONPATH=str(REPO))
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", _DEFAULT_RUN, "p", "--data-root", str(data), "--size",
           f"{W}x{H}", "--out", str(out), "--no-eval", "--threads", "1"]
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
                       check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    new = _tree(tmp_path) - before
    cache = Path("home") / ".cache" / "struct2depth-vo" / "onnx"
    stray = [f for f in new if not (f.startswith("out/") or Path(f).is_relative_to(cache))]
    assert not stray, stray
    assert any(f.endswith("depth.onnx") for f in new) and "out/run.json" in new
    inf = json.loads((out / "run.json").read_text())["config"]["inference"]
    assert (inf["backend"], inf["precision"], inf["cpu_bf16"]) == ("onnx", "fp32", False)
    assert inf["chosen"].startswith("default: ONNX Runtime fp32 on a CPU without native bf16")
    # the networks on ONNX Runtime's --threads, torch's glue on one thread, both recorded
    assert inf["onnx_threads"] == 1 and inf["torch_threads"].startswith("1: ")
    assert inf["threads"] == 1


def test_pipelined_onnx_run_writes_what_the_serial_one_writes(tmp_path):
    """The default path's reader and writer threads (on by ``--pipeline auto`` once torch's
    glue runs on one thread) change no byte of the outputs."""
    _onnx()
    from vo.cli.run import main

    _write_sequence(tmp_path, 9)
    runs = {}
    for flag in ("--pipeline", "--no-pipeline"):
        out = tmp_path / flag.strip("-")
        assert main(["p", "--data-root", str(tmp_path), "--size", f"{W}x{H}", "--out",
                     str(out), "--no-eval", "--threads", "1", "--backend", "onnx",
                     "--batch", "3", flag]) == 0
        runs[flag] = out
        assert json.loads((out / "run.json").read_text())["config"]["inference"][
            "pipeline"] is (flag == "--pipeline")
    a, b = runs.values()
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert Path("depth/000008.npy") in files
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for f in files:
        if f.name != "run.json":
            assert (a / f).read_bytes() == (b / f).read_bytes(), f


@pytest.mark.parametrize("pipeline", ["--pipeline", "--no-pipeline"])
def test_an_unreadable_frame_stops_the_run_naming_its_file(tmp_path, capsys, pipeline):
    """A truncated PNG in the middle of the sequence: exit 2, one line naming the file, no
    traceback and no run directory, with the reader thread or without."""
    from vo.cli.run import main

    _write_sequence(tmp_path, 8)
    bad = tmp_path / "sequences" / "p" / "image_2" / "000005.png"
    bad.write_bytes(bad.read_bytes()[:60])
    out = tmp_path / "run"
    rc = main(["p", "--data-root", str(tmp_path), "--size", f"{W}x{H}", "--out", str(out),
               "--no-eval", "--threads", "1", "--backend", "torch", pipeline])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert str(bad) in err and "Traceback" not in err
    assert not out.exists()


def test_frames_are_read_once_into_contiguous_float_tensors(tmp_path):
    """Each frame is converted once, channels first and contiguous (so a batch is one copy),
    with the values of the uint8 image / 255."""
    from vo.data import open_sequence
    from vo.data.preprocess import Preprocess
    from vo.inference.frames import FrameSource

    _write_sequence(tmp_path, 4)
    seq = open_sequence("p", tmp_path)
    pre = Preprocess((W, H), seq.native_size)
    src = FrameSource(seq, pre, False, None, "cpu")
    img, mask = src.load(2)
    assert mask is None and img.shape == (3, H, W) and img.is_contiguous()
    want = pre.image(seq.read_image(2)).astype(np.float32).transpose(2, 0, 1) / np.float32(255)
    assert np.array_equal(img.numpy(), want)
    assert src.load(2)[0] is img  # cached, not read again
