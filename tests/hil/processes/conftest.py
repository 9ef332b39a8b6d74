"""Fixtures of the emulator process tests: ``hil emulate`` as its own OS process, on each transport.

* ``bus_spec`` (parametrised: ``loopback``, ``socketcan``): a bus of the transport that nobody
  else hears (a fresh loopback channel; vcan0 on SocketCAN, skipped with the reason where this
  machine has none);
* :class:`EmulatorProcess`: ``python -m hil emulate SCENARIO --bus ... --ready-file ...``,
  started and waited for through its ready file, stopped with SIGTERM; :meth:`EmulatorProcess.stop`
  asserts the exit status 0 and a clean shutdown (no traceback on stderr);
* :class:`Wire`: a python-can bus of the test's own for frame-level exchanges (golden frames,
  bad input); :func:`master`: canopen's Network on another, the independent master.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
import pytest

from drives import cob_ids
from drives.trace import format_frame, parse_frame, sdo_download, sdo_upload
from hil.testing import scaled, socketcan_spec
from hil.transport.bus import BusSpec, open_bus, run_bus_spec
from hil.transport.end_of_cycle import is_end_of_cycle

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
SCENARIOS = REPO / "scenarios"
GYMNAST = SCENARIOS / "gymnast_case1.toml"
MOTOR_STEP = SCENARIOS / "motor_step.toml"
#: the excavator's scenario: the shipped one once it exists, else the tests' own plant
EXCAVATOR = (
    SCENARIOS / "excavator_step.toml"
    if (SCENARIOS / "excavator_step.toml").exists()
    else HERE / "data" / "excavator_step.toml"
)
#: how long ``hil emulate`` may take to come up (imports numpy, scipy, canopen) on a loaded host
READY_TIMEOUT = scaled(30.0)  # a first start in hil vcan compiles numba's kernels
#: how long a frame may take to cross the process boundary before a test calls it lost (s)
FRAME_TIMEOUT = 2.0


TRANSPORTS = [
    pytest.param("loopback", id="loopback"),
    pytest.param("socketcan", id="socketcan", marks=pytest.mark.socketcan),
]


def spec_of(transport: str) -> BusSpec:
    """A bus of ``transport`` that nobody else hears (vcan0 on SocketCAN: it is shared)."""
    if transport == "loopback":
        return run_bus_spec(BusSpec("loopback", "emu"))
    return socketcan_spec("vcan0")


@pytest.fixture(params=TRANSPORTS)
def bus_spec(request: pytest.FixtureRequest) -> BusSpec:
    """A fresh bus, once per transport."""
    return spec_of(str(request.param))


class EmulatorProcess:
    """``hil emulate`` in its own OS process.

    Parameters
    ----------
    scenario : Path
        Scenario file.
    spec : BusSpec
        The bus.
    workdir : Path
        Where the ready file, the truth and the logs go.
    mode : {"lockstep", "realtime"}
    args : str
        More command-line arguments (``--variant``, ``--sync-watchdog`` ...).
    """

    def __init__(
        self, scenario: Path, spec: BusSpec, workdir: Path, mode: str = "lockstep", *args: str
    ) -> None:
        self.spec = spec
        self.workdir = workdir
        self.ready_file = workdir / "emulator.ready"
        self.truth_path = workdir / "truth.npz"
        self._stderr_path = workdir / "emulator.stderr"
        cmd = [
            *(sys.executable, "-m", "hil", "emulate", str(scenario)),
            *("--bus", str(spec), "--mode", mode),
            *("--truth", str(self.truth_path), "--ready-file", str(self.ready_file)),
            *args,
        ]
        self._stderr = self._stderr_path.open("w")
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.DEVNULL,
            stderr=self._stderr,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            cwd=workdir,  # nothing may depend on the working directory
        )
        self.returncode: int | None = None
        try:
            deadline = time.monotonic() + READY_TIMEOUT
            while not self.ready_file.exists():
                if self.proc.poll() is not None:
                    raise AssertionError(
                        f"hil emulate exited with {self.proc.returncode} before it was ready:\n"
                        f"{self.stderr()}"
                    )
                if time.monotonic() > deadline:
                    raise AssertionError(f"hil emulate not ready after {READY_TIMEOUT} s")
                time.sleep(0.01)
        except BaseException:
            self.kill()
            raise
        #: what the ready file says: pid, bus, mode, drives, encoders, master
        self.ready: dict[str, Any] = json.loads(self.ready_file.read_text())

    def stderr(self) -> str:
        """Everything the process wrote to stderr so far."""
        self._stderr.flush()
        return self._stderr_path.read_text()

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: signal.Signals = signal.SIGTERM) -> str:
        """Stop with ``sig``; assert exit status 0 and a clean shutdown; return stderr."""
        if self.returncode is None:
            assert self.alive, f"hil emulate died on its own:\n{self.stderr()}"
            self.proc.send_signal(sig)
            try:
                self.returncode = self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.kill()
                raise AssertionError(f"hil emulate ignored {sig.name}:\n{self.stderr()}") from None
            finally:
                self._stderr.close()
        err = self._stderr_path.read_text()
        assert self.returncode == 0, f"hil emulate exited with {self.returncode}:\n{err}"
        assert "Traceback" not in err, err
        assert "stopped:" in err, err  # the shutdown path ran (truth and load written)
        return err

    def kill(self) -> None:
        """SIGKILL (teardown of a failed test)."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10.0)
        if self.returncode is None:
            self.returncode = self.proc.returncode
        self._stderr.close()

    def truth(self) -> dict[str, np.ndarray]:
        """The truth file written at exit (call :meth:`stop` first)."""
        with np.load(self.truth_path) as data:
            return {k: data[k] for k in data.files}


