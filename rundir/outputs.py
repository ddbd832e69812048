"""The one output-path guard: every command asks it before it writes a path it was given.

The toolkit never overwrites or deletes what it did not write (docs/reliability.md). A path
named on the command line may be a user's file, an input of the same command, a file of a
run directory or a folder of someone's files; each command that writes asks here first:

- :func:`check_output_file` for one output file (``--csv``, ``--ply``, ``--out FILE.rrd``,
  ``vo.export``'s DST, ...): refused when it is a folder, one of the command's inputs (the
  same file, also through a symlink), inside an input folder, or a file of a run directory.
- :func:`check_output_dir` for an output folder (``vo-depth --out``, ``vo-eval snippets
  --out``, ``vo-train --out``, ...): refused when it is a file, is or contains an input, or
  holds files without the marker that proves this command wrote the folder.
- :func:`check_run_overwrite` for ``vo-run --overwrite``: only a directory that proves it is
  a run (its manifest and its files) and holds nothing but files the ledger below proves the
  toolkit wrote is replaced (:func:`run_removal_plan`; a run older than its ledger by the
  type and content of each file), and then only those files go (:func:`remove_run_files`).
- :func:`write_owned` / :func:`written_by_toolkit` / :func:`check_replaceable` /
  :func:`record_many`: the ledger ``.vo-written.json`` of a folder records the SHA-256 of
  each file a command wrote there (every file of a run, vo-eval's tables, ``ape.zip``,
  ``--plot`` PNGs and snippets, vo-viz's ``--out`` / ``--ply``, the depth ``.npz``). A file
  is the toolkit's only while its bytes are still the recorded ones: one the user edited or
  made is never overwritten (by :func:`check_output_file`) or removed (by
  :func:`check_run_overwrite`, ``vo-eval snippets``).

Every refusal is an :class:`OutputPathError` (a :class:`rundir.errors.FormatError`, so a
ValueError: the command lines print it as one line and exit 2) naming the flag and path.
Torch-free.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from rundir.errors import FormatError

PathLike = str | os.PathLike

#: The names vo-run writes into a run directory (docs/run-directory.md): no other command
#: writes there under them. What ``vo-run --overwrite`` may remove the ledger decides
#: (:func:`run_removal_plan`), not these names.
RUN_FILES = frozenset({"run.json", "poses.txt", "poses_tum.txt", "motions.txt", "times.txt",
                       "depth", "objects.jsonl", "object_tracks.json", "gt_poses.txt"})
#: The ledger of the files the toolkit wrote into a folder (name -> sha256).
LEDGER = ".vo-written.json"
LEDGER_FORMAT = "vo-written"
_DEPTH_NAME = re.compile(r"^\d{6}\.npy$")


class OutputPathError(FormatError):
    """An output path would overwrite or delete something the toolkit did not write."""


def _resolve(p: PathLike) -> Path:
    return Path(os.path.abspath(os.path.expanduser(os.fspath(p)))).resolve()


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _check_parent(path: Path, flag: str) -> None:
    """The nearest existing ancestor of ``path`` must be a folder we may write in."""
    anc = path.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise OutputPathError(f"{flag} {path}: {anc} is a file, not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputPathError(f"{flag} {path}: cannot write in {anc} (permission denied or "
                              f"read-only)")


def enclosing_run(path: PathLike) -> Path | None:
    """The run directory ``path`` lies in (its parent or a folder above), or None."""
    from rundir.format import is_run_dir

    p = _resolve(path)
    for anc in p.parents:
        if is_run_dir(anc):
            return anc
    return None


def check_output_file(path: PathLike, flag: str, inputs: Iterable = (),
                      input_dirs: Iterable = (),
                      own: Callable[[Path], bool] | None = None) -> Path:
    """Refuse writing the file ``path`` (given as ``flag``) when it would destroy something.

    ``inputs``: files the command reads (refused when ``path`` is one of them, by identity,
    so a symlink or ``./x`` is caught too); ``input_dirs``: folders it reads (an image
    folder, a sequence: nothing may be written inside). A file of a run directory
    (:data:`RUN_FILES`) is refused too. A file already at ``path`` is replaced only when the
    toolkit can prove it wrote it: its folder's ledger records its present bytes
    (:func:`written_by_toolkit`) or ``own(path)`` recognises one of the toolkit's formats;
    a file of the user's under that name is refused (it was overwritten). Returns ``path``
    as a Path.
    """
    p = Path(os.path.expanduser(os.fspath(path)))
    if p.is_dir():
        raise OutputPathError(f"{flag} {path} is a directory; expected a file name "
                              f"({flag} DIR/name)")
    _check_parent(p, flag)
    rp = _resolve(p)
    for i in inputs:
        if i is None:
            continue
        i = Path(i)
        if (p.exists() and _same_file(p, i)) or rp == _resolve(i):
            raise OutputPathError(f"{flag} {path} is the input {i}; writing it would destroy "
                                  f"it: choose another file")
    for d in input_dirs:
        if d is None:
            continue
        if rp.is_relative_to(_resolve(d)):
            raise OutputPathError(f"{flag} {path} is inside the input folder {d}; write "
                                  f"somewhere else")
    run = enclosing_run(rp)
    if run is not None and rp.relative_to(run).parts[0] in RUN_FILES:
        raise OutputPathError(f"{flag} {path} is a file of the run directory {run}; writing "
                              f"it would destroy the run: choose another file")
    if (p.exists() or p.is_symlink()) and not (written_by_toolkit(p) or (own and own(p))):
        raise OutputPathError(f"{flag} {path} exists and the toolkit did not write it (or it "
                              f"was changed since); choose a new name or remove it yourself")
    return p


def check_output_dir(path: PathLike, flag: str, owned: Callable[[Path], bool], what: str,
                     inputs: Iterable = ()) -> Path:
    """Refuse writing into the folder ``path`` (given as ``flag``) unless it is new, empty or
    one ``owned(path)`` proves this command wrote (``what`` names the proof in the message).

    ``inputs``: files and folders the command reads; the folder may not be or contain one.
    Returns ``path`` as a Path.
    """
    p = Path(os.path.expanduser(os.fspath(path)))
    if p.exists() and not p.is_dir():
        raise OutputPathError(f"{flag} {path} is a file; expected a folder")
    _check_parent(p / "x", flag)
    rp = _resolve(p)
    for i in inputs:
        if i is None:
            continue
        ri = _resolve(i)
        if ri.is_relative_to(rp):
            how = "is" if ri == rp else "contains"
            raise OutputPathError(f"{flag} {path} {how} the input {i}; choose another folder")
    if p.is_dir():
        try:
            entries = [e for e in p.iterdir() if not e.name.startswith(".")]
        except OSError as exc:
            raise OutputPathError(f"{flag} {path}: cannot list the folder ({exc})") from None
        if entries and not owned(p):
            raise OutputPathError(f"{flag} {path} holds files this command did not write "
                                  f"(no {what}); give a new or empty folder")
    return p


def json_marker(name: str, check: Callable[[dict], bool]) -> Callable[[Path], bool]:
    """An ``owned`` test for :func:`check_output_dir`: ``DIR/name`` is a JSON object that
    ``check`` accepts."""
    def owned(folder: Path) -> bool:
        try:
            data = json.loads((folder / name).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False
        return isinstance(data, dict) and bool(check(data))
    return owned


def run_dir_proof(path: PathLike) -> str | None:
    """Why ``path`` is not a complete run directory vo-run wrote, or None when it is one:
    ``run.json`` with the format and version, ``poses.txt`` a file, ``depth/`` (if there)
    a folder of ``NNNNNN.npy``."""
    from rundir.format import RUN_FORMAT, RUN_FORMAT_VERSION

    p = Path(path)
    try:
        manifest = json.loads((p / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "no readable run.json"
    if (not isinstance(manifest, dict) or manifest.get("format") != RUN_FORMAT
            or manifest.get("version") != RUN_FORMAT_VERSION):
        return f"run.json is not a vo-run manifest of version {RUN_FORMAT_VERSION}"
    if not (p / "poses.txt").is_file() or (p / "poses.txt").is_symlink():
        return "no poses.txt"
    depth = p / "depth"
    if depth.exists():
        if not depth.is_dir() or depth.is_symlink():
            return "depth is not a folder"
        odd = [e.name for e in depth.iterdir() if not _DEPTH_NAME.match(e.name)]
        if odd:
            return f"depth/ holds files a run does not write ({', '.join(sorted(odd)[:3])})"
    return None


def check_run_overwrite(out: PathLike) -> None:
    """``vo-run --overwrite OUT``: OUT must prove it is a run and hold only files the toolkit
    can prove it wrote (:func:`run_removal_plan`)."""
    from rundir.format import RUN_FORMAT

    out = Path(out)
    if not out.is_dir() or out.is_symlink():
        raise OutputPathError(f"{out} exists and is not a run directory; --overwrite replaces "
                              f"only runs, so remove or rename it yourself")
    why = run_dir_proof(out)
    if why is not None:
        raise OutputPathError(f"{out} exists and is not a run directory ({why}; a run has a "
                              f"run.json with \"format\": \"{RUN_FORMAT}\" and its files); "
                              f"--overwrite replaces only runs, so remove or rename it yourself")
    foreign = run_removal_plan(out).foreign
    if foreign:
        raise OutputPathError(f"{out} holds files a run does not write or that changed since "
                              f"the toolkit wrote them ({', '.join(foreign[:5])}"
                              f"{', ...' if len(foreign) > 5 else ''}); --overwrite would delete "
                              f"them: move them out first (files vo-eval wrote there go with "
                              f"the run while unchanged)")


#: The ``by`` of the ledger entries vo-run records for the files of a run it wrote.
RUN_LEDGER_BY = "vo-run"
#: Columns of each numeric table a run writes (a run older than its ledger is checked by them).
_RUN_TABLES = {"poses.txt": 12, "motions.txt": 12, "gt_poses.txt": 12, "poses_tum.txt": 8,
               "times.txt": 1}
_NPY_MAGIC = b"\x93NUMPY"


@dataclass
class RemovalPlan:
    """What replacing a run may remove (``files``, then the emptied ``folders``, deepest
    first, the ledger last) and what it may not (``foreign``: paths relative to the run)."""

    files: list[Path] = field(default_factory=list)
    folders: list[Path] = field(default_factory=list)
    foreign: list[str] = field(default_factory=list)


def run_removal_plan(out: PathLike, was: PathLike | None = None) -> RemovalPlan:
    """Sort every entry of the run directory ``out`` into what may go with the run and what
    may not; the type and the bytes decide, never the name alone.

    A file may go when a ledger records its present bytes: the run's own ``.vo-written.json``
    (vo-run records each file it writes, ``depth/NNNNNN.npy`` included, and vo-eval / vo-viz
    theirs: ``recording.rrd`` only so), or, in a subfolder, that folder's; ``run.json``, the
    one file of a run the ledger leaves out, when it is a vo-run manifest. A run written
    before vo-run kept a ledger is checked by type and content instead: each table a regular
    file of numbers in its columns, ``objects.jsonl`` JSON lines, ``depth/`` NNNNNN.npy
    arrays, and ``gt_poses.txt`` only where its run.json names it as the run's copy. A
    symlink, a device, a folder that holds anything not provable: never. ``was``: the path
    the run was written to, where it has been renamed aside since (``out`` by default).
    """
    out = Path(out)
    was = Path(was) if was is not None else out
    top = _read_ledger(out)
    by_run = top is not None and any(isinstance(e, dict) and e.get("by") == RUN_LEDGER_BY
                                     for e in top.values())
    manifest = None
    if not by_run:
        try:
            manifest = json.loads((out / "run.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            manifest = None

    def ours(p: Path, rel: str) -> bool:
        if rel == "run.json":
            return _is_run_manifest(p)  # not in the ledger: it proves itself
        entry = (top or {}).get(rel)
        if isinstance(entry, dict):
            try:
                if entry.get("sha256") == sha256_file(p):
                    return True
            except OSError:
                return False
        if "/" in rel and written_by_toolkit(p):
            return True
        return not by_run and _old_run_file(p, rel, manifest, was)

    plan = RemovalPlan()
    _sort_entries(out, "", ours, plan)
    if (out / LEDGER).is_file() and not (out / LEDGER).is_symlink() and top is not None:
        plan.files.append(out / LEDGER)  # last: until then the files it records stay proven
    return plan


def _sort_entries(folder: Path, prefix: str, ours, plan: RemovalPlan) -> bool:
    """Add ``folder``'s entries to ``plan``; True when every one of them may go."""
    import stat

    try:
        entries = sorted(folder.iterdir())
    except OSError:
        plan.foreign.append(prefix.rstrip("/") or ".")
        return False
    clean = True
    for e in entries:
        rel = prefix + e.name
        if rel == LEDGER:
            continue  # the run's ledger: decided by the caller
        try:
            mode = os.lstat(e).st_mode
        except OSError:
            continue  # gone meanwhile: nothing to remove
        if stat.S_ISDIR(mode):
            if _sort_entries(e, rel + "/", ours, plan):
                plan.folders.append(e)
            else:
                clean = False
        elif stat.S_ISREG(mode) and (ours(e, rel) or (e.name == LEDGER and prefix
                                                       and _read_ledger(folder) is not None)):
            plan.files.append(e)
        else:
            plan.foreign.append(rel)
            clean = False
    return clean


