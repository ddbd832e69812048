"""Sweep bad output paths and numbers over every command (issue 24b).

    OMP_NUM_THREADS=1 python3 -m bench.sweep_outputs [-k SUBSTRING] [-v]

Each case runs in a fresh temporary folder holding a small synthetic sequence (vo-synth), a
vo-run of it, an image folder, KITTI pose files and files of "the user" (thesis.tex,
figure.png, notes.csv, ...), and calls the command's ``main`` in this process (so faults can
be monkeypatched: a read-only folder is a PermissionError from every write under it, as the
sweep runs as root). Every case is classified:

- ``ok``: refused with one line (``error:`` naming the flag or file), exit 2, or handled as
  the case expects;
- ``weak``: a traceback, a misleading or multi-line message, or a bad value accepted;
- ``lost``: a file the command did not write changed or vanished, or a wrong result.

Prints the counts and every case that is not ok; exit status 1 when something is lost.
Runs in about a minute on one core.
"""

from __future__ import annotations

import argparse
import builtins
import contextlib
import errno
import hashlib
import io
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from rundir.outputs import LEDGER

T = "@T"  # replaced by the case's folder in argv


@dataclass
class Case:
    name: str
    command: str  # vo-run, vo-depth, vo-train, vo-prep, vo-synth, vo.export, vo-eval, vo-viz
    argv: list
    needle: str = ""  # what the one-line error must name
    expect: str = "refuse"  # or "handle": exit 0 and check() true
    read_only: str | None = None  # a folder (with @T) whose writes fail with EACCES
    check: object = None  # callable(T: Path) -> str | None (what is wrong)
    prepare: object = None  # callable(T: Path): more set-up
    notes: list = field(default_factory=list)


def _entry(command: str):
    if command == "vo-run":
        from vo.cli.run import main
    elif command == "vo-depth":
        from vo.cli.depth_cli import main
    elif command == "vo-train":
        from vo.cli.train import main
    elif command == "vo-prep":
        from vo.cli.prep import main
    elif command == "vo-synth":
        from vo.synth.cli import main
    elif command == "vo.export":
        from vo.cli.export import main
    elif command == "vo-eval":
        from eval.cli import main
    elif command == "vo-viz":
        from viz.cli import main
    else:
        raise KeyError(command)
    return main


# ---------------------------------------------------------------- the fixture

def build_template(root: Path) -> Path:
    """Sequence, run, frames, pose files and the user's files once; copied for each case."""
    from vo.cli.run import main as vo_run
    from vo.synth.writer import generate

    data = root / "data"
    generate("s", data, frames=5, seed=0, size=(32, 16))
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = vo_run(["s", "--data-root", str(data), "--out", str(root / "run"), "--size",
                     "64x32", "--threads", "1"])
    assert rc == 0, "the template run failed"
    shutil.copytree(data / "sequences" / "s" / "image_2", root / "frames")
    shutil.copy(data / "sequences" / "s" / "times.txt", root / "frames" / "times.txt")
    shutil.copy(data / "poses" / "s.txt", root / "gt.txt")
    shutil.copy(root / "run" / "poses.txt", root / "pred.txt")
    user = root / "user"
    user.mkdir()
    (user / "thesis.tex").write_text("months of work")
    (user / "notes.csv").write_text("a,b\n1,2\n")
    (user / "table.json").write_text('{"mine": true}\n')
    (user / "paper.tex").write_text("\\section{mine}\n")
    (user / "figure.png").write_bytes(b"\x89PNG\r\n\x1a\nmine")
    (user / "ape.zip").write_bytes(b"PK\x05\x06" + b"\0" * 18)
    (user / "scene.rrd").write_bytes(b"my recording")
    (user / "cloud.ply").write_bytes(b"ply\nmine\n")
    (user / "model.safetensors").write_bytes(b"my weights")
    (user / "gt.npz").write_bytes(b"PK mine")
    (root / "ro").mkdir()
    return root


def instantiate(template: Path, dest: Path) -> None:
    shutil.copytree(template, dest, symlinks=True)
    for f in list(dest.rglob("*.json")):
        text = f.read_text()
        if str(template) in text:
            f.write_text(text.replace(str(template), str(dest)))