@pytest.fixture
def start_emulator(tmp_path: Path) -> Iterator[Callable[..., EmulatorProcess]]:
    """``start_emulator(scenario, spec, mode="lockstep", *args)``; killed at teardown if the
    test did not stop it."""
    started: list[EmulatorProcess] = []

    def start(scenario: Path, spec: BusSpec, mode: str = "lockstep", *args: str) -> EmulatorProcess:
        workdir = tmp_path / f"emulator{len(started)}"
        workdir.mkdir()
        emu = EmulatorProcess(scenario, spec, workdir, mode, *args)
        started.append(emu)
        return emu

    yield start
    for emu in started:
        if emu.returncode is None:
            emu.kill()


class Wire:
    """A python-can bus of the test's own, for frame-level exchanges with the emulator.

    Frames are written and read as candump text (``"601#4000100000000000"``). The lockstep
    end-of-cycle frame (:mod:`hil.transport.end_of_cycle`) is no drive traffic: it is skipped,
    as a user's tool would (:attr:`end_of_cycle` counts them).
    """

    def __init__(self, spec: BusSpec) -> None:
        self.bus = open_bus(spec)
        self.end_of_cycle = 0

    def _recv(self, timeout: float) -> can.Message | None:
        deadline = time.monotonic() + timeout
        while (msg := self.bus.recv(max(0.0, deadline - time.monotonic()))) is not None:
            if not is_end_of_cycle(msg):
                return msg
            self.end_of_cycle += 1
        return None

    def close(self) -> None:
        self.bus.shutdown()

    def send(self, *frames: str | can.Message) -> None:
        for frame in frames:
            self.bus.send(parse_frame(frame) if isinstance(frame, str) else frame)

    def drain(self) -> None:
        """Forget everything received so far."""
        while self.bus.recv(0.0) is not None:
            pass

    def collect(self, count: int | None = None, *, quiet: float | None = None) -> list[str]:
        """Frames received until ``count`` of them came, then until ``quiet`` seconds pass
        without another (default 0.2 s with no ``count``: "nothing else came"; 0.02 s with one).
        """
        if quiet is None:
            quiet = 0.2 if count is None else 0.02
        out: list[str] = []
        deadline = time.monotonic() + FRAME_TIMEOUT
        while count is not None and len(out) < count:
            msg = self._recv(max(0.0, deadline - time.monotonic()))
            assert msg is not None, f"expected {count} frames, got {out}"
            out.append(format_frame(msg))
        while (msg := self._recv(quiet)) is not None:
            out.append(format_frame(msg))
        return out

    def exchange(
        self, *frames: str | can.Message, count: int | None = None, quiet: float | None = None
    ) -> list[str]:
        """Send ``frames`` and return what came back (see :meth:`collect`)."""
        self.drain()
        self.send(*frames)
        return self.collect(count, quiet=quiet)

    def sdo_write(self, node: int, index: int, subindex: int, value: int, size: int) -> None:
        """Expedited SDO download; fails the test unless it is accepted."""
        answer = self.exchange(sdo_download(node, index, subindex, value, size), count=1)
        mux = f"{index & 0xFF:02X}{index >> 8:02X}{subindex:02X}"
        assert answer == [f"{cob_ids.sdo_response(node):03X}#60{mux}00000000"], (
            f"0x{index:04X}:{subindex:02X} = {value} refused by node {node}: {answer}"
        )

    def sdo_read(self, node: int, index: int, subindex: int = 0) -> int:
        """Expedited SDO upload of an unsigned value; fails the test on an abort."""
        (answer,) = self.exchange(sdo_upload(node, index, subindex), count=1)
        data = bytes.fromhex(answer.split("#")[1])
        assert data[0] & 0xE3 == 0x43, f"0x{index:04X}:{subindex:02X} of node {node}: {answer}"
        return int.from_bytes(data[4 : 8 - ((data[0] >> 2) & 3)], "little")

    def enable_cst(self, *nodes: int) -> None:
        """CST, OPERATION ENABLED (over SDO), then NMT start of each node."""
        for node in nodes:
            self.sdo_write(node, 0x6060, 0, 10, 1)
            self.sdo_write(node, 0x6040, 0, 0x06, 2)
            self.sdo_write(node, 0x6040, 0, 0x0F, 2)
        for node in nodes:
            self.send(f"000#01{node:02X}")

    def wait_for(self, prefix: str, timeout: float = FRAME_TIMEOUT) -> tuple[str, list[str]]:
        """The first frame starting with ``prefix``, and the frames before it."""
        before: list[str] = []
        deadline = time.monotonic() + timeout
        while True:
            msg = self._recv(max(0.0, deadline - time.monotonic()))
            assert msg is not None, f"no frame {prefix}... within {timeout} s; got {before}"
            text = format_frame(msg)
            if text.startswith(prefix):
                return text, before
            before.append(text)


