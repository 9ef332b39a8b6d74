"""The bench's pytest plugin: fixtures for a user's own integration tests (docs/testing.md).

Installed with the package (entry point ``pytest11``, name ``hil``): any test in the environment
where the bench is installed can ask for

- ``hil_emulator(scenario, bus=None, *, mode="lockstep", variant=None, args=())``: the plant of a
  scenario emulated by a real ``hil emulate`` OS process, its nodes booted on the bus; returns an
  :class:`EmulatedPlant` (its bus, the node ids the emulator reports, its pid). ``bus`` None is a
  fresh loopback channel that no other test hears. Stopped at teardown (SIGTERM, then SIGKILL of
  its process group): no process is left, and a teardown error says so if the emulator had died
  on its own. The test process is its supervisor: should the test process be killed before its
  teardown, the kernel stops the emulator too (``PR_SET_PDEATHSIG``);
- ``hil_run_scenario(path, **overrides)``: a real ``hil run`` of a scenario (recorder, emulator
  and controller processes, supervised), its run directory under the test's ``tmp_path``;
  returns the parsed ``report.json`` (:class:`RunReport`, a dict with ``exit_code``,
  ``run_dir``, ``stderr`` and ``failed_verdicts``). Each override is a ``hil run`` flag:
  ``duration=0.2`` is ``--duration 0.2``, ``no_offline=True`` is ``--no-offline`` (False and
  None leave the flag out).

The module imports only the standard library and pytest at load, so that loading it costs a
test session nothing.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

__all__ = [
    "EmulatedPlant",
    "RunReport",
    "hil_emulator",
    "hil_run_scenario",
]

#: how long ``hil emulate`` may take to boot its nodes (imports numpy, scipy, canopen, numba) (s)
EMULATOR_READY_S = 60.0
#: how long ``hil_run_scenario`` waits for ``hil run`` by default (s)
RUN_TIMEOUT_S = 600.0
#: how long a stopped process may take to exit before it is killed (s)
STOP_S = 10.0


def _hil() -> list[str]:
    """The ``hil`` command of this environment (the interpreter running the tests)."""
    return [sys.executable, "-m", "hil"]


def _child_env() -> dict[str, str]:
    """The environment of a ``hil`` process the test starts: the test process is its supervisor
    (:func:`hil.processes.supervisor.join_supervisor`), so the kernel ends it should the test
    process die without its teardown (killed, a timeout of the whole session)."""
    from hil.processes.supervisor import SUPERVISOR_ENV

    return dict(os.environ, PYTHONUNBUFFERED="1", **{SUPERVISOR_ENV: str(os.getpid())})


def _end(proc: subprocess.Popen[Any], *, sig: int = signal.SIGTERM) -> int:
    """Stop ``proc`` with ``sig`` (SIGKILL of its process group if it has not exited within
    :data:`STOP_S`); return its exit status. Whatever else of its group is still there goes too."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(sig)
        try:
            proc.wait(STOP_S)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(STOP_S)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)  # anything it left in its group (it has a new one)
    return int(proc.returncode)


