"""The depth net in int8 (``vo-run --precision int8``): the recipe that quantises its ONNX
graph (:data:`INT8_RECIPE`, the encoder only by default), the static quantisation itself on
ONNX Runtime's tools with the calibration frames of the footage being run
(:func:`calibration_frames`), and the recipe's key in the cache file's name. Which CPUs and
models run it by default, and its accuracy gates: :mod:`vo.inference.backends`."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch

from rundir.atomic import atomic_path

__all__ = [
    "INT8_RECIPE",
    "calibration_frames",
    "int8_nodes",
    "int8_recipe_key",
    "quantize_depth_int8",
    "split_thin_concat_inputs",
]

#: How :func:`quantize_depth_int8` quantises the depth graph (its fields, see there): the
#: ResNet encoder int8 (55 % of the arithmetic), the decoder float32, the image's range as the
#: first convolution's (bench/bench_int8.py, issue 25: the whole net in int8 is 4.8e-2 mean
#: |log| off fp32's depth, +14 / +22 % Abs Rel on the gate frames, its error carried by the
#: decoder (the finest level's and the disparity heads' per-tensor uint8 ranges: a disparity
#: of 0.01-0.76 in steps of 3e-3, beside ELU features of -1..25 with std 1); the encoder alone
#: 1.5e-3, +0.1 % Abs Rel). Part of the int8 cache file's name, so a changed recipe never
#: reuses an old file.
INT8_RECIPE = {"method": "minmax", "percentile": None, "activation": "uint8",
               "symmetric": False, "reduce_range": False, "op_types": None, "fp32": [],
               "only": [r"^/depth_net/encoder/"], "split_thin": False, "input_range": True}


def int8_recipe_key(recipe: dict | None = None) -> str:
    """A short hash of ``recipe`` (default :data:`INT8_RECIPE`) for cache file names."""
    import json

    r = {**INT8_RECIPE, **(recipe or {})}
    return hashlib.sha256(json.dumps(r, sort_keys=True).encode()).hexdigest()[:8]


def int8_nodes(graph, patterns: list[str]) -> list[str]:
    """The names of ``graph``'s nodes that match any of the regular expressions ``patterns``
    (``re.search`` on the node name)."""
    import re

    return [n.name for n in graph.node if any(re.search(p, n.name) for p in patterns)]


def split_thin_concat_inputs(model) -> list[str]:
    """Rewrite ``model`` (an ONNX ModelProto with shapes inferred) in place, exactly in real
    arithmetic: every ``Conv(Concat(features..., thin...))`` whose concatenation has 1-channel
    inputs (the decoder's upsampled coarser disparity, 0.01-0.5 beside features in [-1, 25])
    becomes ``Conv(Concat(features...)) + Conv(thin...)``, the convolution's input channels
    split between the two. Returns the names of the thin convolutions, to be kept float32 so
    that the disparity stays out of a per-tensor uint8 range that quantises it in steps of
    ~0.08 (bench_int8.py: measured worse than not splitting, so not in :data:`INT8_RECIPE`).
    Other graphs pass unchanged (an empty list)."""
    g = model.graph
    chans = {v.name: v.type.tensor_type.shape.dim[1].dim_value
             for v in list(g.value_info) + list(g.input)
             if len(v.type.tensor_type.shape.dim) == 4}
    inits = {t.name: t for t in g.initializer}
    users: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            users.setdefault(i, []).append(n)
    thin_convs = []
    for cat in [n for n in g.node if n.op_type == "Concat"]:
        axis = next((a.i for a in cat.attribute if a.name == "axis"), None)
        conv = users.get(cat.output[0], [None])[0]
        ch = [chans.get(i, 0) for i in cat.input]
        if (axis != 1 or len(users[cat.output[0]]) != 1 or conv.op_type != "Conv"
                or conv.input[1] not in inits or min(ch) <= 0 or 1 not in ch
                or set(ch) == {1}
                or any(a.name == "group" and a.i != 1 for a in conv.attribute)):
            continue
        thin_convs.append(_split_conv(g, cat, conv, ch, inits[conv.input[1]]))
        if len(users[conv.input[1]]) == 1:  # the unsplit weights, now unused
            g.initializer.remove(inits[conv.input[1]])
    return thin_convs


def _split_conv(g, cat, conv, ch: list[int], weight) -> str:
    """:func:`split_thin_concat_inputs` of one concatenation ``cat`` (input channels ``ch``)
    and its convolution ``conv``; returns the thin convolution's name."""
    from onnx import helper, numpy_helper

    w = numpy_helper.to_array(weight)
    offs = np.cumsum([0] + ch)
    name, out = conv.name, conv.output[0]
    nodes, ins = [], {}
    for tag, ks in (("wide", [k for k, c in enumerate(ch) if c != 1]),
                    ("thin", [k for k, c in enumerate(ch) if c == 1])):
        part = np.concatenate([w[:, offs[k]:offs[k + 1]] for k in ks], 1)
        g.initializer.append(numpy_helper.from_array(part, f"{name}.w_{tag}"))
        ins[tag] = cat.input[ks[0]]
        if len(ks) > 1:
            ins[tag] = f"{out}_{tag}_in"
            nodes.append(helper.make_node("Concat", [cat.input[k] for k in ks], [ins[tag]],
                                          name=f"{cat.name}_{tag}", axis=1))
    c_wide = helper.make_node("Conv", [ins["wide"], name + ".w_wide", *conv.input[2:]],
                              [out + "_wide"], name=name + "_wide")
    c_thin = helper.make_node("Conv", [ins["thin"], name + ".w_thin"], [out + "_thin"],
                              name=name + "_thin")
    for c in (c_wide, c_thin):
        c.attribute.extend(conv.attribute)
    nodes += [c_wide, c_thin, helper.make_node("Add", [out + "_wide", out + "_thin"], [out],
                                               name=name + "_sum")]
    at = list(g.node).index(cat)  # every input of the concatenation is made before it
    g.node.remove(conv)
    g.node.remove(cat)
    for k, n in enumerate(nodes):
        g.node.insert(at + k, n)
    return c_thin.name


def _input_range(graph) -> dict:
    """The range override of the first convolution's input, the ImageNet-normalised image: all
    it can hold, ``[min (0 - mean) / std, max (1 - mean) / std]``, not the calibration frames'
    (training frames' ranges clipped 3.5 % of KITTI 04's values, its brightest pixels: 2e-2
    mean |log| depth error on 04)."""
    from vo.method.networks import IMAGENET_MEAN, IMAGENET_STD

    first = next(n for n in graph.node if n.op_type == "Conv")
    lo = min(-m / s for m, s in zip(IMAGENET_MEAN, IMAGENET_STD))
    hi = max((1 - m) / s for m, s in zip(IMAGENET_MEAN, IMAGENET_STD))
    return {first.input[0]: [{"rmin": np.float32(lo), "rmax": np.float32(hi)}]}


def _reader(calibration: torch.Tensor):
    """An ONNX Runtime calibration reader of the (N, 3, H, W) frames, one at a time."""
    from onnxruntime.quantization import CalibrationDataReader

    frames = [{"images": calibration[i:i + 1].float().numpy()} for i in range(len(calibration))]

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(frames)

        def get_next(self):
            return next(self.it, None)

    return Reader()


def quantize_depth_int8(src: Path, dst: Path, calibration: torch.Tensor,
                        recipe: dict | None = None) -> None:
    """Static QDQ quantisation of the depth graph ``src`` into ``dst``: per-channel int8
    weights, activations as ``recipe`` says (default :data:`INT8_RECIPE`), their ranges
    calibrated on ``calibration`` (N, 3, H, W) frames in [0, 1].

    ``recipe`` fields: ``method`` (ONNX Runtime's calibration: minmax, percentile (with
    ``percentile``), entropy, distribution), ``activation`` uint8 / int8, ``symmetric``
    activation ranges, ``reduce_range`` (7-bit weights), ``op_types`` (the op types to
    quantise; None: all ONNX Runtime can), ``fp32`` (regular expressions of node names kept
    float32), ``only`` (None, or regular expressions of the only nodes quantised),
    ``input_range`` (the first convolution's input range is all the normalised image can hold,
    not the calibration frames'), ``split_thin`` (:func:`split_thin_concat_inputs` first).
    """
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    r = {**INT8_RECIPE, **(recipe or {})}
    methods = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
               "entropy": CalibrationMethod.Entropy,
               "distribution": CalibrationMethod.Distribution}
    extra = {"ActivationSymmetric": bool(r["symmetric"])}
    if r["percentile"] is not None:
        extra["CalibPercentile"] = float(r["percentile"])
    act = QuantType.QUInt8 if r["activation"] == "uint8" else QuantType.QInt8
    pre = dst.with_name(dst.stem + f".pre-{os.getpid()}.onnx")  # an intermediate, removed
    try:
        quant_pre_process(str(src), str(pre))
        model = onnx.load(str(pre))
        fp32 = int8_nodes(model.graph, r["fp32"])
        if r.get("split_thin"):
            fp32 += split_thin_concat_inputs(model)
            onnx.save(model, str(pre))
        graph = model.graph
        if r.get("input_range"):
            extra["TensorQuantOverrides"] = _input_range(graph)
        only = int8_nodes(graph, r["only"]) if r.get("only") else None
        with atomic_path(dst, suffix=".onnx") as tmp:
            quantize_static(str(pre), str(tmp), _reader(calibration),
                            quant_format=QuantFormat.QDQ, per_channel=True,
                            activation_type=act, weight_type=QuantType.QInt8,
                            reduce_range=bool(r["reduce_range"]),
                            op_types_to_quantize=r["op_types"], nodes_to_exclude=fp32,
                            nodes_to_quantize=only, calibrate_method=methods[r["method"]],
                            extra_options=extra)
    finally:
        pre.unlink(missing_ok=True)


def calibration_frames(seq, size, frames: tuple[int, int], count: int = 8) -> torch.Tensor:
    """``count`` frames spread evenly over ``frames`` of ``seq``, preprocessed as vo-run does:
    the int8 depth net's activation ranges are calibrated on the footage it will see."""
    from vo.data.preprocess import Preprocess

    pre = Preprocess(tuple(size), seq.native_size)
    a, b = frames
    idx = sorted(set(np.linspace(a, b - 1, min(count, b - a)).round().astype(int).tolist()))
    imgs = [torch.from_numpy(pre.image(seq.read_image(j))).permute(2, 0, 1).float() / 255.0
            for j in idx]
    return torch.stack(imgs)