def tree(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


# ---------------------------------------------------------------- read-only folders

@contextlib.contextmanager
def read_only(prefix: str):
    """Every write under ``prefix`` fails with EACCES (open for writing, os.open O_CREAT,
    mkdir, os.replace), as a read-only folder would for a user other than root."""
    real_open, real_os_open = builtins.open, os.open
    real_mkdir, real_replace, real_makedirs = os.mkdir, os.replace, os.makedirs

    def under(p) -> bool:
        try:
            return os.path.abspath(os.fspath(p)).startswith(prefix)
        except TypeError:
            return False

    def deny(p):
        raise PermissionError(errno.EACCES, "Permission denied", os.fspath(p))

    def fake_open(file, mode="r", *a, **k):
        if isinstance(file, (str, os.PathLike)) and any(c in mode for c in "wax+") and under(file):
            deny(file)
        return real_open(file, mode, *a, **k)

    def fake_os_open(path, flags, *a, **k):
        if flags & (os.O_CREAT | os.O_WRONLY | os.O_RDWR) and under(path):
            deny(path)
        return real_os_open(path, flags, *a, **k)

    def fake_mkdir(path, *a, **k):
        if under(path):
            deny(path)
        return real_mkdir(path, *a, **k)

    def fake_makedirs(path, *a, **k):
        if under(path) and not os.path.isdir(path):
            deny(path)
        return real_makedirs(path, *a, **k)

    def fake_replace(src, dst, *a, **k):
        if under(dst):
            deny(dst)
        return real_replace(src, dst, *a, **k)

    real_access = os.access

    def fake_access(path, mode, *a, **k):
        if mode & os.W_OK and under(path):
            return False
        return real_access(path, mode, *a, **k)

    builtins.open, os.open, os.mkdir, os.makedirs = fake_open, fake_os_open, fake_mkdir, \
        fake_makedirs
    os.replace, os.access = fake_replace, fake_access
    try:
        yield
    finally:
        builtins.open, os.open, os.mkdir, os.makedirs = real_open, real_os_open, real_mkdir, \
            real_makedirs
        os.replace, os.access = real_replace, real_access


# ---------------------------------------------------------------- running one case

class Timeout(Exception):
    pass


def _alarm(signum, frame):
    raise Timeout


def run_case(case: Case, template: Path, limit_s: int = 20) -> tuple[str, str]:
    with tempfile.TemporaryDirectory(prefix="sweep-") as tmp:
        t = Path(tmp) / "t"
        instantiate(template, t)
        if case.prepare:
            case.prepare(t)
        argv = [a.replace(T, str(t)) if isinstance(a, str) else a for a in case.argv]
        before = tree(t)
        out, err = io.StringIO(), io.StringIO()
        exc_text = ""
        rc = None
        cwd = os.getcwd()
        old = signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(limit_s)
        try:
            ctx = read_only(case.read_only.replace(T, str(t))) if case.read_only else \
                contextlib.nullcontext()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), ctx:
                rc = _entry(case.command)(argv)
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 2
        except Timeout:
            exc_text = f"ran past {limit_s} s (accepted and working)"
        except BaseException as e:  # noqa: BLE001 - a traceback is what the sweep looks for
            exc_text = f"traceback: {type(e).__name__}: {str(e)[:160]}"
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
            os.chdir(cwd)
        after = tree(t)
        # a ledger (rundir.outputs.LEDGER) is the toolkit's record of what it wrote: a command
        # that writes into a run or a folder of its own records its files there
        changed = sorted(k for k in before if after.get(k) != before[k]
                         and Path(k).name != LEDGER)
        if changed:
            return "lost", f"changed or removed: {', '.join(changed[:4])} (rc {rc})"
        if exc_text:
            return "weak", exc_text
        msg = err.getvalue().strip()
        lines = [ln for ln in msg.splitlines() if ln.strip()]
        last = lines[-1] if lines else ""
        if case.expect == "handle":
            if rc != 0:
                return "weak", f"expected to be handled, rc {rc}: {last[:200]}"
            bad = case.check(t) if case.check else None
            return ("lost", bad) if bad else ("ok", "handled")
        if rc == 0:
            return "weak", "accepted (exit 0)" + (f": {last[:160]}" if last else "")
        if "Traceback" in msg:
            return "weak", "traceback in stderr: " + last[:160]
        if rc != 2:
            return "weak", f"exit {rc}: {last[:200]}"
        err_lines = [ln for ln in lines if "error" in ln.lower()]
        if len(err_lines) != 1:
            return "weak", f"{len(err_lines)} error lines: {' | '.join(lines)[:200]}"
        needle = case.needle.replace(T, str(t))
        if needle and needle not in err_lines[0]:
            return "weak", f"does not name {needle!r}: {err_lines[0][:200]}"
        return "ok", err_lines[0][:200]


