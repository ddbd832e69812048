"""bench/check_identical_runs.py (issue 26): two runs the same up to timings and the checkout's
path are identical; a changed byte, a changed run.json value or a missing file is not."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("check_identical_runs",
                                              REPO / "bench" / "check_identical_runs.py")
cir = importlib.util.module_from_spec(spec)
spec.loader.exec_module(cir)


def _run(root: Path, total_s: float, path: str) -> Path:
    (root / "depth").mkdir(parents=True)
    for i in range(3):
        (root / "depth" / f"{i:06d}.npy").write_bytes(bytes([i]) * 16)
    (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    (root / "run.json").write_text(json.dumps({
        "format": "vo-run", "timings": {"total_s": total_s},
        "checkpoint": {"path": path, "sha256": "ab"}, "units": {"metric": False}}))
    return root


def test_same_run_up_to_timings_and_checkout_is_identical(tmp_path, capsys):
    a = _run(tmp_path / "a", 1.5, "/x/vo/checkpoints/c.safetensors")
    b = _run(tmp_path / "b", 2.5, "/y/vo/checkpoints/c.safetensors")
    assert cir.main([str(a), str(b)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == ["depth/: 3 files identical", "poses.txt: identical",
                   "run.json: identical (without checkpoint.path, timings)", "identical"]


def test_a_changed_byte_value_or_missing_file_is_reported(tmp_path, capsys):
    a = _run(tmp_path / "a", 1.5, "/x")
    b = tmp_path / "b"
    shutil.copytree(a, b)
    (b / "depth" / "000001.npy").write_bytes(bytes([9]) * 16)
    (b / "depth" / "000002.npy").unlink()
    meta = json.loads((b / "run.json").read_text())
    meta["units"]["metric"] = True
    (b / "run.json").write_text(json.dumps(meta))
    assert cir.main([str(a), str(b), "--every-file"]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out == ["depth/000000.npy: identical", "depth/000001.npy: differs",
                   "depth/000002.npy: only in A", "poses.txt: identical",
                   "run.json: differs (without checkpoint.path, timings): units.metric",
                   "DIFFERENT"]


def test_a_missing_directory_is_one_line_exit_2(tmp_path, capsys):
    assert cir.main([str(tmp_path / "nope"), str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "RUN_A" in err and "nope" in err
