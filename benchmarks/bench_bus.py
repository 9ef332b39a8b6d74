"""Benchmark of the bench's bus between two OS processes, against a real 1 Mbit/s wire.

Prints:
- one-way latency (sender's ``time.monotonic_ns()`` in the frame, receiver's on return from
  ``recv``; one clock for all processes of a host) for frames paced like a 2 kHz control loop,
- round trip (send, the peer echoes, receive) one frame at a time,
- the frame rate one receiver process sustains without loss: 1 s at each offered rate, counting
  what arrived and what the kernel dropped; for a bare receiver and for ``hil record`` (BLF),
- and both against a 1 Mbit/s bus's maximum frame rates and frame times, computed by
  :mod:`hil.transport.bus_timing`.

Usage: ``python benchmarks/bench_bus.py [--bus loopback:NAME | socketcan:vcan0] [--quick]``.
Without ``--bus`` it uses a fresh loopback channel.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from drives import cob_ids
from hil.transport.bus import BusSpec, bus_kernel_drops, open_bus, run_bus_spec
from hil.transport.bus_timing import Frame, frame_bits, frame_duration, frame_length, max_frame_rate

__all__ = ["main"]

STOP_ID = 0x7FF
MBIT = 1_000_000


def stop_frame() -> can.Message:
    return can.Message(arbitration_id=STOP_ID, is_extended_id=False, data=b"stop")


def _child(role: str, spec: BusSpec) -> int:
    """The peer process: latency | echo | count."""
    with open_bus(spec) as bus:
        print("ready", flush=True)
        latencies: list[int] = []
        count = 0
        expected = 0
        gaps = 0
        while True:
            msg = bus.recv(5.0)
            if msg is None:
                break
            if msg.arbitration_id == STOP_ID:
                break
            if role == "latency":
                now = time.monotonic_ns()
                latencies.append(now - int.from_bytes(msg.data, "big"))
            elif role == "echo":
                bus.send(msg)
            else:
                seq = int.from_bytes(msg.data[:4], "big")
                gaps += max(0, seq - expected)
                expected = seq + 1
                count += 1
        result = {
            "latencies_ns": latencies,
            "count": count,
            "gaps": gaps,
            "kernel_drops": bus_kernel_drops(bus),
        }
    print(json.dumps(result), flush=True)
    return 0


class Child:
    def __init__(self, role: str, spec: BusSpec) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--child", role, "--bus", str(spec)],
            stdout=subprocess.PIPE,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            self.proc.kill()
            raise RuntimeError(f"benchmark peer {role} did not start: {line!r}")

    def result(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        out = self.proc.stdout.read()
        self.proc.wait(30)
        parsed: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
        return parsed


def _percentiles(values_us: np.ndarray) -> str:
    p50, p99 = np.percentile(values_us, [50, 99])
    return f"p50 {p50:7.1f} us   p99 {p99:7.1f} us   max {values_us.max():8.1f} us"


def one_way(spec: BusSpec, n: int, spacing: float) -> np.ndarray:
    child = Child("latency", spec)
    with open_bus(spec) as bus:
        deadline = time.monotonic()
        for _ in range(n):
            deadline += spacing
            while (left := deadline - time.monotonic()) > 0:
                time.sleep(left)
            bus.send(
                can.Message(
                    arbitration_id=cob_ids.tpdo(1),
                    is_extended_id=False,
                    data=time.monotonic_ns().to_bytes(8, "big"),
                )
            )
        bus.send(stop_frame())
    result = child.result()
    return np.asarray(result["latencies_ns"], dtype=float) / 1e3


def round_trip(spec: BusSpec, n: int) -> np.ndarray:
    child = Child("echo", spec)
    times: list[float] = []
    with open_bus(spec) as bus:
        msg = can.Message(arbitration_id=cob_ids.rpdo(1), is_extended_id=False, data=bytes(8))
        for _ in range(n):
            t0 = time.monotonic_ns()
            bus.send(msg)
            reply = bus.recv(2.0)
            t1 = time.monotonic_ns()
            if reply is None:
                raise RuntimeError("echo peer did not answer within 2 s")
            times.append((t1 - t0) / 1e3)
        bus.send(stop_frame())
    child.result()
    return np.asarray(times)


def offered_rate(bus: can.BusABC, rate: float | None, seconds: float) -> int:
    """Send numbered 8-byte frames at ``rate`` per s (None: as fast as possible) for ``seconds``."""
    start = time.monotonic()
    sent = 0
    tick = 1e-3
    while True:
        now = time.monotonic()
        if now - start >= seconds:
            break
        due = int((now - start) * rate) + 1 if rate is not None else sent + 200
        while sent < due:
            bus.send(
                can.Message(
                    arbitration_id=cob_ids.tpdo(1),
                    is_extended_id=False,
                    data=sent.to_bytes(4, "big") + bytes(4),
                )
            )
            sent += 1
        if rate is not None:
            next_tick = start + (int((time.monotonic() - start) / tick) + 1) * tick
            time.sleep(max(0.0, next_tick - time.monotonic()))
    return sent


def rate_bare(spec: BusSpec, rate: float | None, seconds: float) -> tuple[int, int, int, int]:
    child = Child("count", spec)
    with open_bus(spec) as bus:
        sent = offered_rate(bus, rate, seconds)
        time.sleep(0.3)
        bus.send(stop_frame())
    result = child.result()
    return sent, result["count"], result["gaps"], result["kernel_drops"] or 0


def rate_recorder(spec: BusSpec, rate: float | None, seconds: float) -> tuple[int, int, int, int]:
    with tempfile.TemporaryDirectory() as tmp:
        log, ready = Path(tmp) / "bench.blf", Path(tmp) / "ready"
        proc = subprocess.Popen(
            [
                *(sys.executable, "-m", "hil", "record", "--bus", str(spec)),
                *("--out", str(log), "--ready-file", str(ready)),
            ],
            stdout=subprocess.DEVNULL,
        )
        while not ready.exists():
            time.sleep(0.01)
        with open_bus(spec) as bus:
            sent = offered_rate(bus, rate, seconds)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
        summary = json.loads((Path(tmp) / "bench.blf.json").read_text())
    return sent, summary["frames"], summary["sequence_gaps"] or 0, summary["kernel_drops"] or 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--bus", help="bus to measure (default: a fresh loopback channel)")
    parser.add_argument("--quick", action="store_true", help="fewer frames and rates")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    spec = BusSpec.parse(args.bus) if args.bus else run_bus_spec(BusSpec("loopback", "bench"))
    if args.child:
        return _child(args.child, spec)

    pdo = Frame(cob_ids.tpdo(1), bytes(8))
    sync = Frame(cob_ids.SYNC)
    worst_len = frame_length(pdo, worst_case=True)
    unstuffed_bits = worst_len.total_bits - worst_len.stuff_bits
    best = MBIT / unstuffed_bits
    worst = max_frame_rate(pdo, MBIT, worst_case=True)
    print(f"bus: {spec}   (python-can {can.__version__}, {os.cpu_count()} CPUs)")
    print("1 Mbit/s wire, computed by hil.transport.bus_timing:")
    print(
        f"  8-byte frame: {unstuffed_bits} bits without stuff bits .. {worst_len.total_bits} "
        f"worst case -> {best:,.0f} .. {worst:,.0f} frames/s"
    )
    print(f"  SYNC (DLC 0): {frame_bits(sync)} bits -> {max_frame_rate(sync, MBIT):,.0f} frames/s")

    n = 500 if args.quick else 2000
    lat = one_way(spec, n, 0.5e-3)
    print(f"one-way latency, {n} frames at 2 kHz:  {_percentiles(lat)}")
    rtt = round_trip(spec, n)
    print(f"round trip, {n} frames one at a time: {_percentiles(rtt)}")
    frame_us = frame_duration(pdo, MBIT, worst_case=True) * 1e6
    print(
        f"  p50 one-way = {np.percentile(lat, 50) / frame_us:.2f} x, p99 = "
        f"{np.percentile(lat, 99) / frame_us:.2f} x one worst-case 8-byte frame on a 1 Mbit/s wire"
    )

    rates: list[float | None] = (
        [9009.0, 20000.0, None] if args.quick else [2000.0, 5000.0, 9009.0, 20000.0, 40000.0, None]
    )
    seconds = 1.0
    for label, measure in (("bare receiver", rate_bare), ("hil record -> BLF", rate_recorder)):
        print(f"sustained rate, {label} ({seconds:.0f} s per offered rate):")
        sustained = 0.0
        for rate in rates:
            sent, got, gaps, drops = measure(spec, rate, seconds)
            achieved = sent / seconds
            lost = sent - got
            mark = "ok" if lost == 0 else f"LOST {lost} (kernel drops {drops}, gaps {gaps})"
            offered = "max" if rate is None else f"{rate:,.0f}/s"
            print(
                f"  offered {offered:>9}: sent {achieved:9,.0f}/s  received {got / seconds:9,.0f}/s"
                f"  {mark}"
            )
            if lost == 0:
                sustained = max(sustained, achieved)
        print(
            f"  -> sustained without loss: {sustained:,.0f} frames/s = {sustained / best:.1f} x "
            f"the 1 Mbit/s maximum ({best:,.0f}/s of 8-byte frames without stuff bits), "
            f"{sustained / worst:.1f} x worst case ({worst:,.0f}/s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
