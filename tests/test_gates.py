"""The accuracy gates behind vo-run's defaults: each record is tied to the shipped file it was
measured on (its SHA-256, and for int8 the weights' state key), and ``passed`` is computed from
the figures and thresholds, so a figure beyond its threshold turns the default back to the
shipped model / ONNX Runtime fp32."""

from __future__ import annotations

import math
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from rundir.outputs import sha256_file
from vo.inference import backends, lite
from vo.inference.gates import Gate
from vo.inference.lite import (
    LITE_GATES,
    SHIPPED_CHECKPOINT,
    CheckpointRequest,
    choose_checkpoint,
)

CKPTS = lite.CHECKPOINTS
ALL_GATES = [(f"lite {pose}", g) for pose, g in LITE_GATES.items()] + \
    [(f"lite {pose} metric", g) for pose, g in lite.LITE_METRIC_GATES.items()] + \
    [(f"int8 {pose} {key}", g) for pose, gates in backends.INT8_GATES_BY_POSE.items()
     for key, g in gates.items()]


@pytest.mark.parametrize("name,gate", ALL_GATES, ids=[n for n, _ in ALL_GATES])
def test_each_gate_names_a_shipped_file_with_its_sha256(name, gate):
    """The file a gate was measured on is shipped, and is byte for byte that file: a re-export
    of the checkpoint without a new measurement fails here."""
    assert gate.weights, name
    path = CKPTS / gate.weights
    assert path.is_file(), f"{name}: {path} is not shipped"
    assert gate.sha256 == sha256_file(path), f"{name}: {path.name} is not the file gated"
    assert gate.matches(path)


def test_every_gated_checkpoint_under_checkpoints_has_its_gate():
    """Every shipped checkpoint is the one its gates name (the teacher: int8; the student: its
    --pose gates and int8)."""
    named = {g.weights for _, g in ALL_GATES}
    shipped = {p.name for p in CKPTS.glob("*.safetensors")}
    assert named <= shipped
    assert {SHIPPED_CHECKPOINT.name, lite.LITE_CHECKPOINT.name} <= named


@pytest.mark.parametrize("pose,key", [(p, k) for p, g in backends.INT8_GATES_BY_POSE.items()
                                      for k in sorted(g)])
def test_int8_gates_key_the_weights_they_name(pose, key):
    """An int8 gate is looked up by the state key of the weights and size; the file it names
    loads to exactly those weights."""
    from vo.method.checkpoint import load_model

    gate = backends.INT8_GATES_BY_POSE[pose][key]
    model = load_model(CKPTS / gate.weights)[0]
    size = tuple(int(v) for v in key.rsplit("-", 1)[1].split("x"))
    assert backends._state_key(model, size) == key
    assert backends.int8_gate(model, size, pose) is gate


def test_a_changed_file_parts_from_its_gate(tmp_path):
    """One byte changed in a copy of the student: the gate no longer matches it, and the
    chooser keeps the shipped model for that file."""
    copy = tmp_path / lite.LITE_CHECKPOINT.name
    shutil.copyfile(lite.LITE_CHECKPOINT, copy)
    gate = LITE_GATES["net"]
    assert gate.matches(copy)
    data = bytearray(copy.read_bytes())
    data[-1] ^= 1
    copy.write_bytes(bytes(data))
    assert not gate.matches(copy)
    path, why = choose_checkpoint(None, CheckpointRequest(mode="baseline", device="cpu",
                                                          native_bf16=False, pose="net"),
                                  lite=copy)
    assert path == SHIPPED_CHECKPOINT and "SHA-256 differs" in why


def test_passed_is_computed_from_figures_and_thresholds():
    g = Gate(figures={"a": 0.009, "b": -0.004}, thresholds={"a": 0.01, "b": (-0.01, 0.01)})
    assert g.passed and g.failing() == []
    assert not replace(g, figures={"a": 0.011, "b": 0.0}).passed  # beyond an upper bound
    assert not replace(g, figures={"a": 0.0, "b": -0.02}).passed  # below a two-sided one
    assert not replace(g, figures={"a": 0.0, "b": 0.02}).passed  # above it
    assert replace(g, figures={"a": 0.0}).failing() == ["b not measured"]
    assert not replace(g, figures={"a": math.nan, "b": 0.0}).passed
    assert not Gate(figures={"a": 0.0}, thresholds={}).passed  # gates nothing
    assert "passed" not in set(Gate.__dataclass_fields__)  # never typed by hand
    assert replace(g, figures={"a": 0.02, "b": 0.0}).failing() == ["a +2.0% (gate +1%)"]
    assert replace(g, figures={"a": 0.0, "b": -0.02}).failing() == ["b -2.0% (gate +-1%)"]
    assert g.thresholds_text() == "a within +1%, b within +-1%"


