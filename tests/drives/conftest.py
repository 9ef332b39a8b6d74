"""Fixtures of the drive protocol tests: a pair of connected python-can buses per transport, and two
ways of running emulated nodes on the device end of it.

``bus_pair`` is parametrised over :data:`BUS_FACTORIES`; adding a transport is one entry there:

* ``virtual``: python-can's in-process bus (no latency; the fast unit-test path);
* ``loopback``: the bench's own transport (:mod:`hil.transport.loopback`), two sockets on a
  fresh channel, every frame through the kernel's multicast path exactly as between two
  processes (the cross-process tests of the emulator, ``tests/hil/processes``, run the nodes
  in ``hil emulate``);
* ``socketcan``: ``vcan0``, skipped with the reason where this machine has no SocketCAN or no
  vcan0 (``hil.transport.bus.socketcan_support``).

Each factory yields a :class:`BusPair`.

* :class:`Bench` runs nodes in the test's own thread on a manual clock: the test sends frames,
  calls :meth:`Bench.advance` and reads what came back. It counts the frames each end sent and
  waits for exactly those at the other end, so it is deterministic and as fast on a real
  transport as on the virtual one. Used for golden traces.
* :class:`Pump` runs nodes in a thread on the monotonic clock, for the independent master
  (canopen's RemoteNode / BaseNode402 and our client), whose SDO and state timeouts are real time.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterator

import can
import canopen
import pytest

from drives import cob_ids
from drives.device import CanopenNode
from drives.trace import format_frame, parse_frame, sdo_download, sdo_upload
from hil.testing import socketcan_spec
from hil.transport.bus import BusSpec, open_bus, run_bus_spec

#: how long a frame may take to cross any transport before a test calls it lost (s)
FRAME_TIMEOUT = 2.0


class BusPair:
    """Two ends of one CAN bus: ``master`` (tests, canopen) and ``device`` (emulated nodes).

    Nodes hosted on a :class:`Bench` send through :meth:`device_send`, which counts, so that the
    bench knows how many frames to wait for at the master end.
    """

    def __init__(self, name: str, master: can.BusABC, device: can.BusABC) -> None:
        self.name = name
        self.master = master
        self.device = device
        #: frames sent through :meth:`device_send` so far
        self.device_sent = 0

    def device_send(self, msg: can.Message) -> None:
        """Send from the device end (the ``send`` of nodes on a :class:`Bench`)."""
        self.device.send(msg)
        self.device_sent += 1


def _virtual_pair() -> Iterator[BusPair]:
    channel = f"drives-test-{uuid.uuid4().hex}"
    master = can.Bus(interface="virtual", channel=channel)
    device = can.Bus(interface="virtual", channel=channel)
    try:
        yield BusPair("virtual", master, device)
    finally:
        master.shutdown()
        device.shutdown()


def _spec_pair(spec: BusSpec) -> Iterator[BusPair]:
    master = open_bus(spec)
    try:
        device = open_bus(spec)
    except BaseException:
        master.shutdown()
        raise
    try:
        yield BusPair(spec.interface, master, device)
    finally:
        master.shutdown()
        device.shutdown()


def _loopback_pair() -> Iterator[BusPair]:
    yield from _spec_pair(run_bus_spec(BusSpec("loopback", "drives")))


def _socketcan_pair() -> Iterator[BusPair]:
    yield from _spec_pair(socketcan_spec("vcan0"))


#: transport name -> factory of a connected bus pair. One line per transport.
BUS_FACTORIES: dict[str, Callable[[], Iterator[BusPair]]] = {
    "virtual": _virtual_pair,
    "loopback": _loopback_pair,
    "socketcan": _socketcan_pair,
}
#: the marks of a transport's parameter (``-m "not socketcan"`` deselects vcan0)
_MARKS = {"socketcan": (pytest.mark.socketcan,)}


def transport_params(names: tuple[str, ...] = tuple(BUS_FACTORIES)) -> list[object]:
    """``pytest.param`` per transport, with its marks (for ``@pytest.fixture(params=...)``)."""
    return [pytest.param(n, id=n, marks=_MARKS.get(n, ())) for n in names]


@pytest.fixture(params=transport_params())
def bus_pair(request: pytest.FixtureRequest) -> Iterator[BusPair]:
    """A connected pair of python-can buses, once per transport of :data:`BUS_FACTORIES`."""
    yield from BUS_FACTORIES[request.param]()


class ManualClock:
    """The injected clock of a :class:`Bench`: time moves only when the test says so."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class Bench:
    """Emulated nodes pumped by the test itself on a manual clock (deterministic)."""

    def __init__(self, pair: BusPair, clock: ManualClock) -> None:
        self.pair = pair
        self.clock = clock
        self.nodes: list[CanopenNode] = []
        #: frames other than the SDO response seen by the last read() / write()
        self.other: list[str] = []
        self._to_device = 0  # sent by the master end, not yet received at the device end
        self._from_device = 0  # device frames already received at the master end

    def add(self, node: CanopenNode) -> CanopenNode:
        """Host ``node`` (its ``send`` must be ``self.pair.device_send``); boots it now."""
        self.nodes.append(node)
        node.tick(self.clock.now)
        return node

    def send(self, *frames: str | can.Message) -> None:
        """Put frames on the bus from the master end."""
        for frame in frames:
            self.pair.master.send(parse_frame(frame) if isinstance(frame, str) else frame)
            self._to_device += 1

    def pump(self) -> None:
        """Deliver every frame the master end sent to every node (waits for each one)."""
        while self._to_device:
            msg = self.pair.device.recv(FRAME_TIMEOUT)
            assert msg is not None, (
                f"{self._to_device} frame(s) sent on {self.pair.name} never reached the device end"
            )
            self._to_device -= 1
            for node in self.nodes:
                node.handle(msg)

    def advance(self, dt: float = 0.0) -> None:
        """Deliver waiting frames, move the clock by ``dt`` and tick every node."""
        self.pump()
        self.clock.now += dt
        for node in self.nodes:
            node.tick(self.clock.now)

    def received(self) -> list[str]:
        """Frames the nodes sent since the last call, formatted (waits for each one)."""
        out = []
        while self._from_device < self.pair.device_sent:
            msg = self.pair.master.recv(FRAME_TIMEOUT)
            assert msg is not None, (
                f"{self.pair.device_sent - self._from_device} frame(s) sent by the nodes on "
                f"{self.pair.name} never reached the master end"
            )
            self._from_device += 1
            out.append(format_frame(msg))
        return out

    def exchange(self, *frames: str | can.Message) -> list[str]:
        """Send ``frames``, let the nodes process them (no time passes) and return the answers."""
        self.send(*frames)
        self.advance(0.0)
        return self.received()

    def _sdo(self, node: int, request: str) -> bytes:
        answers = self.exchange(request)
        prefix = f"{cob_ids.sdo_response(node):03X}#"
        sdo = [a for a in answers if a.startswith(prefix)]
        self.other = [a for a in answers if not a.startswith(prefix)]
        assert len(sdo) == 1, f"expected one SDO response to {request}, got {answers}"
        return bytes.fromhex(sdo[0][4:])

    def read(self, node: int, index: int, sub: int = 0, *, signed: bool = False) -> int:
        """Expedited SDO upload; fails the test on an abort."""
        data = self._sdo(node, sdo_upload(node, index, sub))
        where = f"0x{index:04X}:{sub:02X}"
        assert data[0] & 0xE3 == 0x43, f"{where}: {data.hex()} is no expedited reply"
        size = 4 - ((data[0] >> 2) & 3)
        return int.from_bytes(data[4 : 4 + size], "little", signed=signed)

    def write(self, node: int, index: int, sub: int, value: int, size: int) -> int:
        """Expedited SDO download; 0 when accepted, else the abort code."""
        data = self._sdo(node, sdo_download(node, index, sub, value, size))
        if data[0] == 0x80:
            return int.from_bytes(data[4:8], "little")
        assert data[0] == 0x60, data.hex()
        return 0

    def abort_code(self, node: int, request: str) -> int:
        """The abort code a request gets (fails the test if it is not aborted)."""
        data = self._sdo(node, request)
        assert data[0] == 0x80, f"{request} was not aborted: {data.hex()}"
        return int.from_bytes(data[4:8], "little")


