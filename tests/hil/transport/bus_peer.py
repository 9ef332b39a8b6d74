"""A bus peer for the cross-process tests: a separate OS process on a bench bus.

As a script (the child): ``python bus_peer.py --bus SPEC --role ROLE``. It opens the bus with
:func:`hil.transport.bus.open_bus` (or ``can.Bus`` directly with ``--plain-can``; ``--fd`` for
CAN FD), prints ``ready`` once the bus is open, and at the end one JSON line: the frames it
received (see :func:`frame_to_dict`) and its counters.

Roles:
- ``recv``: collect frames until the stop frame (id 0x7FF, data ``stop``) or ``--timeout``.
- ``echo``: as ``recv``, and answer every frame with ``reply_to(frame)``.
- ``send``: send ``--count`` numbered frames (id ``--id``, data = 4-byte big-endian counter,
  then the stop frame), after waiting for the go frame (id 0x7FE) if ``--wait-go``.

As a module (the parent; tests load it by path, since the test folders are no packages):
:class:`PeerGroup` starts peers and always kills and reaps them; the frame helpers are shared by
both sides.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import can

from hil.transport.bus import BusSpec, bus_kernel_drops, open_bus

__all__ = [
    "GO_ID",
    "SCRIPT",
    "STOP_ID",
    "PeerGroup",
    "PeerProcess",
    "frame_to_dict",
    "is_stop",
    "main",
    "reply_to",
    "stop_frame",
]

SCRIPT = Path(__file__).resolve()

STOP_ID = 0x7FF
GO_ID = 0x7FE


def frame_to_dict(msg: can.Message) -> dict[str, Any]:
    """The fields of a frame that must survive the bus, as JSON-ready values."""
    return {
        "id": msg.arbitration_id,
        "ext": msg.is_extended_id,
        "fd": msg.is_fd,
        "brs": msg.bitrate_switch,
        "esi": msg.error_state_indicator,
        "err": msg.is_error_frame,
        "rtr": msg.is_remote_frame,
        "dlc": msg.dlc,
        "data": bytes(msg.data).hex(),
    }


def stop_frame() -> can.Message:
    return can.Message(arbitration_id=STOP_ID, is_extended_id=False, data=b"stop")


def is_stop(msg: can.Message) -> bool:
    return msg.arbitration_id == STOP_ID and not msg.is_extended_id and bytes(msg.data) == b"stop"


def reply_to(msg: can.Message) -> can.Message:
    """The echo peer's answer: identifier + 1 (within its format), data reversed."""
    limit = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
    return can.Message(
        arbitration_id=(msg.arbitration_id + 1) & limit,
        is_extended_id=msg.is_extended_id,
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
        data=bytes(msg.data)[::-1],
    )


class PeerProcess:
    """One peer process, started and waited for until it says ``ready``.

    Its stdout is read to the end by a thread (so a long JSON line never blocks it on a full
    pipe), its stderr goes to a temporary file.
    """

    def __init__(self, args: list[str], prefix: list[str] | None = None) -> None:
        cmd = [*(prefix or []), sys.executable, str(SCRIPT), *args]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.args = args
        self._stderr = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True, env=env
        )
        assert self.proc.stdout is not None
        self._rest: list[str] = []
        line = self.proc.stdout.readline()
        self._reader = threading.Thread(target=self._read_rest, daemon=True)
        self._reader.start()
        if line.strip() != "ready":
            self.close()
            raise AssertionError(f"peer {args} did not get ready: {line!r} {self.stderr()}")

    def _read_rest(self) -> None:
        assert self.proc.stdout is not None
        self._rest.append(self.proc.stdout.read())

    def stderr(self) -> str:
        """What the peer wrote to stderr so far."""
        self._stderr.seek(0)
        return self._stderr.read()

    def result(self, timeout: float = 30.0) -> dict[str, Any]:
        """Wait for the end; its JSON line (received frames and counters)."""
        self.proc.wait(timeout)
        self._reader.join(10)
        assert self.proc.returncode == 0, f"peer {self.args} failed: {self.stderr()}"
        lines = "".join(self._rest).strip().splitlines()
        assert lines, f"peer {self.args} printed no result: {self.stderr()}"
        parsed: dict[str, Any] = json.loads(lines[-1])
        return parsed

    def close(self) -> None:
        """Kill it if still running, reap it, close its pipes."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self._reader.join(10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._stderr.close()


class PeerGroup:
    """Peers started in a ``with`` block; all killed and reaped when it ends."""

    def __init__(self) -> None:
        self.peers: list[PeerProcess] = []

    def start(
        self, bus: object, role: str, *extra: str, prefix: list[str] | None = None
    ) -> PeerProcess:
        """Start ``bus_peer.py --bus BUS --role ROLE EXTRA...``, under ``prefix`` if given."""
        p = PeerProcess(["--bus", str(bus), "--role", role, *extra], prefix=prefix)
        self.peers.append(p)
        return p

    def __enter__(self) -> PeerGroup:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for p in self.peers:
            p.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--bus", required=True)
    parser.add_argument("--role", choices=["recv", "echo", "send"], required=True)
    parser.add_argument("--count", type=int, default=0)
    parser.add_argument("--id", type=lambda s: int(s, 0), default=0x100)
    parser.add_argument("--ext", action="store_true")
    parser.add_argument("--wait-go", action="store_true")
    parser.add_argument("--timeout", type=float, default=20.0)
    parser.add_argument("--fd", action="store_true", help="open the bus for CAN FD")
    parser.add_argument("--plain-can", action="store_true", help="open with can.Bus directly")
    args = parser.parse_args(argv)
    spec = BusSpec.parse(args.bus)
    kwargs: dict[str, Any] = {"fd": True} if args.fd else {}
    if args.plain_can:
        bus = can.Bus(interface=spec.interface, channel=spec.channel, **kwargs)
    else:
        bus = open_bus(spec, **kwargs)
    received: list[dict[str, Any]] = []
    deadline = time.monotonic() + args.timeout
    with bus:
        print("ready", flush=True)
        if args.role == "send":
            if args.wait_go:
                while time.monotonic() < deadline:
                    msg = bus.recv(0.1)
                    if msg is not None and msg.arbitration_id == GO_ID:
                        break
            for i in range(args.count):
                frame = can.Message(
                    arbitration_id=args.id, is_extended_id=args.ext, data=i.to_bytes(4, "big")
                )
                while True:
                    try:
                        bus.send(frame, timeout=1.0)
                        break
                    except can.CanOperationError:  # SocketCAN: TX queue full (ENOBUFS)
                        time.sleep(0.001)
            bus.send(stop_frame())
        else:
            while time.monotonic() < deadline:
                msg = bus.recv(0.1)
                if msg is None:
                    continue
                if is_stop(msg):
                    break
                received.append(frame_to_dict(msg))
                if args.role == "echo":
                    bus.send(reply_to(msg))
        stats = getattr(bus, "stats", None)
        result = {
            "received": received,
            "kernel_drops": bus_kernel_drops(bus),
            "sequence_gaps": None if stats is None else stats.sequence_gaps,
            "reordered": None if stats is None else stats.reordered,
        }
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
