"""The ``loopback`` python-can interface: a CAN bus between processes of one host, for kernels
without SocketCAN.

It is python-can's UDP multicast transport (one datagram per frame, kernel receive timestamps)
with the socket pinned to the loopback interface, and a fixed binary layout of the frame in place
of python-can's msgpack body:

- the group is joined on 127.0.0.1 (``IP_ADD_MEMBERSHIP`` with interface address 127.0.0.1),
- sent datagrams leave through 127.0.0.1 (``IP_MULTICAST_IF``) with TTL 0 (``IP_MULTICAST_TTL``:
  no router would forward them, and the kernel never puts them on a real interface),
- ``IP_MULTICAST_LOOP`` 1 so that the other sockets of the host receive them,
- the socket is bound to the group address itself, never to ``INADDR_ANY``.

The stock ``udp_multicast`` interface binds to ``INADDR_ANY`` and joins on the default interface,
so its frames (and IGMP reports) do go out on the LAN. Pinned this way, nothing leaves the host;
``tests/hil/transport/test_no_leak_netns.py`` checks it with a veth pair in a network
namespace. Linux delivers loopback multicast even when ``lo`` lacks the MULTICAST flag
(checked in a fresh network namespace, whose ``lo`` has it off), so no set-up step is needed.

Each channel name maps deterministically (BLAKE2s of the name) to a group in 239.255.0.0/16
(IPv4 local scope, RFC 2365) and a port in 30000..32767 (below Linux's ephemeral range). Every
datagram is a 20-byte header, then the frame::

    magic "HIL\\x02" (4) | channel tag (4) | sender id (8) | sequence number (4, big-endian)
    CAN-ID (4, big-endian) | flags (1) | DLC (1) | data (0..64)

so that a hash collision between two channels never mixes their frames (the tag differs), a bus
object drops its own frames unless ``receive_own_messages`` (the sender id, random per object),
and frames a receiver missed show up as gaps in a sender's sequence numbers.

flags: bit 0 29-bit identifier, 1 remote frame, 2 error frame, 3 CAN FD, 4 bit-rate switch,
5 error state indicator.

python-can's ``pack_message`` / ``unpack_message`` (msgpack of the Message's fields) cost 1.3 µs and
2.6 µs per frame against 0.3 µs and 1.3 µs for this layout (timeit, python-can 4.6); a lockstep
cycle of the gymnast moves 8 frames through three processes, and unpacking was the largest item
(28 %) of the recorder's time (py-spy). The Message is still python-can's, validated as
``check=True`` does: a classical 11-bit data frame by the same checks inline (0.9 µs a frame
less, sent and received), any other frame by ``Message._check`` itself.

A burst (:meth:`LoopbackBus.send_many`: the frames a sender has ready at once, such as a lockstep
emulator's answers to a SYNC) goes as one datagram of up to ``MAX_BURST`` frames::

    magic "HIL\\x03" (4) | channel tag (4) | sender id (8) | sequence number of its first frame (4)
    then per frame: CAN-ID (4) | flags (1) | DLC (1) | data length (1) | data

Every frame of it has its own sequence number (the first's, plus its place), and the receivers see
single frames, in order, each with the datagram's receive timestamp (the frames were handed to the
kernel at once). A datagram costs a send and a wake-up of every receiver, whatever it carries: a 10
s lockstep gymnast run moves 3 datagrams a cycle instead of 9, and its processes' system time fell
from 3.5-4.0 s to 2.9-3.2 s (three runs each, side by side, this 2-core VM; the loop's wall time
moved less than the machine's noise); it now moves 2 (the master's RPDOs and the next SYNC go
together: ``ControllerProcess._write``). What a receiver has read of a burst and not yet handed out
is queued in the bus object, so the socket's ``fileno()`` is not readable for it: read with
``recv`` (python-can's threaded ``Notifier`` does), not by waiting for the file descriptor alone.

SocketCAN semantics kept: a bus object does not receive its own frames unless
``receive_own_messages=True`` (then with ``is_rx=False``); other bus objects, in this process or
another, do; frames of one sender arrive in order; classical CAN, CAN FD and error frames pass.
The receive buffer (``SO_RCVBUF``, forced past ``net.core.rmem_max`` where the process may)
holds more than a second of a saturated 1 Mbit/s bus; the kernel's drop counter of the socket
(``SO_MEMINFO``, also reported in-band by ``SO_RXQ_OVFL``) is exposed as
:attr:`LoopbackBus.kernel_drops`.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import functools
import hashlib
import itertools
import logging
import math
import os
import re
import select
import socket
import struct
import time
from dataclasses import dataclass
from typing import Any

import can

__all__ = [
    "DEFAULT_CHANNEL",
    "DEFAULT_RECEIVE_BUFFER",
    "LOOPBACK_ADDRESS",
    "ChannelAddress",
    "LoopbackBus",
    "LoopbackStats",
    "channel_address",
    "open_loopback_socket",
    "read_socket_backlog",
    "read_socket_drops",
    "set_receive_buffer",
]

#: The channel ``hil`` tools meet on when no ``--bus`` is given.
DEFAULT_CHANNEL = "hil"
#: The only interface the transport uses.
LOOPBACK_ADDRESS = "127.0.0.1"
#: Requested receive buffer, bytes (the kernel doubles it; one datagram costs about 1.3 KB of
#: buffer, so this holds some 13,000 frames: well over a second of a saturated 1 Mbit/s bus).
DEFAULT_RECEIVE_BUFFER = 8 * 1024 * 1024

_CHANNEL_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,62}")
_GROUP_PREFIX = (239, 255)
_PORT_BASE = 30000
_PORT_COUNT = 2768
_MAGIC = b"HIL\x02"
_MAGIC_BURST = b"HIL\x03"
_HEADER = struct.Struct("!4s4s8sI")
_FRAME = struct.Struct("!IBB")  # CAN-ID, flags, DLC; the data follow
_BURST_FRAME = struct.Struct("!IBBB")  # CAN-ID, flags, DLC, data length; the data follow
#: the most frames in one burst datagram (a longer burst goes in several)
MAX_BURST = 64
_EXTENDED, _REMOTE, _ERROR, _FD, _BRS, _ESI = 1, 2, 4, 8, 16, 32
_MAX_DATAGRAM = _HEADER.size + MAX_BURST * (_BURST_FRAME.size + 64)

#: whether python-can logs every frame received (``can.bus``'s logger at its receive level)
_RECV_LOG_ON = functools.partial(
    logging.getLogger("can.bus").isEnabledFor, can.BusABC.RECV_LOGGING_LEVEL
)

# Linux socket options the socket module does not name.
_SO_TIMESTAMPNS = 35
_SO_RXQ_OVFL = 40
_SO_RCVBUFFORCE = 33
_SO_MEMINFO = 55
_SK_MEMINFO_DROPS = 8
_IP_MULTICAST_ALL = 49
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY_SIZE = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(4)


@dataclass(frozen=True)
class ChannelAddress:
    """Where a loopback channel lives: its multicast group, port and the tag in its datagrams."""

    channel: str
    group: str
    port: int
    tag: bytes


def channel_address(channel: str) -> ChannelAddress:
    """Map a channel name to its group, port and tag (deterministic, same in every process).

    Parameters
    ----------
    channel : str
        1..63 characters of ``[A-Za-z0-9_.-]``, starting with a letter or digit.

    Raises
    ------
    ValueError
        The name breaks that rule (python-can's convention for bad constructor arguments).
    """
    if not isinstance(channel, str) or _CHANNEL_RE.fullmatch(channel) is None:
        raise ValueError(
            f"loopback channel {channel!r} must be 1..63 characters of [A-Za-z0-9_.-] "
            "starting with a letter or digit"
        )
    digest = hashlib.blake2s(channel.encode("ascii"), digest_size=8).digest()
    group = f"{_GROUP_PREFIX[0]}.{_GROUP_PREFIX[1]}.{digest[0]}.{digest[1]}"
    port = _PORT_BASE + int.from_bytes(digest[2:4], "big") % _PORT_COUNT
    return ChannelAddress(channel, group, port, digest[4:8])


def set_receive_buffer(sock: socket.socket, size: int) -> int:
    """Ask for a receive buffer of ``size`` bytes; returns what the kernel granted.

    ``SO_RCVBUFFORCE`` (allowed with CAP_NET_ADMIN) passes ``net.core.rmem_max``; without the
    capability ``SO_RCVBUF`` is capped there. Linux reports twice the requested size (its
    bookkeeping overhead).
    """
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, size)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def _meminfo(sock: socket.socket) -> tuple[int, ...] | None:
    """The kernel's ``SO_MEMINFO`` counters of ``sock`` (``SK_MEMINFO_*`` order, through the
    drop count), or None where it does not offer them."""
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 4 * (_SK_MEMINFO_DROPS + 1))
    except OSError:
        return None
    if len(raw) < 4 * (_SK_MEMINFO_DROPS + 1):
        return None
    return struct.unpack_from(f"{_SK_MEMINFO_DROPS + 1}I", raw)


def read_socket_drops(sock: socket.socket) -> int | None:
    """The kernel's count of datagrams/frames dropped on ``sock`` (``SO_MEMINFO``), or None.

    Works for UDP and SocketCAN raw sockets alike (the counter ``SO_RXQ_OVFL`` reports in-band);
    None where the kernel does not offer ``SO_MEMINFO`` with its drop count.
    """
    info = _meminfo(sock)
    return None if info is None else int(info[_SK_MEMINFO_DROPS])


def read_socket_backlog(sock: socket.socket) -> tuple[int, int] | None:
    """What waits in ``sock``'s receive queue and what it may hold, bytes (``SO_MEMINFO``: the
    kernel's accounting of the queued buffers, not their payload), or None where unknown."""
    info = _meminfo(sock)
    return None if info is None else (int(info[0]), int(info[1]))  # RMEM_ALLOC, RCVBUF


