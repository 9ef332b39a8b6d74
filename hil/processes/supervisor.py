"""The supervisor of a bus run: starts, watches and stops the bench's processes.

``hil run`` starts three OS processes on one bus, each a ``hil`` sub-command whose command line
names its role: ``hil record`` (every frame into ``frames.blf``), ``hil emulate`` (the plant) and
``hil control`` (the controller); their command lines are ``hil run``'s
(:class:`hil.commands.run.RunPlan`), this module knows no command. It waits for the recorder
and the emulator to be on the bus before the controller starts, then watches all three: a child
that exits early, or a controller that makes no progress for ``hang_s`` seconds, stops the run.
The others are then shut down in order (controller, emulator, recorder: SIGTERM, then SIGKILL
after a grace period) and the run directory still gets its frames log and a report naming the
failure.

No child outlives the supervisor. Each child is told the supervisor's pid in its environment
(:data:`SUPERVISOR_ENV`) and, first thing, calls :func:`join_supervisor`: the kernel then sends
it SIGTERM when the supervisor dies, however it dies (``PR_SET_PDEATHSIG``; the parent is checked
again after setting it, so a supervisor that died during the child's start-up is seen too), and
a child that has lost its supervisor has :data:`ORPHAN_EXIT_S` seconds to write its records
before SIGALRM ends it. The children stay in the supervisor's process group (a terminal's signals
reach them too) but ignore SIGINT and SIGHUP: the supervisor stops them in order itself
(:meth:`Supervisor.interrupt`: a first signal stops the run as if it had failed, a second one
kills the children at once; the report is written either way).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, NoReturn

from hil.core.errors import HilError

__all__ = [
    "ORPHAN_EXIT_S",
    "REALTIME_LOCK",
    "SPAWN_ENV",
    "SUPERVISOR_ENV",
    "Child",
    "ControllerStalls",
    "Supervisor",
    "arm_orphan_exit",
    "exit_now",
    "join_supervisor",
    "may_fork",
    "realtime_lock",
    "supervised",
    "supervisor_gone",
]

#: the environment variable that tells a child the pid of the supervisor it belongs to
SUPERVISOR_ENV = "HIL_SUPERVISOR_PID"
#: a child that lost its supervisor is ended (SIGALRM) this long after its SIGTERM (s)
ORPHAN_EXIT_S = 0.9
_PR_SET_PDEATHSIG = 1


#: the machine-wide lock of realtime runs (one at a time: two would take each other's CPUs)
REALTIME_LOCK = Path(
    "/run/lock/hil-realtime.lock" if os.path.isdir("/run/lock") else "/tmp/hil-realtime.lock"
)


def realtime_lock(what: str, *, force: bool = False, path: Path | None = None) -> IO[str] | None:
    """Take the machine-wide lock of realtime runs (``flock`` on :data:`REALTIME_LOCK`), held
    until the returned file is closed (or the process ends). ``what`` (the run directory) is
    written into it for the message a second run gets.

    Raises
    ------
    HilError
        Another process holds it (its pid and run named), unless ``force``: then None is
        returned and the run goes on beside the other.
    """
    import fcntl

    path = REALTIME_LOCK if path is None else path
    f = path.open("a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        if force:
            return None
        raise HilError(
            f"another realtime run holds this machine ({holder}; lock {path}): two realtime runs "
            "at once take each other's CPUs; wait for it, or give --force"
        ) from None
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()}, {what}\n")
    f.flush()
    return f


#: the supervisor this process joined (join_supervisor), or None
_joined: int | None = None


def supervised() -> int | None:
    """The pid of this process's supervisor (None: not started by one)."""
    if _joined is not None:
        return _joined
    value = os.environ.get(SUPERVISOR_ENV)
    return int(value) if value and value.isdigit() else None


def supervisor_gone() -> bool:
    """Whether this process was started by a supervisor that is no longer its parent."""
    pid = supervised()
    return pid is not None and os.getppid() != pid


def join_supervisor() -> None:
    """Child side: die with the supervisor, leave SIGINT and SIGHUP to it.

    Asks the kernel for SIGTERM when the parent dies (``prctl(PR_SET_PDEATHSIG)``, Linux), then
    checks that the parent is still the supervisor (it may have died before the request): if
    not, the process exits at once (status 1). Does nothing in a process no supervisor started.
    """
    global _joined
    pid = supervised()
    if pid is None:
        return
    # what this process starts is not the supervisor's child: the variable goes no further
    _joined = pid
    os.environ.pop(SUPERVISOR_ENV, None)
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != pid:
        sys.stderr.write("supervisor gone before this process started: exiting\n")
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)


