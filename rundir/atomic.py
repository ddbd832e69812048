"""The one atomic write: a file is complete or absent, never half-written.

A temporary file in the target's folder is written, flushed to disk and renamed over the
target (``os.replace``); the folder is then synced so the rename survives a crash. On any
error the temporary file is removed and the target is left as it was. ``durable=False``
keeps the rename without the two syncs, for bulk frame exports: a killed process still leaves
no half-written file, a power cut may lose the last ones.

Temporary names are ``.NAME.tmp-PID-XXXXXX[SUFFIX]`` (:data:`TEMP_GLOB` finds the ones a
killed process left), created with the mode an ordinary ``open`` gives (``0o666`` less the
umask), so the file keeps that mode once renamed.
"""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

PathLike = str | os.PathLike

#: Glob of the temporary files beside their targets (``folder.glob(TEMP_GLOB)``).
TEMP_GLOB = ".*.tmp-*"


def fsync_dir(directory: PathLike) -> None:
    """Sync a folder's entries (a rename is durable only once its folder is on disk)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _new_temp(path: Path, suffix: str) -> Path:
    """Create an empty, not yet used temporary file beside ``path`` (mode 0o666 & ~umask)."""
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(3)}{suffix}")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(f"{path.parent}: no free temporary name for {path.name}")


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: PathLike, suffix: str = "", durable: bool = True) -> Iterator[Path]:
    """A temporary path beside ``path`` for a writer that wants a file name (``np.savez``,
    open3d, safetensors); renamed to ``path`` when the block ends without error, removed
    otherwise. ``suffix`` keeps the extension a library insists on (``.npz``, ``.ply``);
    ``durable``: sync the file and the folder (see the module's docstring)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _new_temp(path, suffix)
    try:
        yield tmp
        if durable:
            _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(path.parent)


def write_bytes_atomic(path: PathLike, data: bytes, durable: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically; create the parent folder if needed."""
    path = Path(path)
    with atomic_path(path, durable=durable) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
    return path


def write_text_atomic(path: PathLike, text: str, durable: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; create the parent folder if needed."""
    return write_bytes_atomic(path, text.encode("utf-8"), durable)


def publish_atomic(src: PathLike, dst: PathLike) -> Path:
    """Make ``dst`` an atomic copy of the finished file ``src``: a hard link where the file
    system has them (no second write of a large file), else a copy."""
    src = Path(src)
    with atomic_path(dst) as tmp:
        tmp.unlink()
        try:
            os.link(src, tmp)
        except OSError:  # file systems without hard links
            shutil.copyfile(src, tmp)
    return Path(dst)