def open_loopback_socket(address: ChannelAddress, receive_buffer: int) -> socket.socket:
    """A UDP socket on ``address``'s group, pinned to 127.0.0.1, checked after set-up.

    Raises
    ------
    can.CanInitializationError
        A socket option could not be set or did not take (the message names it); the socket is
        closed.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    step = "socket()"
    try:
        loopback = socket.inet_aton(LOOPBACK_ADDRESS)
        group = socket.inet_aton(address.group)
        step = "SO_REUSEADDR"
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        step = "IP_MULTICAST_IF 127.0.0.1"
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loopback)
        step = "IP_MULTICAST_TTL 0"
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        step = "IP_MULTICAST_LOOP 1"
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        with contextlib.suppress(OSError):  # Linux only: hear only the groups this socket joined
            sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
        step = "SO_TIMESTAMPNS"
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
        step = f"receive buffer of {receive_buffer} bytes"
        set_receive_buffer(sock, receive_buffer)
        step = f"bind to {address.group}:{address.port}"
        sock.bind((address.group, address.port))
        step = f"IP_ADD_MEMBERSHIP {address.group} on 127.0.0.1"
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group + loopback)
        sock.setblocking(False)
        step = "check of the pinned options"
        if sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) != 0:
            raise OSError(errno.EINVAL, "IP_MULTICAST_TTL did not stay 0")
        if sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4) != loopback:
            raise OSError(errno.EINVAL, "IP_MULTICAST_IF is not 127.0.0.1")
        if sock.getsockname() != (address.group, address.port):
            raise OSError(errno.EINVAL, f"socket bound to {sock.getsockname()}")
    except OSError as err:
        sock.close()
        raise can.CanInitializationError(
            f"loopback channel {address.channel!r} ({address.group}:{address.port}): {step} "
            f"failed: {err}"
        ) from err
    return sock


@dataclass(frozen=True)
class LoopbackStats:
    """Counters of one :class:`LoopbackBus` (a snapshot).

    Attributes
    ----------
    sent : int
        Frames this bus object sent.
    received : int
        Frames handed to the caller (own echoes included where asked for).
    own_dropped : int
        Own frames discarded because ``receive_own_messages`` is off.
    sequence_gaps : int
        Frames of other senders that never arrived (gaps in their sequence numbers).
    reordered : int
        Frames that arrived after a later frame of the same sender.
    foreign : int
        Datagrams on the group/port that were not frames of this channel (hash collision of two
        channel names, or another program), discarded.
    kernel_drops : int or None
        Datagrams the kernel dropped because the receive buffer was full (``SO_MEMINFO``).
    """

    sent: int
    received: int
    own_dropped: int
    sequence_gaps: int
    reordered: int
    foreign: int
    kernel_drops: int | None


class LoopbackBus(can.BusABC):
    """A CAN bus shared by every process of this host that opens the same channel name.

    Parameters
    ----------
    channel : str
        Channel name (see :func:`channel_address`); default ``DEFAULT_CHANNEL``.
    receive_own_messages : bool
        Also receive the frames this object sends (with ``is_rx=False``), as SocketCAN's
        ``CAN_RAW_RECV_OWN_MSGS``.
    fd : bool
        Accept CAN FD frames (default True); when False, sending one raises and received ones are
        ignored, as on a classical-only SocketCAN socket.
    receive_buffer : int
        Requested ``SO_RCVBUF`` in bytes (default ``DEFAULT_RECEIVE_BUFFER``).
    can_filters : optional
        See :meth:`can.BusABC.set_filters` (applied in user space).
    **kwargs
        Passed to :class:`can.BusABC`; bus options of other interfaces (``bitrate``,
        ``data_bitrate``, ``single_handle`` ...) are accepted and ignored.

    Raises
    ------
    ValueError
        Bad channel name or receive buffer size.
    can.CanInitializationError
        The socket could not be set up (the message names the failing step).
    """

    def __init__(
        self,
        channel: Any = None,
        receive_own_messages: bool = False,
        fd: bool = True,
        receive_buffer: int = DEFAULT_RECEIVE_BUFFER,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        name = DEFAULT_CHANNEL if channel is None else str(channel)
        self.address = channel_address(name)
        if not isinstance(receive_buffer, int) or not 256 <= receive_buffer <= 1 << 30:
            raise ValueError(f"receive_buffer (={receive_buffer!r}) must be in [256, 2**30] bytes")
        self._socket = open_loopback_socket(self.address, receive_buffer)
        self._destination = (self.address.group, self.address.port)
        self._tag = self.address.tag
        self._sender_id = os.urandom(8)
        self._sequence = itertools.count()
        self._receive_own = bool(receive_own_messages)
        self._fd = bool(fd)
        self._can_protocol = can.CanProtocol.CAN_FD if self._fd else can.CanProtocol.CAN_20
        self._last_seq: dict[bytes, int] = {}
        #: frames of a burst read and not handed out yet
        self._queued: collections.deque[can.Message] = collections.deque()
        self._sent = 0
        self._received = 0
        self._own_dropped = 0
        self._gaps = 0
        self._reordered = 0
        self._foreign = 0
        self._inband_drops = 0
        self.receive_buffer_size = int(self._socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
        self.channel_info = (
            f"loopback channel {name!r} ({self.address.group}:{self.address.port} on lo)"
        )
        self.channel = name
        try:
            super().__init__(channel=name, can_filters=can_filters, **kwargs)
        except BaseException:
            self._socket.close()
            raise

    # -- sending ------------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to every other bus object on the channel.

        Raises
        ------
        can.CanOperationError
            The frame is invalid (python-can's checks), FD on a classical bus, or the socket
            failed.
        can.CanTimeoutError
            The socket's send buffer stayed full for ``timeout`` s.
        """
        flags = self._checked_flags(msg)
        seq = next(self._sequence) & 0xFFFFFFFF
        try:
            packet = b"".join(
                (
                    _HEADER.pack(_MAGIC, self._tag, self._sender_id, seq),
                    _FRAME.pack(msg.arbitration_id, flags, msg.dlc),
                    msg.data or b"",
                )
            )
        except (struct.error, TypeError) as err:  # what Message._check lets through
            raise can.CanOperationError(f"{self.channel_info}: invalid frame: {err}") from err
        self._send_datagram(packet, timeout)
        self._sent += 1

    def send_many(self, msgs: list[can.Message], timeout: float | None = None) -> None:
        """Send ``msgs``, in order, as one burst datagram (up to ``MAX_BURST`` frames each; see
        the module docstring): what the receivers get is what ``send`` of each would give them,
        for one send and one wake-up. Every frame is checked before any is sent.

        Raises
        ------
        can.CanOperationError
            A frame is invalid (the message names its place), or the socket failed.
        can.CanTimeoutError
            The socket's send buffer stayed full for ``timeout`` s.
        """
        records: list[bytes] = []
        for i, msg in enumerate(msgs):
            try:
                flags = self._checked_flags(msg)
                data = bytes(msg.data or b"")
                records.append(_BURST_FRAME.pack(msg.arbitration_id, flags, msg.dlc, len(data)))
                records.append(data)
            except (struct.error, TypeError) as err:
                raise can.CanOperationError(
                    f"{self.channel_info}: invalid frame {i} of the burst: {err}"
                ) from err
            except can.CanOperationError as err:
                raise can.CanOperationError(f"{err} (frame {i} of the burst)") from err
        for first in range(0, len(msgs), MAX_BURST):
            count = min(MAX_BURST, len(msgs) - first)
            seq = next(self._sequence) & 0xFFFFFFFF
            for _ in range(count - 1):  # the burst's frames take the numbers after its first
                next(self._sequence)
            head = _HEADER.pack(_MAGIC_BURST, self._tag, self._sender_id, seq)
            self._send_datagram(
                b"".join((head, *records[2 * first : 2 * (first + count)])), timeout
            )
            self._sent += count

    def _checked_flags(self, msg: can.Message) -> int:
        """``msg``'s flags byte, after python-can's checks of it (and FD on this bus)."""
        if not (
            msg.is_extended_id
            or msg.is_remote_frame
            or msg.is_error_frame
            or msg.is_fd
            or msg.bitrate_switch
            or msg.error_state_indicator
        ) and (
            0 <= msg.arbitration_id < 0x800
            and 0 <= msg.dlc <= 8
            and msg.dlc == len(msg.data)
            and 0.0 <= msg.timestamp < math.inf
        ):  # a classical 11-bit data frame that Message._check passes: its checks, inline
            return 0  # (0.8 us a frame less)
        if msg.is_fd and not self._fd:
            raise can.CanOperationError(
                f"{self.channel_info}: CAN FD frame on a bus opened fd=False"
            )
        try:
            # python-can's own validation of a Message (what Message(check=True) runs)
            msg._check()
        except ValueError as err:
            raise can.CanOperationError(f"{self.channel_info}: invalid frame: {err}") from err
        return (
            (_EXTENDED if msg.is_extended_id else 0)
            | (_REMOTE if msg.is_remote_frame else 0)
            | (_ERROR if msg.is_error_frame else 0)
            | (_FD if msg.is_fd else 0)
            | (_BRS if msg.bitrate_switch else 0)
            | (_ESI if msg.error_state_indicator else 0)
        )

    def _send_datagram(self, packet: bytes, timeout: float | None) -> None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                self._socket.sendto(packet, self._destination)
                return
            except BlockingIOError:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise can.CanTimeoutError(f"{self.channel_info}: send timed out") from None
                select.select([], [self._socket], [], remaining)
            except OSError as err:
                raise can.CanOperationError(f"{self.channel_info}: send failed: {err}") from err

    # -- receiving ----------------------------------------------------------------------------

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """:meth:`can.BusABC.recv`; the rest of a burst already read, with no filter set and
        python-can's receive logging off, is handed out at once (``BusABC.recv``'s clock, loop
        and log call cost 0.55 us a frame, timeit; a lockstep cycle reads some 10 frames on its
        critical path)."""
        queued = self._queued
        if queued and self._filters is None and not _RECV_LOG_ON():
            self._received += 1
            return queued.popleft()
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        queued = self._queued
        if queued:  # the rest of a burst already read
            self._received += 1
            return queued.popleft(), False
        sock = self._socket
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                data, ancillary, _flags, _addr = sock.recvmsg(_MAX_DATAGRAM, _ANCILLARY_SIZE)
            except BlockingIOError:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None, False
                try:
                    readable, _, _ = select.select([sock], [], [], remaining)
                except (OSError, ValueError) as err:
                    raise can.CanOperationError(f"{self.channel_info}: wait failed: {err}") from err
                if not readable:
                    return None, False
                continue
            except OSError as err:
                raise can.CanOperationError(f"{self.channel_info}: receive failed: {err}") from err
            msg = self._decode(data, ancillary)
            if msg is not None:
                self._received += 1
                return msg, False

    def _sequence_of(self, sender: bytes, seq: int) -> None:
        """Account frame ``seq`` of another sender: a gap, or a frame that came out of order."""
        last = self._last_seq.get(sender)
        if last is not None:
            step = (seq - last) & 0xFFFFFFFF
            if step == 0 or step >= 0x80000000:
                self._reordered += 1
                seq = last
            else:
                self._gaps += step - 1
        self._last_seq[sender] = seq

    def _decode(self, data: bytes, ancillary: list[tuple[int, int, bytes]]) -> can.Message | None:
        """The datagram's (first) frame; a burst's others go to the queue."""
        if len(data) < _HEADER.size + _FRAME.size:
            self._foreign += 1
            return None
        magic, tag, sender, seq = _HEADER.unpack_from(data)
        burst = magic == _MAGIC_BURST
        if (magic != _MAGIC and not burst) or tag != self._tag:
            self._foreign += 1
            return None
        own = sender == self._sender_id
        if own and not self._receive_own:
            self._own_dropped += self._burst_length(data) if burst else 1
            return None
        timestamp = None
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                seconds, nanoseconds = _TIMESPEC.unpack_from(payload)
                timestamp = seconds + nanoseconds * 1e-9
            elif level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL:
                self._inband_drops = struct.unpack_from("I", payload)[0]
        if timestamp is None:
            timestamp = time.time()
        if not burst:
            if not own:
                self._sequence_of(sender, seq)
            can_id, flags, dlc = _FRAME.unpack_from(data, _HEADER.size)
            return self._message(
                timestamp, can_id, flags, dlc, data[_HEADER.size + _FRAME.size :], own
            )
        out: list[can.Message] = []
        at, end = _HEADER.size, len(data)
        while at < end:
            if at + _BURST_FRAME.size > end:
                self._foreign += 1  # cut short: not one of this channel's
                break
            can_id, flags, dlc, length = _BURST_FRAME.unpack_from(data, at)
            at += _BURST_FRAME.size
            if at + length > end:
                self._foreign += 1
                break
            if not own:
                self._sequence_of(sender, seq)
            seq = (seq + 1) & 0xFFFFFFFF
            msg = self._message(timestamp, can_id, flags, dlc, data[at : at + length], own)
            at += length
            if msg is not None:
                out.append(msg)
        if not out:
            return None
        self._queued.extend(out[1:])
        return out[0]

    @staticmethod
    def _burst_length(data: bytes) -> int:
        """How many frames a burst datagram carries."""
        n, at = 0, _HEADER.size
        while at + _BURST_FRAME.size <= len(data):
            at += _BURST_FRAME.size + data[at + _BURST_FRAME.size - 1]
            n += 1
        return n

    def _message(
        self, timestamp: float, can_id: int, flags: int, dlc: int, data: bytes, own: bool
    ) -> can.Message | None:
        if not flags and can_id < 0x800 and dlc == len(data) <= 8:
            # a classical 11-bit data frame (a timestamp of the kernel's or the wall clock):
            # everything Message._check would pass, so it is not run (2.1 -> 1.2 us a frame)
            return can.Message(
                timestamp=timestamp,
                arbitration_id=can_id,
                is_extended_id=False,
                dlc=dlc,
                data=data,
                is_rx=not own,
                check=False,
            )
        try:
            msg = can.Message(
                timestamp=timestamp,
                arbitration_id=can_id,
                is_extended_id=bool(flags & _EXTENDED),
                is_remote_frame=bool(flags & _REMOTE),
                is_error_frame=bool(flags & _ERROR),
                is_fd=bool(flags & _FD),
                bitrate_switch=bool(flags & _BRS),
                error_state_indicator=bool(flags & _ESI),
                dlc=dlc,
                data=data,
                is_rx=not own,
                check=True,
            )
        except (ValueError, TypeError):  # a malformed frame: not one of this channel's
            self._foreign += 1
            return None
        if msg.is_fd and not self._fd:
            return None
        return msg

    # -- bookkeeping --------------------------------------------------------------------------

    @property
    def backlog(self) -> tuple[int, int] | None:
        """Bytes queued in this bus's socket and what it may hold (:func:`read_socket_backlog`)."""
        return read_socket_backlog(self._socket) if self._socket.fileno() >= 0 else None

    @property
    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped on this bus's socket because its buffer was full."""
        if self._socket.fileno() < 0:
            return self._inband_drops
        drops = read_socket_drops(self._socket)
        return self._inband_drops if drops is None else max(drops, self._inband_drops)

    @property
    def stats(self) -> LoopbackStats:
        """A snapshot of this bus object's counters."""
        return LoopbackStats(
            sent=self._sent,
            received=self._received,
            own_dropped=self._own_dropped,
            sequence_gaps=self._gaps,
            reordered=self._reordered,
            foreign=self._foreign,
            kernel_drops=self.kernel_drops,
        )

    def fileno(self) -> int:
        """The socket's file descriptor (readable when a datagram is queued)."""
        return self._socket.fileno()

    def shutdown(self) -> None:
        """Leave the group and close the socket (idempotent)."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._socket.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return [{"interface": "loopback", "channel": DEFAULT_CHANNEL}]