def arm_orphan_exit() -> None:
    """Where the supervisor is gone: end this process (SIGALRM, its default action) in
    :data:`ORPHAN_EXIT_S` seconds, whatever its shutdown is doing by then. Called from the
    children's SIGTERM handlers."""
    if supervisor_gone():
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.setitimer(signal.ITIMER_REAL, ORPHAN_EXIT_S)


#: the dispositions of the signals ``hil run`` handles, as they were when this module loaded
#: (before any handler of the run's): what a forked child starts with, as a spawned one would
_FIRST_SIGNALS = {
    sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
}


#: ``HIL_SPAWN=1``: the children of ``hil run`` are spawned (a fresh interpreter each), never
#: forked
SPAWN_ENV = "HIL_SPAWN"


def may_fork() -> bool:
    """Whether a child may be forked from this process rather than spawned: Linux (macOS's
    system libraries are not safe to use after a fork without exec), no other thread of Python
    in this process (a lock one holds would stay held in the child for ever), rerun not loaded
    (its threads are native, invisible to ``threading``) and no ``HIL_SPAWN=1`` in the
    environment (every child a fresh interpreter)."""
    return (
        sys.platform == "linux"
        and threading.active_count() == 1
        and "rerun" not in sys.modules
        and os.environ.get(SPAWN_ENV) != "1"
    )