class EmulatedPlant:
    """A running ``hil emulate`` of a scenario, as :func:`hil_emulator` hands it out.

    Attributes
    ----------
    scenario : Path
        The scenario file.
    bus : hil.transport.bus.BusSpec
        The bus it serves (``bus.interface``, ``bus.channel``: what ``can.Bus`` or
        ``canopen.Network.connect`` take).
    mode : str
        ``lockstep`` or ``realtime``.
    drives, encoders : tuple of int
        The node ids of its CiA 402 drives (one per actuated joint) and CiA 406 encoders (one per
        passive joint), as the emulator reports them once they have booted.
    master : int
        The node id whose heartbeat the nodes consume (the master's).
    pid : int
        The emulator's process id.
    workdir : Path
        Its ready file, stderr log and truth (``truth.npz``, written when it stops).
    """

    def __init__(
        self,
        scenario: Path,
        bus: Any,
        workdir: Path,
        *,
        mode: str = "lockstep",
        variant: str | None = None,
        args: Sequence[str] = (),
    ) -> None:
        self.scenario = Path(scenario)
        self.bus = bus
        self.mode = mode
        self.workdir = workdir
        self.truth_path = workdir / "truth.npz"
        ready = workdir / "emulator.ready"
        self._stderr_path = workdir / "emulator.stderr"
        cmd = [
            *_hil(),
            "emulate",
            str(self.scenario),
            *("--bus", str(bus), "--mode", mode),
            *(("--variant", variant) if variant else ()),
            *("--truth", str(self.truth_path), "--ready-file", str(ready)),
            *args,
        ]
        self._stderr = self._stderr_path.open("w")
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=self._stderr,
            env=_child_env(),
            start_new_session=True,  # its own process group: the teardown ends all of it
        )
        self.returncode: int | None = None
        try:
            deadline = time.monotonic() + EMULATOR_READY_S
            while not ready.exists():
                if self.proc.poll() is not None:
                    raise RuntimeError(
                        f"hil emulate {self.scenario} exited with {self.proc.returncode} before "
                        f"its nodes booted:\n{self.stderr()}"
                    )
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"hil emulate {self.scenario}: nodes not booted after "
                        f"{EMULATOR_READY_S:g} s:\n{self.stderr()}"
                    )
                time.sleep(0.01)
        except BaseException:
            self._finish(signal.SIGKILL)
            raise
        info = json.loads(ready.read_text())
        self.pid: int = int(info["pid"])
        self.drives: tuple[int, ...] = tuple(info["drives"])
        self.encoders: tuple[int, ...] = tuple(info["encoders"])
        self.master: int = int(info["master"])

    def __repr__(self) -> str:
        return (
            f"EmulatedPlant({self.scenario.name}, bus={self.bus}, drives={self.drives}, "
            f"encoders={self.encoders}, pid={self.pid})"
        )

    @property
    def alive(self) -> bool:
        """The process still runs."""
        return self.proc.poll() is None

    def stderr(self) -> str:
        """What the emulator wrote to stderr so far (its log)."""
        self._stderr.flush()
        return self._stderr_path.read_text()

    def _finish(self, sig: int) -> int:
        if self.returncode is None:
            self.returncode = _end(self.proc, sig=sig)
            self._stderr.close()
        return self.returncode

    def stop(self) -> str:
        """Stop the emulator (SIGTERM: it writes its truth and exits 0); return its stderr.

        Raises
        ------
        AssertionError
            It had died on its own, or did not exit cleanly (the status and its stderr said).
        """
        died = not self.alive
        code = self._finish(signal.SIGTERM)
        err = self._stderr_path.read_text()
        if died:
            raise AssertionError(f"hil emulate died on its own (exit {code}):\n{err}")
        if code != 0:
            raise AssertionError(f"hil emulate exited with {code} when stopped:\n{err}")
        return err


class RunReport(dict[str, Any]):
    """``report.json`` of a ``hil run``, with how the run ended.

    Attributes
    ----------
    exit_code : int
        ``hil run``'s status: 0 ok, 1 the run failed, 3 a target of the scenario's ``[spec]``
        failed.
    run_dir : Path
        The run directory (report.md, frames.blf, plots/, ...).
    stderr : str
        What ``hil run`` wrote to stderr.
    """

    def __init__(self, report: dict[str, Any], exit_code: int, run_dir: Path, stderr: str):
        super().__init__(report)
        self.exit_code = exit_code
        self.run_dir = run_dir
        self.stderr = stderr

    @property
    def failed_verdicts(self) -> list[str]:
        """One line per verdict that failed: target, what it measured, value, limit, reason."""
        return [
            f"{v['target']} ({v['what']}: {v['value']} against {v['limit']})"
            + (f": {v['reason']}" if v.get("reason") else "")
            for v in self.get("verdicts", [])
            if not v.get("pass")
        ]


