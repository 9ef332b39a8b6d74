"""Which CAN bus the bench talks on: ``--bus INTERFACE:CHANNEL``, the default, one per run.

All CAN I/O goes through python-can. A bus is named ``INTERFACE:CHANNEL``: ``socketcan:vcan0``,
``socketcan:can0``, ``loopback:bench1`` (the bench's own transport,
:mod:`hil.transport.loopback`), or any other python-can interface (``pcan:PCAN_USBBUS1``) for
physical drives.

- :func:`default_bus_spec`: SocketCAN ``vcan0`` where the kernel has SocketCAN and vcan0 exists,
  else ``loopback:hil``, so that two terminals meet without flags.
- :func:`run_bus_spec`: what ``hil run`` uses; on loopback a fresh channel per run, so parallel
  runs and tests never hear each other. On SocketCAN the interface is shared by everyone on it:
  parallel runs need one interface each (vcan0, vcan1, ...).
- :func:`open_bus`: opens it, python-can's configuration files and environment ignored (the spec
  says everything), foreign errors wrapped in :class:`~hil.core.errors.BusError`.
- :func:`available_transports`: what ``hil bus`` prints.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from hil.core.errors import BusError, ConfigError
from hil.transport.loopback import (
    DEFAULT_CHANNEL,
    DEFAULT_RECEIVE_BUFFER,
    LoopbackBus,
    channel_address,
    read_socket_backlog,
    read_socket_drops,
    set_receive_buffer,
)

__all__ = [
    "DEFAULT_LOOPBACK",
    "HIL_VCAN_HINT",
    "VCAN_HINT",
    "WALL_CLOCK_BUSES",
    "BusSpec",
    "TransportStatus",
    "available_transports",
    "bus_backlog",
    "bus_kernel_drops",
    "default_bus_spec",
    "local_frames_are_rx",
    "open_bus",
    "run_bus_spec",
    "send_burst",
    "socketcan_interfaces",
    "socketcan_support",
]

#: How to make a virtual SocketCAN interface on a kernel that has the vcan module.
VCAN_HINT = (
    "sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0"
)
#: How to get vcan interfaces on a kernel without CAN (the user-mode kernel, ``hil vcan``).
HIL_VCAN_HINT = (
    "or run any command with vcan0 and vcan1 of its own in a user-mode kernel: "
    "hil vcan -- COMMAND (needs: apt-get install user-mode-linux kmod iproute2)"
)

_SYS_NET = Path("/sys/class/net")
_ARPHRD_CAN = "280"
_IFNAME_RE = re.compile(r"[^\s/:]{1,15}")


@dataclass(frozen=True)
class BusSpec:
    """A CAN bus named as ``INTERFACE:CHANNEL``.

    Attributes
    ----------
    interface : str
        A python-can interface name (``socketcan``, ``loopback``, ``pcan`` ...).
    channel : str
        The interface's channel (``vcan0``; a loopback channel name).

    Raises
    ------
    ConfigError
        Unknown interface, or a channel the interface cannot take.
    """

    interface: str
    channel: str

    def __post_init__(self) -> None:
        _validate(self.interface, self.channel, where=f"bus {self.interface}:{self.channel}")

    @classmethod
    def parse(cls, text: str, *, source: str = "--bus") -> BusSpec:
        """Parse ``INTERFACE:CHANNEL``.

        Parameters
        ----------
        text : str
            E.g. ``socketcan:vcan0`` or ``loopback:bench1``.
        source : str
            Where ``text`` came from (``--bus``, ``scenario.toml: bus``), for the error message.

        Raises
        ------
        ConfigError
            Malformed text, unknown interface or bad channel; the message names ``source``.
        """
        interface, sep, channel = str(text).strip().partition(":")
        if not sep or not interface or not channel:
            raise ConfigError(
                f"{source} {text!r}: expected INTERFACE:CHANNEL, e.g. 'socketcan:vcan0' or "
                "'loopback:bench1'"
            )
        _validate(interface, channel, where=f"{source} {text!r}")
        return cls(interface, channel)

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"

    @property
    def is_loopback(self) -> bool:
        """The bench's loopback transport."""
        return self.interface == "loopback"


