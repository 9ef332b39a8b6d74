"""Bus selection (BusSpec, defaults, open_bus) and the transport contract across OS processes.

The cross-process tests run once per transport (``bus_spec``: loopback, and SocketCAN vcan0 where
it exists) with peers in their own processes (``bus_peer.py``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import can
import pytest

from hil.core.errors import BusError, ConfigError
from hil.testing import socketcan_spec
from hil.transport.bus import (
    DEFAULT_LOOPBACK,
    BusSpec,
    available_transports,
    bus_kernel_drops,
    default_bus_spec,
    local_frames_are_rx,
    open_bus,
    recv_polling,
    run_bus_spec,
    socketcan_interfaces,
    socketcan_support,
)

from .conftest import peer


@pytest.fixture(
    params=[
        pytest.param("loopback", id="loopback"),
        pytest.param("socketcan", id="socketcan", marks=pytest.mark.socketcan),
    ]
)
def transport(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def bus_spec(transport: str) -> BusSpec:
    """A bus of the transport under test that nobody else hears (vcan0 on SocketCAN)."""
    if transport == "loopback":
        return run_bus_spec(BusSpec("loopback", "test"))
    return socketcan_spec("vcan0")


@pytest.fixture
def second_bus_spec(transport: str) -> BusSpec:
    """A second, separate bus of the same transport (vcan1 on SocketCAN)."""
    if transport == "loopback":
        return run_bus_spec(BusSpec("loopback", "test"))
    return socketcan_spec("vcan1")


@pytest.fixture
def peers() -> Iterator[Any]:
    """Peer processes of the test (bus_peer.PeerGroup); killed and reaped at its end."""
    with peer.PeerGroup() as group:
        yield group


def std(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)


def collect_until_stop(bus: can.BusABC, timeout: float = 10.0) -> list[can.Message]:
    frames: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = bus.recv(0.1)
        if msg is None:
            continue
        if peer.is_stop(msg):
            return frames
        frames.append(msg)
    raise AssertionError(f"no stop frame within {timeout} s ({len(frames)} frames so far)")


def counters(frames: list[can.Message], arbitration_id: int) -> list[int]:
    return [int.from_bytes(m.data, "big") for m in frames if m.arbitration_id == arbitration_id]


# -- BusSpec ----------------------------------------------------------------------------------


@pytest.mark.parametrize("text", ["loopback:bench1", "socketcan:vcan0", "socketcan:can0"])
def test_bus_spec_parses_and_prints_back(text: str) -> None:
    spec = BusSpec.parse(text)
    assert str(spec) == text
    assert spec == BusSpec(*text.split(":"))


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("vcan0", "expected INTERFACE:CHANNEL"),
        ("loopback:", "expected INTERFACE:CHANNEL"),
        (":bench1", "expected INTERFACE:CHANNEL"),
        ("nosuchcan:x", "unknown interface 'nosuchcan'"),
        ("loopback:bad name", "must be 1..63 characters"),
        ("loopback:" + "x" * 64, "must be 1..63 characters"),
        ("socketcan:vcan0/../x", "network interface name"),
        ("socketcan:averyveryverylongname", "network interface name"),
    ],
)
def test_bus_spec_rejects_bad_input_naming_source(text: str, says: str) -> None:
    with pytest.raises(ConfigError, match=r"scenario\.toml: bus") as info:
        BusSpec.parse(text, source="scenario.toml: bus")
    assert says in str(info.value)
    assert repr(text) in str(info.value)


def test_bus_spec_validates_direct_construction() -> None:
    with pytest.raises(ConfigError, match="unknown interface"):
        BusSpec("carrier-pigeon", "1")


def test_default_bus_matches_what_the_kernel_offers() -> None:
    expected = (
        BusSpec("socketcan", "vcan0")
        if socketcan_support()[0] and "vcan0" in socketcan_interfaces()
        else DEFAULT_LOOPBACK
    )
    assert default_bus_spec() == expected
    assert str(DEFAULT_LOOPBACK) == "loopback:hil"


def test_run_bus_spec_gives_each_run_its_own_loopback_channel() -> None:
    base = BusSpec.parse("loopback:bench1")
    runs = {run_bus_spec(base) for _ in range(50)}
    assert len(runs) == 50
    assert all(r.is_loopback and r.channel.startswith("bench1-") for r in runs)
    long = run_bus_spec(BusSpec("loopback", "x" * 63))
    assert len(long.channel) <= 63


def test_run_bus_spec_keeps_socketcan_as_given() -> None:
    spec = BusSpec.parse("socketcan:can0")
    assert run_bus_spec(spec) is spec


def test_run_bus_spec_default_follows_default_bus() -> None:
    spec = run_bus_spec(None)
    if default_bus_spec().is_loopback:
        assert spec.channel.startswith("hil-")
    else:
        assert spec == default_bus_spec()


def test_open_bus_wraps_foreign_errors_naming_the_spec() -> None:
    spec = BusSpec.parse("socketcan:vcan9")
    with pytest.raises(BusError, match=r"cannot open bus socketcan:vcan9") as info:
        open_bus(spec)
    assert info.value.__cause__ is not None
    if not socketcan_support()[0]:
        assert "no SocketCAN" in str(info.value)


def test_open_bus_rejects_bad_loopback_option() -> None:
    with pytest.raises(BusError, match="receive_buffer"):
        open_bus(run_bus_spec(BusSpec("loopback", "t")), receive_buffer=-1)


def test_available_transports_say_why() -> None:
    status = {t.name: t for t in available_transports()}
    assert set(status) == {"socketcan", "loopback"}
    assert status["loopback"].available, status["loopback"].reason
    supported, why = socketcan_support()
    if not supported:
        assert not status["socketcan"].available
        assert status["socketcan"].reason == why
        assert "ip link add dev vcan0 type vcan" in status["socketcan"].hint
        assert "hil vcan -- COMMAND" in status["socketcan"].hint  # for kernels without vcan


def test_hil_bus_command_reports_transports() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "hil", "bus", "--json"],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    )
    report = json.loads(out.stdout)
    assert report["default"] == str(default_bus_spec())
    by_name = {t["name"]: t for t in report["transports"]}
    assert by_name["loopback"]["available"] is True
    text = subprocess.run(
        [sys.executable, "-m", "hil", "bus"], capture_output=True, text=True, timeout=30, check=True
    ).stdout
    assert "default bus:" in text
    assert "loopback" in text


# -- the transport contract, across processes ----------------------------------------------------


def test_two_processes_exchange_frames_both_ways(bus_spec: BusSpec, peers: Any) -> None:
    sent = [
        std(0x181, bytes([1, 2, 3, 4, 5, 6, 7, 8])),
        std(0x000),
        can.Message(arbitration_id=0x1ABCDE0, is_extended_id=True, data=b"\xaa\x55"),
        std(0x7FD, b"\x00\xff"),
    ]
    with open_bus(bus_spec) as bus:
        echo = peers.start(bus_spec, "echo")
        replies = []
        for msg in sent:
            bus.send(msg)
            reply = bus.recv(5.0)
            assert reply is not None, f"no reply to {msg}"
            replies.append(reply)
        bus.send(peer.stop_frame())
        result = echo.result()
    assert result["received"] == [peer.frame_to_dict(m) for m in sent]
    assert [peer.frame_to_dict(r) for r in replies] == [
        peer.frame_to_dict(peer.reply_to(m)) for m in sent
    ]
    # a frame of another process: is_rx on loopback (as from another node of a physical bus),
    # not on vcan (python-can marks every frame made on this host as sent)
    assert [r.is_rx for r in replies] == [local_frames_are_rx(bus_spec)] * len(sent)


def test_no_cross_talk_between_two_buses(
    bus_spec: BusSpec, second_bus_spec: BusSpec, peers: Any
) -> None:
    with open_bus(bus_spec) as bus_a, open_bus(second_bus_spec) as bus_b:
        sender_a = peers.start(bus_spec, "send", "--count", "300", "--id", "0x10A")
        sender_b = peers.start(second_bus_spec, "send", "--count", "300", "--id", "0x10B")
        got_a = collect_until_stop(bus_a)
        got_b = collect_until_stop(bus_b)
        sender_a.result()
        sender_b.result()
        assert bus_a.recv(0.2) is None
        assert bus_b.recv(0.0) is None
    assert {m.arbitration_id for m in got_a} == {0x10A}
    assert {m.arbitration_id for m in got_b} == {0x10B}
    assert counters(got_a, 0x10A) == list(range(300))
    assert counters(got_b, 0x10B) == list(range(300))


def test_own_frames_not_echoed_but_heard_by_other_bus_objects(bus_spec: BusSpec) -> None:
    with (
        open_bus(bus_spec) as sender,
        open_bus(bus_spec) as listener,
        open_bus(bus_spec, receive_own_messages=True) as own,
    ):
        others_rx = local_frames_are_rx(bus_spec)
        sender.send(std(0x201, b"\x01"))
        for bus in (listener, own):
            got = bus.recv(2.0)
            assert got is not None
            assert got.arbitration_id == 0x201
            assert got.is_rx is others_rx
        assert sender.recv(0.3) is None  # no echo of its own frame

        own.send(std(0x202, b"\x02"))
        echo = own.recv(2.0)
        assert echo is not None
        assert echo.arbitration_id == 0x202
        assert not echo.is_rx  # SocketCAN marks own frames as transmitted
        for bus in (sender, listener):
            got = bus.recv(2.0)
            assert got is not None
            assert got.arbitration_id == 0x202
            assert got.is_rx is others_rx
        assert own.recv(0.1) is None  # one echo, not two


def test_order_kept_per_sender_with_two_senders(bus_spec: BusSpec, peers: Any) -> None:
    n = 3000
    with open_bus(bus_spec) as bus:
        a = peers.start(bus_spec, "send", "--count", str(n), "--id", "0x301", "--wait-go")
        b = peers.start(bus_spec, "send", "--count", str(n), "--id", "0x302", "--wait-go")
        bus.send(std(peer.GO_ID))
        frames: list[can.Message] = []
        frames += collect_until_stop(bus)
        frames += collect_until_stop(bus)
        a.result()
        b.result()
        drops = bus_kernel_drops(bus)
    assert counters(frames, 0x301) == list(range(n))
    assert counters(frames, 0x302) == list(range(n))
    ids = [m.arbitration_id for m in frames]
    assert ids.index(0x302) < ids.index(0x301) + n  # the two streams did interleave or follow
    assert drops in (0, None)


def test_burst_of_a_saturated_1mbit_second_without_loss(bus_spec: BusSpec, peers: Any) -> None:
    # 9,000 8-byte frames: more than one second of a 1 Mbit/s bus (111 bits each unstuffed),
    # sent as fast as the sender can while this process only starts reading afterwards.
    n = 9000
    with open_bus(bus_spec) as bus:
        sender = peers.start(bus_spec, "send", "--count", str(n), "--id", "0x181")
        sender.result()
        frames = collect_until_stop(bus)
        drops = bus_kernel_drops(bus)
    assert counters(frames, 0x181) == list(range(n))
    assert drops in (0, None)


def test_fd_frames_cross_both_ways(bus_spec: BusSpec, peers: Any) -> None:
    if bus_spec.interface == "socketcan":
        try:
            with open_bus(bus_spec, fd=True) as bus:
                bus.send(can.Message(arbitration_id=1, is_fd=True, data=bytes(64)))
        except (BusError, can.CanError) as err:
            pytest.skip(f"{bus_spec} does not take CAN FD frames (needs mtu 72): {err}")
    sent = [
        can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, data=bytes(range(64))),
        can.Message(
            arbitration_id=0x1234567,
            is_extended_id=True,
            is_fd=True,
            bitrate_switch=True,
            error_state_indicator=True,
            data=bytes(range(12)),
        ),
        can.Message(arbitration_id=0x55, is_extended_id=False, is_fd=True, bitrate_switch=True),
    ]
    with open_bus(bus_spec, fd=True) as bus:
        echo = peers.start(bus_spec, "echo", "--fd")
        replies = []
        for msg in sent:
            bus.send(msg)
            reply = bus.recv(5.0)
            assert reply is not None
            replies.append(reply)
        bus.send(peer.stop_frame())
        result = echo.result()
    assert result["received"] == [peer.frame_to_dict(m) for m in sent]
    assert [peer.frame_to_dict(r) for r in replies] == [
        peer.frame_to_dict(peer.reply_to(m)) for m in sent
    ]
    assert all(r.is_fd for r in replies)


def test_error_and_remote_frames_pass(bus_spec: BusSpec, peers: Any) -> None:
    sent = [
        can.Message(
            is_error_frame=True, arbitration_id=0x004, data=bytes([0, 0x10, 0, 0, 0, 0, 0, 0])
        ),
        can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1),
    ]
    with open_bus(bus_spec) as bus:
        receiver = peers.start(bus_spec, "recv")
        for msg in sent:
            bus.send(msg)
        bus.send(peer.stop_frame())
        result = receiver.result()
    assert result["received"] == [peer.frame_to_dict(m) for m in sent]
    assert result["received"][0]["err"] is True
    assert result["received"][1]["rtr"] is True


def test_recv_polling_without_timeout_waits_for_the_frame(bus_spec: BusSpec) -> None:
    with open_bus(bus_spec) as sender, open_bus(bus_spec) as listener:
        timer = threading.Timer(0.1, sender.send, args=(std(0x182, b"\x08"),))
        timer.start()
        try:
            got = recv_polling(listener, None, 0.02)  # polls 20 ms, then sleeps until it comes
        finally:
            timer.join()
        assert got is not None
        assert got.arbitration_id == 0x182


@pytest.mark.parametrize("poll_s", [0.0, 0.05])
def test_recv_polling_gets_frames_that_come_while_it_polls_or_sleeps(
    bus_spec: BusSpec, poll_s: float
) -> None:
    with open_bus(bus_spec) as sender, open_bus(bus_spec) as listener:
        # nothing comes: it returns None once the whole timeout has passed, not the poll time
        t0 = time.monotonic()
        assert recv_polling(listener, 0.15, poll_s) is None
        assert 0.15 <= time.monotonic() - t0 < 1.0
        # a frame within the polling window, then one after it (the sleeping wait gets it)
        for delay in (0.01, 0.1):
            timer = threading.Timer(delay, sender.send, args=(std(0x181, b"\x07"),))
            timer.start()
            try:
                t0 = time.monotonic()
                got = recv_polling(listener, 2.0, poll_s)
            finally:
                timer.join()
            assert got is not None
            assert (got.arbitration_id, bytes(got.data)) == (0x181, b"\x07")
            assert time.monotonic() - t0 < 1.0
