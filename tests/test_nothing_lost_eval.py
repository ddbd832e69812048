"""Nothing lost, round three (issue 24), vo-eval: its outputs never replace what it did not
write, and bad pose files are refused by line. Each test is a row of docs/reliability.md.
"""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import pytest
from fault_helpers import eval_layout as _eval_layout
from fault_helpers import ok_error as _ok_error
from fault_helpers import tree as _tree
from fault_helpers import user_folder as _user_folder


def test_vo_eval_table_csv_onto_the_pose_file_it_scores_is_refused(tmp_path, capsys):
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    poses = write_poses(tmp_path / "77.txt", noisy(drive(12)))
    before = _tree(tmp_path)
    for flag in ("--csv", "--json", "--latex"):
        rc = main(["table", str(poses), "--data-root", str(root), flag, str(poses)])
        _ok_error(capsys, rc, flag, "input")
    assert _tree(tmp_path) == before


def test_vo_eval_snippets_out_a_user_folder_is_refused_and_old_snippets_go(tmp_path, capsys):
    from eval.cli import main

    root = _eval_layout(tmp_path)
    gt = root / "poses" / "77.txt"
    mine = _user_folder(tmp_path / "mine")
    (mine / "000000.txt").write_text("my own notes")
    before = _tree(mine)
    rc = main(["snippets", "--gt", str(gt), "--length", "5", "--out", str(mine)])
    _ok_error(capsys, rc, "--out", "did not write")
    assert _tree(mine) == before
    out = tmp_path / "snip"
    assert main(["snippets", "--gt", str(gt), "--length", "3", "--out", str(out)]) == 0
    assert main(["snippets", "--gt", str(gt), "--length", "5", "--out", str(out)]) == 0
    left = sorted(p.name for p in out.glob("*.txt"))
    assert left == [f"{k:06d}.txt" for k in range(8)]  # not the 3-frame cut's 000008, 000009
    assert all(len(np.loadtxt(out / n)) == 5 for n in left)


def test_vo_eval_save_results_on_a_full_disk_leaves_nothing(tmp_path, capsys, monkeypatch):
    pytest.importorskip("evo")
    from evo.tools import file_interface
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    pred = write_poses(tmp_path / "pred.txt", noisy(drive(12)))

    def full_disk(path, *a, **k):
        Path(path).write_bytes(b"PK" + b"\0" * 4094)
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(file_interface, "save_res_file", full_disk)
    rc = main(["traj", "--gt", str(root / "poses" / "77.txt"), "--pred", str(pred),
               "--save-results", str(tmp_path / "r.zip")])
    _ok_error(capsys, rc, "No space left")
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".zip") or ".tmp-" in p.name]


@pytest.mark.parametrize("flag, value", [("--rigid-tol", "nan"), ("--rigid-tol", "-1"),
                                         ("--rigid-tol", "inf")])
def test_vo_eval_numeric_flags_are_validated(tmp_path, capsys, flag, value):
    from test_eval_cli import drive

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    bent = drive(12)
    bent[:, :3, :3] *= 1.1  # not a rotation: the rigidity check must refuse it
    pred = write_poses(tmp_path / "pred.txt", bent)
    rc = main(["ate5", "--gt", str(root / "poses" / "77.txt"), "--pred", str(pred), flag, value])
    _ok_error(capsys, rc, flag)


# ---------------------------------------------------------------- TUM files

def _tum_lines(n: int = 12) -> list[str]:
    return [f"{0.1 * k:.3f} {0.5 * k:.3f} 0 {1.0 * k:.3f} 0 0 0 1\n" for k in range(n)]


@pytest.mark.parametrize("fault, line", [("unsorted", 5), ("duplicate", 5), ("nan", 4),
                                         ("zero_quaternion", 7)])
def test_vo_eval_tum_file_with_bad_stamps_or_quaternion_is_refused_by_line(tmp_path, capsys,
                                                                            fault, line):
    pytest.importorskip("evo")
    from eval.cli import main

    gt = tmp_path / "gt.txt"
    gt.write_text("".join(_tum_lines()))
    lines = _tum_lines()
    if fault == "unsorted":
        lines[3], lines[4] = lines[4], lines[3]
    elif fault == "duplicate":
        lines[4] = "0.300" + lines[4][lines[4].index(" "):]  # line 4 is at 0.300 too
    elif fault == "nan":
        lines[3] = "nan" + lines[3][lines[3].index(" "):]
    else:
        lines[6] = lines[6].replace(" 0 0 0 1", " 0 0 0 0")
    pred = tmp_path / "pred.txt"
    pred.write_text("".join(lines))
    rc = main(["traj", "--gt", str(gt), "--pred", str(pred)])
    _ok_error(capsys, rc, f"{pred}:{line}")