def _old_run_file(p: Path, rel: str, manifest, out: Path) -> bool:
    """A file of a run written before vo-run kept a ledger, by its type and content."""
    try:
        if rel.startswith("depth/"):
            with open(p, "rb") as fh:
                return bool(_DEPTH_NAME.match(p.name)) and rel.count("/") == 1 \
                    and fh.read(len(_NPY_MAGIC)) == _NPY_MAGIC
        if rel == "gt_poses.txt" and not _names_its_gt_copy(manifest, out):
            return False  # the run never wrote one: the user's
        if rel in _RUN_TABLES:
            return _numeric_table(p, _RUN_TABLES[rel])
        if rel == "objects.jsonl":
            lines = p.read_text(encoding="utf-8").splitlines()
            return all(isinstance(json.loads(line), dict) for line in lines if line.strip())
        if rel == "object_tracks.json":
            data = json.loads(p.read_text(encoding="utf-8"))
            return isinstance(data, dict) and isinstance(data.get("tracks"), list)
    except (OSError, ValueError):
        return False
    return False


def _is_run_manifest(p: Path) -> bool:
    from rundir.format import RUN_FORMAT

    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("format") == RUN_FORMAT


def _names_its_gt_copy(manifest, out: Path) -> bool:
    """run.json's ``gt_poses`` is the run's own ``gt_poses.txt`` (also once the run moved)."""
    gt = manifest.get("gt_poses") if isinstance(manifest, dict) else None
    if not isinstance(gt, str) or Path(gt).name != "gt_poses.txt":
        return False
    parent = Path(gt).parent
    return _same_file(parent, out) or parent.name == out.name