# ---------------------------------------------------------------- the cases

# argv pieces of the cases (@T: the case's folder)
S = ["s", "--data-root", f"{T}/data"]
RUN = ["--size", "64x32", "--threads", "1", "--no-eval"]
GT, PRED = f"{T}/gt.txt", f"{T}/pred.txt"
TRAIN = ["--data-root", f"{T}/data", "--sequences", "s", "--size", "32x16", "--batch", "2",
         "--steps", "1", "--no-augment", "--workers", "0", "--device", "cpu"]
DEPTH = [f"{T}/frames", "--threads", "1", "--size", "64x32"]
VIZ = [f"{T}/run", "-q"]


def _eval_output_cases(add) -> None:
    """vo-eval: existing user files and inputs at every output flag."""
    add("eval table --csv existing user csv", "vo-eval",
        ["table", f"{T}/run", "--csv", f"{T}/user/notes.csv"], "--csv")
    add("eval table --json existing user json", "vo-eval",
        ["table", f"{T}/run", "--json", f"{T}/user/table.json"], "--json")
    add("eval table --latex existing user tex", "vo-eval",
        ["table", f"{T}/run", "--latex", f"{T}/user/paper.tex"], "--latex")
    add("eval table --csv RUN/motions.txt", "vo-eval",
        ["table", f"{T}/run", "--csv", f"{T}/run/motions.txt"], "--csv")
    add("eval table --csv RUN/depth/000000.npy", "vo-eval",
        ["table", f"{T}/run", "--csv", f"{T}/run/depth/000000.npy"], "--csv")
    add("eval table --csv = --json same file", "vo-eval",
        ["table", f"{T}/run", "--csv", f"{T}/o.txt", "--json", f"{T}/o.txt"], "--json")
    add("eval table --csv inside the sequence folder", "vo-eval",
        ["table", f"{T}/run", "--data-root", f"{T}/data", "--csv",
         f"{T}/data/sequences/s/times.txt"], "--csv")
    add("eval table --plot user folder with its figure name", "vo-eval",
        ["table", f"{T}/run", "--plot", f"{T}/user"], "--plot",
        prepare=lambda t: shutil.copy(t / "user" / "figure.png", t / "user" / "run_s.png"))
    add("eval table --plot a file", "vo-eval",
        ["table", f"{T}/run", "--plot", f"{T}/user/thesis.tex"], "--plot")
    add("eval table --csv read-only folder", "vo-eval",
        ["table", f"{T}/run", "--csv", f"{T}/ro/t.csv"], f"{T}/ro", read_only=f"{T}/ro")
    add("eval traj --save-results existing user zip", "vo-eval",
        ["traj", "--pred", f"{T}/run", "--save-results", f"{T}/user/ape.zip"], "--save-results")
    add("eval traj --save-results the gt file", "vo-eval",
        ["traj", "--pred", PRED, "--gt", GT, "--save-results", GT], "--save-results")
    add("eval traj --save-results RUN/run.json", "vo-eval",
        ["traj", "--pred", f"{T}/run", "--save-results", f"{T}/run/run.json"], "--save-results")
    add("eval traj --save-results read-only folder", "vo-eval",
        ["traj", "--pred", f"{T}/run", "--save-results", f"{T}/ro/a.zip"], f"{T}/ro",
        read_only=f"{T}/ro")
    add("eval traj --plot read-only folder", "vo-eval",
        ["traj", "--pred", f"{T}/run", "--plot", f"{T}/ro"], f"{T}/ro", read_only=f"{T}/ro")
    add("eval traj --plot a file", "vo-eval",
        ["traj", "--pred", f"{T}/run", "--plot", f"{T}/gt.txt"], "--plot")
    add("eval traj --plot into the run (handled)", "vo-eval",
        ["traj", "--pred", f"{T}/run", "--plot", f"{T}/run"], expect="handle",
        check=lambda t: None if list((t / "run").glob("*.png")) else "no PNG written")
    add("eval traj --plot the image folder (an input of the run)", "vo-eval",
        ["traj", "--pred", f"{T}/run", "--plot", f"{T}/data/sequences/s/image_2"], "--plot")
    add("eval snippets --out the run it cuts", "vo-eval",
        ["snippets", "--pred", f"{T}/run", "--length", "3", "--out", f"{T}/run"], "--out")
    add("eval snippets --out a file", "vo-eval",
        ["snippets", "--gt", GT, "--length", "3", "--out", f"{T}/user/thesis.tex"], "--out")
    add("eval snippets --out the data root", "vo-eval",
        ["snippets", "--gt", f"{T}/data/poses/s.txt", "--length", "3", "--out", f"{T}/data"],
        "--out")
    add("eval snippets --out read-only", "vo-eval",
        ["snippets", "--gt", GT, "--length", "3", "--out", f"{T}/ro/sn"], f"{T}/ro",
        read_only=f"{T}/ro")
    add("eval snippets --length 1e9", "vo-eval",
        ["snippets", "--gt", GT, "--length", "1000000000", "--out", f"{T}/sn"], "--length")
    add("eval snippets --times the gt file", "vo-eval",
        ["snippets", "--gt", GT, "--length", "3", "--times", GT, "--out", f"{T}/sn"], GT)


