"""``vo-run`` as a pipeline (issue 12): a reader thread and a writer thread around the networks.

:class:`FrameReader` decodes and resizes the frames of a run, in order, ahead of the loop, into
a bounded queue (``ahead`` frames at most: memory stays flat whatever the sequence's length);
:class:`ThreadedWriter` takes the run writer's per-frame calls (``add_depth``, ``add_motion``,
``add_object``) off the loop into a bounded queue that one thread drains in order. Neither
changes what is computed or written: the loop calls the same functions, in the same order, on
the same arrays, and the files are byte-identical to the serial loop's
(``tests/test_fast_inference.py::test_pipeline_writes_what_the_serial_loop_writes``). PNG
decoding (OpenCV) and numpy's file writes release the GIL, so they overlap the networks even
on two cores.

An error in either thread is raised in the loop at its next call, never lost; ``close()`` stops
the threads (an aborted run leaves no thread behind).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable

_END = object()


class PipelineError(RuntimeError):
    """The order of requests broke the reader's contract (frames in increasing order)."""


class FrameReader:
    """``load(j)`` for ``j`` in ``indices`` (increasing), computed ``ahead`` frames in advance.

    :meth:`get` must be called with increasing indices out of ``indices`` (skipping some is
    fine: they are dropped); each call returns ``load(j)``.
    """

    def __init__(self, load: Callable[[int], object], indices: Iterable[int], ahead: int = 4):
        self._load = load
        self._indices = list(indices)
        self._q: queue.Queue = queue.Queue(maxsize=max(1, ahead))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="vo-run-reader", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _work(self) -> None:
        try:
            for j in self._indices:
                if self._stop.is_set():
                    return
                if not self._put((j, self._load(j), None)):
                    return
        except BaseException as exc:  # noqa: BLE001  (handed to the loop, raised there)
            self._put((None, None, exc))
            return
        self._put((None, _END, None))

    def get(self, j: int):
        while True:
            k, item, exc = self._q.get()
            if exc is not None:
                self.close()
                raise exc
            if item is _END:
                raise PipelineError(f"frame {j} was asked for after the reader's last frame "
                                    "(frames must be asked for in increasing order)")
            if k == j:
                return item
            if k > j:
                raise PipelineError(f"frame {j} asked for after frame {k} was read")

    def close(self) -> None:
        self._stop.set()
        while True:  # unblock a put waiting on a full queue
            try:
                self._q.get_nowait()
            except queue.Empty:
                break
        self._thread.join(timeout=5)


class ThreadedWriter:
    """A :class:`rundir.RunWriter` whose per-frame calls run on a writer thread, in order.

    Any other attribute or method is the wrapped writer's, reached after the queue has drained
    (so ``finish``, ``write_json``, ``tmp`` ... see every earlier call done).
    """

    QUEUED = ("add_depth", "add_motion", "add_object", "add_first_pose")

    def __init__(self, writer, maxsize: int = 8):
        object.__setattr__(self, "_writer", writer)
        object.__setattr__(self, "_q", queue.Queue(maxsize=max(1, maxsize)))
        object.__setattr__(self, "_error", None)
        t = threading.Thread(target=self._work, name="vo-run-writer", daemon=True)
        object.__setattr__(self, "_thread", t)
        t.start()

    def _work(self) -> None:
        while True:
            job = self._q.get()
            try:
                if job is _END:
                    return
                if self._error is None:
                    name, args, kwargs = job
                    getattr(self._writer, name)(*args, **kwargs)
            except BaseException as exc:  # noqa: BLE001  (raised in the loop at its next call)
                object.__setattr__(self, "_error", exc)
            finally:
                self._q.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            exc = self._error
            object.__setattr__(self, "_error", None)
            raise exc

    def _enqueue(self, name: str, *args, **kwargs) -> None:
        self._raise()
        self._q.put((name, args, kwargs))

    def flush(self) -> None:
        """Wait until every queued call has run; raise the first error one of them raised."""
        self._q.join()
        self._raise()

    def close(self) -> None:
        """Stop the thread (after the queued calls)."""
        if self._thread.is_alive():
            self._q.put(_END)
            self._thread.join()

    def __getattr__(self, name):
        if name in ThreadedWriter.QUEUED:
            return lambda *a, **k: self._enqueue(name, *a, **k)
        if name in ("finish", "abort"):
            def call(*a, **k):
                try:
                    if name == "finish":
                        self.flush()
                    else:
                        self._q.join()
                finally:
                    self.close()
                return getattr(self._writer, name)(*a, **k)
            return call
        self.flush()
        return getattr(self._writer, name)

    def __setattr__(self, name, value):
        self.flush()
        setattr(self._writer, name, value)


def pipeline_helps(device: str = "cpu") -> bool:
    """Whether the reader and writer threads pay: on a GPU, or where torch's threads leave a
    CPU core free. Where the networks' threads take every core, the threads only preempt them
    (each preemption stalls the whole parallel region at its next barrier): on 2 cores with 2
    torch threads the pipelined loop measured 1.1-1.4x slower than the serial one
    (bench/bench_run.py), with 1 thread it was up to 5 % faster."""
    import os

    import torch

    if str(device).startswith("cuda"):
        return True
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return torch.get_num_threads() < cores