def _numeric_table(p: Path, columns: int) -> bool:
    for line in p.read_text(encoding="utf-8").splitlines():
        parts = line.split()
        if not parts:
            continue
        if len(parts) != columns:
            return False
        for v in parts:
            float(v)
    return True


def remove_run_files(out: PathLike, was: PathLike | None = None) -> list[str]:
    """Remove what :func:`run_removal_plan` proves may go from ``out`` (never a whole tree at
    once: file by file, then each folder only while empty) and ``out`` itself when nothing is
    left (``was``: as :func:`run_removal_plan`). Returns the names of the entries of ``out``
    that stay (sorted)."""
    out = Path(out)
    plan = run_removal_plan(out, was)
    for f in plan.files:
        with contextlib.suppress(FileNotFoundError):
            f.unlink()
    for d in plan.folders:
        with contextlib.suppress(OSError):  # something appeared in it: it stays
            os.rmdir(d)
    try:
        os.rmdir(out)
        return []
    except OSError:
        try:
            return sorted(e.name for e in out.iterdir())
        except OSError:
            return []


def unproven_files(folder: PathLike) -> list[str]:
    """The entries of ``folder`` (its hidden ones aside) that its ledger does not record with
    their present bytes: what nothing may overwrite or remove there (sorted)."""
    folder = Path(folder)
    try:
        entries = sorted(e for e in folder.iterdir() if not e.name.startswith("."))
    except OSError:
        return []
    return [e.name for e in entries if not written_by_toolkit(e)]