def test_run_json_gt_poses_outside_any_data_root_is_named_and_never_echoed(tmp_path, capsys):
    from test_eval_cli import drive, make_run

    from eval.cli import main

    private = tmp_path / "private" / "secret.txt"
    private.parent.mkdir()
    private.write_text("password: hunter2\n")
    run = make_run(tmp_path / "run", private, drive(12))
    rc = main(["traj", "--pred", str(run)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "hunter2" not in err
    assert f"names {private} as its ground truth" in err and "gt_poses" in err


@pytest.mark.parametrize("flag", ["--csv", "--json", "--latex"])
def test_vo_eval_table_output_that_is_a_folder_is_refused_before_any_work(tmp_path, capsys,
                                                                          flag):
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    poses = write_poses(tmp_path / "77.txt", noisy(drive(12)))
    (tmp_path / "adir").mkdir()
    rc = main(["table", str(poses), "--data-root", str(root), flag, str(tmp_path / "adir")])
    out, err = capsys.readouterr()
    assert rc == 2 and f"{flag} {tmp_path / 'adir'} is a directory" in err
    assert "Traceback" not in err and out == ""  # refused before the table was printed


def test_vo_eval_may_write_its_results_into_a_run_but_not_over_its_files(tmp_path, capsys):
    from test_eval_cli import drive, make_run

    from eval.cli import main

    root = _eval_layout(tmp_path)
    run = make_run(tmp_path / "run", root / "poses" / "77.txt", drive(12))
    assert main(["table", str(run), "--csv", str(run / "table.csv")]) == 0
    assert (run / "table.csv").is_file()
    capsys.readouterr()
    rc = main(["table", str(run), "--csv", str(run / "poses.txt")])
    _ok_error(capsys, rc, "--csv", "file of the run directory")


def _png(path: Path, data: bytes = b"\x89PNG\r\n\x1a\n my own figure") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("command", ["traj", "table"])
def test_vo_eval_plot_never_overwrites_a_png_it_did_not_write(tmp_path, capsys, command):
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    pred = write_poses(tmp_path / "77.txt", noisy(drive(12)))
    plots = tmp_path / "figs"
    argv = (["traj", "--gt", str(root / "poses" / "77.txt"), "--pred", str(pred)]
            if command == "traj" else ["table", str(pred), "--data-root", str(root)])
    argv += ["--plot", str(plots)]
    assert main(argv) == 0  # the toolkit's own PNG: written, then written again
    assert main(argv) == 0
    (png,) = plots.glob("*.png")
    capsys.readouterr()
    _png(png)  # now the user's figure under the same name
    before = _tree(plots)
    _ok_error(capsys, main(argv), "--plot", "the toolkit did not write it")
    assert _tree(plots) == before


@pytest.mark.parametrize("flag, name", [("--csv", "notes.csv"), ("--json", "table.json"),
                                        ("--latex", "paper.tex"), ("--save-results", "ape.zip"),
                                        ("--csv", "TIMES")])
def test_vo_eval_output_flags_never_overwrite_a_users_file(tmp_path, capsys, flag, name):
    """An existing file at an output flag is replaced only when the toolkit wrote it (the
    folder's ledger proves its bytes); a user's file of that name was overwritten, exit 0
    (also the sequence's times.txt under --data-root)."""
    if flag == "--save-results":
        pytest.importorskip("evo")
    from test_eval_cli import drive, noisy

    from eval.cli import main
    from eval.io import write_poses

    root = _eval_layout(tmp_path)
    pred = write_poses(tmp_path / "77.txt", noisy(drive(12)))
    if name == "TIMES":
        target = root / "sequences" / "77" / "times.txt"
    else:
        target = tmp_path / "mine" / name
        target.parent.mkdir()
        target.write_bytes(b"PK\x05\x06" + b"\0" * 18 if name.endswith(".zip") else b"mine\n")
    if flag == "--save-results":
        argv = ["traj", "--gt", str(root / "poses" / "77.txt"), "--pred", str(pred)]
    else:
        argv = ["table", str(pred), "--data-root", str(root)]
    before = _tree(tmp_path)
    _ok_error(capsys, main([*argv, flag, str(target)]), flag, "the toolkit did not write it")
    assert _tree(tmp_path) == before
    # its own file is written again, a second time too
    own = tmp_path / "out" / (name if name != "TIMES" else "t.csv")
    assert main([*argv, flag, str(own)]) == 0
    assert main([*argv, flag, str(own)]) == 0
