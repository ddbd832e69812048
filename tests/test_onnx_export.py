"""python -m vo.export --onnx (issue 13): onnxruntime reproduces torch to 1e-4 at any batch.

"To 1e-4" is relative to each tensor's magnitude: motion vectors are ~1e-4 in size, so an
absolute 1e-4 would accept an all-zero output."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vo.cli.export import main
from vo.cli.run import SHIPPED_CHECKPOINT
from vo.method.checkpoint import load_model

REL = 1e-4


def assert_close_scaled(actual, expected, what: str, rel: float = REL) -> None:
    """``actual`` within ``rel`` of ``expected``, relative per entry and, for entries near 0,
    relative to the tensor's largest magnitude (never an absolute floor of its own)."""
    expected = np.asarray(expected)
    scale = float(np.abs(expected).max())
    assert scale > 0, f"{what}: the reference is all zero"
    np.testing.assert_allclose(actual, expected, rtol=rel, atol=rel * scale, err_msg=what)


def test_onnx_matches_torch(tmp_path, capsys):
    pytest.importorskip("onnx", reason="ONNX export needs onnx (pip install '.[onnx]')")
    ort = pytest.importorskip("onnxruntime", reason="the check needs onnxruntime ('.[onnx]')")
    out = tmp_path / "onnx"
    assert main(["--onnx", str(out), "--size", "64x32"]) == 0
    meta = json.loads((out / "onnx.json").read_text())
    assert meta["opset"] == 17 and meta["size"] == [64, 32] and meta["dynamic"] == ["batch"]
    model, _, _ = load_model(SHIPPED_CHECKPOINT)
    depth = ort.InferenceSession(str(out / "depth.onnx"))
    ego = ort.InferenceSession(str(out / "ego_motion.onnx"))
    obj = ort.InferenceSession(str(out / "object_motion.onnx"))
    g = torch.Generator().manual_seed(0)
    for batch in (1, 3):  # not the export's batch of 2: the batch axis is dynamic
        images = torch.rand(batch, 3, 32, 64, generator=g)
        frames = torch.rand(batch, 3, 3, 32, 64, generator=g)
        masks = (torch.rand(batch, 3, 1, 32, 64, generator=g) > 0.5).float()
        with torch.no_grad():
            d = model.predict_depth(images).numpy()
            v = model.ego_net(frames)
            T = model.ego_net.transforms(v).numpy()
            vo = model.object_net(frames, masks).numpy()
        (d_onnx,) = depth.run(None, {"images": images.numpy()})
        v_onnx, T_onnx = ego.run(None, {"frames": frames.numpy()})
        (vo_onnx,) = obj.run(None, {"frames": frames.numpy(), "masks": masks.numpy()})
        assert_close_scaled(d_onnx, d, "depth")
        assert_close_scaled(v_onnx, v.numpy(), "ego-motion vectors")
        # rotation (~1) and translation (~1e-4) apart: each on its own scale
        assert_close_scaled(T_onnx[..., :3, :3], T[..., :3, :3], "ego rotations")
        assert_close_scaled(T_onnx[..., :3, 3], T[..., :3, 3], "ego translations")
        np.testing.assert_array_equal(T_onnx[..., 3, :], T[..., 3, :])
        assert_close_scaled(vo_onnx, vo, "object-motion vectors")


def test_export_usage_errors_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([])  # neither SRC DST nor --onnx
    assert exc.value.code == 2
    assert main([str(tmp_path / "missing.safetensors"), "--onnx", str(tmp_path / "o")]) == 2
    assert "missing.safetensors" in capsys.readouterr().err
