"""Helpers for tests that put the bench's parts on a bus together (this repository's, or a user's
own tests of a controller against emulated drives). Imports pytest, so only tests import this.

- :func:`socketcan_spec`: a SocketCAN interface, or the test skipped saying why there is none;
- :func:`needs_cpus`: skip a realtime test where its processes cannot run at once;
- :func:`timeout_scale` and :func:`scaled`: how much slower than the reference machine this one
  exchanges messages between processes (calibrated once), and a timeout stretched by that;
- :func:`boot` and :func:`remote_node`: a python ``canopen`` master's view of an emulated node,
  booted (reset communication, then the boot-up message awaited);
- :func:`base_node_402`: canopen's own CiA 402 client of a drive, set up and OPERATIONAL, and
  :data:`CYCLIC_MODES` to walk it through the cyclic synchronous modes.
"""

from __future__ import annotations

import functools
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import canopen
from canopen.profiles.p402 import BaseNode402

from drives.nmt import BOOTUP_STATE, NmtCommand
from drives.objects import eds_path
from hil.transport.bus import BusSpec, socketcan_interfaces, socketcan_support

#: the repository this package runs from (an editable install)
REPO = Path(__file__).resolve().parent.parent

__all__ = [
    "CYCLIC_MODES",
    "REPO",
    "assert_sdo_abort",
    "base_node_402",
    "boot",
    "eds_without",
    "needs_cpus",
    "released_lockstep_emulator",
    "remote_node",
    "run_hil",
    "scaled",
    "socketcan_spec",
    "timeout_scale",
]

#: Median round trip of one small message between two processes over a socket pair on the
#: reference machine (the 2-core VM the tests' timeouts were set on), s; see :func:`timeout_scale`.
REFERENCE_ROUND_TRIP_S = 30e-6
#: The scale never exceeds this (a broken calibration must not make a test wait for hours).
MAX_TIMEOUT_SCALE = 20.0

#: canopen's names of the cyclic synchronous modes, each one after the other and back to torque
CYCLIC_MODES = (
    "CYCLIC SYNCHRONOUS TORQUE",
    "CYCLIC SYNCHRONOUS VELOCITY",
    "CYCLIC SYNCHRONOUS POSITION",
    "CYCLIC SYNCHRONOUS TORQUE",
)


def socketcan_spec(name: str) -> BusSpec:
    """``socketcan:NAME``, or skip the test saying why this machine has none."""
    import pytest

    supported, why = socketcan_support()
    if not supported:
        pytest.skip(f"socketcan:{name} not testable here: {why}")
    if name not in socketcan_interfaces():
        pytest.skip(f"socketcan:{name} not testable here: no interface {name} (see docs/bus.md)")
    return BusSpec("socketcan", name)


def needs_cpus(count: int, why: str) -> Any:
    """A ``skipif`` mark: fewer than ``count`` CPUs are this process's (``sched_getaffinity``),
    as in the one-CPU user-mode kernel of ``hil vcan``; ``why`` says what the test needs them
    for. Only for realtime tests whose processes must run at the same time: a lockstep test
    passes on one CPU."""
    import pytest

    cpus = len(os.sched_getaffinity(0))
    return pytest.mark.skipif(
        cpus < count, reason=f"realtime, needs {count} CPUs, this machine has {cpus}: {why}"
    )


