"""Issue 12: backends and precisions agree with fp32; the pipelined vo-run writes what the serial
loop writes; reader/writer errors reach the caller. No timings are asserted."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vo.data import open_sequence
from vo.inference.backends import BackendError, InferenceModel, cpu_supports_bf16, fold_batchnorm
from vo.inference.engine import run_sequence
from vo.inference.options import InferenceOptions, OutputOptions, RunOptions, ScaleOptions
from vo.inference.pipeline import FrameReader, ThreadedWriter
from vo.method.config import ModelConfig
from vo.method.model import Struct2Depth

W, H = 64, 32


def _model(seed: int = 0) -> Struct2Depth:
    torch.manual_seed(seed)
    model = Struct2Depth(ModelConfig(depth_normalisation="mean", initial_disparity=0.1)).eval()
    with torch.no_grad():  # non-trivial BN statistics, so folding has something to fold
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.8, 1.2)
    return model


def _frames(n: int = 2, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(n, 3, H // 4, W // 4, generator=g)
    return torch.nn.functional.interpolate(base, size=(H, W), mode="bilinear")  # smooth images


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b).abs() / b.abs()).mean())


#: ONNX Runtime fp32 ego-motion against torch (the fixture's model, 64x32): the translations
#: are 0.9e-4..1.6e-4 long and differ by at most 3.8e-7 of their length; the rotations
#: (0.8e-3..1.4e-3 rad) by at most 6e-8 per matrix entry. The tolerances are about ten times
#: those (a 20 % error in a translation, which atol=1e-5 let pass, fails).
EGO_T_RTOL = 5e-6
EGO_R_ATOL = 6e-7
#: int8 depth (encoder in int8, 4 calibration frames) against torch: mean relative difference
#: 3.5e-5 measured; ten times that.
INT8_DEPTH_REL = 4e-4


def assert_ego_motion_close(got: torch.Tensor, want: torch.Tensor,
                            t_rtol: float = EGO_T_RTOL, r_atol: float = EGO_R_ATOL) -> None:
    """``got`` and ``want`` (..., 4, 4): each translation within ``t_rtol`` of its length,
    each rotation matrix entry within ``r_atol`` (radians, for these small rotations)."""
    t_got, t_want = got[..., :3, 3], want[..., :3, 3]
    err = (t_got - t_want).norm(dim=-1) / t_want.norm(dim=-1)
    assert float(err.max()) < t_rtol, f"translation off by {float(err.max()):.2e} of its length"
    r_err = float((got[..., :3, :3] - want[..., :3, :3]).abs().max())
    assert r_err < r_atol, f"rotation off by {r_err:.2e}"
    torch.testing.assert_close(got[..., 3, :], want[..., 3, :], rtol=0, atol=0)


def test_the_ego_motion_tolerance_sees_a_small_translation_error():
    """The absolute atol=1e-5 it replaces let a 6 % error through on these translations (1e-4
    long; 20 % on an entry of 5e-5); this one fails on 0.01 % and on a rotation entry moved by
    1e-6, and passes what it measured."""
    with torch.no_grad():
        want = _model().predict_ego_motion(torch.stack([_frames(3, s) for s in (1, 2)]))
    off = want.clone()
    off[..., :3, 3] *= 1.06
    torch.testing.assert_close(off, want, rtol=1e-3, atol=1e-5)  # what the old bound passed
    for scale, entry in ((1.0001, None), (1.0, 1e-6)):
        off = want.clone()
        off[..., :3, 3] *= scale
        if entry:
            off[..., 0, 1] += entry
        with pytest.raises(AssertionError):
            assert_ego_motion_close(off, want)
    near = want.clone()
    near[..., :3, 3] *= 1 + 4e-7
    assert_ego_motion_close(near, want)


def test_folded_batchnorm_is_exact():
    model = _model()
    x = _frames()
    folded = fold_batchnorm(model.depth_net)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    with torch.no_grad():
        torch.testing.assert_close(folded(x)[0], model.depth_net(x)[0], rtol=1e-4, atol=1e-5)
    fp32 = InferenceModel(model, "torch", "fp32")
    frames = torch.stack([_frames(3, s) for s in (1, 2)])
    with torch.no_grad():
        torch.testing.assert_close(fp32.predict_depth(x), model.predict_depth(x), rtol=1e-4,
                                   atol=1e-5)
        torch.testing.assert_close(fp32.predict_ego_motion(frames),
                                   model.predict_ego_motion(frames), rtol=1e-4, atol=1e-6)
    assert fp32.config is model.config and fp32.static_mask is not None  # the rest: the model's


@pytest.mark.skipif(not cpu_supports_bf16(), reason="this CPU has no native bfloat16")
def test_bf16_is_within_tolerance_of_fp32():
    model = _model()
    x = _frames()
    frames = torch.stack([_frames(3, s) for s in (1, 2)])
    bf16 = InferenceModel(model, "torch", "bf16")
    with torch.no_grad():
        d32, e32 = model.predict_depth(x), model.predict_ego_motion(frames)
    d16, e16 = bf16.predict_depth(x), bf16.predict_ego_motion(frames)
    assert d16.dtype == torch.float32 and e16.dtype == torch.float32
    assert _rel(d16, d32) < 0.02
    assert float((e16[..., :3, 3] - e32[..., :3, 3]).norm()) < 0.02 * float(
        e32[..., :3, 3].norm()) + 1e-5


def test_unsupported_combinations_say_why():
    model = _model()
    with pytest.raises(BackendError, match="onnx"):
        InferenceModel(model, "torch", "int8")
    with pytest.raises(BackendError, match="bf16"):
        InferenceModel(model, "onnx", "bf16", size=(W, H))
    with pytest.raises(BackendError, match="backend"):
        InferenceModel(model, "tensorrt", "fp32")


def test_onnx_fp32_and_int8_agree_with_torch(tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    model = _model()
    x = _frames(2, 5)
    frames = torch.stack([_frames(3, s) for s in (1, 2)])
    with torch.no_grad():
        d32, e32 = model.predict_depth(x), model.predict_ego_motion(frames)
    onnx32 = InferenceModel(model, "onnx", "fp32", onnx_dir=tmp_path, size=(W, H))
    torch.testing.assert_close(onnx32.predict_depth(x), d32, rtol=1e-3, atol=1e-4)
    assert_ego_motion_close(onnx32.predict_ego_motion(frames), e32)
    int8 = InferenceModel(model, "onnx", "int8", onnx_dir=tmp_path, size=(W, H),
                          calibration=_frames(4, 9))
    assert _rel(int8.predict_depth(x), d32) < INT8_DEPTH_REL
    assert_ego_motion_close(int8.predict_ego_motion(frames), e32)  # int8 is the depth's only
    assert int8.assumptions == [] and int8.describe()["int8_calibration"] == "4 frames"
    assert onnx32.describe()["torch_parts"] == ["masked ego-motion", "object motion"]
    # no calibration frames: random tensors, and it says so
    with pytest.warns(UserWarning, match="random frames"):
        blind = InferenceModel(model, "onnx", "int8", onnx_dir=tmp_path, size=(W, H))
    assert any("random frames" in a for a in blind.assumptions)
    assert "random" in blind.describe()["int8_calibration"]


def test_vo_run_onnx_motion_mode_records_what_runs_on_torch(tmp_path, capsys):
    """--backend onnx --mode motion: the masked ego-motion and object motion are torch's;
    vo-run says so on stderr and in run.json (config.inference and assumptions)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    import json

    from tests.test_run import write_coded_sequence
    from vo.cli.run import main

    write_coded_sequence(tmp_path, "m", 5, size=(W, H), masks=True)
    out = tmp_path / "run"
    rc = main(["m", "--data-root", str(tmp_path), "--mode", "motion", "--backend", "onnx",
               "--size", f"{W}x{H}", "--out", str(out), "--no-eval", "--threads", "1"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "vo-run: warning: --backend onnx --mode motion" in err
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["config"]["inference"]["backend"] == "onnx"
    assert "masked ego-motion" in manifest["config"]["inference"]["torch_parts"]
    assert any("run on torch" in a for a in manifest["assumptions"])


def _write_sequence(root: Path, n: int) -> None:
    seq = root / "sequences" / "p"
    (seq / "image_2").mkdir(parents=True)
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (H, W * 2, 3), dtype=np.uint8)
    base = cv2.GaussianBlur(base, (5, 5), 2)
    for i in range(n):
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), base[:, 2 * i:2 * i + W])
    P = f"40 0 {W / 2} 0 0 40 {H / 2} 0 0 0 1 0"
    (seq / "calib.txt").write_text(f"P2: {P}\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(n)))


@pytest.mark.parametrize("batch", [1, 3])
def test_pipeline_writes_what_the_serial_loop_writes(tmp_path, batch):
    _write_sequence(tmp_path, 9)
    seq = open_sequence("p", tmp_path)
    model = InferenceModel(_model(), "torch", "fp32")
    runs = {}
    for pipeline in (False, True):
        runs[pipeline] = run_sequence(seq, model, tmp_path / f"run-{pipeline}",
                                      RunOptions(inference=InferenceOptions(size=(W, H),
                                                                            batch=batch,
                                                                            pipeline=pipeline,
                                                                            read_ahead=2),
                                                 output=OutputOptions(progress=False)))
    files = sorted(p.relative_to(runs[False]) for p in runs[False].rglob("*") if p.is_file())
    assert Path("poses.txt") in files and Path("depth/000008.npy") in files
    assert files == sorted(p.relative_to(runs[True]) for p in runs[True].rglob("*")
                           if p.is_file())
    for f in files:
        if f.name != "run.json":  # timings differ
            assert (runs[False] / f).read_bytes() == (runs[True] / f).read_bytes(), f


def test_reader_order_and_errors():
    seen = []
    reader = FrameReader(lambda j: seen.append(j) or j * 10, range(5), ahead=2)
    assert reader.get(0) == 0 and reader.get(2) == 20  # skipping is fine
    with pytest.raises(RuntimeError, match="after frame"):
        reader.get(1) if reader.get(3) == 30 else None
    reader.close()

    def bad(j):
        if j == 2:
            raise OSError("frame 2 is unreadable")
        return j

    reader = FrameReader(bad, range(5), ahead=1)
    assert reader.get(0) == 0 and reader.get(1) == 1
    with pytest.raises(OSError, match="unreadable"):
        reader.get(2)
    reader.close()


def test_writer_runs_calls_in_order_and_raises_their_errors():
    class Sink:
        def __init__(self):
            self.calls = []

        def add_depth(self, frame, depth):
            if frame < 0:
                raise OSError("disk full")
            self.calls.append(frame)

        def finish(self, manifest):
            return list(self.calls)

        def abort(self):
            self.calls.append("aborted")

    w = ThreadedWriter(Sink(), maxsize=2)
    for j in range(20):
        w.add_depth(j, None)
    assert w.finish({}) == list(range(20))
    w = ThreadedWriter(Sink())
    w.add_depth(-1, None)
    with pytest.raises(OSError, match="disk full"):
        w.flush()
    w.abort()


def _refine_batch():
    K = torch.tensor([[[40.0, 0, W / 2 - 0.5], [0, 40.0, H / 2 - 0.5], [0, 0, 1]]])
    return {"images": torch.stack([_frames(3, 4)]), "K": K,
            "masks": torch.zeros(1, 3, H, W, dtype=torch.int64),
            "instance_classes": torch.full((1, 8), -1, dtype=torch.int64)}


def test_cheaper_refinement_options_adapt_and_restore():
    from vo.inference.frames import TripletPredictor
    from vo.inference.refine import RefineConfig, Refiner, adaptation_batch, finest_scales

    batch = _refine_batch()
    half = adaptation_batch(batch, 0.5)
    assert half["images"].shape == (1, 3, 3, H // 2, W // 2)
    assert half["masks"].shape == (1, 3, H // 2, W // 2) and half["masks"].dtype == torch.int64
    # pixel-centre convention: the principal point at the centre stays at the centre
    assert float(half["K"][0, 0, 2]) == pytest.approx(W / 4 - 0.5)
    assert float(half["K"][0, 0, 0]) == pytest.approx(20.0)
    assert adaptation_batch(batch, 1.0) is batch

    model = _model()
    if cpu_supports_bf16():  # bf16 only inside the networks: geometry and losses see fp32
        from vo.inference.refine import adaptation_networks

        with adaptation_networks(model, 2, bf16=True):
            disps = model.depth_net(batch["images"][:, 1])
            assert len(disps) == 2 and disps[0].dtype == torch.float32
            assert model.ego_net(batch["images"]).dtype == torch.float32
    with finest_scales(model, 1):
        assert len(model.depth_net(batch["images"][:, 1])) == 1
    assert len(model.depth_net(batch["images"][:, 1])) == model.config.scales  # restored

    before = {k: v.clone() for k, v in model.state_dict().items()}
    opts = {"adapt_scale": 0.5, "loss_scales": 1}
    if cpu_supports_bf16():
        opts["adapt_precision"] = "bf16"
    refiner = Refiner(model, RefineConfig(steps=2, **opts))
    pred = refiner.refine_and_predict(batch, TripletPredictor(use_masks=False))
    # every step applied: no non-finite gradient (bf16 ego-net weight gradients were, at
    # random, before that net was kept in float32)
    assert refiner.stats.steps_taken == 2 and refiner.stats.skipped_nonfinite == 0
    assert pred["depth"].shape == (1, 3, 1, H, W)  # predictions at the run's size
    for k, v in model.state_dict().items():  # per-triplet: the trained weights come back
        torch.testing.assert_close(v, before[k])
    # the depth encoder held fixed: decoder and motion nets adapt, the encoder does not, and
    # its parameters are trainable again afterwards
    refiner = Refiner(model, RefineConfig(steps=2, freeze_depth_encoder=True))
    refiner.adapt(batch, 2)
    after = model.state_dict()
    enc = [k for k in before if k.startswith("depth_net.encoder.") and "running" not in k]
    assert enc and all(torch.equal(after[k], before[k]) for k in enc)
    assert any(not torch.equal(after[k], before[k]) for k in before
               if k.startswith(("depth_net.upconvs", "depth_net.iconvs", "depth_net.heads")))
    assert any(not torch.equal(after[k], before[k]) for k in before if k.startswith("ego_net"))
    assert all(p.requires_grad for p in model.depth_net.encoder.parameters())
    refiner.restore()
    with pytest.raises(ValueError, match="adapt_scale"):
        RefineConfig(adapt_scale=0.0)
    with pytest.raises(ValueError, match="adapt_precision"):
        RefineConfig(adapt_precision="fp16")


def test_pipeline_auto_only_with_a_free_core(monkeypatch):
    import os

    import torch

    from vo.inference.pipeline import pipeline_helps

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert pipeline_helps("cpu") is False   # the networks' threads take every core
        assert pipeline_helps("cuda") is True
        torch.set_num_threads(1)
        assert pipeline_helps("cpu") is True
    finally:
        torch.set_num_threads(threads)


class _Eager:
    """TripletPredictor without its ``motion`` hook: Refiner predicts the unrefined triplet
    eagerly, before adapting (the path of any predictor without the hook)."""

    def __init__(self, inner):
        self.inner = inner

    def __call__(self, model, batch):
        return self.inner(model, batch)


@pytest.mark.parametrize("continuous", [False, True])
@pytest.mark.parametrize("branch", ["refined", "small motion", "collapse"])
def test_lazy_unrefined_prediction_equals_the_eager_one(continuous, branch):
    """With the predictor's ``motion`` hook the unrefined triplet is predicted only where a
    guard keeps it, from the weights the triplet started from: the same prediction, weights
    and decisions as predicting it before adapting, in every branch, per-triplet and
    continuous (where the carried-over weights, not the trained ones, are the unrefined)."""
    from vo.inference.frames import TripletPredictor
    from vo.inference.refine import RefineConfig, Refiner

    batch = _refine_batch()
    results = []
    for wrap in (lambda p: p, _Eager):
        model = _model()
        cfg = RefineConfig(steps=2, continuous=continuous, continuous_steps=2, lr=1e-3,
                           min_translation=1e9 if branch == "small motion" else 0.0)
        refiner = Refiner(model, cfg)
        if branch == "collapse":
            refiner.collapsed = lambda *a: True
        pred = wrap(TripletPredictor(use_masks=False))
        refiner.refine_and_predict(batch, pred)  # a first triplet: continuous carries it over
        out = refiner.refine_and_predict(batch, pred)
        state = {k: v.clone() for k, v in model.state_dict().items()}
        results.append((out, state, refiner.stats.to_dict()))
    (lazy, s_lazy, st_lazy), (eager, s_eager, st_eager) = results
    assert lazy["reason"] == eager["reason"] == branch
    assert st_lazy == st_eager
    for key in ("ego", "depth", "disparity", "inverse_depth"):
        torch.testing.assert_close(lazy[key], eager[key], equal_nan=True)
    for k in s_eager:
        torch.testing.assert_close(s_lazy[k], s_eager[k])
    trained = _model().state_dict()
    changed = any(not torch.equal(s_lazy[k], trained[k]) for k in trained)
    # continuous keeps adapted weights unless a collapse reset them; per-triplet never does
    assert changed == (continuous and branch != "collapse")


def test_predictor_depth_slots():
    """Only the asked slots' depth is computed (NaN elsewhere); the middle one is the same as
    from the whole triplet; the middle slot is required."""
    from vo.inference.frames import TripletPredictor

    batch, model = _refine_batch(), _model()
    with torch.no_grad():
        full = TripletPredictor(False)(model, batch)
        mid = TripletPredictor(False).slots((1,))(model, batch)
        ends = TripletPredictor(False).slots((2, 1))(model, batch)
    assert mid["depth"].shape == full["depth"].shape == (1, 3, 1, H, W)
    assert torch.isnan(mid["depth"][:, [0, 2]]).all() and torch.isfinite(mid["depth"][:, 1]).all()
    torch.testing.assert_close(mid["depth"][:, 1], full["depth"][:, 1])
    torch.testing.assert_close(ends["depth"][:, 1:], full["depth"][:, 1:])
    torch.testing.assert_close(mid["disparity"], full["disparity"])
    torch.testing.assert_close(mid["ego"], full["ego"])
    with pytest.raises(ValueError, match="depth_slots"):
        TripletPredictor(False, (0, 2))


@pytest.mark.parametrize("frames", [(0, 5), (1, 7)])
def test_refined_run_writes_every_frames_depth(tmp_path, monkeypatch, frames):
    """A refined run computes frame c +- 1's depth only at its ends: every frame's depth file
    is still written, finite, and equal to what the refined triplet predicted: the first
    frame from the first triplet's slot 0, each centre from its own triplet's slot 1, the last
    frame from the last triplet's slot 2 (scale chain off, so the files are the raw depth)."""
    from tests.test_run import write_coded_sequence
    from vo.inference.refine import RefineConfig, Refiner

    predicted = []  # each triplet's depth (3, H, W) as the refiner returned it, in run order
    original = Refiner.refine_and_predict

    def spy(self, batch, predict):
        out = original(self, batch, predict)
        assert out["refined"], out["reason"]  # the refined weights, not the kept unrefined
        predicted.append(out["depth"][0, :, 0].detach().float().cpu().numpy().copy())
        return out

    monkeypatch.setattr(Refiner, "refine_and_predict", spy)
    write_coded_sequence(tmp_path, "r", 8, size=(W, H))
    out = run_sequence(open_sequence("r", tmp_path), _model(), tmp_path / "run",
                       RunOptions(inference=InferenceOptions(mode="refine", size=(W, H),
                                                             frames=frames,
                                                             refine=RefineConfig(steps=1, min_translation=0.0)),
                                  scale=ScaleOptions(chain="none"),
                                  output=OutputOptions(progress=False)))
    a, b = frames
    assert len(predicted) == b - a - 2  # one triplet per centre a+1 .. b-2
    expected = {a: predicted[0][0], b - 1: predicted[-1][2]}
    expected.update({c: predicted[c - a - 1][1] for c in range(a + 1, b - 1)})
    depth_files = sorted((Path(out) / "depth").glob("*.npy"))
    assert len(depth_files) == b - a
    for k, f in zip(range(a, b), depth_files):
        d = np.load(f)
        assert d.shape == (H, W) and np.isfinite(d).all() and (d > 0).all()
        # the same float32 numbers, stored in the file's dtype (float16): equal bit for bit
        np.testing.assert_array_equal(d, expected[k].astype(d.dtype), err_msg=f.name)


@pytest.mark.parametrize("continuous, native, flags, expected", [
    (True, True, {}, (2, "bf16")),            # continuous: 2 scales, bf16 where native
    (True, False, {}, (2, "fp32")),
    (False, True, {}, (None, "fp32")),        # per-triplet: the paper's 4 scales, fp32
    (True, True, {"refine_loss_scales": 4, "refine_precision": "fp32"}, (4, "fp32")),
    (False, True, {"refine_precision": "bf16"}, (None, "bf16")),
])
def test_refinement_cost_defaults(monkeypatch, continuous, native, flags, expected):
    import argparse

    import vo.inference.backends
    from vo.cli.run import refine_cost_options

    monkeypatch.setattr(vo.inference.backends, "cpu_supports_bf16", lambda: native)
    args = argparse.Namespace(refine_continuous=continuous, refine_loss_scales=None,
                              refine_precision="auto")
    for k, v in flags.items():
        setattr(args, k, v)
    assert refine_cost_options(args, "cpu") == expected
    assert refine_cost_options(args, "cuda")[1] == ("bf16" if flags.get("refine_precision")
                                                    == "bf16" else "fp32")


def test_explicit_bf16_refinement_refused_without_native_bf16(monkeypatch):
    import argparse

    import vo.inference.backends
    from vo.cli.run import refine_cost_options
    from vo.inference.checks import RunError

    monkeypatch.setattr(vo.inference.backends, "cpu_supports_bf16", lambda: False)
    args = argparse.Namespace(refine_continuous=True, refine_loss_scales=None,
                              refine_precision="bf16")
    with pytest.raises(RunError, match="--refine-precision bf16"):
        refine_cost_options(args, "cpu")


@pytest.mark.parametrize("native, mode, flags, want", [
    (False, "baseline", [], ("onnx", "fp32")),
    (True, "baseline", [], ("torch", "fp32")),
    (False, "motion", [], ("torch", "fp32")),
    (False, "refine", [], ("torch", "fp32")),
    (False, "baseline", ["--backend", "torch"], ("torch", "fp32")),
    (False, "baseline", ["--precision", "fp32"], ("torch", "fp32")),
    (False, "baseline", ["--backend", "onnx", "--precision", "int8"], ("onnx", "int8")),
])
def test_default_backend_is_onnx_fp32_only_on_a_cpu_without_native_bf16(monkeypatch, native,
                                                                         mode, flags, want):
    """Issue 25: with neither flag, baseline mode on a CPU without native bf16 runs ONNX
    Runtime fp32 (faster there, fp32's outputs); explicit flags win as before."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    import vo.inference.backends
    from vo.cli.run import build_parser, resolve_inference

    monkeypatch.setattr(vo.inference.backends, "cpu_supports_bf16", lambda: native)
    monkeypatch.setattr(vo.inference.backends, "cpu_flags",  # native: an AMX CPU
                        lambda: {"avx2"} | ({"amx_bf16"} if native else set()))
    args = build_parser().parse_args(["s", "--mode", mode, *flags])
    backend, precision, why = resolve_inference(args, "cpu")
    assert (backend, precision) == want
    assert why == "flags" if flags else why.startswith("default")
    if not flags:  # CUDA keeps torch
        assert resolve_inference(args, "cuda")[:2] == ("torch", "fp32")


def test_vo_run_default_without_native_bf16_records_onnx_and_matches_fp32(tmp_path, monkeypatch):
    """The default on a CPU without native bf16 is recorded in run.json (config.inference:
    backend, precision, chosen) and its depth and poses match an explicit torch fp32 run:
    depth within 1e-3 relative, positions within 6e-5 of the largest step along each axis
    (shipped checkpoint, 64x32, 5 frames)."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    import json

    import vo.inference.backends
    from vo.cli.run import main

    monkeypatch.setattr(vo.inference.backends, "cpu_supports_bf16", lambda: False)
    _write_sequence(tmp_path, 5)
    common = ["p", "--data-root", str(tmp_path), "--size", f"{W}x{H}", "--no-eval",
              "--threads", "1"]
    assert main([*common, "--out", str(tmp_path / "auto")]) == 0
    assert main([*common, "--out", str(tmp_path / "torch"), "--backend", "torch"]) == 0
    runs = {k: json.loads((tmp_path / k / "run.json").read_text())["config"]["inference"]
            for k in ("auto", "torch")}
    assert (runs["auto"]["backend"], runs["auto"]["precision"]) == ("onnx", "fp32")
    assert runs["auto"]["chosen"].startswith("default: ONNX Runtime fp32")
    assert runs["auto"]["cpu_bf16"] is False
    assert (runs["torch"]["backend"], runs["torch"]["chosen"]) == ("torch", "flags")
    depth_files = sorted((tmp_path / "torch" / "depth").glob("*.npy"))
    assert len(depth_files) == 5
    for f in depth_files:
        a, b = np.load(tmp_path / "auto" / "depth" / f.name), np.load(f)
        assert np.abs(a.astype(np.float64) / b - 1).max() < 1e-3, f.name
    pa, pb = (np.loadtxt(tmp_path / k / "poses.txt") for k in ("auto", "torch"))
    # Scaled to the motion: the largest step along x / y / z is 4.3e-5 / 7.6e-5 / 3.1e-3 and
    # the runs differ by at most 5.6e-11 / 2.2e-10 / 1.8e-8 there (6e-6 of the step at most),
    # the rotation entries by 6e-8; the bounds are about ten times those.
    xyz, rot = [3, 7, 11], [0, 1, 2, 4, 5, 6, 8, 9, 10]
    steps = np.abs(np.diff(pb[:, xyz], axis=0)).max(axis=0)
    np.testing.assert_array_less(np.abs(pa - pb)[:, xyz], np.broadcast_to(6e-5 * steps, (len(pb), 3)))
    np.testing.assert_allclose(pa[:, rot], pb[:, rot], rtol=0, atol=6e-7)
