"""Clocks of the bench: the fixed-rate wall clock of realtime runs and the simulated clock.

:class:`FixedRateClock` keeps absolute deadlines on the monotonic clock (``next += period``; never
``sleep(period)``), so errors never accumulate; an overrun is counted and the schedule resumes at
the next deadline still ahead. :class:`SimClock` is the simulated time of lockstep runs: it moves
only when told to. :func:`realtime_settings` asks the OS for what keeps a loop on time and says
what it got. :func:`least_busy_cpus` and :func:`pin_to_cpu` put a lockstep run's two polling
processes on CPUs of their own.
"""

from __future__ import annotations

import contextlib
import gc
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from hil.core.errors import ConfigError

__all__ = [
    "FixedRateClock",
    "RealtimeSettings",
    "SimClock",
    "cpu_times",
    "cpus_held",
    "idle_priority",
    "least_busy_cpus",
    "normal_priority",
    "pin_to_cpu",
    "process_settings",
    "realtime_settings",
    "restore_settings",
]


class SimClock:
    """Simulated time (s); a callable, like ``time.monotonic``."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = float(t)

    def __call__(self) -> float:
        return self.t

    def set(self, t: float) -> None:
        self.t = float(t)


class FixedRateClock:
    """Absolute deadlines ``t0 + k·period`` on ``time.monotonic``.

    Parameters
    ----------
    period : float
        Loop period (s).
    spin : float
        The last ``spin`` seconds before a deadline are busy-waited instead of slept, which cuts
        the scheduler's wake-up latency (default 0.2 ms).
    """

    def __init__(self, period: float, spin: float = 2e-4) -> None:
        self.period = float(period)
        self.spin = float(spin)
        self.t0 = time.monotonic()
        self.k = 0
        self.overruns = 0

    def start(self) -> float:
        """Start the schedule now; returns the first deadline (now)."""
        self.t0 = time.monotonic()
        self.k = 0
        return self.t0

    def deadline(self, k: int | None = None) -> float:
        """The ideal time of cycle ``k`` (default: the current one)."""
        return self.t0 + (self.k if k is None else k) * self.period

    def wait_next(self) -> float:
        """Advance to the next cycle and sleep until its deadline; returns that deadline.

        When the deadline has already passed by more than a period, the skipped cycles count as
        overruns and the schedule jumps to the next deadline ahead (no burst of late cycles).
        """
        self.k += 1
        target = self.deadline()
        now = time.monotonic()
        if now > target + self.period:
            skipped = int((now - target) // self.period)
            self.overruns += skipped
            self.k += skipped
            target = self.deadline()
        remaining = target - now
        if remaining > self.spin:
            time.sleep(remaining - self.spin)
        while time.monotonic() < target:
            pass
        return target


@dataclass
class RealtimeSettings:
    """What the OS granted a realtime loop; recorded in the report."""

    sched_fifo: bool = False
    priority: int | None = None
    cpu_affinity: list[int] | None = None
    gc_disabled: bool = False
    #: the objects alive as the loop began are out of the collector's sight (``gc.freeze``)
    gc_frozen: bool = False
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {
            "sched_fifo": self.sched_fifo,
            "priority": self.priority,
            "cpu_affinity": self.cpu_affinity,
            "gc_disabled": self.gc_disabled,
            "gc_frozen": self.gc_frozen,
            "notes": list(self.notes),
        }


def realtime_settings(
    *, priority: int = 50, cpu: int | None = None, fifo: bool = True
) -> RealtimeSettings:
    """Ask for SCHED_FIFO at ``priority``, pin to ``cpu`` (if given) and freeze the garbage
    collector; never fails, records what was refused and why."""
    got = RealtimeSettings()
    if fifo and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            got.sched_fifo, got.priority = True, priority
        except (PermissionError, OSError) as err:
            got.notes.append(f"SCHED_FIFO refused: {err}")
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError as err:
            got.notes.append(f"CPU affinity refused: {err}")
    if hasattr(os, "sched_getaffinity"):
        got.cpu_affinity = sorted(os.sched_getaffinity(0))
    gc.collect()
    gc.freeze()
    gc.disable()
    got.gc_disabled = got.gc_frozen = True
    return got


def freeze_collector() -> RealtimeSettings:
    """Before a lockstep loop: move every object alive (the imports, numba's and scipy's modules,
    the models) out of the cyclic collector's sight (``gc.freeze``; without a collection first,
    which costs start-up 50-90 ms: start-up's garbage, if any, stays for the process's life). The
    collector stays on for what the loop itself makes, and a full collection in the loop scans
    only that: without it one took ~100 ms of the emulator's loop, a run's longest stall (the
    controller waits for the TPDOs meanwhile; benchmarks/bench_run.py, section 0, shows the loop
    factor). Realtime freezes and disables it (:func:`realtime_settings`);
    :func:`restore_settings` undoes either."""
    gc.freeze()
    return RealtimeSettings(gc_frozen=True)


def restore_settings(got: RealtimeSettings) -> None:
    """Undo :func:`realtime_settings` where it matters for the rest of the process."""
    if got.gc_disabled:
        gc.enable()
    if got.gc_frozen:
        gc.unfreeze()
    if got.sched_fifo and hasattr(os, "sched_setscheduler"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


#: the scheduling policies by number (``os.sched_getscheduler``)
_POLICIES = {
    getattr(os, name): name.removeprefix("SCHED_").lower()
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, name)
}


def process_settings() -> dict[str, object]:
    """How the OS schedules the calling thread now: ``policy`` (``other``, ``fifo``, ``rr``,
    ``batch``, ``idle``), ``priority`` (the realtime priority, 0 for the others), ``nice`` and
    ``affinity`` (the CPUs it may run on), with the ``pid``; what the report lists per process."""
    out: dict[str, object] = {"pid": os.getpid()}
    try:
        out["policy"] = _POLICIES.get(os.sched_getscheduler(0), "unknown")
        out["priority"] = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        out["policy"], out["priority"] = None, None
    out["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        out["affinity"] = sorted(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        out["affinity"] = None
    return out


def cpu_times(stat: Path = Path("/proc/stat")) -> dict[int, tuple[int, int]] | None:
    """Per CPU, ``(busy, total)`` clock ticks since boot (``/proc/stat``: idle and iowait are
    not busy); None where the file cannot be read (not Linux)."""
    try:
        text = stat.read_text(encoding="ascii")
    except OSError:
        return None
    out: dict[int, tuple[int, int]] = {}
    for line in text.splitlines():
        name, _, rest = line.partition(" ")
        if not (name.startswith("cpu") and name[3:].isdigit()):
            continue
        ticks = [int(v) for v in rest.split()[:8]]  # user nice system idle iowait irq softirq steal
        idle = sum(ticks[3:5])
        out[int(name[3:])] = (sum(ticks) - idle, sum(ticks))
    return out


def least_busy_cpus(
    before: dict[int, tuple[int, int]] | None,
    after: dict[int, tuple[int, int]] | None,
    allowed: set[int],
    n: int = 2,
) -> list[int] | None:
    """The ``n`` CPUs of ``allowed`` least busy between two :func:`cpu_times` samples (pure; the
    lower number first among equals, which is also the order where no tick passed between the
    samples); None where fewer than ``n`` are allowed or a sample is missing."""
    if before is None or after is None:
        return None
    load = {}
    for cpu in allowed:
        if cpu not in before or cpu not in after:
            continue
        busy = after[cpu][0] - before[cpu][0]
        total = after[cpu][1] - before[cpu][1]
        load[cpu] = busy / total if total > 0 else 0.0
    if len(load) < n:
        return None
    return sorted(load, key=lambda cpu: (load[cpu], cpu))[:n]


def cpus_held(proc: Path = Path("/proc")) -> set[int]:
    """CPUs other lockstep runs hold: those of ``hil`` processes pinned to one CPU (a polling
    emulator or controller, ``--cpu``; forked children keep ``hil run``'s command line), so that
    a run starting beside them does not take the same two (the load of a CPU whose run is still
    starting up does not show yet). Empty where ``proc`` cannot be read."""
    held: set[int] = set()
    try:
        entries = list(proc.iterdir())
    except OSError:
        return held
    for entry in entries:
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
            status = (entry / "status").read_text(encoding="ascii", errors="replace")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if not any(a == b"hil" or a.endswith(b"/hil") for a in argv):
            continue
        for line in status.splitlines():
            if line.startswith("Cpus_allowed_list:"):
                value = line.split(":", 1)[1].strip()
                if value.isdigit():
                    held.add(int(value))
    return held


def pin_to_cpu(cpu: int) -> None:
    """Run the calling process on CPU ``cpu`` only.

    Raises
    ------
    ConfigError
        ``cpu`` is not one this process may run on (the message lists those), or the OS has
        no CPU affinity.
    """
    if not hasattr(os, "sched_setaffinity"):
        raise ConfigError(f"--cpu {cpu}: this OS sets no CPU affinity")
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise ConfigError(
            f"--cpu {cpu}: not one of the CPUs this process may run on "
            f"({', '.join(map(str, allowed))})"
        )
    os.sched_setaffinity(0, {cpu})


def normal_priority() -> None:
    """Back from :func:`idle_priority`'s SCHED_IDLE to SCHED_OTHER (the nice value stays): a
    recorder that drains its socket at the end must not wait for the machine to be idle."""
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) == os.SCHED_IDLE:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def idle_priority() -> str:
    """Take the CPU only when nothing else wants it: SCHED_IDLE, else nice 19 (the recorder,
    whose frames wait in the kernel's receive buffer, stamped on arrival). Returns what it got
    (``idle`` or ``nice 19``)."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "idle"
    except (OSError, AttributeError):
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, 0, 19)
        return "nice 19"