@pytest.fixture
def clock() -> ManualClock:
    """A manual clock at t = 0."""
    return ManualClock()


@pytest.fixture
def bench(bus_pair: BusPair, clock: ManualClock) -> Bench:
    """An empty :class:`Bench` on the bus pair."""
    return Bench(bus_pair, clock)


class Pump:
    """Emulated nodes served by a thread on the monotonic clock (for canopen's real-time master).

    Exceptions raised by a node are kept and re-raised by :meth:`stop`, so a crash fails the test.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.nodes: list[CanopenNode] = []
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="device-pump", daemon=True)

    def clock(self) -> float:
        """Seconds since the pump was made (the nodes' injected clock)."""
        return time.monotonic() - self._t0

    def start(self, *nodes: CanopenNode) -> None:
        """Start serving ``nodes``."""
        self.nodes.extend(nodes)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                msg = self.bus.recv(0.001)
                if msg is not None:
                    for node in self.nodes:
                        node.handle(msg)
                now = self.clock()
                for node in self.nodes:
                    node.tick(now)
        except BaseException as err:  # re-raised in the test thread by stop()
            self._error = err

    def stop(self) -> None:
        """Stop the thread; re-raise what a node raised."""
        self._stop.set()
        self._thread.join(5.0)
        if self._error is not None:
            raise self._error


@pytest.fixture
def pump(bus_pair: BusPair) -> Iterator[Pump]:
    """A :class:`Pump` on the device end, stopped (and checked) at teardown."""
    p = Pump(bus_pair.device)
    yield p
    if p._thread.is_alive():
        p.stop()


@pytest.fixture
def network(bus_pair: BusPair) -> Iterator[canopen.Network]:
    """canopen's Network on the master end (the independent master)."""
    net = canopen.Network(bus_pair.master)
    net.NOTIFIER_CYCLE = 0.02  # the notifier's recv timeout: how long stopping it takes
    net.connect()
    yield net
    if net.notifier is not None:
        net.notifier.stop(1.0)
    net.check()