def sha256_file(path: Path) -> str:
    """The SHA-256 of a file's bytes, hex (the ledger's, and run.json's checkpoint hash)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _read_ledger(folder: Path) -> dict | None:
    """The ledger's ``files`` (name -> {"sha256", "by"}), {} when there is none, None when a
    file of that name is not a ledger the toolkit wrote."""
    led = Path(folder) / LEDGER
    if not led.exists() and not led.is_symlink():
        return {}
    if led.is_symlink() or not led.is_file():
        return None
    try:
        data = json.loads(led.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if (not isinstance(data, dict) or data.get("format") != LEDGER_FORMAT
            or not isinstance(data.get("files"), dict)):
        return None
    return data["files"]


def written_by_toolkit(path: PathLike) -> bool:
    """True when the ledger of ``path``'s folder records ``path`` with its present bytes."""
    p = Path(path)
    if p.is_symlink() or not p.is_file():
        return False
    files = _read_ledger(p.parent)
    entry = (files or {}).get(p.name)
    if not isinstance(entry, dict):
        return False
    try:
        return entry.get("sha256") == sha256_file(p)
    except OSError:
        return False


def check_replaceable(path: PathLike, flag: str) -> Path:
    """Refuse ``path`` when a file is there that the toolkit cannot prove it wrote."""
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(f"{flag} {p} is a directory; expected a file name")
    if (p.exists() or p.is_symlink()) and not written_by_toolkit(p):
        raise OutputPathError(f"{flag} {p} exists and the toolkit did not write it (or it was "
                              f"changed since); move it away or choose another folder")
    return p


