"""vo-train: config precedence, data order, resume exactness, kill safety, NaN handling."""

from __future__ import annotations

import functools
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
TINY = ["--size", "64x32", "--batch", "2"]


# ----------------------------------------------------------------- helpers


def write_sequence(root: Path, name: str = "00", n: int = 8, size=(96, 48), masks: bool = False,
                   seed: int = 0, speed: float = 2.0) -> Path:
    """A tiny KITTI-layout sequence: a camera panning over a smooth random texture.

    With ``masks`` a rectangle (instance 1, a car) moves against the background.
    """
    w, h = size
    rng = np.random.default_rng(seed)
    big = rng.integers(0, 255, (h, w + int(speed * n) + 8, 3)).astype(np.uint8)
    big = cv2.GaussianBlur(big, (0, 0), 2.0)
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX)
    seq = root / "sequences" / name
    (seq / "image_2").mkdir(parents=True, exist_ok=True)
    fx = 0.8 * w
    (seq / "calib.txt").write_text(
        "".join(f"P{c}: {fx} 0 {w / 2} 0 0 {fx} {h / 2} 0 0 0 1 0\n" for c in (0, 2))
    )
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6f}\n" for i in range(n)))
    poses = []
    if masks:
        (seq / "instances_2").mkdir(exist_ok=True)
        (seq / "instances_2" / "classes.json").write_text(json.dumps({"1": "car"}))
    for i in range(n):
        x0 = round(speed * i)
        img = big[:, x0:x0 + w].copy()
        if masks:
            m = np.zeros((h, w), np.uint16)
            cx = w // 3 + i
            m[h // 3: h // 3 + h // 3, cx: cx + w // 5] = 1
            img[m > 0] = (200, 40, 40)
            cv2.imwrite(str(seq / "instances_2" / f"{i:06d}.png"), m)
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), img)
        poses.append([1, 0, 0, 0.1 * i, 0, 1, 0, 0, 0, 0, 1, 0])
    (root / "poses").mkdir(exist_ok=True)
    np.savetxt(root / "poses" / f"{name}.txt", np.asarray(poses))
    return seq




class StandIn(torch.nn.Module):
    """Same call signature as Struct2Depth: ``loss, terms = model(batch)``.

    Has a batch-norm buffer (saved/restored) and a parameter that never gets a gradient
    (like the object net on triplets without instances).
    """

    def __init__(self, cfg=None):
        super().__init__()
        self.conv = torch.nn.Conv2d(6, 3, 3, padding=1)
        self.bn = torch.nn.BatchNorm2d(3)
        self.unused = torch.nn.Linear(2, 2)

    def forward(self, batch):
        imgs = batch["images"]
        pred = torch.sigmoid(self.bn(self.conv(torch.cat([imgs[:, 0], imgs[:, 2]], 1))))
        photometric = (pred - imgs[:, 1]).abs().mean()
        smoothness = (pred[..., 1:] - pred[..., :-1]).abs().mean()
        size = photometric.new_zeros(())
        total = photometric + 0.04 * smoothness
        return total, {"photometric": photometric, "smoothness": smoothness, "size": size,
                       "total": total}


def standin_factory(cfg):
    torch.manual_seed(cfg["train"]["seed"])
    return StandIn(cfg)


def tiny_args(root: Path, out: Path, *extra: str) -> list[str]:
    return ["--data-root", str(root), "--sequences", "00", *TINY, "--out", str(out),
            "--log-every", "1", "--device", "cpu", *extra]


def resolved(argv: list[str]):
    from vo.cli.train import build_parser, config_from_flags

    return config_from_flags(build_parser().parse_args(argv))


def state_of(path: Path) -> dict[str, torch.Tensor]:
    from vo.method.checkpoint import model_state_from, read_checkpoint

    tensors, meta = read_checkpoint(path)
    return model_state_from(tensors), meta


def metrics(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]


def needs_model(test):
    """Marks a test that uses the real networks. vo.method.model is part of the package, so a broken
    import must fail these tests, never skip them: the import is the test's first step."""

    @functools.wraps(test)
    def run(*args, **kwargs):
        import vo.method.model  # noqa: F401

        return test(*args, **kwargs)

    return run


# ------------------------------------------------------------------- tests