@pytest.mark.parametrize("name,gate", ALL_GATES, ids=[n for n, _ in ALL_GATES])
def test_shipped_gates_hold_a_threshold_for_each_gated_figure(name, gate):
    """Each record's ``passed`` comes from its own figures: every threshold has its figure."""
    assert gate.thresholds, name
    assert set(gate.thresholds) <= set(gate.figures), name
    assert gate.passed == (not gate.failing())


def _choose(**kw):
    """:func:`choose_checkpoint` without ``--checkpoint``, the request's fields as keywords."""
    return choose_checkpoint(None, CheckpointRequest(**kw))


def _beyond(gate: Gate) -> Gate:
    """``gate`` with its first gated figure pushed past its threshold."""
    name, bound = next(iter(gate.thresholds.items()))
    high = bound[1] if isinstance(bound, tuple) else bound
    return replace(gate, figures={**gate.figures, name: high + 0.01})


@pytest.mark.parametrize("pose", ["net", "geometric"])
def test_a_figure_beyond_its_threshold_keeps_the_shipped_model(monkeypatch, pose):
    """The student is the default for a --pose only while that pose's gate passes; a figure past
    its threshold turns the default back to the shipped model, and the reason says so."""
    passing = Gate(figures=dict.fromkeys(LITE_GATES[pose].thresholds, 0.0),
                   thresholds=LITE_GATES[pose].thresholds,
                   sha256=sha256_file(lite.LITE_CHECKPOINT), weights=lite.LITE_CHECKPOINT.name)
    kw = {"mode": "baseline", "device": "cpu", "native_bf16": False, "pose": pose}
    monkeypatch.setitem(LITE_GATES, pose, passing)
    path, why = _choose(**kw)
    assert path == lite.LITE_CHECKPOINT and f"--pose {pose}" in why, why
    monkeypatch.setitem(LITE_GATES, pose, _beyond(passing))
    path, why = _choose(**kw)
    assert path == SHIPPED_CHECKPOINT, why
    assert "did not pass" in why and f"--pose {pose}" in why and "failing" in why, why


def test_each_pose_is_decided_by_its_own_gate(monkeypatch):
    """A failing geometric gate does not touch --pose net's choice, and the other way round."""
    kw = {"mode": "baseline", "device": "cpu", "native_bf16": False}
    good = {p: Gate(figures=dict.fromkeys(g.thresholds, 0.0), thresholds=g.thresholds,
                    sha256=sha256_file(lite.LITE_CHECKPOINT)) for p, g in LITE_GATES.items()}
    monkeypatch.setitem(LITE_GATES, "net", good["net"])
    monkeypatch.setitem(LITE_GATES, "geometric", _beyond(good["geometric"]))
    assert _choose(pose="net", **kw)[0] == lite.LITE_CHECKPOINT
    assert _choose(pose="geometric", **kw)[0] == SHIPPED_CHECKPOINT
    monkeypatch.setitem(LITE_GATES, "net", _beyond(good["net"]))
    monkeypatch.setitem(LITE_GATES, "geometric", good["geometric"])
    assert _choose(pose="net", **kw)[0] == SHIPPED_CHECKPOINT
    assert _choose(pose="geometric", **kw)[0] == lite.LITE_CHECKPOINT
    monkeypatch.delitem(LITE_GATES, "geometric")
    path, why = _choose(pose="geometric", **kw)
    assert path == SHIPPED_CHECKPOINT and "no gate for --pose geometric" in why


