"""Checkpoints: round trip of model/optimiser/RNG, atomic writes, no unpickling, clear errors."""

from __future__ import annotations

import json
import os
import random
import struct

import numpy as np
import pytest
import torch

from vo.method import checkpoint as ckpt
from vo.method.checkpoint import CheckpointError


class Net(torch.nn.Module):
    def __init__(self, width: int = 4):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, width, 3, padding=1)
        self.bn = torch.nn.BatchNorm2d(width)
        self.head = torch.nn.Linear(width, 2)

    def forward(self, x):
        return self.head(self.bn(self.conv(x)).mean(dim=(2, 3)))


def _trained(steps: int = 3):
    torch.manual_seed(0)
    net = Net()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2, betas=(0.9, 0.999))
    for _ in range(steps):
        opt.zero_grad()
        net(torch.rand(2, 3, 8, 8)).square().mean().backward()
        opt.step()
    return net, opt


CFG = {"data": {"size": [64, 32]}, "model": {"mode": "baseline"}, "train": {"lr": 1e-2}}


def test_training_checkpoint_round_trip(tmp_path):
    net, opt = _trained()
    path = tmp_path / "last.safetensors"
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    ckpt.save_training_checkpoint(path, net, opt, 3, CFG, {"world_size": 1})
    expect = (random.random(), np.random.rand(), torch.rand(1).item())

    fresh = Net()
    fresh_opt = torch.optim.Adam(fresh.parameters(), lr=5.0)
    random.seed(9), np.random.seed(9), torch.manual_seed(9)
    meta = ckpt.load_training_state(path, fresh, fresh_opt)
    assert meta["step"] == 3 and meta["config"] == CFG and meta["info"]["world_size"] == 1
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expect
    for (k, a), b in zip(net.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), k
    assert fresh.bn.num_batches_tracked.item() == 3
    sa, sb = opt.state_dict(), fresh_opt.state_dict()
    assert sb["param_groups"][0]["lr"] == 1e-2 and tuple(sb["param_groups"][0]["betas"]) == (0.9, 0.999)
    for pid in sa["state"]:
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(sa["state"][pid][key], sb["state"][pid][key])
    # one more step from both gives the same weights
    x = torch.rand(2, 3, 8, 8)
    for n, o in ((net, opt), (fresh, fresh_opt)):
        o.zero_grad()
        n(x).square().mean().backward()
        o.step()
    for a, b in zip(net.parameters(), fresh.parameters()):
        assert torch.equal(a, b)


def test_file_is_plain_safetensors_with_json_metadata(tmp_path):
    net, opt = _trained(1)
    path = tmp_path / "c.safetensors"
    ckpt.save_training_checkpoint(path, net, opt, 1, CFG)
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    meta = header["__metadata__"]
    assert meta["format"] == ckpt.FORMAT and meta["kind"] == "training"
    assert json.loads(meta["config"]) == CFG
    assert "model/conv.weight" in header and "rng/torch_cpu" in header
    assert any(k.startswith("optim/") for k in header)
    assert b"\x80\x04" not in raw[8:8 + n]  # no pickle protocol marker in the header


def test_atomic_write_keeps_the_old_file(tmp_path, monkeypatch):
    net, opt = _trained(1)
    path = tmp_path / "last.safetensors"
    ckpt.save_training_checkpoint(path, net, opt, 1, CFG)
    before = path.read_bytes()

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save_training_checkpoint(path, net, opt, 2, CFG)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.safetensors"]  # no temp left


