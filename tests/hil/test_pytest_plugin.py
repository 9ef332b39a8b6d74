"""The pytest plugin as a user meets it: a pytest of its own, in a folder of its own, that loads
the plugin through its ``pytest11`` entry point (no conftest, no import of the plugin) and runs
docs/testing.md's example as the user copies it; then a test that keeps the emulator's pid, to
see that the teardown leaves no process."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from importlib.metadata import entry_points
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "testing.md"
SCENARIO = REPO / "scenarios" / "motor_step.toml"


def _example() -> str:
    """The first python block of docs/testing.md (the example a user copies)."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.DOTALL)
    assert blocks, f"{DOC}: no python example"
    return str(blocks[0])


def _pytest(folder: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """``python -m pytest`` in ``folder``, as a user's project would run it: its own rootdir,
    none of this repository's configuration, the plugins of the environment loaded."""
    (folder / "pytest.ini").write_text("[pytest]\n")  # the user's own (empty) configuration
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", *args],
        cwd=folder,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )


def test_the_plugin_is_registered_as_a_pytest11_entry_point() -> None:
    names = {ep.name: ep.value for ep in entry_points(group="pytest11")}
    assert names.get("hil") == "hil.pytest_plugin", (
        f"pytest11 entry points: {names}; reinstall the bench (pip install -e .)"
    )


@pytest.mark.slow
def test_the_documented_example_passes_in_a_users_project(tmp_path: Path) -> None:
    shutil.copy(SCENARIO, tmp_path / "motor_step.toml")
    (tmp_path / "test_my_bench.py").write_text(_example())
    r = _pytest(tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"\b2 passed\b", r.stdout), r.stdout


@pytest.mark.slow
def test_the_emulator_fixture_leaves_no_process_and_reports_its_nodes(tmp_path: Path) -> None:
    gymnast = REPO / "scenarios" / "gymnast_case1.toml"
    pids = tmp_path / "pids.txt"
    (tmp_path / "test_pids.py").write_text(
        f"""
import time
import can

def test_nodes_and_bus(hil_emulator):
    plant = hil_emulator({str(gymnast)!r}, variant="servo_coupled")
    assert plant.alive
    assert plant.drives == (1, 2, 3) and plant.encoders == (4,) and plant.master == 100
    assert plant.bus.interface == "loopback" and plant.bus.channel.startswith("hil-test-")
    with open({str(pids)!r}, "a") as f:
        f.write(f"{{plant.pid}}\\n")
    # the plant answers on its bus (lockstep: no heartbeat before SYNC; an SDO needs none):
    # node 1's device type 0x1000 by an expedited SDO upload
    with can.Bus(interface="loopback", channel=plant.bus.channel) as bus:
        bus.send(can.Message(arbitration_id=0x601, data=[0x40, 0, 0x10, 0, 0, 0, 0, 0],
                             is_extended_id=False))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            m = bus.recv(0.5)
            if m is not None and m.arbitration_id == 0x581:
                assert m.data[0] == 0x43 and int.from_bytes(m.data[4:8], "little") == 0x20192
                break
        else:
            raise AssertionError("node 1 never answered the SDO upload")

def test_two_plants_on_buses_of_their_own(hil_emulator):
    a = hil_emulator({str(SCENARIO)!r})
    b = hil_emulator({str(SCENARIO)!r})
    assert a.bus != b.bus
    with open({str(pids)!r}, "a") as f:
        f.write(f"{{a.pid}}\\n{{b.pid}}\\n")
    err = a.stop()
    assert "stopped:" in err and not a.alive

def test_a_plant_that_dies_fails_the_test(hil_emulator):
    import os, signal
    plant = hil_emulator({str(SCENARIO)!r})
    with open({str(pids)!r}, "a") as f:
        f.write(f"{{plant.pid}}\\n")
    os.kill(plant.pid, signal.SIGKILL)
    plant.proc.wait()

def test_bad_input_fails_with_hil_runs_own_error(hil_run_scenario):
    hil_run_scenario({str(SCENARIO)!r}, duration=-1, no_offline=True)
"""
    )
    r = _pytest(tmp_path, "-rA")
    # the third test's teardown says the emulator died (an error); the fourth fails with hil
    # run's message, which names the flag
    assert re.search(r"\b1 failed, 3 passed, 1 error\b", r.stdout), r.stdout + r.stderr
    assert "hil emulate died during the test" in r.stdout, r.stdout
    assert "exited with 2 and no report" in r.stdout, r.stdout
    assert "--duration (=-1.0) must be in" in r.stdout, r.stdout
    started = [int(line) for line in pids.read_text().split()]
    assert len(started) == 4
    for pid in started:  # gone (and not a zombie of this process: pytest ran in another)
        assert not Path(f"/proc/{pid}").exists(), f"hil emulate pid {pid} still there"


@pytest.mark.slow
def test_a_killed_test_process_takes_its_emulator_along(tmp_path: Path) -> None:
    """No teardown runs in a pytest that is killed (SIGKILL, a CI's timeout): the emulator goes
    all the same, as the test process is its supervisor."""
    pids = tmp_path / "pids.txt"
    (tmp_path / "test_killed.py").write_text(
        f"""
import os, signal

def test_killed(hil_emulator):
    plant = hil_emulator({str(SCENARIO)!r})
    with open({str(pids)!r}, "w") as f:
        f.write(str(plant.pid))
    os.kill(os.getpid(), signal.SIGKILL)
"""
    )
    r = _pytest(tmp_path)
    assert r.returncode == -signal.SIGKILL, r.stdout + r.stderr
    pid = int(pids.read_text())
    deadline = time.monotonic() + 15.0
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{pid}").exists(), f"hil emulate pid {pid} outlived its test process"
