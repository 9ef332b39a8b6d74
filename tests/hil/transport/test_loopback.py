"""The loopback interface: pinned socket, channel mapping, drop counting, python-can tools."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hil.transport.bus import BusSpec, open_bus, run_bus_spec
from hil.transport.loopback import (
    DEFAULT_CHANNEL,
    MAX_BURST,
    LoopbackBus,
    channel_address,
    open_loopback_socket,
)

from .conftest import peer


def fresh_channel() -> str:
    return run_bus_spec(BusSpec("loopback", "lbtest")).channel


def std(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data)


def test_channel_mapping_is_deterministic_and_spread() -> None:
    first = channel_address("bench1")
    assert first == channel_address("bench1")
    assert first.group.startswith("239.255.")
    assert 30000 <= first.port < 32768
    assert len(first.tag) == 4
    names = [f"run-{i}" for i in range(500)]
    pairs = {(channel_address(n).group, channel_address(n).port) for n in names}
    tags = {channel_address(n).tag for n in names}
    assert len(pairs) == 500
    assert len(tags) == 500


@pytest.mark.parametrize("bad", ["", "with space", "-leading-dash", "x" * 64, "semi;colon"])
def test_bad_channel_names_are_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="loopback channel"):
        LoopbackBus(channel=bad)


def test_socket_is_pinned_to_loopback() -> None:
    address = channel_address(fresh_channel())
    sock = open_loopback_socket(address, 65536)
    try:
        assert sock.getsockname() == (address.group, address.port)  # never INADDR_ANY
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1
        interface = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
        assert socket.inet_ntoa(interface) == "127.0.0.1"
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= 65536
    finally:
        sock.close()


def test_default_channel_and_big_receive_buffer() -> None:
    with LoopbackBus() as bus:
        assert bus.channel == DEFAULT_CHANNEL
        # room for more than a second of a saturated 1 Mbit/s bus (~9,000 frames, ~1.3 KB each)
        # where the process may force it past net.core.rmem_max (root, as in CI)
        if os.geteuid() == 0:
            assert bus.receive_buffer_size >= 9000 * 1280


def test_same_name_hash_collision_cannot_mix_channels() -> None:
    # two channels forced onto one group/port: the tag in every datagram keeps them apart
    a_name, b_name = fresh_channel(), fresh_channel()
    with LoopbackBus(a_name) as a, LoopbackBus(b_name) as b, LoopbackBus(b_name) as b_sender:
        b_sender._destination = a._destination  # b_sender now lands on a's group and port
        b_sender.send(std(0x123, b"\x01"))
        assert a.recv(0.3) is None
        assert a.stats.foreign == 1
        assert b.recv(0.0) is None


def test_fd_disabled_bus_refuses_and_ignores_fd() -> None:
    channel = fresh_channel()
    fd_frame = can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=bytes(12))
    with LoopbackBus(channel, fd=False) as classic, LoopbackBus(channel) as fd_bus:
        with pytest.raises(can.CanOperationError, match="fd=False"):
            classic.send(fd_frame)
        fd_bus.send(fd_frame)
        fd_bus.send(std(2))
        got = classic.recv(1.0)
        assert got is not None
        assert got.arbitration_id == 2


def _every_kind() -> list[can.Message]:
    """One frame of each kind the transport carries."""
    return [
        std(0x7FF, bytes(range(8))),
        can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b""),
        can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=6),
        can.Message(
            arbitration_id=0x0ABCDEF,
            is_extended_id=True,
            is_fd=True,
            bitrate_switch=True,
            error_state_indicator=True,
            data=bytes(range(48)),
        ),
        can.Message(arbitration_id=0x42, is_extended_id=False, is_fd=True, data=bytes(12)),
        can.Message(is_error_frame=True, arbitration_id=0x004, data=bytes(8)),
    ]


FIELDS = [
    *("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd"),
    *("bitrate_switch", "error_state_indicator", "dlc"),
]


def test_every_frame_field_survives_the_wire() -> None:
    frames, fields = _every_kind(), FIELDS
    channel = fresh_channel()
    with LoopbackBus(channel) as tx, LoopbackBus(channel) as rx:
        t0 = time.time()
        for msg in frames:
            tx.send(msg)
        for msg in frames:
            got = rx.recv(1.0)
            assert got is not None
            assert [getattr(got, f) for f in fields] == [getattr(msg, f) for f in fields]
            assert bytes(got.data) == bytes(msg.data)
            assert got.is_rx
            assert got.channel is None
            assert t0 - 1e-3 <= got.timestamp <= time.time()  # the kernel's receive time


def test_malformed_datagram_of_the_channel_is_dropped_and_counted() -> None:
    # right magic and tag, but 12 data bytes in a classical frame: python-can's check refuses it
    from hil.transport.loopback import _FRAME, _HEADER, _MAGIC

    channel = fresh_channel()
    with LoopbackBus(channel) as rx, LoopbackBus(channel) as tx:
        header = _HEADER.pack(_MAGIC, rx.address.tag, os.urandom(8), 0)
        for packet in (header + _FRAME.pack(0x123, 0, 12) + bytes(12), header + b"\x00"):
            tx._socket.sendto(packet, tx._destination)
        tx.send(std(0x124, b"\x01"))
        got = rx.recv(1.0)
        assert got is not None
        assert got.arbitration_id == 0x124  # the good frame after the bad ones
        assert rx.stats.foreign == 2


def test_invalid_frame_is_refused_at_send() -> None:
    float_id = can.Message(arbitration_id=0x123, is_extended_id=False)
    float_id.arbitration_id = 291.0  # type: ignore[assignment]  # passes python-can's check
    with LoopbackBus(fresh_channel()) as bus:
        too_long = can.Message(arbitration_id=0x1FFFFEC0, is_extended_id=True, data=b"\x00\x00")
        too_long.dlc = 3  # a data length the frame does not carry
        for bad in (
            can.Message(arbitration_id=0x800, is_extended_id=False),
            can.Message(arbitration_id=0x20000000, is_extended_id=True),  # 30 bits
            too_long,
            float_id,
        ):
            with pytest.raises(can.CanOperationError, match="invalid frame"):
                bus.send(bad)
        assert bus.stats.sent == 0


def test_drops_are_counted_by_the_kernel_and_by_sequence_gaps() -> None:
    channel = fresh_channel()
    n = 2000
    with (
        LoopbackBus(channel, receive_buffer=4096) as small,
        LoopbackBus(channel) as sender,
    ):
        for i in range(n):
            sender.send(std(0x181, i.to_bytes(4, "big")))
        got: list[int] = []
        while (msg := small.recv(0.2)) is not None:
            got.append(int.from_bytes(msg.data, "big"))
        sender.send(std(0x181, n.to_bytes(4, "big")))  # once drained: closes the last gap
        last = small.recv(2.0)
        assert last is not None
        got.append(int.from_bytes(last.data, "big"))
        stats = small.stats
    assert got == sorted(got)
    assert stats.kernel_drops is not None
    assert stats.kernel_drops > 0
    assert stats.kernel_drops == n + 1 - len(got)  # every frame not received is counted
    assert stats.sequence_gaps == n + 1 - len(got) - got[0]


def test_can_bus_entry_point_works_in_another_process() -> None:
    channel = fresh_channel()
    with peer.PeerGroup() as group, LoopbackBus(channel) as bus:
        receiver = group.start(BusSpec("loopback", channel), "recv", "--plain-can")
        bus.send(std(0x321, b"plain"))
        bus.send(peer.stop_frame())
        result = receiver.result()
    assert result["received"] == [peer.frame_to_dict(std(0x321, b"plain"))]


def test_python_can_logger_listens_on_loopback(tmp_path: Path) -> None:
    channel = fresh_channel()
    log = tmp_path / "logger.asc"
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "loopback", "-c", channel, "-f", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        # Ctrl-C must reach it even when pytest runs in a shell's background job, whose children
        # inherit SIGINT ignored (Python then installs no KeyboardInterrupt handler)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert "Connected to LoopbackBus" in first, first + (
            proc.stderr.read() if proc.stderr else ""
        )
        sent = [std(0x100 + i, bytes([i] * (i % 9))) for i in range(20)]
        with open_bus(BusSpec("loopback", channel)) as bus:
            for msg in sent:
                bus.send(msg)
            time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    logged = list(can.LogReader(log))
    assert [(m.arbitration_id, bytes(m.data)) for m in logged] == [
        (m.arbitration_id, bytes(m.data)) for m in sent
    ]


# -- bursts: several frames in one datagram (LoopbackBus.send_many) ----------------------------
def _datagrams(sock: socket.socket) -> list[bytes]:
    """What is queued on a raw socket of the channel, datagram by datagram. Called once another
    member of the group has read the frames: the kernel queues a multicast datagram on every
    member's socket in the sender's one ``sendto``, so nothing more is on its way."""
    out: list[bytes] = []
    with contextlib.suppress(BlockingIOError):
        while True:
            out.append(sock.recv(65536))
    return out


def test_a_burst_is_one_datagram_and_every_frame_comes_as_sent() -> None:
    """Every kind of frame in one burst: one datagram on the wire, and the receiver reads the
    frames one by one, in order, fields intact, with the datagram's kernel receive time."""
    frames = _every_kind()
    channel = fresh_channel()
    raw = open_loopback_socket(channel_address(channel), 1 << 20)
    try:
        with LoopbackBus(channel) as tx, LoopbackBus(channel) as rx:
            t0 = time.time()
            tx.send_many(frames)
            got = [rx.recv(1.0) for _ in frames]
            assert rx.recv(0.05) is None
            assert len(_datagrams(raw)) == 1
            assert tx.stats.sent == len(frames)
            assert rx.stats.received == len(frames)
            assert rx.stats.sequence_gaps == 0
    finally:
        raw.close()
    for msg, back in zip(frames, got, strict=True):
        assert back is not None
        assert [getattr(back, f) for f in FIELDS] == [getattr(msg, f) for f in FIELDS]
        assert bytes(back.data) == bytes(msg.data)
        assert back.is_rx
    stamps = {back.timestamp for back in got if back is not None}
    assert len(stamps) == 1
    assert t0 - 1e-3 <= stamps.pop() <= time.time()