def _round_trip_s(count: int = 200) -> float:
    """Median time of ``count`` one-byte round trips between this process and a forked child
    over a ``socketpair`` (s)."""
    ours, theirs = socket.socketpair()
    pid = os.fork()
    if pid == 0:  # the child echoes, then leaves without running any cleanup of the parent
        try:
            ours.close()
            for _ in range(count):
                theirs.sendall(theirs.recv(1))
        finally:
            os._exit(0)
    theirs.close()
    times = []
    try:
        for _ in range(count):
            start = time.perf_counter()
            ours.sendall(b"x")
            ours.recv(1)
            times.append(time.perf_counter() - start)
    finally:
        ours.close()
        os.waitpid(pid, 0)
    times.sort()
    return times[len(times) // 2]


@functools.cache
def timeout_scale() -> float:
    """How many times slower than the reference machine this one passes messages between
    processes: the median round trip between two processes (:func:`_round_trip_s`, best of
    three) over :data:`REFERENCE_ROUND_TRIP_S`, at least 1, at most :data:`MAX_TIMEOUT_SCALE`.
    Measured once per process.

    Pure Python computes as fast in the user-mode kernel of ``hil vcan`` as on the host, but
    every system call traps into that kernel: a round trip between two processes takes about
    ten times as long there (220 µs against 22 µs measured on the reference machine), and so do
    an SDO answer, a process start and a frame exchange. That is what the tests' timeouts wait
    for, so that is what scales them.
    """
    measured = min(_round_trip_s() for _ in range(3))
    return min(MAX_TIMEOUT_SCALE, max(1.0, measured / REFERENCE_ROUND_TRIP_S))


def scaled(seconds: float) -> float:
    """``seconds`` stretched by :func:`timeout_scale` (a deadline, never a period)."""
    return seconds * timeout_scale()


def boot(node: canopen.RemoteNode, timeout: float | None = None) -> None:
    """NMT reset communication of ``node``, then wait for its boot-up message (AssertionError if
    none comes within ``timeout`` s; default 2 s, :func:`scaled`)."""
    if timeout is None:
        timeout = scaled(2.0)
    booted = threading.Event()
    node.nmt.add_heartbeat_callback(lambda state: booted.set() if state == BOOTUP_STATE else None)
    # reset communication: canopen sees the boot-up message
    node.nmt.send_command(NmtCommand.RESET_COMMUNICATION)
    assert booted.wait(timeout), f"node {node.id}: no boot-up message"


def remote_node(network: canopen.Network, node_id: int, kind: str = "drive") -> canopen.RemoteNode:
    """A booted ``canopen.RemoteNode`` of an emulated drive or encoder (its EDS: ``kind``)."""
    node = canopen.RemoteNode(node_id, str(eds_path(kind)))
    network.add_node(node)
    boot(node)
    return node


def base_node_402(network: canopen.Network, node_id: int) -> BaseNode402:
    """canopen's CiA 402 client of drive ``node_id``: booted, its quick stop option 6 (stay in
    QUICK STOP ACTIVE, so that canopen can see the state), its PDOs read, NMT OPERATIONAL. The
    caller starts SYNC and RPDO 1 (and stops them)."""
    node = BaseNode402(node_id, str(eds_path()))
    network.add_node(node)
    boot(node)
    node.sdo[0x605A].raw = 6
    node.setup_402_state_machine(read_pdos=True)
    node.nmt.state = "OPERATIONAL"
    return node


def assert_sdo_abort(
    node: canopen.RemoteNode, index: int, subindex: int, data: bytes | None, code: int
) -> None:
    """An SDO upload of ``index``/``subindex`` (``data`` None) or a download of ``data`` is
    aborted by the node with the abort ``code`` (AssertionError otherwise)."""
    import pytest

    def access() -> None:
        if data is None:
            node.sdo.upload(index, subindex)
        else:
            node.sdo.download(index, subindex, data)

    with pytest.raises(canopen.SdoAbortedError) as caught:
        access()
    assert caught.value.code == code, f"abort 0x{caught.value.code:08X}, expected 0x{code:08X}"


def eds_without(kind: str, dest: Path, *indices: int) -> Path:
    """The shipped EDS of ``kind`` without the objects ``indices`` (a device that lacks them,
    e.g. a drive without the optional 0x6091 and 0x608F), written to ``dest``."""
    import re

    from drives.objects import eds_path

    text = Path(eds_path(kind)).read_text()
    for index in indices:
        text = re.sub(rf"\n\[{index:04X}(sub\d+)?\]\n(?:[^\[\n][^\n]*\n)*", "\n", text)
        text = re.sub(rf"\n\d+=0x{index:04X}\n", "\n", text)
    dest.write_text(text)
    return dest


def released_lockstep_emulator(variant: Any) -> tuple[Any, can.BusABC]:
    """A lockstep :class:`~hil.processes.emulator.Emulator` of ``variant`` on a fresh virtual
    bus, its nodes booted, every drive in CST and OPERATION ENABLED and the nodes OPERATIONAL
    (served the SDO writes and the NMT start a master would send: its next SYNC releases the
    plant); and the master's side of the bus, emptied of the answers."""
    import uuid

    from drives.trace import parse_frame, sdo_download
    from hil.processes.emulator import Emulator

    channel = f"emu-{uuid.uuid4().hex}"
    dev = can.Bus(interface="virtual", channel=channel)
    master = can.Bus(interface="virtual", channel=channel)
    emu = Emulator(variant, dev, "lockstep")
    for node in emu.nodes:
        node.tick(0.0)
    for node_id in emu.ids.drives:
        for index, value, size in ((0x6060, 10, 1), (0x6040, 6, 2), (0x6040, 15, 2)):
            emu.serve(parse_frame(sdo_download(node_id, index, 0, value, size)))
    emu.serve(parse_frame("000#0100"))
    while master.recv(0.0) is not None:
        pass
    return emu, master


def run_hil(
    *args: str, timeout: float = 120.0, cwd: Path | None = None
) -> subprocess.CompletedProcess[str]:
    """``python -m hil ARGS`` as a user runs it (this interpreter, its output captured as text,
    unbuffered), from ``cwd`` (default: the repository); its exit status is not checked."""
    return subprocess.run(
        [sys.executable, "-m", "hil", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO if cwd is None else cwd,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        check=False,
    )