def test_help_and_module_entry_point():
    r = subprocess.run([sys.executable, "-m", "vo.train", "--help"], cwd=REPO, capture_output=True,
                       text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    for flag in ("--data-root", "--sequences", "--mode", "--resume", "--config", "--w-smooth"):
        assert flag in r.stdout


@needs_model
def test_config_precedence_defaults_file_flags(tmp_path):
    write_sequence(tmp_path, "00")
    cfg_file = tmp_path / "c.json"
    cfg_file.write_text(json.dumps({"train": {"lr": 1e-3, "batch": 3},
                                    "model": {"smooth_weight": 0.5}, "run": {"steps": 7}}))
    cfg, _ = resolved(["--data-root", str(tmp_path), "--sequences", "00", "--config",
                       str(cfg_file), "--batch", "5", "--out", str(tmp_path / "o")])
    assert cfg["train"]["lr"] == 1e-3           # file over default
    assert cfg["train"]["batch"] == 5           # flag over file
    assert cfg["model"]["smooth_weight"] == 0.5
    assert cfg["run"]["steps"] == 7
    assert cfg["train"]["seed"] == 8964 and cfg["train"]["betas"] == [0.9, 0.999]
    assert cfg["data"]["size"] == [416, 128]
    cfg2, _ = resolved(["--data-root", str(tmp_path), "--sequences", "00", "--config",
                        str(cfg_file), "--w-smooth", "0.1", "--set", "train.lr=0.01"])
    assert cfg2["model"]["smooth_weight"] == 0.1 and cfg2["train"]["lr"] == 0.01
    from vo.method.config import ConfigError

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"train": {"learning_rate": 1}}))
    with pytest.raises(ConfigError, match="learning_rate"):
        resolved(["--sequences", "00", "--config", str(bad)])
    with pytest.raises(ConfigError, match="sequences"):
        resolved(["--data-root", str(tmp_path)])


def test_data_order_is_seeded_and_sharded():
    from vo.training.distributed import batch_indices, steps_per_epoch

    n, b = 11, 2
    assert steps_per_epoch(n, b, 2) == 2
    a = [batch_indices(s, n, b, 8964) for s in range(5)]
    assert a == [batch_indices(s, n, b, 8964) for s in range(5)]
    assert a != [batch_indices(s, n, b, 1) for s in range(5)]
    epoch0 = [i for batch in a for i in batch]
    assert len(set(epoch0)) == 10  # 5 steps of one epoch: no repeats
    for s in range(4):
        r0, r1 = batch_indices(s, n, b, 3, 0, 2), batch_indices(s, n, b, 3, 1, 2)
        assert len(r0) == len(r1) == b and not set(r0) & set(r1)
    with pytest.raises(ValueError, match="fewer than one global batch"):
        steps_per_epoch(3, 2, 2)


def _run(cfg, resume=False, factory=standin_factory):
    from vo.training.trainer import train

    return train(cfg, resume=resume, model_factory=factory, stream=io.StringIO())


@needs_model
def test_resume_reproduces_uninterrupted_run(tmp_path):
    # The real model in motion mode, with augmentation and a worker process: 2 + 2 steps
    # must give what 4 uninterrupted steps give.
    from vo.training.trainer import build_model

    write_sequence(tmp_path, "00", n=9, masks=True)
    extra = ("--mode", "motion", "--workers", "1")
    full, _ = resolved(tiny_args(tmp_path, tmp_path / "full", "--steps", "4", *extra))
    _run(full, factory=build_model)
    part, _ = resolved(tiny_args(tmp_path, tmp_path / "part", "--steps", "2", *extra))
    _run(part, factory=build_model)
    resumed, saved = resolved(["--out", str(tmp_path / "part"), "--resume", "--steps", "4"])
    assert saved is not None and resumed["model"]["mode"] == "motion"
    _run(resumed, resume=True, factory=build_model)
    a, meta_a = state_of(tmp_path / "full" / "last.safetensors")
    b, meta_b = state_of(tmp_path / "part" / "last.safetensors")
    assert meta_a["step"] == meta_b["step"] == 4
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-6, atol=1e-7, msg=k)
    assert any(not torch.equal(a[k], v) for k, v in state_of(
        tmp_path / "part" / "step_0000002.safetensors")[0].items())  # it did train
    log_full, log_part = metrics(tmp_path / "full"), metrics(tmp_path / "part")
    assert [m["step"] for m in log_full] == [m["step"] for m in log_part] == [1, 2, 3, 4]
    for m_full, m_part in zip(log_full, log_part):
        assert m_full["total"] == pytest.approx(m_part["total"], rel=1e-5)
    # last is the newest periodic checkpoint (a hard link, not a second write)
    assert (tmp_path / "part" / "last.safetensors").read_bytes() == (
        tmp_path / "part" / "step_0000004.safetensors").read_bytes()
    assert json.loads((tmp_path / "part" / "config.json").read_text())["run"]["steps"] == 4


