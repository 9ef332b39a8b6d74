"""The recorder: every frame on a bus into a BLF or ASC log, flushed as it goes.

:func:`record` is the main of the recorder process (``hil record`` calls it; a supervisor can run
it in a child process). It writes through python-can's writers, so the log opens in
:class:`can.LogReader`, ``python -m can.player`` and Vector tools.

Clocks. Each frame's timestamp in the log is its kernel receive time on the wall clock
(``SO_TIMESTAMPNS``, CLOCK_REALTIME; SocketCAN stamps the same way). Beside the log, a sidecar
``<log>.json`` (:class:`RecorderSummary`) holds ``wall_minus_monotonic`` sampled at start and at
end, so that a frame's monotonic receive time is ``timestamp - wall_minus_monotonic`` (the
controller and the emulator time their cycles on ``time.monotonic()``, which is one clock for all
processes of a host). Should the wall clock be stepped during a run, the two samples differ and
``clock_stepped`` says so.

Nothing kept silently. The sidecar is rewritten about once a second and at the end; it counts the
frames written and what could not be kept: ``kernel_drops`` (what the kernel dropped on the
recorder's socket because its receive buffer was full: ``SO_MEMINFO``, on loopback and SocketCAN
alike; on loopback it counts datagrams, and a burst is one) and, on loopback, ``sequence_gaps``
(frames of a sender that never reached the recorder, a burst's each).
The same summary goes into the log itself at the end (an ASC event line that readers skip, a
BLF global marker).

Killed runs. ASC is written line-buffered (each frame reaches the OS as a whole line at once);
BLF, whose frames go in compressed containers, is flushed every ``flush_interval`` s, and its file
header (object count, start time) is rewritten then. A recorder killed with SIGKILL thus leaves a
log that reads back, absolute times included, to the last flushed frame (at most
``flush_interval`` s of BLF frames are lost) and a sidecar that says ``complete: false``.

Ready signal. Once the bus is open (the socket hears the bus) ``ready_file`` is written (JSON with
the pid, the bus and the log path, created atomically), so a supervisor can wait for it before
letting frames flow.

The lockstep end-of-cycle frame (:mod:`hil.transport.end_of_cycle`) is no drive traffic: it is
not written, nor counted.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import can

from hil.core.errors import BusError, ConfigError
from hil.processes.pacing import PaceFlag, behind
from hil.results.frames_log import LOG_SUFFIXES, RecorderSummary, open_writer
from hil.results.rundir import sidecar_path, write_json_atomic
from hil.transport.bus import WALL_CLOCK_BUSES, BusSpec, bus_backlog, bus_kernel_drops, open_bus
from hil.transport.end_of_cycle import is_end_of_cycle
from hil.transport.loopback import LoopbackBus

__all__ = ["record"]

_SIDECAR_EVERY = 1.0
#: how often the recorder looks at its socket's backlog for the pace flag (s)
_PACE_EVERY = 0.005
#: how long the recorder sleeps when the socket is empty (s)
POLL_S = 0.004
#: the recorder's socket receive buffer (bytes; the kernel doubles it, a loopback datagram
#: takes about 1.3 KB of it: some 100,000 frames). The recorder may fall seconds behind the bus
#: on a loaded machine (beside two processes that poll the bus) and catch up; with the
#: 8 MiB of the other bus objects a 10 s gymnast run beside another run lost 17,407 frames here.
RECORDER_RECEIVE_BUFFER = 64 * 1024 * 1024
#: the longest drain after the stop (s): the frames still queued then are not read, and the
#: summary says the log is not complete (a supervisor gives the recorder longer to stop)
_DRAIN_LIMIT = 30.0


def record(
    spec: BusSpec,
    path: Path | str,
    *,
    stop: threading.Event | None = None,
    ready_file: Path | str | None = None,
    flush_interval: float = 0.1,
    receive_buffer: int | None = None,
    on_ready: Callable[[], None] | None = None,
    pace_file: Path | str | None = None,
) -> RecorderSummary:
    """Record every frame on ``spec`` into ``path`` until ``stop`` is set.

    Parameters
    ----------
    spec : BusSpec
        The bus to listen on.
    path : Path or str
        The log, ``.blf`` or ``.asc`` (its folder must exist); a sidecar ``<path>.json`` is
        written beside it.
    stop : threading.Event, optional
        Set it to end the recording (``hil record`` sets it on SIGINT/SIGTERM). Without one the
        recorder runs until the process is killed.
    ready_file : Path or str, optional
        Written once the bus is open, before the first frame is awaited.
    flush_interval : float
        Longest time a received BLF frame waits in memory before it goes to the OS, s, in
        [0.001, 10] (ASC frames go at once).
    receive_buffer : int, optional
        Socket receive buffer to ask for, bytes (default :data:`RECORDER_RECEIVE_BUFFER`).
    on_ready : callable, optional
        Called once the bus is open (after ``ready_file`` is written).
    pace_file : Path or str, optional
        Created before ``ready_file``: the flag that says when the recorder is behind the bus
        (:mod:`hil.processes.pacing`; a lockstep emulator waits for it then).

    Returns
    -------
    RecorderSummary
        Also written to the sidecar, with ``complete=True``.

    Raises
    ------
    ConfigError
        Unsupported log format, missing folder or bad ``flush_interval``.
    BusError
        The bus could not be opened or failed while recording (the log is closed readable and the
        sidecar carries the error).
    """
    path = Path(path)
    if not 0.001 <= flush_interval <= 10.0:
        raise ConfigError(f"recorder flush_interval (={flush_interval}) must be in [0.001, 10] s")
    if path.suffix.lower() not in LOG_SUFFIXES:
        open_writer(path)  # raises the ConfigError naming the format
    if not path.parent.is_dir():
        raise ConfigError(f"recorder log {str(path)!r}: folder {str(path.parent)!r} does not exist")
    stop = threading.Event() if stop is None else stop
    bus = open_bus(
        spec,
        receive_buffer=RECORDER_RECEIVE_BUFFER if receive_buffer is None else receive_buffer,
    )
    wall0, mono0 = time.time(), time.monotonic()
    summary = RecorderSummary(
        bus=str(spec),
        log=str(path),
        frames=0,
        kernel_drops=bus_kernel_drops(bus),
        sequence_gaps=0 if isinstance(bus, LoopbackBus) else None,
        wall_start=wall0,
        monotonic_start=mono0,
        wall_minus_monotonic_start=wall0 - mono0,
        wall_minus_monotonic_end=wall0 - mono0,
        first_frame=None,
        last_frame=None,
        duration=0.0,
        complete=False,
    )
    side = sidecar_path(path)
    frames = 0
    first: float | None = None
    last: float | None = None
    error: str | None = None
    stopped = False

    def current(complete: bool) -> RecorderSummary:
        wall, mono = time.time(), time.monotonic()
        return replace(
            summary,
            frames=frames,
            kernel_drops=bus_kernel_drops(bus),
            sequence_gaps=bus.stats.sequence_gaps if isinstance(bus, LoopbackBus) else None,
            wall_minus_monotonic_end=wall - mono,
            first_frame=first,
            last_frame=last,
            duration=mono - mono0,
            complete=complete,
            error=error,
        )

    try:
        writer = open_writer(path)
        pace = PaceFlag(Path(pace_file), create=True) if pace_file is not None else None
    except BaseException:
        bus.shutdown()
        raise
    try:
        writer.flush()  # the file header reaches the OS before anything else
        write_json_atomic(side, summary.to_dict())
        if ready_file is not None:
            write_json_atomic(
                Path(ready_file), {"pid": os.getpid(), "bus": str(spec), "log": str(path)}
            )
        if on_ready is not None:
            on_ready()
        poll_s = min(flush_interval, POLL_S)
        next_flush = time.monotonic() + flush_interval
        next_sidecar = time.monotonic() + _SIDECAR_EVERY
        next_pace = 0.0
        pending = False
        # at the stop: every frame queued is read (all that came before it), to the first one
        # the kernel stamped after it (another tool may go on sending) or an empty socket, for
        # at most _DRAIN_LIMIT. A recorder behind the bus (a loaded machine) has a backlog of
        # seconds to drain: a drain cut at 0.5 s left frames of a 20 s gymnast run unread, and
        # the log passed for complete
        drain_until: float | None = None
        drain_wall = math.inf  # a bus that stamps on its own clock: to the empty socket
        cut_short = False
        while True:
            if drain_until is None and stop.is_set():
                drain_until = time.monotonic() + _DRAIN_LIMIT
                if type(bus).__name__ in WALL_CLOCK_BUSES:
                    drain_wall = time.time()
            msg = bus.recv(0.0)
            if msg is None and drain_until is None:
                # Empty: sleep instead of blocking on the socket, so the recorder wakes a few
                # hundred times a second, not once a frame, and leaves the CPU to the emulator
                # and the controller (a lockstep cycle is a ping-pong between those two). Frames
                # wait in the kernel's receive buffer, stamped on arrival (SO_TIMESTAMPNS): the
                # log's times do not depend on when they are read.
                time.sleep(poll_s)
                msg = bus.recv(0.0)
            if msg is not None and is_end_of_cycle(msg):
                continue  # lockstep's end of a SYNC's burst: not drive traffic, not in the log
            if msg is not None and drain_until is not None and msg.timestamp > drain_wall:
                break  # came after the stop: the run's frames are all read
            if msg is not None:
                # and the CPU back after each frame: in lockstep the two processes of the cycle
                # poll the bus on both cores, so the recorder runs when one of them yields, and
                # a batch of 4 ms of frames read at once (some 300 us) held the core of the one
                # whose frame had come. A 10 s gymnast loop: 6.4-8.2 s -> 5.4-5.8 s (three runs
                # each, side by side, this 2-core VM). Realtime's processes preempt it anyway.
                os.sched_yield()
                msg.channel = None
                writer.on_message_received(msg)
                frames += 1
                last = msg.timestamp
                if first is None:
                    first = last
                pending = True
            elif drain_until is not None:
                break
            now = time.monotonic()
            if drain_until is not None and now >= drain_until:
                cut_short = bus.recv(0.0) is not None
                break
            if pending and now >= next_flush:
                writer.flush()
                pending = False
                next_flush = now + flush_interval
            if now >= next_sidecar:
                write_json_atomic(side, current(False).to_dict())
                next_sidecar = now + _SIDECAR_EVERY
            if pace is not None and now >= next_pace:  # behind the bus, or caught up again
                backlog = bus_backlog(bus)
                if backlog is not None:
                    pace.set(behind(*backlog, pace.said))
                next_pace = now + _PACE_EVERY
        stopped = not cut_short
        if cut_short:
            error = f"stopped with frames still queued after a drain of {_DRAIN_LIMIT:g} s"
    except can.CanError as err:
        error = f"bus {spec} failed while recording: {err}"
        raise BusError(error) from err
    finally:
        final = current(stopped)
        with contextlib.suppress(Exception):
            writer.log_event(final.describe(), time.time())
        writer.stop()
        if pace is not None:
            pace.set(False)  # no emulator waits for a recorder that is gone
            pace.close()
        bus.shutdown()
        write_json_atomic(side, final.to_dict())
    return final