def test_bad_files_raise_checkpoint_error_naming_them(tmp_path):
    with pytest.raises(CheckpointError, match="no such file"):
        ckpt.read_checkpoint(tmp_path / "nope.safetensors")
    net, opt = _trained(1)
    good = tmp_path / "good.safetensors"
    ckpt.save_training_checkpoint(good, net, opt, 1, CFG)
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(good.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="cut.safetensors"):
        ckpt.read_checkpoint(cut)
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(CheckpointError, match="format"):
        ckpt.read_checkpoint(foreign)
    wider = Net(width=6)
    with pytest.raises(CheckpointError, match=r"good.safetensors.*shape mismatches.*conv.weight"):
        ckpt.load_training_state(good, wider, None)

    class Renamed(Net):
        def __init__(self):
            super().__init__()
            self.extra = torch.nn.Linear(1, 1)

    with pytest.raises(CheckpointError, match=r"missing keys: extra.bias, extra.weight"):
        ckpt.load_training_state(good, Renamed(), None)


def test_model_only_file_is_small_and_cannot_resume(tmp_path):
    net, _ = _trained(1)
    path = tmp_path / "m.safetensors"
    size16 = ckpt.save_model_only(net, CFG, path, dtype=torch.float16)
    tensors, meta = ckpt.read_checkpoint(path)
    assert meta["kind"] == "model" and meta["dtype"] == "float16"
    assert tensors["model/conv.weight"].dtype == torch.float16
    assert tensors["model/bn.num_batches_tracked"].dtype == torch.int64
    size32 = ckpt.save_model_only(net, CFG, tmp_path / "m32.safetensors", dtype=torch.float32)
    assert size32 > size16
    tensors32, _ = ckpt.read_checkpoint(tmp_path / "m32.safetensors")
    assert torch.equal(tensors32["model/conv.weight"], net.conv.weight.detach())
    with pytest.raises(CheckpointError, match="cannot resume"):
        ckpt.load_training_state(path, Net(), None)
    with pytest.raises(ValueError, match="over the"):
        ckpt.save_model_only(net, CFG, tmp_path / "big.safetensors", limit_bytes=100)
    assert not (tmp_path / "big.safetensors").exists()


def test_load_model_builds_struct2depth_in_eval_mode(tmp_path):
    import vo.method.model  # noqa: F401 - part of the package: a broken import fails, never skips
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    torch.manual_seed(0)
    mc = ModelConfig()
    model = Struct2Depth(mc)
    cfg = {"model": mc.to_dict()}
    path = tmp_path / "s2d.safetensors"
    size = ckpt.save_model_only(model, cfg, path)  # auto: int8 when float16 is too big
    assert size <= ckpt.MODEL_ONLY_LIMIT_BYTES
    loaded, cfg_back, info = ckpt.load_model(path)
    assert not loaded.training and cfg_back == cfg and info["kind"] == "model"
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert b.dtype == a.dtype, k
        if a.is_floating_point():
            tol = 0.51 * float(a.abs().max()) / 127 + 1e-3
            torch.testing.assert_close(b, a, rtol=0, atol=tol, msg=k)
    model.eval()
    x = torch.rand(2, 3, 64, 192)
    with torch.no_grad():
        d_ref, d_q = model.predict_depth(x), loaded.predict_depth(x)
    rel = ((d_q - d_ref).abs() / d_ref).mean().item()
    assert rel < 0.05, rel  # shipped weights predict (nearly) the same depth
    # a checkpoint whose config names no model section, or whose weights do not fit
    bad = tmp_path / "bad.safetensors"
    ckpt.save_model_only(Net(), cfg, bad)
    with pytest.raises(CheckpointError, match=r"bad.safetensors.*(missing|unexpected) keys"):
        ckpt.load_model(bad)


def test_int8_quantisation_error_is_bounded():
    torch.manual_seed(0)
    w = torch.randn(16, 8, 3, 3) * torch.linspace(0.01, 2.0, 16).reshape(-1, 1, 1, 1)
    q, scale = ckpt.quantize_int8(w)
    assert q.dtype == torch.int8 and scale.shape == (16, 1, 1, 1)
    err = (q.float() * scale - w).abs()
    assert (err <= scale / 2 + 1e-7).all()
    assert q.abs().amax(dim=(1, 2, 3)).eq(127).all()  # each channel uses the full range
