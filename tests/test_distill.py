"""Issue 25: the slim depth net, its distillation from the shipped one, and vo-run's choice."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from vo.cli.distill import main
from vo.inference.lite import LITE_SIZE, SHIPPED_CHECKPOINT, CheckpointRequest, choose_checkpoint
from vo.method.config import ConfigError, ModelConfig
from vo.method.model import Struct2Depth
from vo.method.networks import DepthNet
from vo.training.distill import distillation_loss, prune_depth_net, student_model


@pytest.mark.parametrize("width, enc, dec", [
    (1.0, (64, 64, 128, 256, 512), (16, 32, 64, 128, 256)),
    (0.5, (32, 32, 64, 128, 256), (8, 16, 32, 64, 128)),
    (0.25, (16, 16, 32, 64, 128), (8, 8, 16, 32, 64)),
])
def test_student_architecture_shapes(width, enc, dec):
    net = DepthNet(scales=4, activation="elu", width=width).eval()
    assert net.encoder.channels == enc and net.filters == dec
    with torch.no_grad():
        disps = net(torch.rand(2, 3, 64, 96))
    assert [tuple(d.shape) for d in disps] == [(2, 1, 64, 96), (2, 1, 32, 48), (2, 1, 16, 24),
                                               (2, 1, 8, 12)]
    assert all(bool(((d > 0.01) & (d < 10.01)).all()) for d in disps)
    full = sum(p.numel() for p in DepthNet(width=1.0).parameters())
    if width < 1:  # a slimmer net: far fewer parameters
        assert sum(p.numel() for p in net.parameters()) < 0.3 * full


def test_depth_width_is_validated_and_absent_at_full_width():
    with pytest.raises(ConfigError, match="depth_width"):
        ModelConfig(depth_width=0.0)
    with pytest.raises(ConfigError, match="depth_width"):
        ModelConfig(depth_width=1.5)
    assert "depth_width" not in ModelConfig().to_dict()  # configs as before the field
    assert ModelConfig(depth_width=0.5).to_dict()["depth_width"] == 0.5
    assert ModelConfig.from_dict(ModelConfig().to_dict()).depth_width == 1.0


def _zero_outside(teacher: DepthNet, width: float, seed: int = 0) -> None:
    """Zero every channel of ``teacher`` that a ``width`` student would not keep under a
    random choice: the dropped channels then carry exact zeros through the whole net."""
    g = torch.Generator().manual_seed(seed)
    student = DepthNet(width=width)

    def keep(n, k):
        mask = torch.zeros(n, dtype=torch.bool)
        mask[torch.randperm(n, generator=g)[:k]] = True
        return mask

    te, c = teacher.encoder, student.encoder.channels
    streams = [keep(64, c[0]), keep(128, c[2]), keep(256, c[3]), keep(512, c[4])]

    def zero_bn(bn, mask):
        bn.weight.data[~mask] = 0
        bn.bias.data[~mask] = 0

    zero_bn(te.bn1, streams[0])
    for li, name in enumerate(("layer1", "layer2", "layer3", "layer4")):
        for tb, sb in zip(getattr(te, name), getattr(student.encoder, name), strict=True):
            zero_bn(tb.bn1, keep(tb.conv1.out_channels, sb.conv1.out_channels))
            zero_bn(tb.bn2, streams[li])
            if tb.downsample is not None:
                zero_bn(tb.downsample[1], streams[li])
    for tu, su in zip(teacher.upconvs, student.upconvs, strict=True):
        m = keep(tu[0].out_channels, su[0].out_channels)
        tu[0].weight.data[:, ~m] = 0
        tu[0].bias.data[~m] = 0
    for ti, si in zip(teacher.iconvs, student.iconvs, strict=True):
        m = keep(ti[0].out_channels, si[0].out_channels)
        ti[0].weight.data[~m] = 0
        ti[0].bias.data[~m] = 0


@pytest.mark.parametrize("activation", ["elu", "relu"])
def test_pruning_keeps_the_teachers_channels_exactly(activation):
    """A teacher whose dropped channels are zero computes exactly what its pruned student
    computes: the pruning takes the right channels of every layer, inputs and outputs."""
    torch.manual_seed(0)
    teacher = DepthNet(scales=4, activation=activation, initial_disparity=0.1)
    with torch.no_grad():  # non-trivial batch-norm statistics
        for m in teacher.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
        _zero_outside(teacher, 0.5)
    teacher.eval()
    student = prune_depth_net(teacher, 0.5).eval()
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        for t, s in zip(teacher(x), student(x), strict=True):
            torch.testing.assert_close(s, t, rtol=1e-4, atol=1e-5)
    full = torch.nn.utils.parameters_to_vector(teacher.parameters()).numel()
    assert torch.nn.utils.parameters_to_vector(student.parameters()).numel() < 0.3 * full


def test_distillation_loss_zero_on_the_teacher_and_falls_on_a_tiny_batch():
    torch.manual_seed(0)
    teacher = DepthNet(scales=4, activation="elu").eval()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        target = teacher(x)
    zero, terms = distillation_loss(target, target)
    assert float(zero) == 0.0 and terms == {"log_l1": 0.0, "grad_l1": 0.0}
    student = DepthNet(scales=4, activation="elu", width=0.25).train()
    opt = torch.optim.Adam(student.parameters(), lr=1e-3)
    losses = []
    for _ in range(40):
        loss, _ = distillation_loss(student(x), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses[::10]
    with pytest.raises(ValueError, match="scales"):
        distillation_loss(target[:2], target)


def test_student_checkpoint_round_trip_reads_the_architecture(tmp_path):
    """The student is saved and loaded by the ordinary checkpoint format; load_model builds
    the width the file's config says (not guessed), and an old config (no depth_width) loads
    as the full-width net."""
    from vo.method.checkpoint import load_model, save_model_only

    torch.manual_seed(0)
    teacher = Struct2Depth(ModelConfig(activation="elu", depth_normalisation="mean")).eval()
    student = student_model(teacher, 0.5).eval()
    assert student.config.depth_width == 0.5
    # the motion nets are the teacher's
    for k, v in teacher.ego_net.state_dict().items():
        torch.testing.assert_close(student.ego_net.state_dict()[k], v)
    cfg = {"model": student.config.to_dict(), "data": {"size": [96, 64]}}
    path = tmp_path / "student.safetensors"
    save_model_only(student, cfg, path, dtype="float32")
    loaded, _, _ = load_model(path)
    assert loaded.config.depth_width == 0.5 and loaded.depth_net.encoder.channels[4] == 256
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(loaded.predict_depth(x), student.predict_depth(x))
    shipped, scfg, _ = load_model(SHIPPED_CHECKPOINT)
    assert "depth_width" not in scfg["model"] and shipped.config.depth_width == 1.0
    assert shipped.depth_net.encoder.channels == (64, 64, 128, 256, 512)


def _gate_for(path):
    from rundir.outputs import sha256_file
    from vo.inference.gates import Gate

    return Gate(figures={"04 ate5": 0.01}, thresholds={"04 ate5": 0.02},
                sha256=sha256_file(path))


def test_default_checkpoint_selection(tmp_path, monkeypatch):
    """The student is vo-run's default only on a CPU without native bf16, in baseline mode,
    on the CPU, at its size, without --checkpoint / --backend / --precision, and only if the
    very file that passed the gate is there."""
    lite = tmp_path / "lite.safetensors"
    lite.write_bytes(b"weights")
    gate = _gate_for(lite)
    base = {"mode": "baseline", "device": "cpu", "size": None, "inference_flags": False,
            "native_bf16": False, "lite": lite, "gate": gate}

    def pick(**kw):
        kw = {**base, **kw}
        return choose_checkpoint(kw.pop("checkpoint", None), CheckpointRequest(
            **{k: v for k, v in kw.items() if k not in ("lite", "gate")}),
            lite=kw["lite"], gate=kw["gate"])

    path, why = pick()
    assert path == lite and why.startswith("default: the distilled student")
    assert pick(size=LITE_SIZE)[0] == lite
    for kw, reason in (({"native_bf16": True}, "native bf16"),
                       ({"mode": "motion"}, "--mode motion"),
                       ({"device": "cuda"}, "cuda"),
                       ({"size": (208, 64)}, "--size 208x64"),
                       ({"inference_flags": True}, "--backend"),
                       ({"gate": replace(gate, figures={"04 ate5": 0.03})}, "did not pass"),
                       ({"gate": replace(gate, sha256="0" * 64)}, "SHA-256 differs"),
                       ({"lite": tmp_path / "absent.safetensors"}, "no distilled student")):
        path, why = pick(**kw)
        assert path == SHIPPED_CHECKPOINT and reason in why, (kw, why)
    path, why = pick(checkpoint="mine.safetensors")
    assert str(path) == "mine.safetensors" and why == "--checkpoint"
    # native_bf16=None asks the CPU (mocked here)
    import vo.inference.backends

    monkeypatch.setattr(vo.inference.backends, "cpu_supports_bf16", lambda: True)
    monkeypatch.setattr(vo.inference.backends, "cpu_flags", lambda: {"amx_bf16"})
    assert pick(native_bf16=None)[0] == SHIPPED_CHECKPOINT
    monkeypatch.setattr(vo.inference.backends, "cpu_flags", lambda: {"avx512_bf16"})
    assert pick(native_bf16=None)[0] == lite  # native bf16 without AMX: not its fast path
    monkeypatch.setattr(vo.inference.backends, "cpu_supports_bf16", lambda: False)
    assert pick(native_bf16=None)[0] == lite


def test_vo_run_records_the_model_choice(tmp_path, monkeypatch):
    """run.json's config.inference.model says which checkpoint the default chose and why."""
    import numpy as np

    import vo.inference.backends
    from vo.cli.run import main as vo_run
    from vo.synth import generate

    monkeypatch.setattr(vo.inference.backends, "cpu_supports_bf16", lambda: True)
    monkeypatch.setattr(vo.inference.backends, "cpu_flags", lambda: {"amx_bf16"})
    generate("s", tmp_path, frames=4, size=(64, 32), seed=3)
    rc = vo_run(["s", "--data-root", str(tmp_path), "--size", "64x32", "--no-eval",
                 "--threads", "1", "--out", str(tmp_path / "run")])
    assert rc == 0
    inf = json.loads((tmp_path / "run" / "run.json").read_text())["config"]["inference"]
    assert inf["model"] == "default: the shipped model (a CPU with AMX: native bf16 is its " \
                           "fast path)"
    assert np.load(min((tmp_path / "run" / "depth").glob("*.npy"))).shape == (32, 64)