def _validate(interface: str, channel: str, *, where: str) -> None:
    known = can.VALID_INTERFACES | {"loopback"}
    if interface not in known:
        raise ConfigError(
            f"{where}: unknown interface {interface!r}; python-can offers "
            f"{', '.join(sorted(known))}"
        )
    if not channel:
        raise ConfigError(f"{where}: the channel is empty")
    if interface == "loopback":
        try:
            channel_address(channel)
        except ValueError as err:
            raise ConfigError(f"{where}: {err}") from err
    elif interface == "socketcan" and _IFNAME_RE.fullmatch(channel) is None:
        raise ConfigError(
            f"{where}: a SocketCAN channel is a network interface name of 1..15 characters "
            "without spaces, '/' or ':' (e.g. vcan0, can0)"
        )


#: Where the bench's tools meet on loopback when no ``--bus`` is given.
DEFAULT_LOOPBACK = BusSpec("loopback", DEFAULT_CHANNEL)


def socketcan_support() -> tuple[bool, str]:
    """Whether this kernel offers SocketCAN raw sockets, and why (not)."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False, "this Python has no AF_CAN (SocketCAN is Linux only)"
    try:
        sock = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as err:
        if err.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return False, f"this kernel has no SocketCAN (socket(AF_CAN, SOCK_RAW, CAN_RAW): {err})"
        return False, f"SocketCAN raw socket refused: {err}"
    sock.close()
    return True, "this kernel has SocketCAN"


def socketcan_interfaces() -> tuple[str, ...]:
    """Names of the CAN network interfaces of this network namespace (vcan0, can0 ...)."""
    names = []
    for entry in sorted(_SYS_NET.glob("*")):
        with contextlib.suppress(OSError):
            if (entry / "type").read_text().strip() == _ARPHRD_CAN:
                names.append(entry.name)
    return tuple(names)


def default_bus_spec() -> BusSpec:
    """``socketcan:vcan0`` where the kernel has SocketCAN and vcan0 exists, else loopback:hil."""
    if socketcan_support()[0] and "vcan0" in socketcan_interfaces():
        return BusSpec("socketcan", "vcan0")
    return DEFAULT_LOOPBACK


def run_bus_spec(base: BusSpec | None = None) -> BusSpec:
    """The bus of one run: on loopback a channel of its own, on anything else ``base`` itself.

    Parameters
    ----------
    base : BusSpec, optional
        The bus asked for (default :func:`default_bus_spec`). On loopback its channel name becomes
        the prefix of a fresh random channel (``hil-3f9a1c0e``), so that runs in parallel never
        hear each other; a SocketCAN interface is shared, so parallel runs need one each.
    """
    spec = default_bus_spec() if base is None else base
    if not spec.is_loopback:
        return spec
    return BusSpec("loopback", f"{spec.channel[:50]}-{secrets.token_hex(4)}")


def open_bus(spec: BusSpec, **kwargs: Any) -> can.BusABC:
    """Open ``spec`` through python-can (its config files and environment are ignored).

    On ``socketcan`` and ``loopback`` the socket's receive buffer is enlarged to
    ``receive_buffer`` bytes (default :data:`hil.transport.loopback.DEFAULT_RECEIVE_BUFFER`) so
    that bursts of a saturated 1 Mbit/s bus are kept.

    Parameters
    ----------
    spec : BusSpec
        The bus.
    **kwargs
        Passed to the python-can interface (``receive_own_messages``, ``fd``, ``can_filters``,
        ``bitrate`` ...).

    Raises
    ------
    BusError
        The bus could not be opened; the message names the spec and, where it helps, what to do.
    """
    receive_buffer = kwargs.pop("receive_buffer", DEFAULT_RECEIVE_BUFFER)
    if spec.is_loopback:
        kwargs["receive_buffer"] = receive_buffer
    try:
        if spec.is_loopback:  # directly: works from a checkout whose entry points are not installed
            bus: can.BusABC = LoopbackBus(spec.channel, **kwargs)
        else:
            bus = can.Bus(
                interface=spec.interface, channel=spec.channel, ignore_config=True, **kwargs
            )
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as err:
        raise BusError(f"cannot open bus {spec}: {err}{_open_hint(spec, err)}") from err
    sock = getattr(bus, "socket", None)
    if spec.interface == "socketcan" and isinstance(sock, socket.socket):
        with contextlib.suppress(OSError):
            set_receive_buffer(sock, receive_buffer)
    return bus


def _open_hint(spec: BusSpec, err: BaseException) -> str:
    if spec.interface != "socketcan":
        return ""
    supported, why = socketcan_support()
    if not supported:
        return f" ({why}; use --bus loopback:NAME, or hil vcan -- COMMAND for a vcan0)"
    if spec.channel not in socketcan_interfaces():
        return f" (no CAN interface {spec.channel!r} here; create one: {VCAN_HINT})"
    return ""


def local_frames_are_rx(spec: BusSpec) -> bool:
    """The ``is_rx`` a frame carries when another bus object of this host sent it on ``spec``.

    - loopback: True (as a frame from another node of a physical bus); an own frame echoed with
      ``receive_own_messages`` comes back False.
    - SocketCAN: False. The kernel flags every frame created on the local host
      (``MSG_DONTROUTE``; the kernel's SocketCAN documentation, "RAW socket returned message
      flags"), and python-can reads that flag as "sent", so on vcan no frame is ``is_rx``; on a
      physical interface frames from other nodes on the wire are True, those of other local
      sockets False.
    - any other interface: True (frames from the wire).
    """
    return spec.interface != "socketcan"


def _open_socket(bus: can.BusABC) -> socket.socket | None:
    """The kernel socket of a python-can bus that has one (SocketCAN's ``socket``), still open."""
    sock = getattr(bus, "socket", None)
    return sock if isinstance(sock, socket.socket) and sock.fileno() >= 0 else None


def bus_backlog(bus: can.BusABC) -> tuple[int, int] | None:
    """What waits in ``bus``'s socket to be read and what the socket may hold, bytes (the
    kernel's accounting: :func:`~hil.transport.loopback.read_socket_backlog`), or None where
    unknown (not a socket the kernel accounts)."""
    if isinstance(bus, LoopbackBus):
        return bus.backlog
    sock = _open_socket(bus)
    return None if sock is None else read_socket_backlog(sock)


def bus_kernel_drops(bus: can.BusABC) -> int | None:
    """Frames the kernel dropped on ``bus``'s socket (receive buffer full), or None if unknown."""
    if isinstance(bus, LoopbackBus):
        return bus.kernel_drops
    sock = _open_socket(bus)
    return None if sock is None else read_socket_drops(sock)


@dataclass(frozen=True)
class TransportStatus:
    """Whether one transport works on this machine.

    Attributes
    ----------
    name : str
        ``socketcan`` or ``loopback``.
    available : bool
        Whether a bus on it can be opened now.
    reason : str
        Why (not), in words.
    channels : tuple of str
        Channels found (CAN interfaces; the default loopback channel).
    hint : str
        What to do to make it available (empty when it is).
    """

    name: str
    available: bool
    reason: str
    channels: tuple[str, ...] = ()
    hint: str = ""


def _loopback_status() -> TransportStatus:
    spec = run_bus_spec(BusSpec("loopback", "probe"))
    try:
        with open_bus(spec, receive_own_messages=True, receive_buffer=65536) as bus:
            probe = can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"hil")
            bus.send(probe)
            echo = bus.recv(1.0)
    except BusError as err:
        return TransportStatus(
            "loopback", False, str(err), (), "check that lo is up: ip link set lo up"
        )
    if echo is None or bytes(echo.data) != b"hil":
        return TransportStatus(
            "loopback",
            False,
            "a probe frame sent on lo did not come back within 1 s",
            (),
            "check that lo is up and that no firewall drops multicast on lo",
        )
    return TransportStatus(
        "loopback",
        True,
        "multicast on 127.0.0.1 works (a probe frame came back)",
        (DEFAULT_CHANNEL,),
    )


def _socketcan_status() -> TransportStatus:
    supported, why = socketcan_support()
    if not supported:
        return TransportStatus(
            "socketcan", False, why, (), f"on a kernel with vcan: {VCAN_HINT}; {HIL_VCAN_HINT}"
        )
    names = socketcan_interfaces()
    if not names:
        return TransportStatus(
            "socketcan",
            False,
            "this kernel has SocketCAN but no CAN interface exists",
            (),
            VCAN_HINT,
        )
    up = tuple(n for n in names if _is_up(n))
    if not up:
        return TransportStatus(
            "socketcan",
            False,
            f"CAN interfaces {', '.join(names)} are all down",
            names,
            f"sudo ip link set up {names[0]}",
        )
    return TransportStatus("socketcan", True, f"CAN interfaces up: {', '.join(up)}", up)


def _is_up(name: str) -> bool:
    try:
        flags = int((_SYS_NET / name / "flags").read_text(), 16)
    except (OSError, ValueError):
        return False
    return bool(flags & 0x1)  # IFF_UP


def available_transports() -> list[TransportStatus]:
    """SocketCAN and loopback: available or not on this machine, and why (probes both)."""
    return [_socketcan_status(), _loopback_status()]


#: python-can buses whose receive timestamps are the host's wall clock (``time.time()``)
WALL_CLOCK_BUSES = frozenset({"LoopbackBus", "SocketcanBus", "VirtualBus"})

#: Lockstep's default polling time before a wait sleeps, µs (see :func:`recv_polling`).
LOCKSTEP_POLL_US = 1000.0


def recv_polling(bus: can.BusABC, timeout: float | None, poll_s: float) -> can.Message | None:
    """``bus.recv(timeout)`` that first polls the bus for up to ``poll_s`` seconds.

    A process asleep in ``select`` takes tens of microseconds to wake when a frame arrives (on a
    virtual machine, 50 µs and more: the idle vCPU has to be woken by the host), and the sender
    pays for the wake-up in its send call. In lockstep the answer to a frame comes within a few
    hundred microseconds, so both sides poll for it (yielding the CPU between polls to any other
    runnable process) and sleep only when it is late. Any python-can bus; ``poll_s = 0`` is a
    plain ``recv``; ``timeout`` None waits as long as it takes, as ``recv(None)``.
    """
    if poll_s > 0.0:
        start = time.monotonic()
        end = start + (poll_s if timeout is None else min(poll_s, timeout))
        while True:
            msg = bus.recv(timeout=0.0)
            if msg is not None:
                return msg
            now = time.monotonic()
            if now >= end:
                break
            os.sched_yield()
        if timeout is not None:
            timeout = max(0.0, timeout - (now - start))
    return bus.recv(timeout=timeout)


def send_burst(bus: can.BusABC, msgs: list[can.Message]) -> None:
    """Send ``msgs``, in order, as the frames a sender has ready at once: in one datagram where
    the bus can (the loopback transport's :meth:`~hil.transport.loopback.LoopbackBus.send_many`:
    one send and one wake-up of each receiver for the lot), else one ``send`` each (SocketCAN
    and adapters: every frame is its own on the wire anyway). The receivers see the same frames
    in the same order either way."""
    send_many = getattr(bus, "send_many", None)
    if send_many is not None:
        send_many(msgs)
        return
    for msg in msgs:
        bus.send(msg)
