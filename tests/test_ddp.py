"""vo-train under torchrun: 2 CPU processes (gloo on localhost), one writer, identical weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from test_train import write_sequence

REPO = Path(__file__).resolve().parents[1]

DRIVER = '''
import os, sys
import torch
from safetensors.torch import save_file
from vo.cli.train import build_parser, config_from_flags
from vo.training import trainer as T
holder = {}

def factory(cfg):
    holder["model"] = T.build_model(cfg)
    holder["init"] = {k: v.detach().contiguous().clone()
                      for k, v in holder["model"].state_dict().items()}
    return holder["model"]

dump = sys.argv[1]
cfg, _ = config_from_flags(build_parser().parse_args(sys.argv[2:]))
summary = T.train(cfg, model_factory=factory)
rank = int(os.environ["RANK"])
state = {k: v.detach().contiguous().clone() for k, v in holder["model"].state_dict().items()}
save_file(state, os.path.join(dump, f"rank{rank}.safetensors"))
save_file(holder["init"], os.path.join(dump, f"rank{rank}_init.safetensors"))
print("RANK", rank, "WORLD", summary["world_size"], "STEP", summary["step"])
'''


def test_torchrun_two_cpu_processes(tmp_path):
    from safetensors.torch import load_file

    import vo.method.model  # noqa: F401 - part of the package: a broken import fails, never skips

    write_sequence(tmp_path, "00", n=12)
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    out = tmp_path / "run"
    dump = tmp_path / "dump"
    dump.mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1",
           "MASTER_ADDR": "127.0.0.1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(driver), str(dump), "--data-root", str(tmp_path), "--sequences", "00",
           "--size", "64x32", "--batch", "2", "--steps", "3", "--ckpt-every", "2",
           "--log-every", "1", "--device", "cpu", "--out", str(out)]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240,
                       check=False)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "RANK 0 WORLD 2 STEP 3" in r.stdout and "RANK 1 WORLD 2 STEP 3" in r.stdout

    a, b = load_file(dump / "rank0.safetensors"), load_file(dump / "rank1.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # the weights moved: a trained model, not the initial one (the same on both ranks)
    init = load_file(dump / "rank0_init.safetensors")
    assert all(torch.equal(init[k], v) for k, v in load_file(dump / "rank1_init.safetensors").items())
    moved = [k for k in a if a[k].is_floating_point() and not torch.equal(a[k], init[k])]
    assert any(k.startswith("depth_net") for k in moved) and any(k.startswith("ego_net")
                                                                 for k in moved)
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json", "last.safetensors", "metrics.jsonl", "step_0000002.safetensors",
        "step_0000003.safetensors"]
    log = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in log] == [1, 2, 3]  # one writer
    from vo.method.checkpoint import model_state_from, read_checkpoint

    tensors, meta = read_checkpoint(out / "last.safetensors")
    assert meta["info"]["world_size"] == 2 and meta["step"] == 3
    for k, v in model_state_from(tensors).items():
        assert torch.equal(v, a[k]), k