def test_vo_distill_bad_input_is_one_line_exit_2(tmp_path, capsys):
    assert main(["--teacher", str(tmp_path / "none.safetensors"), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--teacher" in err and "no such file" in err
    assert main(["--teacher", str(SHIPPED_CHECKPOINT), "--out", str(tmp_path / "o"),
                 "--width", "1.0"]) == 2
    assert "--width" in capsys.readouterr().err
    assert main(["--teacher", str(SHIPPED_CHECKPOINT), "--out", str(tmp_path / "o"),
                 "--synth-root", str(tmp_path)]) == 2
    assert "--synth-root" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_vo_distill_trains_resumes_and_exports(tmp_path):
    """Two steps on a tiny synthetic train sequence, resumed to three; the export loads as a
    half-width model; a different --width on the same --out is refused."""
    from vo.method.checkpoint import load_model
    from vo.synth import generate

    generate("train1", tmp_path / "synth", frames=3, size=(64, 32), seed=5)
    out = tmp_path / "run"
    common = ["--teacher", str(SHIPPED_CHECKPOINT), "--out", str(out), "--synth-root",
              str(tmp_path / "synth"), "--batch", "1", "--log-every", "1", "--ckpt-every", "1",
              "--threads", "1"]
    assert main([*common, "--steps", "2"]) == 0
    assert len((out / "log.jsonl").read_text().splitlines()) == 2
    assert main([*common, "--steps", "3"]) == 0
    lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3]
    model, cfg, info = load_model(out / "student.safetensors")
    assert model.config.depth_width == 0.5 and info["step"] == 3
    assert cfg["distill"]["frames"] == {"synth": 3, "real": 0}
    assert main([*common, "--steps", "3", "--width", "0.25"]) == 2


def test_vo_distill_init_continues_a_student_and_freeze_bn_keeps_its_statistics(tmp_path):
    """--init starts from an exported student (its depth net exactly, not the pruned teacher);
    --freeze-bn trains with the running statistics, so they stay the initial ones; an --init of
    another width and a missing --init file are one-line errors."""
    from vo.method.checkpoint import load_model
    from vo.synth import generate
    from vo.training.distill import _init_from

    generate("train1", tmp_path / "synth", frames=3, size=(64, 32), seed=5)
    common = ["--teacher", str(SHIPPED_CHECKPOINT), "--synth-root", str(tmp_path / "synth"),
              "--batch", "1", "--threads", "1"]
    assert main([*common, "--out", str(tmp_path / "a"), "--steps", "2"]) == 0
    first, _, _ = load_model(tmp_path / "a" / "student.safetensors")
    teacher, _, _ = load_model(SHIPPED_CHECKPOINT)
    fresh = student_model(teacher, 0.5)
    _init_from(fresh, tmp_path / "a" / "student.safetensors", 0.5)
    for k, v in first.depth_net.state_dict().items():
        assert torch.equal(fresh.depth_net.state_dict()[k].float(), v.float()), k
    assert main([*common, "--out", str(tmp_path / "b"), "--steps", "2", "--freeze-bn",
                 "--init", str(tmp_path / "a" / "student.safetensors")]) == 0
    second, cfg, _ = load_model(tmp_path / "b" / "student.safetensors")
    assert cfg["distill"]["freeze_bn"] is True and cfg["distill"]["init"] == "student.safetensors"
    bn = [k for k in first.depth_net.state_dict() if k.endswith("running_mean")]
    assert bn
    for k in bn:  # frozen: the statistics are the initial student's (up to the fp16 export)
        assert torch.allclose(second.depth_net.state_dict()[k], first.depth_net.state_dict()[k])
    assert any(not torch.equal(second.depth_net.state_dict()[k], first.depth_net.state_dict()[k])
               for k in first.depth_net.state_dict() if k.endswith("conv1.weight"))
    assert main([*common, "--out", str(tmp_path / "c"), "--init", str(tmp_path / "none")]) == 2
    assert main([*common, "--out", str(tmp_path / "d"), "--width", "0.25", "--steps", "1",
                 "--init", str(tmp_path / "a" / "student.safetensors")]) == 2
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


def test_a_slim_decoder_student_keeps_the_teachers_encoder_exactly():
    """Width 1 with a decoder width: the encoder is the teacher's (weights and output), the
    decoder has the narrower filters, and a teacher whose dropped decoder channels are zero
    computes exactly what that student computes; the config says so and round-trips, and is
    absent where unset (every older file reads as before)."""
    torch.manual_seed(0)
    teacher = DepthNet(scales=4, activation="elu", initial_disparity=0.1)
    g = torch.Generator().manual_seed(1)
    slim = DepthNet(width=1.0, decoder_width=0.5)
    assert slim.encoder.channels == (64, 64, 128, 256, 512)
    assert slim.filters == (8, 16, 32, 64, 128)
    with torch.no_grad():
        for tu, su in zip(teacher.upconvs, slim.upconvs, strict=True):
            m = torch.zeros(tu[0].out_channels, dtype=torch.bool)
            m[torch.randperm(len(m), generator=g)[:su[0].out_channels]] = True
            tu[0].weight.data[:, ~m] = 0
            tu[0].bias.data[~m] = 0
        for ti, si in zip(teacher.iconvs, slim.iconvs, strict=True):
            m = torch.zeros(ti[0].out_channels, dtype=torch.bool)
            m[torch.randperm(len(m), generator=g)[:si[0].out_channels]] = True
            ti[0].weight.data[~m] = 0
            ti[0].bias.data[~m] = 0
    teacher.eval()
    student = prune_depth_net(teacher, 1.0, decoder_width=0.5).eval()
    for k, v in teacher.encoder.state_dict().items():
        assert torch.equal(student.encoder.state_dict()[k], v), k
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        for t, s in zip(teacher(x), student(x), strict=True):
            torch.testing.assert_close(s, t, rtol=1e-4, atol=1e-5)
        feats = teacher.encoder(teacher.normalise(x))
        for a, b in zip(student.decode(feats, x.shape[-2:]), student(x), strict=True):
            torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="one of them below 1"):
        prune_depth_net(teacher, 1.0)
    with pytest.raises(ConfigError, match="depth_decoder_width"):
        ModelConfig(depth_decoder_width=0.0)
    assert "depth_decoder_width" not in ModelConfig().to_dict()
    cfg = ModelConfig(depth_decoder_width=0.5)
    assert ModelConfig.from_dict(cfg.to_dict()).depth_decoder_width == 0.5
    assert Struct2Depth(cfg).depth_net.filters == (8, 16, 32, 64, 128)