def _eval_number_cases(add) -> None:
    """vo-eval: numbers out of range."""
    add("eval depth --cap inf", "vo-eval",
        ["depth", "--gt", f"{T}/data/sequences/s/depth_2", "--pred", f"{T}/run", "--cap", "inf"],
        "--cap")
    add("eval depth --cap -5", "vo-eval",
        ["depth", "--gt", f"{T}/data/sequences/s/depth_2", "--pred", f"{T}/run", "--cap", "-5"],
        "--cap")
    add("eval depth --min-depth -1", "vo-eval",
        ["depth", "--gt", f"{T}/data/sequences/s/depth_2", "--pred", f"{T}/run", "--min-depth",
         "-1"], "--min-depth")
    add("eval depth --min-depth nan", "vo-eval",
        ["depth", "--gt", f"{T}/data/sequences/s/depth_2", "--pred", f"{T}/run", "--min-depth",
         "nan"], "--min-depth")
    add("eval ate5 --rigid-tol 1e300", "vo-eval",
        ["ate5", "--pred", f"{T}/run", "--rigid-tol", "1e300"], "--rigid-tol")
    add("eval ate5 --length -3", "vo-eval", ["ate5", "--pred", f"{T}/run", "--length", "-3"],
        "--length")
    add("eval traj --length 0", "vo-eval", ["traj", "--pred", f"{T}/run", "--length", "0"],
        "--length")
    add("eval table --length 1e6", "vo-eval",
        ["table", f"{T}/run", "--length", "1000000"], expect="handle")


def _depth_cases(add) -> None:
    """vo-depth: output folders and numbers."""
    add("depth --out a user file", "vo-depth", [*DEPTH, "--out", f"{T}/user/thesis.tex"],
        "--out")
    add("depth --out a run directory", "vo-depth", [*DEPTH, "--out", f"{T}/run"], "--out")
    add("depth --out the data root containing the frames", "vo-depth",
        [f"{T}/data/sequences/s/image_2", "--threads", "1", "--out", f"{T}/data"], "--out")
    add("depth --out inside the input folder", "vo-depth",
        [*DEPTH, "--out", f"{T}/frames/depth"], "--out")
    add("depth --out read-only", "vo-depth", [*DEPTH, "--out", f"{T}/ro/d"], f"{T}/ro",
        read_only=f"{T}/ro")
    add("depth --range nan,1", "vo-depth", [*DEPTH, "--out", f"{T}/d", "--range", "nan,1"],
        "--range")
    add("depth --range 5,1", "vo-depth", [*DEPTH, "--out", f"{T}/d", "--range", "5,1"],
        "--range")
    add("depth --scale -1", "vo-depth", [*DEPTH, "--out", f"{T}/d", "--scale", "-1"], "--scale")
    add("depth --scale nan", "vo-depth", [*DEPTH, "--out", f"{T}/d", "--scale", "nan"],
        "--scale")
    add("depth --camera-height inf", "vo-depth",
        [*DEPTH, "--out", f"{T}/d", "--camera-height", "inf"], "--camera-height")
    add("depth --size 0x0", "vo-depth", [f"{T}/frames", "--out", f"{T}/d", "--size", "0x0"],
        "--size")
    add("depth --K nan,1,1,1", "vo-depth", [*DEPTH, "--out", f"{T}/d", "--K", "nan,50,16,8"],
        "--K")
    add("depth --frames 4:2", "vo-depth", [*DEPTH, "--out", f"{T}/d", "--frames", "4:2"],
        "--frames")
    add("depth --fps inf", "vo-depth", [*DEPTH, "--out", f"{T}/d", "--fps", "inf"], "--fps")


