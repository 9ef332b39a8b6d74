"""Lockstep paced by the recorder: a recorder behind the bus holds the emulator back.

In lockstep nothing ties the loop to the wall clock, so it runs as fast as the emulator and the
controller go: a 10 s gymnast run moves some 33,000 frames a second through the recorder, which
polls at a normal priority beside two processes that never sleep and logs fewer than that during
the loop (it catches up while they are idle). A long run's backlog outgrows its socket's receive
buffer, and the kernel drops frames: a 600 s gymnast run lost 3.3 million of 5 million frames. So
the recorder says when it is behind, and the lockstep emulator waits before serving a SYNC while
it is (simulated time stands still meanwhile: the frames are the same, the loop slower).

The flag is one byte of a small file both processes map (:class:`PaceFlag`): the recorder sets it
when the bytes queued in its socket pass :data:`HIGH_WATER` of what the socket may hold, and
clears it below :data:`LOW_WATER` (:func:`behind`); the emulator reads it at each SYNC (a read of
mapped memory, no system call) and, while it is set, sleeps up to :data:`MAX_WAIT_S` per SYNC,
leaving its CPU to the recorder (which drains some 200,000 frames a second with a CPU to itself).
The master notices nothing but a later TPDO (its lockstep TPDO window is a second), and the
emulator's lost-master watchdog counts from the SYNC served.
"""

from __future__ import annotations

import mmap
import os
import time
from pathlib import Path

__all__ = ["HIGH_WATER", "LOW_WATER", "MAX_WAIT_S", "PaceFlag", "behind"]

#: the recorder is behind once its socket holds this fraction of what it may (a quarter: the
#: rest still takes seconds of a bus at its fastest)
HIGH_WATER = 0.25
#: ... and caught up again below this fraction
LOW_WATER = 0.05
#: the longest the emulator waits for the recorder before one SYNC (s)
MAX_WAIT_S = 0.005
#: how long each of its sleeps is (s)
_STEP_S = 0.0005


def behind(queued: int, capacity: int, was_behind: bool) -> bool:
    """Whether a recorder whose socket holds ``queued`` of ``capacity`` bytes is behind the bus,
    with hysteresis: behind from :data:`HIGH_WATER` on, again caught up below
    :data:`LOW_WATER` (pure)."""
    if capacity <= 0:
        return False
    return queued >= (LOW_WATER if was_behind else HIGH_WATER) * capacity


class PaceFlag:
    """One byte in a file, mapped by the recorder (which writes it) and the emulator (which
    reads it): 1 while the recorder is behind the bus.

    Parameters
    ----------
    path : Path
        The file (in the run directory).
    create : bool
        The recorder's side: create (or clear) the file, writable. Else the emulator's: open the
        file the recorder created, read-only.

    Raises
    ------
    OSError
        The file cannot be created or opened (the emulator's side: it does not exist).
    """

    def __init__(self, path: Path, *, create: bool) -> None:
        self.path = Path(path)
        if create:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                os.write(fd, b"\x00")
                self._map = mmap.mmap(fd, 1, access=mmap.ACCESS_WRITE)
            finally:
                os.close(fd)
        else:
            fd = os.open(self.path, os.O_RDONLY)
            try:
                self._map = mmap.mmap(fd, 1, access=mmap.ACCESS_READ)
            finally:
                os.close(fd)
        self._set = False

    @property
    def behind(self) -> bool:
        """Whether the recorder says it is behind the bus now."""
        return self._map[0] != 0

    @property
    def said(self) -> bool:
        """The recorder's side: what it last said (:meth:`set`)."""
        return self._set

    def set(self, behind: bool) -> None:
        """The recorder's side: say whether it is behind (written only on a change)."""
        if behind != self._set:
            self._map[0] = 1 if behind else 0
            self._set = behind

    def wait(self) -> float:
        """The emulator's side: while the recorder is behind, sleep (at most :data:`MAX_WAIT_S`
        in all); returns how long it waited (s; 0.0 at once where it is not behind)."""
        if not self._map[0]:
            return 0.0
        start = time.monotonic()
        end = start + MAX_WAIT_S
        while self._map[0]:
            now = time.monotonic()
            if now >= end:
                break
            time.sleep(min(_STEP_S, end - now))
        return time.monotonic() - start

    def close(self) -> None:
        """Unmap the file (left in place: the recorder's summary may still be read beside it)."""
        self._map.close()