@needs_model
def test_resume_refuses_a_different_config(tmp_path):
    from vo.method.config import ConfigError

    write_sequence(tmp_path, "00", n=6)
    cfg, _ = resolved(tiny_args(tmp_path, tmp_path / "o", "--steps", "1"))
    _run(cfg)
    with pytest.raises(ConfigError) as err:
        resolved(tiny_args(tmp_path, tmp_path / "o", "--steps", "2", "--resume", "--lr", "1e-3",
                           "--w-smooth", "0.3"))
    assert "train.lr" in str(err.value) and "model.smooth_weight" in str(err.value)
    # run-control keys may change; a bare --resume takes the saved config
    cfg2, _ = resolved(["--out", str(tmp_path / "o"), "--resume", "--steps", "2"])
    assert cfg2["data"]["size"] == [64, 32] and cfg2["run"]["steps"] == 2
    with pytest.raises(ConfigError, match="already holds a run"):
        _run(cfg)
    with pytest.raises(ConfigError, match="no checkpoint to resume"):
        resolved(tiny_args(tmp_path, tmp_path / "empty", "--resume"))


@needs_model
def test_nonfinite_steps_are_skipped_then_stop(tmp_path):
    from vo.training.trainer import TrainingError

    write_sequence(tmp_path, "00", n=8)

    class Poisoned(StandIn):
        def __init__(self, bad_calls):
            super().__init__()
            self.calls, self.bad = 0, bad_calls

        def forward(self, batch):
            loss, terms = super().forward(batch)
            self.calls += 1
            if self.calls in self.bad:
                loss = loss * float("nan")
            return loss, terms

    holder = {}

    def factory(cfg):
        torch.manual_seed(0)
        holder["m"] = Poisoned({2, 3})
        return holder["m"]

    cfg, _ = resolved(tiny_args(tmp_path, tmp_path / "a", "--steps", "4", "--max-nonfinite", "3"))
    summary = _run(cfg, factory=factory)
    assert summary["step"] == 4 and summary["skipped"] == 2
    log = metrics(tmp_path / "a")
    assert [m["skipped"] for m in log] == [0, 1, 2, 2]
    assert all(np.isfinite(list(p.detach().numpy().ravel())).all()
               for p in holder["m"].parameters())

    cfg, _ = resolved(tiny_args(tmp_path, tmp_path / "b", "--steps", "9", "--max-nonfinite", "3"))
    with pytest.raises(TrainingError, match="3 consecutive"):
        _run(cfg, factory=lambda c: Poisoned(set(range(2, 20))))


@needs_model
def test_motion_mode_needs_masks(tmp_path):
    from vo.method.config import ConfigError
    from vo.training.train_config import build_dataset

    write_sequence(tmp_path, "00", n=5)
    cfg, _ = resolved(tiny_args(tmp_path, tmp_path / "o", "--mode", "motion"))
    with pytest.raises(ConfigError, match="instance masks"):
        build_dataset(cfg)
    write_sequence(tmp_path, "01", n=5, masks=True)
    cfg["data"]["sequences"] = ["00", "01"]
    with pytest.warns(UserWarning, match="00"):
        ds = build_dataset(cfg)
    assert len(ds) == 6 and ds[4]["masks"].max() == 1


def test_progress_bar_quiet_off_tty():
    from vo.common.progress import Progress, format_duration

    buf = io.StringIO()
    bar = Progress(10, start=2, stream=buf, every_s=3600)
    for s in range(3, 11):
        bar.update(s, {"photometric": 0.25, "total": 0.3})
    bar.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2  # one at the first update, one at the end
    assert lines[-1].startswith("step 10/10") and "photometric 0.25" in lines[-1]
    assert "ETA" in lines[-1] and "\r" not in buf.getvalue()
    silent = io.StringIO()
    Progress(5, stream=silent, enabled=False).update(5, {"x": 1.0})
    assert silent.getvalue() == ""
    assert format_duration(3725) == "1:02:05" and format_duration(65) == "1:05"

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    bar = Progress(3, stream=tty)
    bar.update(1, {"total": 1.0})
    bar.write("warning: something")
    bar.update(3, {"total": 0.5})
    bar.close()
    text = tty.getvalue()
    assert text.count("\r") >= 3 and "warning: something\n" in text
    assert text.rstrip().endswith("ETA 0:00") and "step 3/3" in text


# ------------------------------------------- real model, end to end