def _run_cases(add) -> None:
    """vo-run: output folders and numbers."""
    add("run --out a user file", "vo-run", [*S, *RUN, "--out", f"{T}/user/thesis.tex"],
        "thesis.tex")
    add("run --out inside the sequence folder", "vo-run",
        [*S, *RUN, "--out", f"{T}/data/sequences/s/run"], "--out")
    add("run --out the image folder (folder format)", "vo-run",
        [f"{T}/frames", "--format", "folder", "--fov", "60", *RUN, "--out", f"{T}/frames"],
        "--out")
    add("run --overwrite a user folder", "vo-run",
        [*S, *RUN, "--out", f"{T}/user", "--overwrite"], "not a run")
    add("run --out read-only", "vo-run", [*S, *RUN, "--out", f"{T}/ro/r"], f"{T}/ro",
        read_only=f"{T}/ro")
    add("run --camera-height -1", "vo-run",
        [*S, *RUN, "--out", f"{T}/r", "--camera-height", "-1"], "--camera-height")
    add("run --camera-height nan", "vo-run",
        [*S, *RUN, "--out", f"{T}/r", "--camera-height", "nan"], "--camera-height")
    add("run --refine-adapt-scale nan", "vo-run",
        [*S, *RUN, "--out", f"{T}/r", "--refine-adapt-scale", "nan"], "--refine-adapt-scale")
    add("run --refine-loss-scales 0", "vo-run",
        [*S, *RUN, "--out", f"{T}/r", "--refine-loss-scales", "0"], "--refine-loss-scales")
    add("run --fov 180", "vo-run",
        [f"{T}/frames", "--format", "folder", "--fov", "180", *RUN, "--out", f"{T}/r"], "--fov")
    add("run --fps inf", "vo-run",
        [f"{T}/frames", "--format", "folder", "--fov", "60", "--fps", "inf", *RUN, "--out",
         f"{T}/r"], "--fps")
    add("run --K 0,0,0,0", "vo-run",
        [f"{T}/frames", "--format", "folder", "--K", "0,0,0,0", *RUN, "--out", f"{T}/r"], "--K")
    add("run --calib a folder", "vo-run",
        [f"{T}/frames", "--format", "folder", "--calib", f"{T}/user", *RUN, "--out", f"{T}/r"],
        "--calib")
    add("run --every -1", "vo-run", [*S, *RUN, "--out", f"{T}/r", "--every", "-1"], "--every")
    add("run --batch 1e9", "vo-run", [*S, *RUN, "--out", f"{T}/r", "--batch", "1000000000"],
        "1000000000 frame")


