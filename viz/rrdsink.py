"""Rerun's file sink, made to fail loudly: a full disk is an ``OSError`` naming the file.

rerun's writer runs in a thread of its own. When a write fails (a full disk) it logs the error
and stops; ``flush`` then raises a bare ``RuntimeError``, or, where only the footer was lost,
nothing at all, and the log calls before it go on filling memory. So the recording is probed
while it is written (:meth:`FileSink.probe`, every :data:`PROBE_FRAMES` frames), and the file
is checked once the sink is closed (:func:`check_rrd`): it must end in its footer, whose
manifest rerun then reads. A recording that fails either is never published.
"""

from __future__ import annotations

import errno
import os
import shutil
import warnings
from pathlib import Path

import rerun as rr

PROBE_FRAMES = 25  # frames between two probes of the sink (one flush each)
FLUSH_STEP_S = 2.0  # a flush is waited for in steps this long, the disk checked between them
FLUSH_LIMIT_S = 600.0  # the longest wait for a writer that still writes
DISCONNECT_WAIT_S = 5.0  # how long a failed sink is given to close
LOW_SPACE = 1 << 20  # below this many free bytes a failed write is taken for a full disk


def free_bytes(path: Path) -> int:
    """Bytes free to an ordinary user on the file system holding ``path``'s folder."""
    try:
        return shutil.disk_usage(path.parent).free
    except OSError:
        return -1


def write_failed(out: Path, tmp: Path, why: str) -> OSError:
    """The error of a recording that could not be written: ENOSPC where the disk is (nearly)
    full, else what rerun said; its text names ``out`` and says nothing was written."""
    free = free_bytes(tmp)
    if 0 <= free < LOW_SPACE:
        return OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} ({free} bytes free; "
                       f"nothing written)", str(out))
    return OSError(errno.EIO, f"the recording could not be written ({why}; nothing written)",
                   str(out))


def check_rrd(out: Path, tmp: Path) -> None:
    """Raise unless ``tmp`` is a complete recording: it ends in rerun's footer and its
    manifest reads back (cheap: the chunks themselves are not decoded)."""
    from rerun.chunk import RrdReader

    try:
        with warnings.catch_warnings():  # a file without footer: rerun warns, then we raise
            warnings.simplefilter("ignore")
            RrdReader(tmp).store()
    except (RuntimeError, ValueError, OSError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise write_failed(out, tmp, f"the file came out incomplete: {why}") from None


class FileSink:
    """``rec.save(tmp)`` with the failures rerun only logs turned into ``OSError``."""

    def __init__(self, rec: rr.RecordingStream, out: Path, tmp: Path, blueprint) -> None:
        self.rec, self.out, self.tmp = rec, out, tmp
        rec.save(tmp, default_blueprint=blueprint)

    def _size(self) -> int:
        try:
            return self.tmp.stat().st_size
        except OSError:
            return -1

    def _flush(self) -> None:
        """Wait for the writer, in steps: a writer that has stopped, or that sits on a full
        disk without the file growing, is an error at once (rerun's own flush would wait on
        it forever); a slow one that still writes is waited for up to FLUSH_LIMIT_S."""
        waited, size = 0.0, self._size()
        while True:
            try:
                self.rec.flush(timeout_sec=FLUSH_STEP_S)
                return
            except RuntimeError as exc:  # "File-writer thread shut down prematurely", a timeout
                why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                if "shut down" in why or 0 <= free_bytes(self.tmp) < LOW_SPACE:
                    raise write_failed(self.out, self.tmp, why) from None
            waited += FLUSH_STEP_S
            grown, size = self._size() > size, self._size()
            if waited >= FLUSH_LIMIT_S or not grown and waited >= 10 * FLUSH_STEP_S:
                raise write_failed(self.out, self.tmp,
                                   f"rerun's file writer stalled for {waited:.0f} s") from None

    def probe(self, k: int) -> None:
        """Every :data:`PROBE_FRAMES` frames: raise if the writer has stopped."""
        if k and k % PROBE_FRAMES == 0:
            if free_bytes(self.tmp) == 0:  # full already: stop before logging more into memory
                raise write_failed(self.out, self.tmp, "no room left")
            self._flush()

    def abandon(self) -> None:
        """Close the sink after an error without waiting on it: rerun's ``disconnect`` blocks
        for good once its writer has died with data still queued, so it runs in a daemon
        thread given :data:`DISCONNECT_WAIT_S` (and rerun's exit hook, which would wait on it
        too, is dropped); the caller removes the temporary file."""
        import threading

        done = threading.Thread(target=self.rec.disconnect, name="rrd-disconnect", daemon=True)
        done.start()
        done.join(DISCONNECT_WAIT_S)
        if done.is_alive():  # rerun's exit hook would wait on the same stuck sink
            rr.unregister_shutdown()

    def close(self) -> None:
        """Flush, close the file and check it is complete; raise OSError naming ``out``."""
        try:
            self._flush()
        except OSError:
            self.abandon()
            raise
        self.rec.disconnect()
        check_rrd(self.out, self.tmp)
