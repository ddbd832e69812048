"""The training state a checkpoint keeps beside the weights, as flat tensors and JSON
(:mod:`vo.method.checkpoint` writes and reads them): the RNG states of torch, numpy and python
``random`` (``rng/...`` tensors, the ``rng`` entry) and the optimiser's state (``optim/...``
tensors, the ``optimizer`` entry)."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch


def capture_rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """RNG states of torch (CPU and every CUDA device), numpy and python ``random``.

    Returns ``(tensors, json_state)`` ready for the checkpoint.
    """
    tensors = {"rng/torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, state in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng/cuda/{i}"] = state
    version, internal, gauss = random.getstate()
    np_state = np.random.get_state(legacy=True)
    js = {
        "python": {"version": version, "state": list(internal), "gauss_next": gauss},
        "numpy": {
            "kind": np_state[0],
            "keys": np_state[1].tolist(),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
    }
    return tensors, js


def restore_rng_state(tensors: dict[str, torch.Tensor], js: dict[str, Any] | None) -> None:
    """Inverse of :func:`capture_rng_state` (missing parts are left alone)."""
    if "rng/torch_cpu" in tensors:
        torch.set_rng_state(tensors["rng/torch_cpu"].to(torch.uint8))
    cuda_states = sorted(k for k in tensors if k.startswith("rng/cuda/"))
    if cuda_states and torch.cuda.is_available():
        n = min(len(cuda_states), torch.cuda.device_count())
        for i in range(n):
            torch.cuda.set_rng_state(tensors[f"rng/cuda/{i}"].to(torch.uint8), device=i)
    if not js:
        return
    if "python" in js:
        p = js["python"]
        random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))
    if "numpy" in js:
        n = js["numpy"]
        np.random.set_state(
            (n["kind"], np.asarray(n["keys"], dtype=np.uint32), n["pos"], n["has_gauss"],
             n["cached_gaussian"])
        )


def optimizer_to_flat(
    optimizer: torch.optim.Optimizer,
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, state in sd["state"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim/{pid}/{key}"] = value
            else:
                scalars.setdefault(str(pid), {})[key] = value
    groups = []
    for group in sd["param_groups"]:
        g = {}
        for key, value in group.items():
            g[key] = list(value) if isinstance(value, tuple) else value
        groups.append(g)
    return tensors, {"param_groups": groups, "scalars": scalars}


def optimizer_from_flat(
    tensors: dict[str, torch.Tensor], js: dict[str, Any], device: torch.device
) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if not name.startswith("optim/"):
            continue
        _, pid, key = name.split("/", 2)
        # Adam keeps its 'step' counters on the CPU unless capturable/fused.
        state.setdefault(int(pid), {})[key] = value if key == "step" else value.to(device)
    for pid, extra in js.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(extra)
    groups = []
    for group in js["param_groups"]:
        g = dict(group)
        if "betas" in g and isinstance(g["betas"], list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}