@pytest.fixture
def wire(bus_spec: BusSpec) -> Iterator[Wire]:
    """A :class:`Wire` on the test's bus."""
    w = Wire(bus_spec)
    yield w
    w.close()


def word(frame: str, byte: int = 0) -> int:
    """The little-endian U16 at ``byte`` of a candump frame's data (a statusword)."""
    data = bytes.fromhex(frame.split("#")[1])
    return int.from_bytes(data[byte : byte + 2], "little")


def connect_master(spec: BusSpec) -> canopen.Network:
    """canopen's Network on a bus of its own (the independent master), notifier running."""
    net = canopen.Network(open_bus(spec))
    net.NOTIFIER_CYCLE = 0.02  # the notifier's recv timeout: how long stopping it takes
    net.connect()
    return net


def disconnect_master(net: canopen.Network) -> None:
    """Stop the notifier, close the bus, re-raise what canopen's notifier thread raised."""
    try:
        if net.notifier is not None:
            net.notifier.stop(1.0)
        net.check()
    finally:
        if net.bus is not None:
            net.bus.shutdown()


@pytest.fixture
def master(bus_spec: BusSpec) -> Iterator[canopen.Network]:
    """canopen's Network on the test's bus."""
    net = connect_master(bus_spec)
    yield net
    disconnect_master(net)
