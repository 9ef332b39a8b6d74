"""Nothing the loopback transport sends leaves the host.

The test makes a network namespace of its own (``A``) joined by a veth pair to a second one
(``B``), with A's default route through the veth, so that anything not pinned to ``lo`` would go
out there. Sender and receiver run as processes inside A and exchange frames; B's veth packet
counter (and A's transmit counter) must not move. As a control, python-can's stock
``udp_multicast`` interface is run in A too, and it does move them: the check can fail.
IPv6 is off in both namespaces so that no neighbour discovery chatter moves the counters.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from hil.transport.bus import BusSpec, run_bus_spec

from .conftest import peer


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


@dataclass(frozen=True)
class Pair:
    ns_a: str
    ns_b: str
    veth_a: str
    veth_b: str

    def counter(self, ns: str, dev: str, name: str) -> int:
        out = ip("netns", "exec", ns, "cat", f"/sys/class/net/{dev}/statistics/{name}")
        return int(out.stdout)

    def counters(self) -> tuple[int, int, int]:
        return (
            self.counter(self.ns_a, self.veth_a, "tx_packets"),
            self.counter(self.ns_b, self.veth_b, "rx_packets"),
            self.counter(self.ns_b, self.veth_b, "rx_bytes"),
        )


@pytest.fixture
def veth_pair() -> Iterator[Pair]:
    """Namespaces A and B joined by a veth pair; deleted again whatever happens."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (the ip command) is not installed")
    tag = f"{os.getpid() % 100000}"
    pair = Pair(f"hiltest-a-{tag}", f"hiltest-b-{tag}", f"hv{tag}a", f"hv{tag}b")
    made: list[str] = []
    try:
        for ns in (pair.ns_a, pair.ns_b):
            result = ip("netns", "add", ns, check=False)
            if result.returncode != 0:
                pytest.skip(f"cannot make a network namespace here: {result.stderr.strip()}")
            made.append(ns)
            for key in ("all", "default"):
                subprocess.run(
                    [
                        "ip",
                        "netns",
                        "exec",
                        ns,
                        "sysctl",
                        "-qw",
                        f"net.ipv6.conf.{key}.disable_ipv6=1",
                    ],
                    capture_output=True,
                    check=False,
                    timeout=10,
                )
        result = ip(
            *("link", "add", "name", pair.veth_a, "netns", pair.ns_a, "type", "veth"),
            *("peer", "name", pair.veth_b, "netns", pair.ns_b),
            check=False,
        )
        if result.returncode != 0:
            pytest.skip(f"cannot make a veth pair here: {result.stderr.strip()}")
        for ns, dev, addr in (
            (pair.ns_a, pair.veth_a, "10.231.0.1/30"),
            (pair.ns_b, pair.veth_b, "10.231.0.2/30"),
        ):
            ip("-n", ns, "link", "set", "lo", "up")
            ip("-n", ns, "addr", "add", addr, "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
        ip("-n", pair.ns_a, "route", "add", "default", "via", "10.231.0.2")
        yield pair
    finally:
        for ns in made:
            ip("netns", "del", ns, check=False)


def settled(pair: Pair) -> tuple[int, int, int]:
    """Counters once they stopped moving (links just came up)."""
    before = pair.counters()
    for _ in range(20):
        time.sleep(0.1)
        now = pair.counters()
        if now == before:
            return now
        before = now
    pytest.fail(f"veth counters never settled: {now}")


def test_loopback_frames_never_reach_the_veth_peer(veth_pair: Pair) -> None:
    prefix = ["ip", "netns", "exec", veth_pair.ns_a]
    spec = run_bus_spec(BusSpec("loopback", "netns"))
    n = 500
    before = settled(veth_pair)
    with peer.PeerGroup() as group:
        receiver = group.start(spec, "recv", prefix=prefix)
        sender = group.start(spec, "send", "--count", str(n), "--id", "0x181", prefix=prefix)
        sender.result()
        got = receiver.result()
    assert [int(f["data"], 16) for f in got["received"]] == list(range(n))  # the bus did work
    time.sleep(0.2)
    assert veth_pair.counters() == before


def test_control_stock_udp_multicast_does_leave(veth_pair: Pair) -> None:
    code = (
        "import can\n"
        "bus = can.Bus(interface='udp_multicast', channel='239.74.163.2', port=43113)\n"
        "for i in range(20):\n"
        "    bus.send(can.Message(arbitration_id=i, is_extended_id=False))\n"
        "bus.shutdown()\n"
    )
    before = settled(veth_pair)
    subprocess.run(
        ["ip", "netns", "exec", veth_pair.ns_a, sys.executable, "-c", code],
        check=True,
        capture_output=True,
        timeout=30,
    )
    time.sleep(0.2)
    after = veth_pair.counters()
    assert after[0] - before[0] >= 20  # A sent them on the veth ...
    assert after[1] - before[1] >= 20  # ... and B's end received them
