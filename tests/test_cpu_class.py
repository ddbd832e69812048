"""vo-run's default inference path by CPU class (vo.inference.backends.cpu_class): native bf16
is the fast path only with AMX; a CPU with AVX-512 bf16 but no AMX runs what a CPU without
native bf16 runs (ONNX Runtime, int8 with VNNI, the student where its gate covers the --pose),
and run.json says which class and why. No timings are asserted."""

from __future__ import annotations

import json

import pytest

from vo.inference import backends
from vo.inference.lite import (
    LITE_CHECKPOINT,
    LITE_GATES,
    SHIPPED_CHECKPOINT,
    CheckpointRequest,
    choose_checkpoint,
)

CLASSES = {  # flags, native bf16 -> class
    "amx": ({"avx512f", "avx512_bf16", "amx_bf16", "amx_int8", "avx512_vnni"}, True),
    "avx512_bf16": ({"avx512f", "avx512_bf16", "avx512_vnni"}, True),
    "vnni": ({"avx2", "avx_vnni"}, False),
    "avx2": ({"avx2", "fma"}, False),
}


def _cpu(monkeypatch, cls: str) -> None:
    flags, native = CLASSES[cls]
    monkeypatch.setattr(backends, "cpu_flags", lambda: set(flags))
    monkeypatch.setattr(backends, "cpu_supports_bf16", lambda: native)


@pytest.mark.parametrize("cls", sorted(CLASSES))
def test_cpu_class_from_the_flags(monkeypatch, cls):
    _cpu(monkeypatch, cls)
    assert backends.cpu_class() == cls
    assert cls in backends.CPU_CLASSES


@pytest.mark.parametrize("cls, want", [("amx", ("torch", "fp32")),
                                       ("avx512_bf16", ("onnx", "int8")),
                                       ("vnni", ("onnx", "int8")),
                                       ("avx2", ("onnx", "fp32"))])
def test_the_default_path_by_cpu_class(monkeypatch, cls, want):
    """The shipped model's default backend/precision per class (baseline mode, 416x128);
    the reason names what decided it."""
    pytest.importorskip("onnxruntime")
    from vo.cli.run import build_parser, resolve_inference
    from vo.method.checkpoint import load_model

    _cpu(monkeypatch, cls)
    model = load_model(SHIPPED_CHECKPOINT)[0]
    args = build_parser().parse_args(["s"])
    backend, precision, why = resolve_inference(args, "cpu", model, (416, 128))
    assert (backend, precision) == want, why
    text = {"amx": "a CPU with AMX", "avx512_bf16": "native bf16 but no AMX",
            "vnni": "without native bf16", "avx2": "no VNNI"}[cls]
    assert text in why, why


@pytest.mark.parametrize("cls", sorted(CLASSES))
def test_the_student_by_cpu_class_and_pose(monkeypatch, cls):
    """Without AMX the student is the default for each --pose whose gate passed; with AMX the
    shipped model."""
    _cpu(monkeypatch, cls)
    for pose, gate in LITE_GATES.items():
        path, why = choose_checkpoint(None, CheckpointRequest(mode="baseline", device="cpu",
                                                              pose=pose))
        student = cls != "amx" and gate.passed
        assert path == (LITE_CHECKPOINT if student else SHIPPED_CHECKPOINT), (pose, why)
        if cls == "amx":
            assert "AMX" in why


def test_run_json_records_the_class_and_why(tmp_path, monkeypatch):
    """A plain vo-run on a CPU with AVX-512 bf16 and no AMX: ONNX Runtime, and run.json's
    config.inference names the class and why."""
    pytest.importorskip("onnxruntime")
    from vo.cli.run import main as vo_run
    from vo.synth import generate

    _cpu(monkeypatch, "avx512_bf16")
    generate("s", tmp_path, frames=4, size=(64, 32), seed=3)
    assert vo_run(["s", "--data-root", str(tmp_path), "--size", "64x32", "--no-eval",
                   "--threads", "1", "--out", str(tmp_path / "run")]) == 0
    inf = json.loads((tmp_path / "run" / "run.json").read_text())["config"]["inference"]
    assert inf["cpu_class"] == "avx512_bf16" and inf["backend"] == "onnx"
    assert "native bf16 but no AMX" in inf["chosen"], inf["chosen"]