def test_vo_distill_slim_decoder_trains_only_the_decoder(tmp_path):
    """--width 1 --decoder-width 0.5: the export has the teacher's encoder unchanged (frozen,
    batch norm statistics included) and a trained decoder; a bad --decoder-width is a
    one-line error, exit 2."""
    from vo.method.checkpoint import load_model
    from vo.synth import generate

    generate("train1", tmp_path / "synth", frames=3, size=(64, 32), seed=5)
    common = ["--teacher", str(SHIPPED_CHECKPOINT), "--synth-root", str(tmp_path / "synth"),
              "--batch", "1", "--threads", "1", "--width", "1"]
    out = tmp_path / "dec"
    assert main([*common, "--out", str(out), "--steps", "2", "--decoder-width", "0.5",
                 "--lr", "0.05"]) == 0
    model, cfg, _ = load_model(out / "student.safetensors")
    teacher, _, _ = load_model(SHIPPED_CHECKPOINT)
    assert model.config.depth_width == 1.0 and model.config.depth_decoder_width == 0.5
    assert cfg["distill"]["decoder_width"] == 0.5
    for k, v in teacher.depth_net.encoder.state_dict().items():  # int8 storage, re-quantised
        torch.testing.assert_close(model.depth_net.encoder.state_dict()[k].float(), v.float(),
                                   rtol=1e-6, atol=0, msg=k)
    assert (out / "student.safetensors").stat().st_size < 20e6  # int8 weights, as shipped
    pruned = prune_depth_net(teacher.depth_net.float(), 1.0, 0.5).state_dict()
    moved = torch.cat([(v.float() - pruned[k]).abs().reshape(-1)  # Adam: ~lr a step, each
                       for k, v in model.depth_net.state_dict().items()
                       if k.startswith(("upconvs.", "iconvs.")) and k.endswith("weight")])
    assert float(moved.median()) > 1e-3  # the decoder trained (int8 storage moves < 4e-4)
    assert main([*common, "--out", str(tmp_path / "bad"), "--decoder-width", "1.5"]) == 2
    assert not (tmp_path / "bad").exists()