def write_owned(path: PathLike, data: bytes, by: str) -> Path:
    """Write ``data`` to ``path`` atomically and record it in its folder's ledger (``by``:
    the command that wrote it). A folder whose ``.vo-written.json`` is not a ledger is left
    without a record (the file is then not provably the toolkit's: refused later, never
    lost)."""
    from rundir.atomic import write_bytes_atomic

    p = Path(path)
    write_bytes_atomic(p, data)
    record_written(p, by)
    return p


def record_written(path: PathLike, by: str) -> None:
    """Add ``path`` (a file just written atomically) with its SHA-256 to the ledger."""
    p = Path(path)
    record_many(p.parent, {p.name: sha256_file(p)}, by)


def record_many(folder: PathLike, written: dict[str, str], by: str,
                removed: Iterable[str] = ()) -> None:
    """One update of ``folder``'s ledger: ``written`` (a name, or a path relative to the folder
    such as ``depth/000000.npy``, -> the SHA-256 of the bytes written there) recorded as
    ``by``'s, the ``removed`` names dropped. A ``.vo-written.json`` that is not a ledger is
    left as it is (the files are then not provably the toolkit's: refused later, never lost).
    """
    from rundir.atomic import write_text_atomic

    folder = Path(folder)
    files = _read_ledger(folder)
    if files is None:
        return
    files = {k: v for k, v in files.items() if k not in set(removed)}
    files.update({name: {"sha256": sha, "by": by} for name, sha in written.items()})
    write_text_atomic(folder / LEDGER, ledger_text(files))


def ledger_text(files: dict) -> str:
    """The text of a ledger recording ``files`` (name -> {"sha256", "by"})."""
    return json.dumps({"format": LEDGER_FORMAT, "version": 1, "files": files}, indent=1,
                      sort_keys=True) + "\n"