def test_a_metric_run_adds_the_metric_gate_of_its_pose(monkeypatch):
    """--camera-height with --pose net: the student only where the net gate and its metric
    gate (the path length in metres) both passed; the reason names the one that did not."""
    kw = {"mode": "baseline", "device": "cpu", "native_bf16": False, "pose": "net"}
    sha = sha256_file(lite.LITE_CHECKPOINT)
    good = {k: Gate(figures=dict.fromkeys(g.thresholds, 0.0), thresholds=g.thresholds,
                    sha256=sha) for k, g in (("net", LITE_GATES["net"]),
                                             ("metric", lite.LITE_METRIC_GATES["net"]))}
    monkeypatch.setitem(LITE_GATES, "net", good["net"])
    monkeypatch.setitem(lite.LITE_METRIC_GATES, "net", good["metric"])
    path, why = _choose(metric=True, **kw)
    assert path == lite.LITE_CHECKPOINT and "--pose net --camera-height" in why, why
    monkeypatch.setitem(lite.LITE_METRIC_GATES, "net", _beyond(good["metric"]))
    path, why = _choose(metric=True, **kw)
    assert path == SHIPPED_CHECKPOINT and "--pose net --camera-height validation gate" in why
    assert _choose(metric=False, **kw)[0] == lite.LITE_CHECKPOINT
    monkeypatch.setitem(lite.LITE_METRIC_GATES, "net", replace(good["metric"], sha256="0" * 64))
    path, why = _choose(metric=True, **kw)
    assert path == SHIPPED_CHECKPOINT and "--camera-height gate: its SHA-256 differs" in why


def test_the_shipped_choice_follows_the_recorded_gates():
    """With the records as shipped: the student for each --pose exactly where its gate
    passed."""
    kw = {"mode": "baseline", "device": "cpu", "native_bf16": False}
    for pose, gate in LITE_GATES.items():
        for metric in (False, True):
            extra = lite.LITE_METRIC_GATES.get(pose) if metric else None
            student = gate.passed and (extra is None or extra.passed)
            path, why = _choose(pose=pose, metric=metric, **kw)
            assert path == (lite.LITE_CHECKPOINT if student else SHIPPED_CHECKPOINT), why


def test_int8_default_follows_its_computed_gate(monkeypatch):
    """A figure beyond its threshold in the int8 gate of the weights refuses the int8 default,
    naming the figure."""
    from vo.method.checkpoint import load_model

    model = load_model(SHIPPED_CHECKPOINT)[0]
    monkeypatch.setattr(backends, "cpu_flags", lambda: {"avx2", "avx512_vnni"})
    assert backends.int8_default_refused(model, (416, 128)) is None
    key = backends._state_key(model, (416, 128))
    monkeypatch.setitem(backends.INT8_GATES, key, _beyond(backends.INT8_GATES[key]))
    refused = backends.int8_default_refused(model, (416, 128))
    assert refused and "did not pass" in refused and "failing" in refused


@pytest.mark.parametrize("pose", ["net", "geometric"])
@pytest.mark.parametrize("metric", [False, True])
def test_vo_run_asks_for_the_gate_of_its_pose(monkeypatch, pose, metric):
    """vo-run's checkpoint choice passes its --pose and whether it runs in metres: the
    recorded gates of that pose decide."""
    from vo.cli.run import _load_checkpoint, build_parser

    monkeypatch.setattr(backends, "cpu_supports_bf16", lambda: False)
    args = build_parser().parse_args(["s", "--pose", pose,
                                      *(["--camera-height", "1.65"] if metric else [])])
    ckpt, *_rest, why = _load_checkpoint(args, "cpu")
    extra = lite.LITE_METRIC_GATES.get(pose) if metric else None
    student = LITE_GATES[pose].passed and (extra is None or extra.passed)
    assert Path(ckpt) == (lite.LITE_CHECKPOINT if student else SHIPPED_CHECKPOINT), why
    assert f"--pose {pose}" in why, why


