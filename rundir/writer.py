"""Writing the run directory (format: docs/run-directory.md), complete or absent.

:class:`RunWriter` streams a run into ``RUN_DIR.partial-<pid>`` and renames it into place as
its last act, with a ledger (``.vo-written.json``) of the SHA-256 of every file it wrote;
``--overwrite`` replaces only a directory whose ``run.json`` says it is a run and whose files
the ledger proves the toolkit's, never one that is or contains the input
(:func:`check_out_dir`), and removes only those files (:func:`replace_run`); ``.partial-PID``
folders of dead runs are removed (:func:`remove_stale_partials`). Torch-free: ``vo`` writes
with it.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import platform
import shutil
import sys
from importlib import metadata
from pathlib import Path

import numpy as np

from rundir.atomic import write_text_atomic
from rundir.format import RUN_FORMAT, RUN_FORMAT_VERSION
from rundir.kitti import format_times, pose_line
from rundir.outputs import (
    LEDGER,
    RUN_LEDGER_BY,
    OutputPathError,
    check_run_overwrite,
    ledger_text,
    remove_run_files,
    sha256_file,
)


def package_versions() -> dict[str, str]:
    """Versions recorded in ``run.json``: vo, python, numpy and torch when the writer's
    process has it loaded (vo-run always has; this module never imports it)."""
    vo = sys.modules.get("vo")
    try:
        vo_version = getattr(vo, "__version__", None) or metadata.version("struct2depth-vo")
    except metadata.PackageNotFoundError:  # pragma: no cover - a source tree without install
        vo_version = "unknown"
    versions = {"vo": vo_version, "python": platform.python_version(), "numpy": np.__version__}
    torch = sys.modules.get("torch")
    if torch is not None:
        versions["torch"] = torch.__version__
    return versions


def check_out_dir(out: Path, overwrite: bool, protect: tuple = ()) -> None:
    """Refuse a run directory ``out`` that would destroy something the toolkit did not write.

    ``out`` may not be, or contain, any path of ``protect`` (the data root, the sequence
    folder); an existing ``out`` may only be replaced with ``overwrite`` and only when its
    ``run.json`` says it is a run and it holds only what a run writes
    (:func:`rundir.outputs.check_run_overwrite`); an empty folder is used as it is. Raises
    FileExistsError naming the directory.
    """
    out = Path(out).resolve()
    for p in protect:
        if p is None:
            continue
        p = Path(p).resolve()
        if p.is_relative_to(out):
            what = "is" if p == out else "contains"
            raise FileExistsError(f"--out {out} {what} the input data {p}; choose another "
                                  f"run directory")
    if out.is_dir() and not out.is_symlink() and not any(out.iterdir()):
        return  # an empty folder holds nothing to lose: the run goes into it
    if out.exists() or out.is_symlink():
        try:
            check_run_overwrite(out)  # a run must prove it is one; only its files go
        except OutputPathError as exc:
            raise FileExistsError(str(exc)) from None
        if not overwrite:
            raise FileExistsError(f"{out}: run directory exists (use --overwrite)")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # someone else's process, or we cannot tell: leave it alone
    return True


def remove_stale_partials(out: Path) -> list[Path]:
    """Remove ``OUT.partial-PID`` folders left by runs whose process is gone (killed runs)."""
    out = Path(out)
    removed = []
    prefix = f"{out.name}.partial-"
    try:
        siblings = list(out.parent.iterdir())
    except OSError:
        return removed
    for p in siblings:
        pid = p.name[len(prefix):]
        if (p.name.startswith(prefix) and pid.isdigit() and int(pid) != os.getpid()
                and p.is_dir() and not p.is_symlink() and not _pid_alive(int(pid))):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def _free_name(path: Path, tag: str) -> Path:
    """``PATH.TAG-PID``, or with ``-N`` after it, whichever name is free."""
    base = path.with_name(f"{path.name}.{tag}-{os.getpid()}")
    candidate, n = base, 1
    while candidate.exists() or candidate.is_symlink():
        candidate, n = base.with_name(f"{base.name}-{n}"), n + 1
    return candidate


def _move_back(src: Path, dst: Path) -> bool:
    """Move ``src`` to ``dst`` only if nothing is there (never over an entry of the new run)."""
    if dst.exists() or dst.is_symlink():
        return False
    try:
        if src.is_dir() and not src.is_symlink():
            os.rename(src, dst)  # fails onto a folder that is not empty or a file
        else:
            os.link(src, dst, follow_symlinks=False)  # fails when dst appeared meanwhile
            os.unlink(src)
    except OSError:
        return False
    return True


def replace_run(out: Path, new: Path) -> list[Path]:
    """Put the finished run ``new`` in place of the old run ``out``, losing nothing.

    The old run is renamed aside first (one atomic step: from then on nothing can be added to
    it by its name), the new one renamed into place, and only then is the old one checked
    against its ledger (:func:`rundir.outputs.remove_run_files`): its proven files are
    removed one by one; anything else, a file that appeared after the last check or one
    changed since the run wrote it, is moved back into the run where its name is free, else
    kept in ``OUT.old-PID/``. Each is reported on stderr. Returns the paths kept.
    """
    old = _free_name(out, "old")
    os.replace(out, old)
    os.replace(new, out)
    left = remove_run_files(old, was=out)
    kept, back = [], []
    for name in left:
        if _move_back(old / name, out / name):
            back.append(out / name)
        else:
            kept.append(old / name)
    if left and not kept:  # all of it put back: the emptied old run goes
        try:
            os.rmdir(old)
        except OSError:
            kept.append(old)
    if back:
        print(f"vo-run: note: {', '.join(p.name for p in back)} appeared in {out} while the "
              f"run was replaced; left in the new run (not deleted)", file=sys.stderr)
    if kept:
        print(f"vo-run: note: {old} keeps what the old run held that the toolkit cannot "
              f"prove it wrote ({', '.join(p.name for p in kept)}: added or changed after "
              f"the check); nothing of it was deleted", file=sys.stderr)
    return back + kept


class RunWriter:
    """Streams a run into ``RUN_DIR.partial-<pid>`` and renames it to ``RUN_DIR`` on success.

    Until :meth:`finish` nothing exists under the final name, so an interrupted run never
    leaves files that look finished. An existing ``RUN_DIR`` is replaced only by a finished
    run (moved aside, then removed), never half-overwritten.
    """

    def __init__(self, out: Path, overwrite: bool = False, protect: tuple = ()):
        self.out = Path(out).resolve()
        self.overwrite = overwrite
        check_out_dir(self.out, overwrite, protect)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(self.out)
        self.tmp = self.out.with_name(f"{self.out.name}.partial-{os.getpid()}")
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        (self.tmp / "depth").mkdir(parents=True)
        # streamed over the run, closed by finish() / abort()
        self._poses = open(self.tmp / "poses.txt", "w")  # noqa: SIM115
        self._motions = open(self.tmp / "motions.txt", "w")  # noqa: SIM115
        self._objects = None
        self._hashes: dict[str, str] = {}  # the ledger's entries known as they were written
        self.kept: list[Path] = []  # what replacing an old run left in place (finish)
        self.frames_written = 0
        self.T_w_k = np.eye(4)

    # The trajectory is chained here: T_w_k+1 = T_w_k @ T_k_k+1.
    def add_first_pose(self) -> None:
        self._poses.write(pose_line(self.T_w_k) + "\n")

    def add_motion(self, T_k_k1: np.ndarray) -> np.ndarray:
        """Append ``T_k_k+1``; returns ``T_w_k+1``."""
        T_k_k1 = np.asarray(T_k_k1, dtype=np.float64)
        if not np.all(np.isfinite(T_k_k1)):
            raise FloatingPointError("non-finite motion predicted; refusing to write it")
        self._motions.write(pose_line(T_k_k1) + "\n")
        self.T_w_k = self.T_w_k @ T_k_k1
        self._poses.write(pose_line(self.T_w_k) + "\n")
        return self.T_w_k

    def add_depth(self, frame: int, depth: np.ndarray) -> None:
        """Depth of absolute frame ``frame`` as float16 (H, W)."""
        depth = np.asarray(depth, dtype=np.float32).squeeze()
        if depth.ndim != 2:
            raise ValueError(f"depth must be (H, W), got {depth.shape}")
        buf = io.BytesIO()
        np.save(buf, depth.astype(np.float16))
        data = buf.getvalue()
        name = f"depth/{frame:06d}.npy"
        with open(self.tmp / name, "wb") as fh:
            fh.write(data)
        self._hashes[name] = hashlib.sha256(data).hexdigest()
        self.frames_written += 1

    def add_object(self, record: dict) -> None:
        if self._objects is None:
            self._objects = open(self.tmp / "objects.jsonl", "w")  # noqa: SIM115 (as above)
        self._objects.write(json.dumps(record) + "\n")

    def write_json(self, name: str, data: dict) -> None:
        write_text_atomic(self.tmp / name, json.dumps(data, indent=1) + "\n")

    def write_times(self, times: np.ndarray) -> None:
        write_text_atomic(self.tmp / "times.txt", format_times(times))

    def write_tum_poses(self) -> None:
        """``poses_tum.txt``: poses.txt as TUM lines ``t tx ty tz qx qy qz qw`` (evo_traj --tum),
        timestamps from times.txt (10 Hz when the run has none)."""
        from scipy.spatial.transform import Rotation

        poses = np.loadtxt(self.tmp / "poses.txt", ndmin=2).reshape(-1, 3, 4)
        tfile = self.tmp / "times.txt"
        times = np.loadtxt(tfile, ndmin=1) if tfile.is_file() else np.arange(len(poses)) / 10.0
        q = Rotation.from_matrix(poses[:, :, :3]).as_quat()  # x y z w
        write_text_atomic(self.tmp / "poses_tum.txt", "".join(
            f"{t:.6f} {p[0, 3]:.9e} {p[1, 3]:.9e} {p[2, 3]:.9e} "
            f"{qi[0]:.9f} {qi[1]:.9f} {qi[2]:.9f} {qi[3]:.9f}\n"
            for t, p, qi in zip(times[:len(poses)], poses, q)))

    def _write_ledger(self) -> None:
        """The ledger of every file of the run (those written beside this writer, such as
        ``gt_poses.txt``, too: the partial folder is this writer's alone) but ``run.json``,
        which proves itself by its content (its timings would make the ledger differ between
        two runs that are otherwise byte for byte the same)."""
        written = dict(self._hashes)
        for p in sorted(self.tmp.rglob("*")):
            rel = p.relative_to(self.tmp).as_posix()
            if p.is_file() and not p.is_symlink() and rel not in written:
                written[rel] = sha256_file(p)
        files = {rel: {"sha256": sha, "by": RUN_LEDGER_BY} for rel, sha in written.items()}
        write_text_atomic(self.tmp / LEDGER, ledger_text(files))

    def finish(self, manifest: dict) -> Path:
        """Close the files, write the ledger, ``run.json`` last, and move the run into place."""
        for f in (self._poses, self._motions, self._objects):
            if f is not None:
                f.flush()
                os.fsync(f.fileno())
                f.close()
        self.write_tum_poses()
        manifest = {"format": RUN_FORMAT, "version": RUN_FORMAT_VERSION, **manifest,
                    "versions": package_versions()}
        self._write_ledger()
        self.write_json("run.json", manifest)
        try:
            # again at the end: a directory may have appeared at the run's name meanwhile
            check_out_dir(self.out, self.overwrite)
        except FileExistsError as exc:
            kept = self.out.with_name(f"{self.out.name}.new-{os.getpid()}")
            os.replace(self.tmp, kept)
            raise FileExistsError(f"{exc}; the finished run is kept in {kept}") from None
        if self.out.is_dir() and not any(self.out.iterdir()):
            os.rmdir(self.out)  # the empty folder --out named
            os.replace(self.tmp, self.out)
        elif self.out.exists():
            self.kept = replace_run(self.out, self.tmp)
        else:
            os.replace(self.tmp, self.out)
        return self.out

    def abort(self) -> None:
        """Remove the partial directory, even when closing a file fails (ENOSPC on a full disk
        surfaces at close, when the buffer is flushed)."""
        try:
            for f in (self._poses, self._motions, self._objects):
                if f is not None and not f.closed:
                    with contextlib.suppress(OSError):
                        f.close()
        finally:
            shutil.rmtree(self.tmp, ignore_errors=True)