def test_bursts_and_single_frames_share_one_sequence() -> None:
    """Single frames and bursts of one sender interleave in order and leave no gap; a longer
    burst than MAX_BURST goes in several datagrams."""
    channel = fresh_channel()
    n = MAX_BURST + 5
    raw = open_loopback_socket(channel_address(channel), 1 << 20)
    try:
        with LoopbackBus(channel) as tx, LoopbackBus(channel) as rx:
            tx.send(std(0x100))
            tx.send_many([std(0x200 + i % 0x100, i.to_bytes(2, "big")) for i in range(n)])
            tx.send(std(0x101))
            ids = [m.arbitration_id for m in iter(lambda: rx.recv(0.2), None)]
            assert len(_datagrams(raw)) == 1 + 2 + 1
            stats = rx.stats
    finally:
        raw.close()
    assert ids == [0x100, *(0x200 + i % 0x100 for i in range(n)), 0x101]
    assert (stats.sequence_gaps, stats.reordered) == (0, 0)


def test_a_lost_burst_counts_every_frame_it_carried_as_a_gap() -> None:
    """A burst of 5 frames between two single frames never reaches the receiver (it is crafted
    with the sender's numbers, the burst left out): 5 gaps."""
    from hil.transport.loopback import _FRAME, _HEADER, _MAGIC

    channel = fresh_channel()
    sender = os.urandom(8)
    with LoopbackBus(channel) as rx, LoopbackBus(channel) as tx:
        for seq in (0, 6):  # 1..5 were the burst's
            packet = _HEADER.pack(_MAGIC, rx.address.tag, sender, seq) + _FRAME.pack(0x181, 0, 0)
            tx._socket.sendto(packet, tx._destination)
        assert rx.recv(1.0) is not None
        assert rx.recv(1.0) is not None
        assert rx.stats.sequence_gaps == 5