class _Forked:
    """The :class:`subprocess.Popen` calls :class:`Child` makes, for a forked child."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                done, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere: its status is lost
                self.returncode = 255
                return self.returncode
            if done:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = 0.0005
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(str(self.pid), timeout or 0.0)
            time.sleep(delay)
            delay = min(2 * delay, 0.02)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _forked_child(
    main: Callable[[Sequence[str]], int], args: Sequence[str], title: str, log_fd: int, parent: int
) -> None:  # pragma: no cover - runs in a forked child
    """The body of a forked child (:meth:`Child._fork`): never returns."""
    global _joined
    code = 1
    try:
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        # streams of its own on those descriptors: the parent's may not write to them at all
        # (a test runner's capture), and a line each reaches the log as it is written
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, errors="backslashreplace", closefd=False)  # noqa: SIM115
        for sig, handler in _FIRST_SIGNALS.items():
            if handler is not None:
                signal.signal(sig, handler)
        _joined = None  # this process's own supervisor is its parent, not the parent's
        os.environ[SUPERVISOR_ENV] = str(parent)
        atexit._clear()  # the parent's exit functions are the parent's
        logging.root.handlers.clear()  # the command sets up its own (setup_logging)
        sys.argv = [sys.argv[0], *args]
        with contextlib.suppress(ImportError):  # ps and /proc/PID/cmdline show its command
            import setproctitle

            setproctitle.setproctitle(title)
        code = int(main(list(args)) or 0)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if isinstance(exc.code, str):
            sys.stderr.write(exc.code + "\n")
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        exit_now(code)


def exit_now(code: int) -> NoReturn:
    """End this process with ``code`` without the interpreter's teardown: the exit functions
    run (``atexit``: logging's shutdown flushes its files), the standard streams are flushed,
    then ``os._exit``. What the teardown would add is the clearing of every module and object
    a command loaded (a ``hil run``: 0.2-0.37 s after its last output, rerun, matplotlib,
    scipy and numpy loaded); a file still open would lose its buffer, so a command's files are
    closed by then (``with``, or the writer's ``close``/``stop``)."""
    try:
        atexit._run_exitfuncs()
        code = _flush_standard_streams(code)
    finally:
        os._exit(code)


def _flush_standard_streams(code: int) -> int:
    """Flush stdout, then stderr, as Python does as it exits: a stream closed is left alone; one
    that cannot be written (a full disk, a closed pipe) is said on stderr where it can be, and
    a command that succeeded then exits 120, Python's status for it (one that failed keeps its
    own status, which says more). Returns the exit status."""
    for stream in (sys.stdout, sys.stderr):
        if stream is None or stream.closed:
            continue
        try:
            stream.flush()
        except OSError as err:
            code = code or 120
            if stream is not sys.stderr and sys.stderr is not None:
                with contextlib.suppress(OSError, ValueError):
                    sys.stderr.write(f"the standard output could not be written: {err}\n")
    return code


@dataclass
class Child:
    """One process of the run."""

    role: str
    argv: list[str]
    log: Path
    #: the file the child writes once it is on the bus (None: nothing to wait for)
    ready_file: Path | None = None
    #: the file the child's command waits for by itself before its first frame (``--after``):
    #: it is started with the first child, so that its imports and models are ready in time
    waits_for: Path | None = None
    #: the child's command as a function of its arguments (``argv[3:]``, after
    #: ``python -m hil``): where given and :func:`may_fork`, the child is forked from this
    #: process and runs it, rather than a new interpreter importing everything again
    main: Callable[[Sequence[str]], int] | None = None
    proc: subprocess.Popen[bytes] | _Forked | None = None
    _log_file: IO[bytes] | None = None

    def start(self) -> None:
        self._log_file = self.log.open("wb")
        if self.main is not None and may_fork():
            self._fork()
            return
        # the child joins this process (see join_supervisor): it dies with it; it stays in this
        # process group, no new session, so nothing of the run is cut off from the terminal
        env = {**os.environ, SUPERVISOR_ENV: str(os.getpid())}
        self.proc = subprocess.Popen(
            self.argv,
            stdout=self._log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
        )

    def _fork(self) -> None:
        """The child as a fork of this process running :attr:`main`, which then needs none of
        the imports this process has made already (numpy, python-can, canopen, the bench's
        own: some 0.4 s of CPU a child here). Everything else is as a spawned child's: its
        output to its log, stdin from /dev/null, the supervisor's pid in its environment (it
        joins it, :func:`join_supervisor`), the signal dispositions a new interpreter has; its
        exit status is :attr:`main`'s."""
        assert self.main is not None
        assert self._log_file is not None
        for stream in (sys.stdout, sys.stderr):  # nothing of this process's output twice
            with contextlib.suppress(Exception):
                stream.flush()
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:  # pragma: no cover - runs in the child (its exit status is what counts)
            title = " ".join(self.argv)
            _forked_child(self.main, self.argv[3:], title, self._log_file.fileno(), parent)
        self.proc = _Forked(pid)

    @property
    def how(self) -> str | None:
        """How the child was started: ``fork`` or ``spawn`` (None: not yet)."""
        if self.proc is None:
            return None
        return "fork" if isinstance(self.proc, _Forked) else "spawn"

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def stop(self, grace_s: float = 5.0, hurry: Any = None) -> int | None:
        """SIGTERM, wait up to ``grace_s`` (less once ``hurry()`` is true), then SIGKILL; returns
        the exit status. A stopped child (SIGSTOP) is continued so that it sees the SIGTERM."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
                self.proc.send_signal(signal.SIGCONT)
            deadline = time.monotonic() + grace_s
            while self.proc.poll() is None:
                if time.monotonic() > deadline or (hurry is not None and hurry()):
                    self.proc.kill()
                    self.proc.wait(5.0)
                    break
                time.sleep(0.01)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        return self.proc.returncode

    def stopped(self) -> bool:
        """Whether the child is stopped (SIGSTOP, a debugger): state ``T`` or ``t`` in
        ``/proc/<pid>/stat``."""
        if self.proc is None or self.proc.poll() is not None:
            return False
        try:
            state = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            return False
        return state in ("T", "t")

    def tail(self, lines: int = 8) -> str:
        try:
            text = self.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


#: what a cycle's records may take to write at the end of a run, s (the controller's records and
#: recording, the emulator's truth: some 40 µs a cycle on a 2-core VM, a 10 s gymnast run; twice
#: that and more, so that a long run on a slower machine is not killed writing them)
RECORDS_S_PER_CYCLE = 100e-6


class ControllerStalls:
    """Stop the controller process (SIGSTOP) for given windows of its run, and continue it
    (SIGCONT): a fault plan's ``stall``, acting around the process, which knows nothing of it.

    The windows are in the run's time from t = 0, the controller's first cycle. That instant on
    the wall clock is read from the controller's progress file: it first writes it right after
    cycle 0 (:meth:`hil.processes.controller.ControllerProcess._loop`, by its file thread:
    :mod:`hil.results.background_writes`), so its modification time is t = 0 to within that
    cycle's compute and the hand-over to that thread (less than a period, where the disk does
    not stall; where it does, the loop goes on regardless). A thread then waits for each
    window's wall time (``time.time()``, the clock of file times) and signals the process.
    What it did is written to ``log`` (JSON: per window ``index``, ``at_s``, ``duration_s``,
    ``stopped_s`` and ``continued_s``, the times it sent the signals from t = 0, null where it
    did not).

    Parameters
    ----------
    windows : sequence of (int, float, float)
        ``(index in the plan, at_s, duration_s)``, s.
    progress_file, log : Path
    """

    def __init__(
        self, windows: Sequence[tuple[int, float, float]], progress_file: Path, log: Path
    ) -> None:
        self.windows = sorted(windows, key=lambda w: w[1])
        self.progress_file = progress_file
        self.log = log
        self.done: list[dict[str, Any]] = [
            {"index": i, "at_s": at, "duration_s": d, "stopped_s": None, "continued_s": None}
            for i, at, d in self.windows
        ]
        self._quit = threading.Event()
        self._stopped_now = False
        self._since = 0.0  # monotonic time of the last SIGSTOP or SIGCONT
        self._thread: threading.Thread | None = None
        self._child: Child | None = None

    def start(self, child: Child) -> None:
        """Begin watching ``child`` (the controller, just started)."""
        self._child = child
        self._thread = threading.Thread(target=self._run, name="stalls", daemon=True)
        self._thread.start()

    def on_purpose(self, grace_s: float) -> bool:
        """Whether the controller is stopped on purpose now, or was continued less than
        ``grace_s`` ago (it has a cycle's catching up to do)."""
        return self._stopped_now or time.monotonic() - self._since < grace_s

    def _signal(self, sig: signal.Signals) -> bool:
        pid = None if self._child is None else self._child.pid
        if pid is None or self._child is None or self._child.returncode is not None:
            return False
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)
            return True
        return False

    def _run(self) -> None:
        t0 = None
        while t0 is None and not self._quit.is_set():
            try:
                t0 = self.progress_file.stat().st_mtime
            except FileNotFoundError:
                self._quit.wait(0.0005)
        if t0 is None:
            return
        for rec in self.done:
            if not self._quit.wait(max(0.0, t0 + rec["at_s"] - time.time())):
                self._stopped_now = self._signal(signal.SIGSTOP)
                self._since = time.monotonic()
                if self._stopped_now:
                    rec["stopped_s"] = time.time() - t0
            end = t0 + rec["at_s"] + rec["duration_s"]
            self._quit.wait(max(0.0, end - time.time()))  # continued at quit too, early
            if self._stopped_now:
                self._signal(signal.SIGCONT)
                rec["continued_s"] = time.time() - t0
                self._stopped_now = False
                self._since = time.monotonic()
            if self._quit.is_set():
                return

    def close(self) -> None:
        """Continue the controller if it is stopped, end the thread, write the log."""
        self._quit.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self._stopped_now:
            self._signal(signal.SIGCONT)
        self.log.write_text(json.dumps({"stalls": self.done}, indent=2) + "\n")


class Supervisor:
    """Run the three processes of a bus run and watch them.

    Parameters
    ----------
    recorder, emulator, controller : Child
        The children, started in this order, each once the one before is ready (its
        ``ready_file`` exists), or all at once where a child's command waits for the one
        before's ready file by itself (``waits_for``: ``hil emulate --after``, ``hil control
        --after``, which import and build their models meanwhile); their command lines are the
        caller's (``hil run`` starts ``hil`` sub-commands), the supervisor knows none.
    run_json : Path
        Written at the start with ``described`` and at the end with the outcome added, so the
        run directory describes itself.
    progress_file : Path
        ``cycles_done cycles_planned``, written by the controller as it goes.

    ready_timeout_s : float
        A child whose ready file is not there this long after its start failed to start (its
        log's tail in the failure). Generous: a start that takes about a second here took 20 s
        in the one-CPU user-mode kernel of ``hil vcan`` on a loaded host (imports and numba's
        cache over hostfs).
    stalls : ControllerStalls, optional
        The controller's stops on purpose (a fault plan's ``stall``): while one lasts, and for
        ``hang_s`` after it, the controller is not taken for hung or stopped.

    Attributes after :meth:`run`: ``failure`` (None, or a sentence naming what failed),
    ``exit_codes`` (role -> status) and ``timeline`` (event -> Unix time: ``started``,
    ``recorder_ready``, ``emulator_ready``, ``controller_started``, ``loop_over`` (the
    controller's progress file said every planned cycle done), ``controller_exited``,
    ``stopped``; those the run reached), written into run.json too, with ``started_as`` (role
    -> ``fork`` or ``spawn``, :meth:`Child.start`).
    """

    def __init__(
        self,
        recorder: Child,
        emulator: Child,
        controller: Child,
        *,
        run_json: Path,
        described: dict[str, object],
        progress_file: Path,
        hang_s: float = 2.0,
        ready_timeout_s: float = 90.0,
        progress: bool = False,
        stalls: ControllerStalls | None = None,
    ) -> None:
        self.recorder, self.emulator, self.controller = recorder, emulator, controller
        self.children = [recorder, emulator, controller]
        self.run_json = run_json
        self.described = dict(described)
        self.progress_file = progress_file
        self.hang_s = hang_s
        self.ready_timeout_s = ready_timeout_s
        self.show_progress = progress
        #: how long the controller may take to exit after its last cycle, and each child to
        #: stop after SIGTERM: this, plus :data:`RECORDS_S_PER_CYCLE` a planned cycle (their
        #: records: a 600 s run at 1 kHz writes 600,000 cycles of them)
        self.shutdown_s = 15.0
        self.stop_grace_s = 5.0
        #: the cycles the controller plans (its progress file), once it said
        self.planned_cycles = 0
        self.failure: str | None = None
        self.exit_codes: dict[str, int | None] = {}
        #: when each step of the run happened (:meth:`_mark`), into run.json as ``timeline``
        self.timeline: dict[str, float] = {}
        #: the signals received (see :meth:`interrupt`)
        self.signals: list[str] = []
        #: the controller's stalls on purpose (a fault plan's ``stall``): not a hang
        self.stalls = stalls
        #: set once the controller's loop is over (its progress file says every planned cycle
        #: is done), or the run is (whatever ended it)
        self.loop_over = threading.Event()

    def interrupt(self, signum: int) -> None:
        """A signal to the supervisor (``hil run`` routes SIGINT, SIGTERM and SIGHUP here, from
        its signal handlers): the first stops the run at the next look (the children are stopped
        in order, the report is written); a second one during the shutdown kills the children
        still running at once."""
        self.signals.append(signal.Signals(signum).name)

    def _interrupted(self) -> None:
        if self.signals and self.failure is None:
            name = self.signals[0]
            raise HilError(f"interrupted ({'Ctrl-C' if name == 'SIGINT' else name})")

    def _hurry(self) -> bool:
        return len(self.signals) > 1

    @property
    def hurried(self) -> bool:
        """Whether a second signal came: the children were killed at once, and whoever runs
        this supervisor is asked to end without what can wait."""
        return self._hurry()

    def _flags(self) -> list[Path]:
        """The files the children signal through, cleared before and after a run."""
        ready = [c.ready_file for c in self.children if c.ready_file is not None]
        return [*ready, self.progress_file, self.progress_file.with_suffix(".tmp")]

    def write_run_json(self, **extra: object) -> None:
        """``run.json``: what was run (scenario, variant, overrides, recording id) and ``extra``
        (the outcome, once known), so that the run directory describes itself."""
        self.run_json.write_text(json.dumps({**self.described, **extra}, indent=2) + "\n")

    def _wait_ready(self, child: Child) -> None:
        if child.ready_file is None:
            return
        deadline = time.monotonic() + self.ready_timeout_s
        while not child.ready_file.exists():
            self._interrupted()
            if child.returncode is not None:
                raise HilError(
                    f"{child.role} exited with status {child.returncode} before it was ready:\n"
                    f"{child.tail()}"
                )
            if time.monotonic() > deadline:
                raise HilError(
                    f"{child.role} not ready after {self.ready_timeout_s} s:\n{child.tail()}"
                )
            time.sleep(0.02)

    def _progress(self) -> tuple[int, int] | None:
        try:
            done, planned = self.progress_file.read_text().split()
            return int(done), int(planned)
        except (OSError, ValueError):
            return None

    def run(self, started: Callable[[], None] | None = None) -> bool:
        """Run to the end or to the first failure; True when everything went well.
        ``started`` is called once the children that start at once are started (and then
        ready or not), before the run is watched."""
        self.write_run_json()
        for f in self._flags():
            f.unlink(missing_ok=True)
        self._mark("started")
        try:
            self.recorder.start()
            for child in (self.emulator, self.controller):
                if child.waits_for is not None:  # it waits for the one before by itself
                    child.start()
            if started is not None:
                started()
                started = None
            self._wait_ready(self.recorder)
            self._mark("recorder_ready")
            if self.emulator.proc is None:
                self.emulator.start()
            self._wait_ready(self.emulator)
            self._mark("emulator_ready")
            if self.controller.proc is None:
                self.controller.start()
            self._mark("controller_started")  # or let go, where it was started early
            if self.stalls is not None:
                self.stalls.start(self.controller)
            self._watch()
        except HilError as err:
            self.failure = str(err)
        except KeyboardInterrupt:
            self.failure = "interrupted (Ctrl-C)"
        except OSError as err:  # a child that cannot be started (a full disk: its log)
            self.failure = f"{type(err).__name__}: {err}"
        finally:
            self.loop_over.set()
            if self.stalls is not None:
                self.stalls.close()
            self._shutdown()
            self._mark("stopped")
            if self.failure is None:  # one that died while the controller finished, unseen
                for child in (self.emulator, self.recorder):
                    code = self.exit_codes.get(child.role)
                    if code not in (0, None):
                        self.failure = (
                            f"{child.role} died (exit status {code}) during the run:\n"
                            f"{child.tail()}"
                        )
                        break
            self.write_run_json(
                failure=self.failure,
                exit_codes=self.exit_codes,
                timeline=self.timeline,
                started_as={c.role: c.how for c in self.children},
            )
        return self.failure is None

    def _mark(self, event: str) -> None:
        """When ``event`` happened (Unix time, s: comparable with the children's own stamps)."""
        self.timeline[event] = time.time()

    def _watch(self) -> None:
        last_progress: tuple[int, int] | None = None
        last_change = time.monotonic()
        stopped_since: dict[str, float] = {}
        while True:
            self._interrupted()
            stalled = self.stalls is not None and self.stalls.on_purpose(self.hang_s)
            for child in self.children:
                if (child is self.controller and stalled) or not child.stopped():
                    stopped_since.pop(child.role, None)
                elif time.monotonic() - stopped_since.setdefault(child.role, time.monotonic()) > (
                    self.hang_s
                ):
                    self.failure = (
                        f"{child.role} stopped (SIGSTOP or a debugger) for more than "
                        f"{self.hang_s:g} s during the run"
                    )
                    return
            rc = self.controller.returncode
            if rc is not None:
                self._loop_done(self._progress())  # its last progress, should this look miss it
                self._mark("controller_exited")
                if rc != 0:
                    self.failure = f"controller exited with status {rc}:\n{self.controller.tail()}"
                return
            for child in (self.emulator, self.recorder):
                if child.returncode is not None:
                    self.failure = (
                        f"{child.role} died (exit status {child.returncode}) during the run:\n"
                        f"{child.tail()}"
                    )
                    return
            p = self._progress()
            now = time.monotonic()
            if p is not None:
                self.planned_cycles = p[1]
                self._loop_done(p)
            if (
                p is not None
                and p[0] >= p[1]
                and now - last_change > self._records_s(self.shutdown_s)
            ):
                self.failure = (
                    f"controller did not exit within {self._records_s(self.shutdown_s):.3g} s "
                    "of its last cycle"
                )
                return
            if p != last_progress or stalled:
                last_progress, last_change = p, now
                if self.show_progress and p is not None:
                    _bar(*p)
            elif p is not None and 0 < p[0] < p[1] and now - last_change > self.hang_s + 2.0:
                self.failure = (
                    f"controller made no progress for {now - last_change:.1f} s "
                    f"(hung at cycle {p[0]})"
                )
                return
            time.sleep(0.05)

    def _loop_done(self, progress: tuple[int, int] | None) -> None:
        """Mark ``loop_over`` (and set :attr:`loop_over`) once ``progress`` says every planned
        cycle is done."""
        if progress is not None and progress[0] >= progress[1] and not self.loop_over.is_set():
            self._mark("loop_over")
            self.loop_over.set()

    def _records_s(self, base_s: float) -> float:
        """``base_s`` and the time the planned cycles' records may take to write."""
        return base_s + self.planned_cycles * RECORDS_S_PER_CYCLE

    def _shutdown(self) -> None:
        for child in (self.controller, self.emulator, self.recorder):
            code = child.stop(self._records_s(self.stop_grace_s), hurry=self._hurry)
            self.exit_codes[child.role] = code
        if self.show_progress:
            sys.stderr.write("\n")
        for f in self._flags():
            f.unlink(missing_ok=True)


def _bar(done: int, planned: int) -> None:
    width = 30
    frac = 0 if planned <= 0 else min(1.0, done / planned)
    n = int(frac * width)
    sys.stderr.write(
        f"\r[{'#' * n}{'.' * (width - n)}] {100 * frac:5.1f} %  {done}/{planned} cycles"
    )
    sys.stderr.flush()
