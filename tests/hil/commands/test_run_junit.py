"""``hil run --junit FILE``, ``--exact-channel`` and the bus printed before the processes start:
one real run on a loopback channel this test names, heard by a bus of the test's own that joins
when the line comes, its JUnit XML read back with :mod:`xml.etree.ElementTree`."""

from __future__ import annotations

import json
import secrets
import subprocess
import sys
import threading
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import can
import pytest

from hil.results.junit import OUTCOME_CASE, junit_xml
from hil.transport.bus import BusSpec, open_bus

REPO = Path(__file__).resolve().parents[3]
SCENARIOS = REPO / "scenarios"


def _listen(spec: BusSpec, frames: list[can.Message], stop: threading.Event) -> None:
    with open_bus(spec) as bus:
        while not stop.is_set():
            m = bus.recv(0.05)
            if m is not None:
                frames.append(m)


@pytest.mark.slow
def test_junit_exact_channel_and_the_bus_printed_first(tmp_path: Path) -> None:
    strict = tmp_path / "strict.toml"  # one target that fails, the others pass
    strict.write_text(
        (SCENARIOS / "motor_step.toml")
        .read_text()
        .replace("overshoot_pct_max = 20.0", "overshoot_pct_max = 1.0")
    )
    channel = f"junit-{secrets.token_hex(4)}"
    junit = tmp_path / "ci" / "results.xml"
    cmd = [
        *(sys.executable, "-m", "hil", "run", str(strict), "--out", str(tmp_path / "run")),
        *("--bus", f"loopback:{channel}", "--exact-channel", "--junit", str(junit)),
        *("--no-offline", "--no-recording", "--json", "--quiet"),
    ]
    frames: list[can.Message] = []
    stop = threading.Event()
    listener: threading.Thread | None = None
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path
    )
    try:
        assert proc.stderr is not None
        first = proc.stderr.readline()  # the bus comes before any process starts
        assert first.startswith(f"hil run: bus loopback:{channel}, run directory "), first
        listener = threading.Thread(
            target=_listen, args=(BusSpec("loopback", channel), frames, stop), daemon=True
        )
        listener.start()
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        stop.set()
        if listener is not None:
            listener.join(5)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    report: dict[str, Any] = json.loads(stdout)
    assert proc.returncode == 3, stderr
    assert report["bus"] == f"loopback:{channel}"  # exactly, no random suffix
    # joined before the emulator started: its node's boot-up message (0x701, state 0) was heard
    assert any(m.arbitration_id == 0x701 and bytes(m.data) == b"\x00" for m in frames)
    assert sum(m.arbitration_id == 0x080 for m in frames) >= report["cycles"]

    root = ET.parse(junit).getroot()
    (suite,) = root.findall("testsuite")
    cases = suite.findall("testcase")
    verdicts = report["verdicts"]
    assert [c.get("name") for c in cases] == [f"{v['target']}: {v['what']}" for v in verdicts]
    assert {c.get("classname") for c in cases} == {f"hil.{report['scenario']}.{report['variant']}"}
    failed = {c.get("name"): c.find("failure") for c in cases if c.find("failure") is not None}
    assert len(failed) == sum(not v["pass"] for v in verdicts) == 1
    ((name, failure),) = failed.items()
    assert name is not None
    assert name.startswith("overshoot_pct_max: ")
    (overshoot,) = (v for v in verdicts if v["target"] == "overshoot_pct_max")
    assert failure is not None
    assert f"{overshoot['value']:.6g} against a limit of 1" in str(failure.get("message"))
    assert suite.get("tests") == str(len(verdicts))
    assert (suite.get("failures"), suite.get("errors")) == ("1", "0")
    assert float(str(suite.get("time"))) > 0


def test_a_failed_run_adds_its_outcome_as_an_error() -> None:
    report = {
        "scenario": "motor_step",
        "variant": "default",
        "outcome": "failed",
        "error": "emulator: exited with -9",
        "verdicts": [
            {"target": "drives_operational", "what": "incidents during the run", "limit": 0,
             "value": None, "pass": False, "reason": "incidents.json missing"},
        ],
    }  # fmt: skip
    suite = junit_xml(report).find("testsuite")
    assert suite is not None
    cases = suite.findall("testcase")
    assert [c.get("name") for c in cases] == [
        "drives_operational: incidents during the run",
        OUTCOME_CASE,
    ]
    failure = cases[0].find("failure")
    assert failure is not None
    assert "none against a limit of 0: incidents.json missing" in str(failure.get("message"))
    error = cases[1].find("error")
    assert error is not None
    assert "emulator: exited with -9" in str(error.get("message"))
    assert (suite.get("tests"), suite.get("failures"), suite.get("errors")) == ("2", "1", "1")