def _flags(overrides: dict[str, Any]) -> list[str]:
    out: list[str] = []
    for key, value in overrides.items():
        flag = "--" + key.replace("_", "-")
        if value is None or value is False:
            continue
        if value is True:
            out.append(flag)
        else:
            out += [flag, str(value)]
    return out


def _fresh_loopback(prefix: str) -> Any:
    from hil.transport.bus import BusSpec, run_bus_spec

    return run_bus_spec(BusSpec("loopback", prefix))


@pytest.fixture
def hil_emulator(tmp_path: Path) -> Iterator[Callable[..., EmulatedPlant]]:
    """``hil_emulator(scenario, bus=None, *, mode="lockstep", variant=None, args=())``: a running
    emulated plant (see :class:`EmulatedPlant`); ``bus`` a ``"INTERFACE:CHANNEL"`` text or a
    BusSpec, None for a fresh loopback channel. Every one started is stopped at teardown."""
    from hil.transport.bus import BusSpec

    started: list[EmulatedPlant] = []

    def start(
        scenario: str | os.PathLike[str],
        bus: Any = None,
        *,
        mode: str = "lockstep",
        variant: str | None = None,
        args: Sequence[str] = (),
    ) -> EmulatedPlant:
        if bus is None:
            spec = _fresh_loopback("hil-test")
        elif isinstance(bus, BusSpec):
            spec = bus
        else:
            spec = BusSpec.parse(str(bus), source="hil_emulator(bus=...)")
        workdir = tmp_path / f"hil_emulator{len(started)}"
        workdir.mkdir()
        plant = EmulatedPlant(
            Path(scenario), spec, workdir, mode=mode, variant=variant, args=tuple(args)
        )
        started.append(plant)
        return plant

    yield start
    died = []
    for plant in started:
        if plant.returncode is None:
            if not plant.alive:
                died.append(f"{plant!r} (exit {plant.proc.returncode}):\n{plant.stderr()}")
            plant._finish(signal.SIGTERM)
    if died:
        pytest.fail("hil emulate died during the test: " + "\n".join(died), pytrace=False)


@pytest.fixture
def hil_run_scenario(tmp_path: Path) -> Callable[..., RunReport]:
    """``hil_run_scenario(path, *, timeout_s=600, **overrides)``: a real ``hil run`` of the
    scenario at ``path`` with ``overrides`` as its flags (``variant="servo"``,
    ``duration=0.2``, ``mode="realtime"``, ``no_offline=True``, ``junit=path`` ...); returns the
    parsed report (:class:`RunReport`). Without ``out=`` the run directory is under the test's
    ``tmp_path``. A run that writes no report (bad input: exit 2) fails the test with
    ``hil run``'s error."""
    count = 0

    def run(
        path: str | os.PathLike[str], *, timeout_s: float = RUN_TIMEOUT_S, **overrides: Any
    ) -> RunReport:
        nonlocal count
        count += 1
        out = Path(overrides.pop("out", None) or tmp_path / f"hil_run{count}")
        overrides.pop("json", None)
        cmd = [*_hil(), "run", str(path), "--out", str(out), *_flags(overrides), "--json"]
        if "quiet" not in overrides:
            cmd.append("--quiet")
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_child_env(),
            start_new_session=True,
        )
        try:
            stdout, stderr = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _end(proc)  # SIGTERM: hil run stops its children and writes its report
            stdout, stderr = proc.communicate()
            pytest.fail(f"hil run {path}: still running after {timeout_s:g} s:\n{stderr}")
        finally:
            _end(proc)
        if not stdout.strip():
            pytest.fail(
                f"hil run {path} exited with {proc.returncode} and no report:\n{stderr}",
                pytrace=False,
            )
        return RunReport(json.loads(stdout), int(proc.returncode), out, stderr)

    return run