def test_bench_lite_names_the_records_figures_and_uses_its_thresholds(capsys):
    """bench_lite's verdict is LITE_GATE's thresholds applied to its rows, under the names the
    record holds."""
    from bench.bench_lite import GATE_NAMES, student_gate

    assert set(GATE_NAMES.values()) == set(LITE_GATES["net"].thresholds)
    teacher = dict.fromkeys(GATE_NAMES, 0.1) | {"kitti 07 ate5": 0.1}
    ok = student_gate({"teacher": teacher, "student": {**teacher, "kitti 04 ate5": 0.1015,
                                                       "kitti 07 ate5": 0.5}})
    assert ok["passed"] and ok["figures"]["04 5-frame ATE"] == pytest.approx(0.015)
    bad = student_gate({"teacher": teacher, "student": {**teacher, "kitti 04 ate5": 0.1025}})
    assert not bad["passed"] and "FAIL: 04 5-frame ATE" in capsys.readouterr().out


def test_bench_lite_geometric_records_the_worst_path():
    """Each geometric gate figure is the worse of the paths measured: the largest 5-frame ATE
    ratio, the path-length ratio farthest from 1; named as the record's thresholds."""
    from bench.bench_lite_geometric import gate_figures

    rows = [{"clip": c, "config": cfg, "ate5_rel": a, "path_rel": p}
            for c in ("04", "06", "01")
            for cfg, a, p in (("onnx/int8", 0.01, -0.008), ("onnx/fp32", 0.02, 0.005))]
    figs = gate_figures(rows)
    assert set(figs) == set(lite.LITE_GEOMETRIC_THRESHOLDS)
    assert figs["04 5-frame ATE"] == 0.02 and figs["06 path length"] == -0.008
    gate = Gate(figures=figs, thresholds=lite.LITE_GEOMETRIC_THRESHOLDS)
    assert gate.passed
    rows[0]["path_rel"] = -0.011
    assert not replace(gate, figures=gate_figures(rows)).passed


def test_int8_default_is_decided_by_the_gate_of_the_pose(monkeypatch):
    """The int8 depth net is the default for a --pose only where that pose's int8 gate passed
    (the teacher's did under --pose geometric, the student's did not); the reason says so."""
    pytest.importorskip("onnxruntime")
    from vo.cli.run import build_parser, resolve_inference
    from vo.method.checkpoint import load_model

    monkeypatch.setattr(backends, "cpu_flags", lambda: {"avx2", "avx512_vnni"})
    monkeypatch.setattr(backends, "cpu_supports_bf16", lambda: False)
    for ckpt in (SHIPPED_CHECKPOINT, lite.LITE_CHECKPOINT):
        model = load_model(ckpt)[0]
        for pose, gates in backends.INT8_GATES_BY_POSE.items():
            gate = gates[backends._state_key(model, (416, 128))]
            args = build_parser().parse_args(["s", "--pose", pose])
            backend, precision, why = resolve_inference(args, "cpu", model, (416, 128))
            assert (backend, precision) == ("onnx", "int8" if gate.passed else "fp32"), why
            assert f"--pose {pose}" in why, why
    model = load_model(SHIPPED_CHECKPOINT)[0]
    key = backends._state_key(model, (416, 128))
    monkeypatch.setitem(backends.INT8_GEOMETRIC_GATES, key,
                        _beyond(backends.INT8_GEOMETRIC_GATES[key]))
    args = build_parser().parse_args(["s", "--pose", "geometric"])
    backend, precision, why = resolve_inference(args, "cpu", model, (416, 128))
    assert (backend, precision) == ("onnx", "fp32") and "did not pass" in why, why
    assert resolve_inference(build_parser().parse_args(["s", "--pose", "net"]), "cpu", model,
                             (416, 128))[:2] == ("onnx", "int8")


def test_bench_lite_geometric_int8_figures_are_each_model_against_its_fp32():
    from bench.bench_lite_geometric import int8_figures

    def run(ate5, path_m):
        return {"ate5": ate5, "path_m": path_m}

    rows = [{"clip": "04", "config": "onnx/int8", "teacher": run(0.0102, 99.0),
             "student": run(0.0105, 100.0)},
            {"clip": "04", "config": "onnx/fp32", "teacher": run(0.0100, 100.0),
             "student": run(0.0100, 100.0)}]
    figs = int8_figures(rows)
    assert figs["teacher"] == {"04 5-frame ATE": 0.02, "04 path length": -0.01}
    assert figs["student"] == {"04 5-frame ATE": 0.05, "04 path length": 0.0}
    assert int8_figures(rows[:1]) == {}  # no fp32 run: nothing to compare against