def test_own_bursts_are_dropped_or_echoed_like_single_frames() -> None:
    channel = fresh_channel()
    frames = [std(0x181, b"\x01"), std(0x281, b"\x02"), std(0x381, b"\x03")]
    with LoopbackBus(channel) as quiet, LoopbackBus(channel, receive_own_messages=True) as echo:
        echo.send_many(frames)
        mine = [echo.recv(1.0) for _ in frames]
        assert [m.arbitration_id for m in mine if m is not None] == [0x181, 0x281, 0x381]
        assert all(m is not None and not m.is_rx for m in mine)
        heard = [quiet.recv(1.0) for _ in frames]
        assert all(m is not None and m.is_rx for m in heard)
        quiet.send_many(frames)
        assert len([echo.recv(1.0) for _ in frames]) == len(frames)
        assert quiet.recv(0.05) is None
        assert quiet.stats.own_dropped == len(frames)


def test_a_burst_with_an_invalid_frame_is_refused_whole() -> None:
    """The third frame of a burst is invalid (11-bit identifier 0x800): the error names it, and
    nothing of the burst is sent."""
    channel = fresh_channel()
    with LoopbackBus(channel) as tx, LoopbackBus(channel) as rx:
        bad = can.Message(arbitration_id=0x800, is_extended_id=False)
        with pytest.raises(can.CanOperationError, match="frame 2 of the burst"):
            tx.send_many([std(0x181), std(0x182), bad, std(0x183)])
        assert tx.stats.sent == 0
        assert rx.recv(0.1) is None


def test_a_burst_cut_short_keeps_the_frames_before_the_cut() -> None:
    """A burst datagram whose second frame's data run past its end: the first frame is read,
    the rest counted foreign."""
    from hil.transport.loopback import _BURST_FRAME, _HEADER, _MAGIC_BURST

    channel = fresh_channel()
    with LoopbackBus(channel) as rx, LoopbackBus(channel) as tx:
        packet = (
            _HEADER.pack(_MAGIC_BURST, rx.address.tag, os.urandom(8), 0)
            + _BURST_FRAME.pack(0x181, 0, 2, 2)
            + b"\x01\x02"
            + _BURST_FRAME.pack(0x182, 0, 8, 8)
            + b"\x00\x00"
        )
        tx._socket.sendto(packet, tx._destination)
        got = rx.recv(1.0)
        assert got is not None
        assert (got.arbitration_id, bytes(got.data)) == (0x181, b"\x01\x02")
        assert rx.recv(0.05) is None
        assert rx.stats.foreign == 1


def test_a_burst_reaches_another_process_as_single_frames() -> None:
    channel = fresh_channel()
    frames = [std(0x181 + i, bytes([i] * 8)) for i in range(4)]
    with peer.PeerGroup() as group, LoopbackBus(channel) as bus:
        receiver = group.start(BusSpec("loopback", channel), "recv")
        bus.send_many([*frames, peer.stop_frame()])
        result = receiver.result()
    assert result["received"] == [peer.frame_to_dict(m) for m in frames]
