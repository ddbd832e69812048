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
  a run (its manifest and its files) and holds nothing but what a run writes, or files the
  ledger below proves the toolkit wrote, is replaced.
- :func:`write_owned` / :func:`written_by_toolkit` / :func:`check_replaceable`: the ledger
  ``.vo-written.json`` of a folder records the SHA-256 of each file a command wrote there
  under a name it was given (vo-eval's tables, ``ape.zip`` and ``--plot`` PNGs, vo-viz's
  ``--out`` / ``--ply``, the depth ``.npz``). A file is the toolkit's only while its bytes
  are still the recorded ones: one the user edited or made is never overwritten (by
  :func:`check_output_file`) or removed (by :func:`check_run_overwrite`).

Every refusal is an :class:`OutputPathError` (a :class:`rundir.errors.FormatError`, so a
ValueError: the command lines print it as one line and exit 2) naming the flag and path.
Torch-free.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Iterable
from pathlib import Path

from rundir.errors import FormatError

PathLike = str | os.PathLike

#: What vo-run writes into a run directory (docs/run-directory.md), and ``recording.rrd``,
#: vo-viz's default output there: the only entries ``vo-run --overwrite`` may remove.
RUN_FILES = frozenset({"run.json", "poses.txt", "poses_tum.txt", "motions.txt", "times.txt",
                       "depth", "objects.jsonl", "object_tracks.json", "gt_poses.txt"})
RUN_REMOVABLE = RUN_FILES | {"recording.rrd"}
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
    """``vo-run --overwrite OUT``: OUT must prove it is a run and hold only run files."""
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
    ledger_ok = _read_ledger(out) is not None

    def removable(e: Path) -> bool:
        if e.name in RUN_REMOVABLE:
            return True
        if e.name == LEDGER:
            return ledger_ok
        return written_by_toolkit(e)  # vo-eval's tables, zips, plots with unchanged bytes

    foreign = sorted(e.name for e in out.iterdir() if not removable(e))
    if foreign:
        raise OutputPathError(f"{out} holds files a run does not write ({', '.join(foreign[:5])}"
                              f"{', ...' if len(foreign) > 5 else ''}); --overwrite would delete "
                              f"them: move them out first (files vo-eval wrote there go with "
                              f"the run while unchanged)")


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
    from rundir.atomic import write_text_atomic

    p = Path(path)
    files = _read_ledger(p.parent)
    if files is None:
        return
    files = dict(files)
    files[p.name] = {"sha256": sha256_file(p), "by": by}
    write_text_atomic(p.parent / LEDGER, json.dumps(
        {"format": LEDGER_FORMAT, "version": 1, "files": files}, indent=1, sort_keys=True) + "\n")