def _train_cases(add) -> None:
    """vo-train: output folders, numbers and the --init file."""
    add("train --out a user file", "vo-train", [*TRAIN, "--out", f"{T}/user/thesis.tex"],
        "--out")
    add("train --out the data root", "vo-train", [*TRAIN, "--out", f"{T}/data"], "--out")
    add("train --out inside the sequence", "vo-train",
        [*TRAIN, "--out", f"{T}/data/sequences/s/train"], "--out")
    add("train --out read-only", "vo-train", [*TRAIN, "--out", f"{T}/ro/tr"], f"{T}/ro",
        read_only=f"{T}/ro")
    for flag, value in (("--lr", "-1"), ("--beta2", "nan"), ("--max-nonfinite", "-1"),
                        ("--ckpt-every", "0"), ("--log-every", "0"), ("--workers", "-1"),
                        ("--keep-periodic", "-1"), ("--time-limit-s", "nan"),
                        ("--w-l1", "-1"), ("--w-ssim", "nan"), ("--w-smooth", "inf"),
                        ("--steps", "-1")):
        add(f"train {flag} {value}", "vo-train", [*TRAIN, "--out", f"{T}/tr", flag, value], flag)
    add("train --set model.ssim_weight=nan", "vo-train",
        [*TRAIN, "--out", f"{T}/tr", "--set", "model.ssim_weight=nan"], "ssim_weight")
    add("train --init a user file", "vo-train",
        [*TRAIN, "--out", f"{T}/tr", "--init", f"{T}/user/model.safetensors"], "model.safetensors")


def _prep_cases(add) -> None:
    """vo-prep: output folders and numbers."""
    add("prep strips --out the data root", "vo-prep",
        ["strips", "s", "--data-root", f"{T}/data", "--out", f"{T}/data", "--size", "32x16"],
        "--out")
    add("prep strips --out inside the sequence", "vo-prep",
        ["strips", "s", "--data-root", f"{T}/data", "--out", f"{T}/data/sequences/s/st",
         "--size", "32x16"], "--out")
    add("prep strips --out a user folder", "vo-prep",
        ["strips", "s", "--data-root", f"{T}/data", "--out", f"{T}/user", "--size", "32x16"],
        "--out")
    add("prep strips --size 0x16", "vo-prep",
        ["strips", "s", "--data-root", f"{T}/data", "--out", f"{T}/st", "--size", "0x16"],
        "--size")
    add("prep strips --out read-only", "vo-prep",
        ["strips", "s", "--data-root", f"{T}/data", "--out", f"{T}/ro/st", "--size", "32x16"],
        f"{T}/ro", read_only=f"{T}/ro")
    add("prep eigen-gt --out existing user npz", "vo-prep",
        ["eigen-gt", "--raw", f"{T}/data", "--out", f"{T}/user/gt.npz"], "--out")
    add("prep masks --score nan", "vo-prep",
        ["masks", "s", "--data-root", f"{T}/data", "--score", "nan"], "--score")
    add("prep masks --score -1", "vo-prep",
        ["masks", "s", "--data-root", f"{T}/data", "--score", "-1"], "--score")
    add("prep import-masks SRC = the sequence's own masks", "vo-prep",
        ["import-masks", f"{T}/data/sequences/s/instances_2", "--data-root", f"{T}/data",
         "--sequence", "s", "--force"], "instances_2")


def _synth_argv(name: str = "x", root: str = f"{T}/data", frames: str = "3",
                size: str = "32x16") -> list[str]:
    return [name, "--data-root", root, "--frames", frames, "--size", size, "--quiet"]


def _synth_cases(add) -> None:
    """vo-synth: names, data roots and numbers."""
    add("synth name ../escape (outside the data root)", "vo-synth",
        _synth_argv(name="../escape"), "name")
    add("synth --data-root a user file", "vo-synth", _synth_argv(root=f"{T}/user/thesis.tex"),
        "thesis.tex")
    add("synth --size 0x0", "vo-synth", _synth_argv(size="0x0"), "--size")
    add("synth --size 100000x100000", "vo-synth", _synth_argv(size="100000x100000"), "--size")
    add("synth --frames 1e9", "vo-synth", _synth_argv(frames="1000000000"), "--frames")
    add("synth --data-root read-only", "vo-synth", _synth_argv(root=f"{T}/ro"), f"{T}/ro",
        read_only=f"{T}/ro")


