"""vo-train on the other data layouts, and the split-hygiene guard."""

from __future__ import annotations

import json

from test_train import write_sequence

from vo.cli.prep import main as prep_main
from vo.cli.train import main as train_main


def test_train_on_struct2depth_strips(tmp_path):
    write_sequence(tmp_path / "data", "00", n=6, size=(96, 48), masks=True)
    strips = tmp_path / "strips"
    assert prep_main(["strips", "00", "--data-root", str(tmp_path / "data"), "--out", str(strips),
                      "--size", "64x32"]) == 0
    assert (strips / "train.txt").read_text().split()[:2] == ["00", "0000000001"]
    out = tmp_path / "run"
    rc = train_main(["--format", "struct2depth", "--data-root", str(strips), "--size", "64x32",
                     "--mode", "motion", "--batch", "2", "--steps", "2", "--log-every", "1",
                     "--out", str(out)])
    assert rc == 0
    logged = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged] == [1, 2]
    assert (out / "last.safetensors").is_file()


def test_odometry_test_sequences_are_refused(tmp_path, capsys):
    write_sequence(tmp_path, "09", n=5, size=(64, 32))
    args = ["--data-root", str(tmp_path), "--sequences", "09", "--size", "64x32", "--steps", "1",
            "--batch", "1", "--out", str(tmp_path / "run")]
    rc = train_main(args)
    assert rc != 0
    assert "09" in capsys.readouterr().err and not (tmp_path / "run" / "last.safetensors").exists()
    assert train_main([*args, "--allow-test-drives"]) == 0