@needs_model
def test_sigkill_mid_run_then_resume(tmp_path):
    write_sequence(tmp_path, "00", n=8)
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "vo.train", *tiny_args(tmp_path, out, "--steps", "400",
                                                          "--ckpt-every", "2")]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    last = out / "last.safetensors"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and not last.is_file():
            time.sleep(0.1)
        # A checkpoint (~200 MB with the Adam moments) takes longer to write than a step
        # takes to run, so this kill most likely lands in the middle of writing one.
        time.sleep(1.0)
        assert proc.poll() is None, proc.stderr.read().decode()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    _, meta = state_of(last)  # never half-written: it reads back
    killed_at = meta["step"]
    assert killed_at >= 2 and killed_at % 2 == 0
    resume = subprocess.run(
        [sys.executable, "-m", "vo.train", "--out", str(out), "--resume",
         "--steps", str(killed_at + 1)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert resume.returncode == 0, resume.stderr
    _, meta2 = state_of(last)
    assert meta2["step"] == killed_at + 1
    steps = [m["step"] for m in metrics(out)]
    assert steps == list(range(1, killed_at + 2))  # no gap, no duplicate after the resume
    assert not list(out.glob(".*.tmp-*"))  # the killed writer's temp file was cleaned up


@needs_model
def test_loss_decreases_with_the_real_model(tmp_path):
    write_sequence(tmp_path, "00", n=10, speed=3.0)
    cfg, _ = resolved(tiny_args(tmp_path, tmp_path / "o", "--steps", "20", "--ckpt-every", "20",
                                "--no-augment", "--lr", "1e-3"))
    from vo.training.trainer import train

    torch.set_num_threads(1)
    train(cfg, stream=io.StringIO())
    log = metrics(tmp_path / "o")
    photo = [m["photometric"] for m in log]
    assert len(photo) == 20
    first, last = np.mean(photo[:5]), np.mean(photo[-5:])
    assert last < 0.8 * first, (first, last)
    assert {"photometric", "smoothness", "size", "total", "lr", "time"} <= set(log[-1])


@needs_model
def test_trained_checkpoint_loads_for_vo_run(tmp_path):
    from vo.method.checkpoint import load_model, save_model_only

    write_sequence(tmp_path, "00", n=5)
    cfg, _ = resolved(tiny_args(tmp_path, tmp_path / "o", "--steps", "1"))
    from vo.training.trainer import train

    train(cfg, stream=io.StringIO())
    model, cfg_back, info = load_model(tmp_path / "o" / "last.safetensors")
    assert not model.training and info["step"] == 1 and cfg_back == cfg
    x = torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        d = model.predict_depth(x)
    d = d[0] if isinstance(d, (list, tuple)) else d
    assert d.shape[-2:] == (32, 64) and torch.isfinite(d).all()
    n = save_model_only(model, cfg_back, tmp_path / "small.safetensors")
    assert n <= 30 * 1024 * 1024
    m16, _, info16 = load_model(tmp_path / "small.safetensors")
    assert info16["dtype"] == "int8" and info16["kind"] == "model"  # float16 is 35 MB
    with torch.no_grad():
        d16 = m16.predict_depth(x)
    d16 = d16[0] if isinstance(d16, (list, tuple)) else d16
    torch.testing.assert_close(d16, d, rtol=2e-2, atol=1e-3)


def test_shipped_configs_resolve(tmp_path):
    write_sequence(tmp_path, "00", n=5)
    files = sorted((REPO / "configs").glob("*.json"))
    assert files
    for f in files:
        # a config with further sources (data.mix) leaves their machine-specific root to
        # --mix-root
        mix = json.loads(f.read_text()).get("data", {}).get("mix")
        cfg, _ = resolved(["--config", str(f), "--data-root", str(tmp_path), "--sequences", "00",
                           *(["--mix-root", str(tmp_path)] if mix else [])])
        assert cfg["train"]["seed"] == 8964, f


def test_time_limit_stops_with_a_checkpoint(tmp_path):
    write_sequence(tmp_path, "00", n=6)
    cfg, _ = resolved(tiny_args(tmp_path, tmp_path / "o", "--steps", "50", "--ckpt-every", "100",
                                "--time-limit-s", "1e-6"))
    summary = _run(cfg)
    assert summary["step"] == 1
    cfg, _ = resolved(tiny_args(tmp_path, tmp_path / "k", "--steps", "5", "--ckpt-every", "1",
                                "--keep-periodic", "2"))
    _run(cfg)
    assert sorted(p.name for p in (tmp_path / "k").glob("step_*")) == [
        "step_0000004.safetensors", "step_0000005.safetensors"]
    _, meta = state_of(tmp_path / "o" / "last.safetensors")
    assert meta["step"] == 1
    assert (tmp_path / "o" / "step_0000001.safetensors").is_file()
