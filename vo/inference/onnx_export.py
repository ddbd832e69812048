"""The depth and motion networks of a checkpoint as ONNX files (``python -m vo.export --onnx``).

Files (opset :data:`OPSET`, batch dimension dynamic, H and W fixed to the checkpoint's size):

``depth.onnx``
    ``images`` (B, 3, H, W) float32 RGB in [0, 1] -> ``depth`` (B, 1, H, W), the finest scale,
    in the units of the motion translations (what ``vo-run`` writes;
    :meth:`vo.method.model.Struct2Depth.predict_depth`).
``ego_motion.onnx``
    ``frames`` (B, 3, 3, H, W) frames (k-1, k, k+1) -> ``vectors`` (B, 2, 6) ``[tx ty tz rx
    ry rz]`` of ``T_k-1_k`` and ``T_k_k+1`` and ``transforms`` (B, 2, 4, 4) (no masks: the
    baseline-mode input).
``object_motion.onnx``
    ``frames`` and ``masks`` (B, 3, 1, H, W) (an instance's masks, 1 inside) -> ``vectors``
    (B, 2, 6), the object network's raw output (see :class:`vo.method.networks.MotionNet`).
``onnx.json``
    opset, sizes, inputs and outputs, the checkpoint's sha256 and step.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

OPSET = 17


def _wrappers(model):
    import torch

    class Depth(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, images):
            return self.model.predict_depth(images)

    class Ego(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = model.ego_net

        def forward(self, frames):
            vectors = self.net(frames)
            return vectors, self.net.transforms(vectors)

    class Obj(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = model.object_net

        def forward(self, frames, masks):
            return self.net(frames, masks)

    return Depth().eval(), Ego().eval(), Obj().eval()


def _export(module, args, path: Path, inputs: list[str], outputs: list[str]) -> None:
    """Export into memory, then one atomic write (rundir.atomic): a full disk or a kill leaves
    the complete file or none, never a truncated .onnx."""
    import io
    import warnings

    import torch

    from rundir.atomic import write_bytes_atomic

    axes = {n: {0: "batch"} for n in inputs + outputs}
    kwargs = {"input_names": inputs, "output_names": outputs, "dynamic_axes": axes,
              "opset_version": OPSET}
    with warnings.catch_warnings():
        # the shape checks in forward() are constants of the trace; batch stays dynamic
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        buf = io.BytesIO()
        try:  # torch >= 2.5 defaults to dynamo; the TorchScript exporter needs no onnxscript
            torch.onnx.export(module, args, buf, dynamo=False, **kwargs)
        except TypeError:
            buf = io.BytesIO()
            torch.onnx.export(module, args, buf, **kwargs)
    write_bytes_atomic(path, buf.getvalue())


def export_onnx(checkpoint: str | Path, out_dir: str | Path,
                size: tuple[int, int] | None = None) -> dict:
    """Write the ONNX files of ``checkpoint`` into ``out_dir``; returns the ``onnx.json`` dict."""
    import torch

    from vo.method.checkpoint import load_model

    try:
        import onnx  # noqa: F401  (the exporter needs it)
    except ImportError:
        raise ImportError("ONNX export needs the onnx package: pip install "
                          "'struct2depth-vo[onnx]' (onnx, onnxruntime)") from None
    checkpoint = Path(checkpoint)
    model, cfg, info = load_model(checkpoint, device="cpu")
    W, H = tuple(size) if size else tuple(cfg.get("data", {}).get("size", (416, 128)))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    depth, ego, obj = _wrappers(model)
    images = torch.rand(2, 3, H, W)
    frames = torch.rand(2, 3, 3, H, W)
    masks = (torch.rand(2, 3, 1, H, W) > 0.5).float()
    with torch.no_grad():
        _export(depth, (images,), out / "depth.onnx", ["images"], ["depth"])
        _export(ego, (frames,), out / "ego_motion.onnx", ["frames"], ["vectors", "transforms"])
        _export(obj, (frames, masks), out / "object_motion.onnx", ["frames", "masks"],
                ["vectors"])
    meta = {
        "opset": OPSET, "size": [W, H], "dynamic": ["batch"],
        "checkpoint": str(checkpoint.resolve()),
        "sha256": hashlib.sha256(checkpoint.read_bytes()).hexdigest(), "step": info.get("step"),
        "files": {
            "depth.onnx": {"inputs": {"images": ["B", 3, H, W]},
                           "outputs": {"depth": ["B", 1, H, W]}},
            "ego_motion.onnx": {"inputs": {"frames": ["B", 3, 3, H, W]},
                                "outputs": {"vectors": ["B", 2, 6],
                                            "transforms": ["B", 2, 4, 4]}},
            "object_motion.onnx": {"inputs": {"frames": ["B", 3, 3, H, W],
                                              "masks": ["B", 3, 1, H, W]},
                                   "outputs": {"vectors": ["B", 2, 6]}},
        },
    }
    from rundir.atomic import write_text_atomic

    write_text_atomic(out / "onnx.json", json.dumps(meta, indent=1) + "\n")
    return meta
