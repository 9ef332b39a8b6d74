"""File writes off a cyclic loop's thread.

The controller and the emulator write files as their loops go: the records' rows every 0.25 s
of run time, the progress file, the watch's events, the process file. A file system call may
block in the kernel for many cycles, and a realtime loop that waits on one sends no SYNC
meanwhile: ``hil run`` of the motor step in realtime at 250 Hz beside two busy processes, with
the loops making these writes themselves, had its longest gap between two SYNCs at 24-144 ms
(median 77 ms over 4 runs; 3 of them failed, the drives' SYNC watchdog fired), against 4.0-6.0 ms
(median 4.3 ms, all ok) with the writes handed over (``python benchmarks/bench_file_stall.py
--busy 2 --repeats 4 --tree OLD_CHECKOUT``). So the loop hands each write to a
:class:`BackgroundWriter`, whose thread makes the system calls in the order they were handed
over; the loop only builds the bytes.

The thread is started by the first write, in the thread that hands it over (the loop's, in a
realtime run already ``SCHED_FIFO``: Linux threads inherit their creator's policy, so the writer
never waits behind the busy processes while it holds the interpreter's lock). It holds that lock
only between its system calls.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable
from pathlib import Path

__all__ = ["BackgroundWriter", "replace_text", "write_bytes_atomic"]


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """``data`` into ``path`` through a temporary file and a rename: a reader polling for the
    file never sees half of it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def replace_text(path: Path, text: str) -> None:
    """``text`` into ``path`` through ``path.tmp`` and a rename (the progress file: its readers
    know the temporary file's name)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text)
    tmp.replace(path)


class BackgroundWriter:
    """Runs the file writes handed over (:meth:`submit`) in one thread, in order.

    The first error a write raises (an :class:`OSError`: a full disk, ``ENOSPC``) ends the
    writing: later writes are dropped, and the error is raised in the handing thread by the next
    :meth:`submit`, by :meth:`check` or by :meth:`close`, so the loop fails as it would have at
    the write itself, a write later.

    Parameters
    ----------
    name : str
        The thread's name (in a traceback, ``py-spy``).
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self._jobs: queue.SimpleQueue[Callable[[], object] | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._error: Exception | None = None

    def submit(self, write: Callable[[], object]) -> None:
        """Hand ``write`` (a callable making the system calls) to the thread; raises the error
        of an earlier write (:meth:`check`)."""
        self.check()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()
        self._jobs.put(write)

    def check(self) -> None:
        """Raise the first error a write met, if any."""
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        """Wait until every write handed over is done (the records' last rows are among them),
        end the thread, raise the first error a write met. A later :meth:`submit` starts a new
        thread."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._jobs.put(None)
            thread.join()
        self.check()

    def _run(self) -> None:
        while (write := self._jobs.get()) is not None:
            if self._error is not None:
                continue  # after a failed write, nothing more: the loop raises it
            try:
                write()
            except Exception as err:  # raised in the handing thread, whatever it is
                self._error = err
