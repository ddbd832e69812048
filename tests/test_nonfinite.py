"""Non-finite weights are never passed on: a checkpoint holding a NaN or an infinity is refused
when it is loaded (vo-run, vo-depth, ``python -m vo.export``, a resumed training) and is never
written (a diverged model, a weight beyond float16's range), naming the tensor and the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from vo.method import checkpoint as ckpt
from vo.method.checkpoint import CheckpointError

LITE = Path(__file__).resolve().parents[1] / "vo/checkpoints/struct2depth_synth_lite.safetensors"
POISONED = "model/depth_net.heads.0.bias"


def poisoned_copy(src, dst, name: str = POISONED, value: float = float("nan")) -> str:
    """Write ``dst``: checkpoint ``src`` with element 0 of tensor ``name`` set to ``value``,
    its content hash recomputed (so only the non-finite check can refuse it, as it would a
    file written by an older toolkit or by hand)."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as fh:
        meta = dict(fh.metadata())
        tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 - not a dict
    bad = tensors[name].clone()
    bad.view(-1)[0] = value
    tensors[name] = bad
    meta[ckpt.HASH_KEY] = ckpt.content_hash(tensors, meta)
    save_file(tensors, str(dst), metadata=meta)
    return name


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_loading_a_non_finite_checkpoint_names_the_tensor_and_the_file(tmp_path, value):
    bad = tmp_path / "bad.safetensors"
    poisoned_copy(LITE, bad, value=value)
    with pytest.raises(CheckpointError) as exc:
        ckpt.load_model(bad)
    msg = str(exc.value)
    assert str(bad) in msg and POISONED in msg and "non-finite" in msg and "\n" not in msg
    ckpt.load_model(LITE)  # the shipped files are finite


class Tiny(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3)
        self.bn = torch.nn.BatchNorm2d(4)


def test_a_training_checkpoint_with_nan_is_neither_written_nor_resumed(tmp_path):
    net = Tiny()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    path = tmp_path / "last.safetensors"
    ckpt.save_training_checkpoint(path, net, opt, 1, {"model": {}})
    before = path.read_bytes()
    with torch.no_grad():
        net.bn.running_var[2] = float("nan")
    with pytest.raises(CheckpointError, match=r"model/bn\.running_var.*non-finite"):
        ckpt.save_training_checkpoint(path, net, opt, 2, {"model": {}})
    assert path.read_bytes() == before  # the last good checkpoint is kept
    assert [p.name for p in tmp_path.iterdir()] == ["last.safetensors"]  # no temporary left
    poisoned_copy(path, tmp_path / "bad.safetensors", "model/conv.weight")
    with pytest.raises(CheckpointError, match=r"bad\.safetensors: tensor model/conv\.weight"):
        ckpt.load_training_state(tmp_path / "bad.safetensors", Tiny(), None)


@pytest.mark.parametrize("dtype", ["float16", "int8", "float32"])
def test_a_model_with_nan_weights_is_not_exported(tmp_path, dtype):
    model, cfg, _ = ckpt.load_model(LITE)
    with torch.no_grad():
        model.depth_net.heads["0"].weight.view(-1)[0] = float("nan")
    dst = tmp_path / "w.safetensors"
    with pytest.raises(CheckpointError, match=r"w\.safetensors: tensor .*depth_net\.heads\.0"):
        ckpt.save_model_only(model, cfg, dst, dtype=dtype)
    assert not dst.exists()


def test_a_weight_beyond_float16s_range_is_not_exported_as_inf(tmp_path):
    model, cfg, _ = ckpt.load_model(LITE)
    with torch.no_grad():
        model.ego_net.state_dict()[next(k for k, v in model.ego_net.state_dict().items()
                                        if v.is_floating_point() and v.dim() == 1)][0] = 1e6
    dst = tmp_path / "w.safetensors"
    with pytest.raises(CheckpointError, match="non-finite"):
        ckpt.save_model_only(model, cfg, dst, dtype="float16")
    assert not dst.exists()
    ckpt.save_model_only(model, cfg, dst, dtype="float32", limit_bytes=None)  # float32 holds it
    assert ckpt.load_model(dst)[0] is not None


def test_vo_run_and_vo_depth_refuse_a_nan_checkpoint_exit_2_one_line(tmp_path, capsys):
    from tests.test_own_footage import write_folder
    from vo.cli.depth_cli import main as vo_depth
    from vo.cli.run import main as vo_run
    from vo.synth import generate

    bad = tmp_path / "nan.safetensors"
    poisoned_copy(LITE, bad)
    generate("s", tmp_path, frames=3, size=(64, 32), seed=3)
    rc = vo_run(["s", "--data-root", str(tmp_path), "--size", "64x32", "--no-eval",
                 "--threads", "1", "--checkpoint", str(bad), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and POISONED in err and str(bad) in err and "Traceback" not in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "run").exists()
    frames = write_folder(tmp_path / "f", n=1)
    rc = vo_depth([str(frames / "000000.png"), "--checkpoint", str(bad), "--out",
                   str(tmp_path / "d"), "--threads", "1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and POISONED in err and len(err.splitlines()) == 1
    assert not list((tmp_path / "d").glob("**/*.npy"))


def test_vo_export_refuses_a_nan_checkpoint(tmp_path, capsys):
    from vo.cli.export import main as vo_export

    bad = tmp_path / "nan.safetensors"
    poisoned_copy(LITE, bad)
    dst = tmp_path / "out.safetensors"
    assert vo_export([str(bad), str(dst)]) == 2
    err = capsys.readouterr().err.strip()
    assert POISONED in err and str(bad) in err and len(err.splitlines()) == 1
    assert not dst.exists()
    pytest.importorskip("onnx")
    assert vo_export([str(bad), "--onnx", str(tmp_path / "onnx")]) == 2
    err = capsys.readouterr().err.strip()
    assert POISONED in err and len(err.splitlines()) == 1 and not (tmp_path / "onnx").exists()


def test_check_finite_skips_integer_tensors():
    ckpt.check_finite({"a": torch.zeros(3, dtype=torch.int8), "b": torch.ones(2)}, "x")
    with pytest.raises(CheckpointError, match="tensor b holds 1 non-finite"):
        ckpt.check_finite({"b": torch.tensor([1.0, np.inf])}, "x")
