"""Issue 25: the int8 depth recipe (vo.inference.int8.INT8_RECIPE) — the encoder in int8, the
decoder in float32, the image's full range at the first convolution — stays within tolerance of
fp32 where the old one (everything int8) was not, and its cache files never mix with the old's.

Tolerances: on this small random net (64x32, the depth mean-normalised) the recipe's depth is
~3-5e-5 mean |log ratio| off ONNX Runtime fp32's (AVX-512 VNNI kernels), the old recipe's
~2.4-2.9e-3. The bound, 5e-4, is 10x the recipe's figure, so other CPUs' int8 kernels (AVX2's
u8s8 products saturate at int16, VNNI's do not) pass, and 5x below the old recipe's, so
quantising the decoder again fails it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.test_fast_inference import H, W, _frames, _model

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from vo.inference import backends, int8
from vo.inference.backends import InferenceModel, export_model_onnx, import_onnxruntime
from vo.inference.int8 import quantize_depth_int8

TOL = 5e-4
OLD = {"only": None, "input_range": False}  # the recipe before issue 25


def _depth(path: Path, x: torch.Tensor) -> np.ndarray:
    ort = import_onnxruntime()
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return sess.run(["depth"], {"images": x.numpy()})[0].astype(np.float64)


def _dev(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(np.log(a / b)).mean())


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("int8")
    export_model_onnx(_model(), d, (W, H))
    return d


def test_recipe_is_within_tolerance_where_all_int8_is_not(exported):
    x, cal = _frames(4, 5), _frames(4, 9)
    ref = _depth(exported / "depth.onnx", x)
    quantize_depth_int8(exported / "depth.onnx", exported / "new.onnx", cal)
    quantize_depth_int8(exported / "depth.onnx", exported / "old.onnx", cal, OLD)
    new, old = _dev(_depth(exported / "new.onnx", x), ref), _dev(_depth(exported / "old.onnx", x),
                                                                 ref)
    assert new < TOL, new
    assert old > 4 * TOL, old  # the net is one on which the recipe matters


def test_frames_brighter_than_the_calibration_are_not_clipped(exported):
    """Ranges calibrated on dark frames, depth of bright ones: the first convolution's input
    range is the image's, not the calibration frames' (KITTI 04's brightest pixels were clipped: 2e-2)."""
    dark, bright = 0.4 * _frames(4, 9), 0.6 + 0.4 * _frames(4, 5)
    ref = _depth(exported / "depth.onnx", bright)
    quantize_depth_int8(exported / "depth.onnx", exported / "dark.onnx", dark)
    quantize_depth_int8(exported / "depth.onnx", exported / "dark_cal.onnx", dark,
                        {"input_range": False})
    assert _dev(_depth(exported / "dark.onnx", bright), ref) < TOL
    assert _dev(_depth(exported / "dark_cal.onnx", bright), ref) > 4 * TOL


def test_only_the_encoder_is_quantised(exported):
    import onnx

    quantize_depth_int8(exported / "depth.onnx", exported / "q.onnx", _frames(4, 9))
    g = onnx.load(str(exported / "q.onnx")).graph
    made_by = {o: n for n in g.node for o in n.output}
    floats = {t.name for t in g.initializer if t.data_type == onnx.TensorProto.FLOAT}
    convs = [n for n in g.node if n.op_type in ("Conv", "ConvTranspose")]
    enc = [n for n in convs if "/encoder/" in n.name]
    dec = [n for n in convs if "/encoder/" not in n.name]
    assert len(enc) == 20 and len(dec) == 14  # ResNet-18's convolutions; the decoder's
    for n in enc:  # weights dequantised from int8
        assert made_by[n.input[1]].op_type == "DequantizeLinear", n.name
    for n in dec:  # float32 weights, no quantised input
        assert n.input[1] in floats, n.name


def test_the_recipe_is_part_of_the_cache_key(tmp_path, monkeypatch):
    model, cal = _model(), _frames(4, 9)
    a = InferenceModel(model, "onnx", "int8", onnx_dir=tmp_path, size=(W, H), calibration=cal)
    monkeypatch.setattr(int8, "INT8_RECIPE", {**int8.INT8_RECIPE, **OLD})
    b = InferenceModel(model, "onnx", "int8", onnx_dir=tmp_path, size=(W, H), calibration=cal)
    fa, fb = Path(a.onnx_files["depth"]), Path(b.onnx_files["depth"])
    assert fa != fb and fa.is_file() and fb.is_file()  # the old recipe's file is its own
    x = _frames(2, 5)
    ref = _depth(fa.parent / "depth.onnx", x)
    assert _dev(a.predict_depth(x).numpy(), ref) < TOL < _dev(b.predict_depth(x).numpy(), ref)


@pytest.fixture(scope="module")
def shipped():
    from vo.inference.lite import SHIPPED_CHECKPOINT
    from vo.method.checkpoint import load_model

    return load_model(SHIPPED_CHECKPOINT)[0].eval()


@pytest.mark.parametrize("case, want, why", [
    ("gated", ("onnx", "int8"), "encoder in int8"),
    ("no vnni", ("onnx", "fp32"), "no VNNI"),
    ("other size", ("onnx", "fp32"), "416x128 only"),
    ("other weights", ("onnx", "fp32"), "416x128 only"),
    ("other recipe", ("onnx", "fp32"), "recipe"),
    ("gate failed", ("onnx", "fp32"), "did not pass"),
    ("flags", ("onnx", "fp32"), "flags"),
])
def test_the_default_is_int8_only_where_its_gate_and_timing_hold(monkeypatch, shipped, case,
                                                                 want, why):
    """vo-run's default on a CPU without native bf16 (baseline mode) is the int8 depth net for
    the weights, size and recipe its gate passed with, on a CPU with the VNNI kernels it was
    timed faster with; else ONNX Runtime fp32, and ``chosen`` says why not int8."""
    from vo.cli.run import build_parser, resolve_inference

    monkeypatch.setattr(backends, "cpu_supports_bf16", lambda: False)
    vnni = case != "no vnni"
    monkeypatch.setattr(backends, "cpu_flags",
                        lambda: {"avx2", "fma"} | ({"avx512_vnni"} if vnni else set()))
    if case == "other recipe":
        monkeypatch.setattr(int8, "INT8_RECIPE", {**int8.INT8_RECIPE, **OLD})
    if case == "gate failed":
        for gates in backends.INT8_GATES_BY_POSE.values():  # figures beyond their thresholds
            for key, gate in gates.items():
                monkeypatch.setitem(gates, key, replace(gate, figures=dict.fromkeys(
                    gate.figures, 0.5)))
    model = _model() if case == "other weights" else shipped
    size = (208, 64) if case == "other size" else (416, 128)
    flags = ["--backend", "onnx", "--precision", "fp32"] if case == "flags" else []
    args = build_parser().parse_args(["s", *flags])
    backend, precision, chosen = resolve_inference(args, "cpu", model, size)
    assert (backend, precision) == want and why in chosen, chosen
    assert resolve_inference(args, "cuda", model, size)[:2] == (
        ("onnx", "fp32") if flags else ("torch", "fp32"))


def test_the_thin_input_split_is_exact_in_fp32(exported, tmp_path):
    """split_thin_concat_inputs (measured by bench_int8.py; not in the recipe) convolves the
    decoder's 1-channel disparity inputs apart: the same depth in fp32, up to rounding."""
    import onnx
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from vo.inference.int8 import split_thin_concat_inputs

    quant_pre_process(str(exported / "depth.onnx"), str(tmp_path / "pre.onnx"))
    model = onnx.load(str(tmp_path / "pre.onnx"))
    thin = split_thin_concat_inputs(model)
    assert len(thin) == 3  # the levels that take an upsampled coarser disparity
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp_path / "split.onnx"))
    x = _frames(2, 5)
    ref = _depth(exported / "depth.onnx", x)
    np.testing.assert_allclose(_depth(tmp_path / "split.onnx", x), ref, rtol=1e-4)
    assert split_thin_concat_inputs(model) == []  # nothing left to split
