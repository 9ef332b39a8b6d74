"""The comparison at start-up (:mod:`hil.processes.drive_check`) against a drive that lacks the
optional 0x6091 and 0x608F: taken from the scenario and reported, not refused. The drive is an
emulated one served by a thread on its own end of a loopback bus; the master is canopen's."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest

from drives.client import DriveClient
from drives.device import Cia402Drive
from drives.objects import CLOCK_MODE_INDEX
from hil.core.config import load_scenario
from hil.processes.bus_plan import BusPlan, NodeIds
from hil.processes.drive_check import (
    SCAN_ANSWER_S,
    SCAN_WAIT_S,
    compare,
    expected_nodes,
    format_table,
    mismatches,
    scan,
)
from hil.processes.drive_data import drive_parameters
from hil.testing import eds_without
from hil.transport.bus import BusSpec, open_bus
from plant_emulator.build import build_plant

from .conftest import MOTOR_STEP, spec_of


@pytest.fixture
def lean_spec() -> BusSpec:
    """The fresh loopback bus of :func:`network` (a third bus object may join it)."""
    return spec_of("loopback")


@pytest.fixture
def network(tmp_path: Path, lean_spec: BusSpec) -> Iterator[canopen.Network]:
    """canopen's Network on one end of a fresh loopback bus, a lean drive (node 1, the motor
    step's data sheet but no 0x6091 / 0x608F) served on the other end."""
    spec = lean_spec
    device_bus = open_bus(spec)
    design = build_plant(load_scenario(MOTOR_STEP).variants[0].plant)
    params = {
        k: v
        for k, v in drive_parameters(design.drives[0]).items()
        if not (isinstance(k, tuple) and k[0] in (0x6091, 0x608F))
    }
    t0 = time.monotonic()
    drive = Cia402Drive(
        1,
        clock=lambda: time.monotonic() - t0,
        send=device_bus.send,
        eds=eds_without("drive", tmp_path / "lean.eds", 0x6091, 0x608F),
        parameters={**params, CLOCK_MODE_INDEX: 1},
    )
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            msg = device_bus.recv(0.001)
            if msg is not None:
                drive.handle(msg)
            drive.tick(time.monotonic() - t0)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    net = canopen.Network(open_bus(spec))
    net.NOTIFIER_CYCLE = 0.02
    net.connect()
    try:
        yield net
    finally:
        net.disconnect()
        stop.set()
        thread.join(5.0)
        device_bus.shutdown()


def test_absent_gear_ratio_and_resolution_are_taken_from_the_scenario(
    network: canopen.Network,
) -> None:
    variant = load_scenario(MOTOR_STEP).variants[0]
    design = build_plant(variant.plant)
    plan = BusPlan(NodeIds.for_plant(1, 0), variant.control.period_s)
    client = DriveClient(network, plan.drive_startup(0))
    expected = expected_nodes(design, variant.plant.passive_encoder_cpr, "lockstep")
    rows = compare(network, plan, [client], [], expected)
    assert not mismatches(rows), format_table(rows)
    absent = {r.item: r for r in rows if r.status == "absent"}
    assert {"0x6091 gear ratio", "0x608F encoder increments / motor rev"} <= set(absent)
    assert absent["0x6091 gear ratio"].expected == f"{design.drives[0].gear_ratio:g}"
    # and the scaling the controller then works with is the scenario's
    scaling = client.read_scaling(fallback=expected.drives[0].scaling)
    assert scaling.gear_ratio == expected.drives[0].gear_ratio
    assert scaling.increments_per_rev == design.drives[0].encoder_cpr
    assert len(scaling.absent) == 2


def test_the_scan_waits_for_the_expected_nodes_not_a_fixed_time(
    network: canopen.Network,
) -> None:
    """Every expected node answered: the scan ends once the requests' wire time and a node's
    answer time have passed, well before its longest wait; one that does not answer is waited
    for the whole of it, and the one that does is still found."""
    t0 = time.monotonic()
    assert scan(network, 127, [1]) == [1]
    quick = time.monotonic() - t0
    t0 = time.monotonic()
    assert scan(network, 127, [1, 5]) == [1]
    silent = time.monotonic() - t0
    assert quick < SCAN_WAIT_S < silent  # the fixed waits took BOOT_WAIT_S + SCAN_WAIT_S always


def test_a_node_the_scenario_lacks_is_found_when_it_answers_after_the_expected(
    network: canopen.Network, lean_spec: BusSpec
) -> None:
    """A third node (node 120, a bus object of its own) answers the scan's request half of
    :data:`SCAN_ANSWER_S` after it comes, after the expected drive has: the scan still waits long
    enough to find it."""
    third = open_bus(lean_spec)
    stop = threading.Event()

    def answer() -> None:  # an SDO abort to the scan's upload of 0x1000
        while not stop.is_set():
            msg = third.recv(0.005)
            if msg is not None and msg.arbitration_id == 0x678:
                time.sleep(SCAN_ANSWER_S / 2)
                abort = bytes([0x80, 0x00, 0x10, 0x00]) + (0x06020000).to_bytes(4, "little")
                third.send(can.Message(arbitration_id=0x5F8, data=abort, is_extended_id=False))

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    try:
        assert scan(network, 127, [1]) == [1, 120]
    finally:
        stop.set()
        thread.join(5.0)
        third.shutdown()