def test_vo_distill_stop_at_stops_within_the_longer_schedule(tmp_path):
    """--stop-at N: training stops (and exports) at step N while the learning rate follows the
    --steps schedule; an N beyond --steps is a one-line error, exit 2."""
    from vo.method.checkpoint import load_model
    from vo.synth import generate
    from vo.training.distill import _lr

    generate("train1", tmp_path / "synth", frames=3, size=(64, 32), seed=5)
    common = ["--teacher", str(SHIPPED_CHECKPOINT), "--synth-root", str(tmp_path / "synth"),
              "--batch", "1", "--threads", "1", "--log-every", "30", "--ckpt-every", "60",
              "--lr", "1e-3"]
    out = tmp_path / "s"
    assert main([*common, "--out", str(out), "--steps", "200", "--stop-at", "60"]) == 0
    lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [30, 60]
    # past the 50 warm-up steps: the 200-step cosine's rate, not the end of a 60-step one's
    assert lines[-1]["lr"] == pytest.approx(_lr(59, 200, 1e-3))
    assert _lr(59, 60, 1e-3) < 0.5 * _lr(59, 200, 1e-3)
    assert load_model(out / "student.safetensors")[2]["step"] == 60
    assert main([*common, "--out", str(tmp_path / "t"), "--steps", "2", "--stop-at", "3"]) == 2
    assert not (tmp_path / "t").exists()
