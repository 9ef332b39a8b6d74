"""``hil control --check`` (the dry run) and the same comparison at start-up, against
``hil emulate``: both as separate OS processes over the loopback transport."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from hil.commands.control import virtual_bus
from hil.transport.bus import BusSpec

from .conftest import EXCAVATOR, MOTOR_STEP, REPO, EmulatorProcess, spec_of


def control(scenario: Path, spec: BusSpec, *args: str) -> subprocess.CompletedProcess[str]:
    """``hil control SCENARIO --bus SPEC ARGS`` in its own process."""
    return subprocess.run(
        [sys.executable, "-m", "hil", "control", str(scenario), "--bus", str(spec), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


def geared(tmp_path: Path, ratio: float) -> Path:
    """The motor step with a gearbox of ``ratio`` (the shipped one has none)."""
    text = MOTOR_STEP.read_text()
    assert "gear_ratio = 1.0" in text
    out = tmp_path / f"motor_gear{ratio:g}.toml"
    out.write_text(text.replace("gear_ratio = 1.0", f"gear_ratio = {ratio}", 1))
    return out


def test_the_dry_run_matches_and_enables_nothing(
    start_emulator: Callable[..., EmulatorProcess], bus_spec: BusSpec
) -> None:
    emu = start_emulator(MOTOR_STEP, bus_spec)
    out = control(MOTOR_STEP, bus_spec, "--check")
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].split() == ["node", "object", "found", "expected", "will", "write", "status"]
    gear = next(line for line in lines if "0x6091 gear ratio" in line)
    assert gear.split()[-1] == "ok"
    clock = next(line for line in lines if "0x2002 clock mode" in line)
    assert clock.split()[-3:] == ["lockstep", "lockstep", "ok"]
    assert "0x6060 = 10" in out.stdout  # what the start-up will write
    # 0x607E is optional and the emulated drive has none: reported, taken from the scenario
    assert "absent, taken from the scenario: node 1: 0x607E polarity" in out.stdout
    assert "ok: 1 node(s) match the scenario" in out.stdout
    err = emu.stop()
    assert "all drives enabled" not in err  # no power stage was enabled


def test_a_gear_ratio_mismatch_is_listed_and_refuses_the_run(
    start_emulator: Callable[..., EmulatorProcess], tmp_path: Path
) -> None:
    spec = spec_of("loopback")
    emu = start_emulator(geared(tmp_path, 16.0), spec)
    out = control(MOTOR_STEP, spec, "--check")
    assert out.returncode == 1, out.stdout + out.stderr
    assert "node 1: 0x6091 gear ratio: found 16/1 = 16, expected 1" in out.stdout
    assert "1 mismatch(es):" in out.stdout
    # without --check the same comparison refuses the run, before anything is enabled
    run = control(MOTOR_STEP, spec, "--duration", "0.1", "--out", str(tmp_path / "c.npz"))
    assert run.returncode == 1, run.stderr
    assert "mismatch(es) between the bus and the scenario" in run.stderr
    assert "0x6091 gear ratio: found 16/1 = 16, expected 1" in run.stderr
    summary = json.loads((tmp_path / "c.json").read_text())
    assert summary["cycles"] == 0
    assert [r["status"] for r in summary["start_up_check"] if "gear" in r["item"]] == ["mismatch"]
    assert "all drives enabled" not in emu.stop()


def test_more_nodes_on_the_bus_than_the_scenario_has(
    start_emulator: Callable[..., EmulatorProcess],
) -> None:
    spec = spec_of("loopback")
    emu = start_emulator(EXCAVATOR, spec)
    out = control(MOTOR_STEP, spec, "--check")
    assert out.returncode == 1, out.stdout + out.stderr
    assert "bus: nodes: found 3 (1, 2, 3), expected 1 (1)" in out.stdout
    emu.stop()


def test_a_partner_on_the_other_clock_is_refused(
    start_emulator: Callable[..., EmulatorProcess],
) -> None:
    spec = spec_of("loopback")
    emu = start_emulator(MOTOR_STEP, spec, "lockstep")
    out = control(MOTOR_STEP, spec, "--check", "--mode", "realtime")
    assert out.returncode == 1, out.stdout + out.stderr
    assert "node 1: 0x2002 clock mode: found lockstep, expected realtime" in out.stdout
    run = control(MOTOR_STEP, spec, "--mode", "realtime", "--duration", "0.1")
    assert run.returncode == 1
    assert "0x2002 clock mode: found lockstep, expected realtime" in run.stderr
    assert "all drives enabled" not in emu.stop()


def test_no_node_at_all_is_an_error_not_a_match() -> None:
    out = control(MOTOR_STEP, spec_of("loopback"), "--check", "--sdo-timeout", "0.1")
    assert out.returncode == 1
    assert "no node answers on the bus" in out.stderr


def test_lockstep_is_refused_on_a_bus_that_is_not_virtual() -> None:
    out = control(MOTOR_STEP, BusSpec("pcan", "PCAN_USBBUS1"))
    assert out.returncode == 2
    assert "--mode lockstep on pcan:PCAN_USBBUS1, which is not a virtual bus" in out.stderr


@pytest.mark.parametrize(
    ("interface", "channel", "virtual"),
    [
        ("loopback", "hil", True),
        ("virtual", "x", True),
        ("pcan", "PCAN_USBBUS1", False),
        ("kvaser", "0", False),
        ("socketcan", "no-such-link0", False),
    ],
)
def test_virtual_buses(interface: str, channel: str, virtual: bool) -> None:
    assert virtual_bus(interface, channel) is virtual


@pytest.mark.socketcan
def test_vcan_is_virtual() -> None:
    from hil.testing import socketcan_spec

    spec = socketcan_spec("vcan0")
    assert virtual_bus(spec.interface, spec.channel)