def _export_cases(add) -> None:
    """vo.export: destinations and sizes."""
    add("export DST an existing user file", "vo.export",
        [f"{T}/tr.safetensors", f"{T}/user/model.safetensors"], "DST",
        prepare=_training_checkpoint)
    add("export DST read-only", "vo.export",
        [f"{T}/tr.safetensors", f"{T}/ro/m.safetensors"], f"{T}/ro", read_only=f"{T}/ro",
        prepare=_training_checkpoint)
    add("export DST a run file", "vo.export",
        [f"{T}/tr.safetensors", f"{T}/run/poses.txt"], "DST", prepare=_training_checkpoint)
    add("export --onnx a user folder", "vo.export", ["--onnx", f"{T}/user"], "--onnx")
    add("export --onnx a file", "vo.export", ["--onnx", f"{T}/user/thesis.tex"], "--onnx")
    add("export --size 0x0", "vo.export", ["--onnx", f"{T}/on", "--size", "0x0"], "--size")
    add("export --size 100000x100000", "vo.export",
        ["--onnx", f"{T}/on", "--size", "100000x100000"], "--size")


def _viz_cases(add) -> None:
    """vo-viz: output files and numbers."""
    add("viz --out an existing user file", "vo-viz", [*VIZ, "--out", f"{T}/user/scene.rrd"],
        "--out")
    add("viz --ply an existing user file", "vo-viz", [*VIZ, "--ply", f"{T}/user/cloud.ply"],
        "--ply")
    add("viz --out inside the image folder", "vo-viz",
        [*VIZ, "--out", f"{T}/data/sequences/s/image_2/x.rrd"], "--out")
    add("viz --ply RUN/motions.txt", "vo-viz", [*VIZ, "--ply", f"{T}/run/motions.txt"], "--ply")
    add("viz --out = --ply", "vo-viz", [*VIZ, "--out", f"{T}/a.rrd", "--ply", f"{T}/a.rrd"],
        "--ply")
    add("viz --out read-only", "vo-viz", [*VIZ, "--out", f"{T}/ro/a.rrd"], f"{T}/ro",
        read_only=f"{T}/ro")
    add("viz --voxel nan", "vo-viz", [*VIZ, "--out", f"{T}/a.rrd", "--voxel", "nan"], "--voxel")
    add("viz --grpc-port 0", "vo-viz", [*VIZ, "--out", f"{T}/a.rrd", "--grpc-port", "-1"],
        "--grpc-port")
    add("viz --jpeg-quality 101", "vo-viz",
        [*VIZ, "--out", f"{T}/a.rrd", "--jpeg-quality", "101"], "--jpeg-quality")
    add("viz --max-depth inf", "vo-viz", [*VIZ, "--out", f"{T}/a.rrd", "--max-depth", "inf"],
        "--max-depth")


# The cases, one group per command: each ``add(name, command, argv, needle, ...)`` is a Case.
_CASE_GROUPS = (_eval_output_cases, _eval_number_cases, _depth_cases, _run_cases, _train_cases,
                _prep_cases, _synth_cases, _export_cases, _viz_cases)


def cases() -> list[Case]:
    c: list[Case] = []

    def add(*a, **k):
        c.append(Case(*a, **k))

    for group in _CASE_GROUPS:
        group(add)
    return c


def _training_checkpoint(t: Path) -> None:
    import torch

    from vo.method.checkpoint import save_training_checkpoint
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    cfg = ModelConfig(mode="baseline")
    model = Struct2Depth(cfg)
    save_training_checkpoint(t / "tr.safetensors", model, torch.optim.Adam(model.parameters()),
                             1, {"model": cfg.to_dict()})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-k", default="", help="run only cases whose name contains this")
    ap.add_argument("-v", action="store_true", help="print every case")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    start = time.time()
    counts = {"ok": 0, "weak": 0, "lost": 0}
    bad = []
    with tempfile.TemporaryDirectory(prefix="sweep-tpl-") as tpl:
        template = build_template(Path(tpl) / "t")
        todo = [c for c in cases() if a.k in c.name]
        for case in todo:
            verdict, why = run_case(case, template)
            counts[verdict] += 1
            if verdict != "ok":
                bad.append((verdict, case, why))
            if a.v:
                print(f"{verdict:4}  {case.command:9} {case.name}: {why}", flush=True)
    print(f"{len(todo)} cases in {time.time() - start:.0f} s: ok {counts['ok']}, "
          f"weak {counts['weak']}, lost {counts['lost']}")
    for verdict, case, why in sorted(bad, key=lambda b: (b[0] != "lost", b[1].command)):
        print(f"  {verdict:4}  {case.command:9} {case.name}: {why}")
    return 1 if counts["lost"] else 0


if __name__ == "__main__":
    sys.exit(main())
