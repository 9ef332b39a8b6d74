"""``hil run`` with a fault plan, lockstep: the run's outcome per kind under ``on_fault`` "stop"
and "continue", the report's ``fault_plan`` and ``disturbance``, the same frames from two runs of
the same plan, and bad plans refused (exit 2) before anything runs."""

from __future__ import annotations

import importlib.util
import itertools
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest

from hil.testing import run_hil

REPO = Path(__file__).resolve().parents[3]
SCENARIOS = REPO / "scenarios"
MOTOR = SCENARIOS / "motor_step.toml"
DISTURBANCE = SCENARIOS / "motor_step_disturbance.toml"
PERIOD = 1e-3  # motor_step's


def _frame_digests(log: Path) -> Any:
    """``tests/golden.py``'s digest of a frames log (a script beside the tests, not a package)."""
    spec = importlib.util.spec_from_file_location("hil_tests_golden", REPO / "tests" / "golden.py")
    assert spec is not None
    assert spec.loader is not None
    module = sys.modules.get(spec.name) or importlib.util.module_from_spec(spec)
    if spec.name not in sys.modules:
        sys.modules[spec.name] = module  # its dataclasses look their module up
        spec.loader.exec_module(module)
    return module.frame_digests(log)


def _hil(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return run_hil(*args, timeout=timeout)


def _run(
    tmp_path: Path, plan: str, *args: str, scenario: Path = MOTOR, name: str = "run"
) -> tuple[int, dict[str, Any], Path]:
    faults = tmp_path / f"{name}.faults.toml"
    faults.write_text(plan)
    out = tmp_path / name
    r = _hil(
        *("run", str(scenario), "--mode", "lockstep", "--out", str(out)),
        *("--faults", str(faults), "--no-offline", "--no-recording", "--quiet", "--json"),
        "--no-reference",  # the fault-free run beside it: tests/hil/commands/test_run_reference.py
        *args,
    )
    assert (out / "report.json").exists(), r.stderr
    return r.returncode, json.loads((out / "report.json").read_text()), out


def _on_fault(tmp_path: Path, value: str) -> Path:
    text = MOTOR.read_text()
    assert 'on_fault = "stop"' in text
    path = tmp_path / f"motor_{value}.toml"
    path.write_text(text.replace('on_fault = "stop"', f'on_fault = "{value}"', 1))
    return path


DRIVE_FAULT = "[[faults]]\nkind = 'drive_fault'\nnode = 1\nat_s = 0.1\ncode = 0x2310\n"


@pytest.mark.parametrize("on_fault", ["stop", "continue"])
def test_drive_fault_outcome_under_on_fault(tmp_path: Path, on_fault: str) -> None:
    """The drive faults at 0.1 s (cycle 100): the master sees EMCY 0x2310 in that cycle; "stop"
    ends the run there, "continue" runs it to the end; either way the run failed, and the report's
    fault_plan says what the emulator applied and observed and what the master did."""
    code, report, _ = _run(
        tmp_path, DRIVE_FAULT, "--duration", "0.2", scenario=_on_fault(tmp_path, on_fault)
    )
    assert code == 1
    assert report["outcome"] == "failed"
    first = report["incidents"][0]
    assert (first["node"], first["cause"], first["code"]) == (1, "emcy", 0x2310)
    assert first["cycle"] == 100
    assert first["error_register"] == 0x03  # generic + current (CiA 301 7.5.2.2)
    assert report["cycles"] == (101 if on_fault == "stop" else 200)
    (entry,) = report["fault_plan"]
    assert (entry["kind"], entry["target"], entry["params"]) == (
        "drive_fault",
        "node 1",
        {"code": 0x2310},
    )
    assert entry["window"]["at_s"] == 0.1
    assert entry["observed"]["emcy"][0] == {"node": 1, "t": 0.1, "code": 0x2310, "register": 3}
    states = [s.get("cia402") for s in entry["observed"]["states"]]
    assert states[0] == "FAULT_REACTION_ACTIVE"
    assert "FAULT" in states
    assert entry["reaction"]["incident"] == "emcy"
    assert entry["reaction"]["after_s"] == 0.0  # within the period it started in


REBOOT = "[[faults]]\nkind = 'reboot'\nnode = 1\nat_s = 0.05\n"
CRASH = "[[faults]]\nkind = 'crash'\nnode = 1\nat_s = 0.05\nduration_s = 0.05\n"


@pytest.mark.parametrize("on_fault", ["stop", "continue"])
@pytest.mark.parametrize(
    ("plan", "incident"),
    [(REBOOT, "bootup"), (CRASH, "missing_tpdo")],
    ids=["reboot", "crash"],
)
def test_a_node_that_reboots_or_crashes_fails_the_run_within_the_missing_cycles(
    tmp_path: Path, plan: str, incident: str, on_fault: str
) -> None:
    """The master notices a reboot by its boot-up message, a crash by the TPDOs it misses, within
    ``max_missing_cycles`` + 1 periods: "stop" ends the run there; failed either way. The
    emulator observed the node leave OPERATIONAL (PRE-OPERATIONAL, or silent) at 0.05 s, and a
    crashed node boot again at 0.1 s where the run got that far."""
    code, report, _ = _run(
        tmp_path, plan, "--duration", "0.15", scenario=_on_fault(tmp_path, on_fault)
    )
    assert code == 1
    assert report["outcome"] == "failed"
    (entry,) = report["fault_plan"]
    reaction = entry["reaction"]
    # the lockstep master reads each cycle up to the emulator's end-of-cycle frame: it never
    # waits on the wall clock for a silent node, so it always meets the incident itself
    assert (reaction["node"], reaction["incident"]) == (1, incident), report["error"]
    assert 0.0 <= reaction["after_s"] <= (3 + 1) * PERIOD + 1e-9  # max_missing_cycles = 3
    first = entry["observed"]["states"][0]
    assert first["t"] == 0.05
    assert first["nmt"] == ("PRE_OPERATIONAL" if entry["kind"] == "reboot" else "SILENT")
    if on_fault == "stop":
        assert report["cycles"] <= 50 + 3 + 2
    else:  # "continue": the run goes on to its end
        assert report["cycles"] == 150
    if entry["kind"] == "crash" and on_fault == "continue":  # the run reached the window's end
        assert entry["observed"]["states"][1] == {
            "node": 1,
            "t": 0.1,
            "nmt": "PRE_OPERATIONAL",
            "cia402": "SWITCH_ON_DISABLED",
        }


def test_an_encoder_fault_is_no_incident_but_costs_the_step(tmp_path: Path) -> None:
    """The position frozen from 0.01 s to 0.05 s, in the rise: the nodes stay operational (no
    EMCY, no incident, outcome ok), but the law, blind for 40 ms, overshoots more than without."""
    plan = (
        "[[faults]]\nkind = 'encoder'\nnode = 1\nat_s = 0.01\nduration_s = 0.04\nmode = 'freeze'\n"
    )
    _, faulty, _ = _run(tmp_path, plan, "--duration", "0.2", name="frozen")
    _, clean, _ = _run(tmp_path, "", "--duration", "0.2", name="clean")
    assert faulty["outcome"] == "ok"
    assert faulty["incidents"] == []
    (entry,) = faulty["fault_plan"]
    assert entry["observed"]["emcy"] == []
    assert entry["reaction"]["incident"] is None
    assert "fault_plan" not in clean  # an empty plan: nothing applied, nothing to say
    (m_faulty,) = faulty["metrics"]
    (m_clean,) = clean["metrics"]
    assert m_faulty["overshoot_pct"] > m_clean["overshoot_pct"] + 5.0


def test_a_load_torque_gives_disturbance_figures(tmp_path: Path) -> None:
    """motor_step_disturbance (fuzzy-PID): 5.85 N·m from 0.4 s to 0.6 s pushes the shaft off
    its reference by far more than the ±2 % band; it comes back before the run ends; the run has
    no incident (a load is no fault of a node)."""
    code, report, _ = _run(tmp_path, "", scenario=DISTURBANCE)
    assert report["outcome"] == "ok", report["error"]
    (entry,) = report["fault_plan"]
    assert entry["kind"] == "load_torque"
    assert entry["observed"]["applied_nm"] == 5.85
    assert entry["reaction"]["incident"] is None
    (d,) = report["disturbance"]
    assert d["joint"] == "shaft"
    assert d["band_rad"] == pytest.approx(0.02)  # 2 % of the 1 rad step
    assert abs(d["peak_deviation"]) > 5 * d["band_rad"]
    assert 0.4 <= d["peak_t_s"] < 0.6
    assert d["recovery_time_s"] is not None
    assert 0.0 < d["recovery_time_s"] < 0.4
    assert code in (0, 3)


def test_the_same_plan_gives_the_same_frames(tmp_path: Path) -> None:
    """Two lockstep runs of a plan with random draws (encoder noise, seeded by default), a drive
    fault and a load: the frames log, bit for bit (ids, flags, data, in order)."""
    plan = (
        "[[faults]]\nkind = 'encoder'\nnode = 1\nat_s = 0.02\nduration_s = 0.05\n"
        "mode = 'noise'\nvalue = 30\n"
        "[[faults]]\nkind = 'load_torque'\njoint = 'shaft'\nat_s = 0.05\nduration_s = 0.02\n"
        "torque_nm = 4.0\n"
        "[[faults]]\nkind = 'drive_fault'\nnode = 1\nat_s = 0.09\ncode = 0x4310\n"
    )
    scenario = _on_fault(tmp_path, "continue")
    _, a, out_a = _run(tmp_path, plan, "--duration", "0.12", scenario=scenario, name="a")
    _, b, out_b = _run(tmp_path, plan, "--duration", "0.12", scenario=scenario, name="b")
    assert a["cycles"] == b["cycles"] == 120
    digests = _frame_digests(out_a / "frames.blf")
    assert digests == _frame_digests(out_b / "frames.blf")
    assert a["fault_plan"] == b["fault_plan"]
    assert a["fault_plan"][2]["observed"]["emcy"][0]["code"] == 0x4310


def test_a_lockstep_only_kind_in_realtime_is_refused_before_anything_runs(tmp_path: Path) -> None:
    """An ``overrun`` (the lockstep timing model's) in a realtime run: exit 2 naming the key,
    no run directory; ``hil check --mode realtime`` names it too."""
    plan = tmp_path / "plan.toml"
    plan.write_text("[[faults]]\nkind = 'overrun'\nat_s = 0.1\nextra_us = 500.0\n")
    out = tmp_path / "run"
    r = _hil(
        *("run", str(MOTOR), "--mode", "realtime", "--faults", str(plan), "--out", str(out)),
        "--no-offline",
    )
    assert r.returncode == 2, r.stderr
    assert "faults[0].kind: 'overrun' acts on the lockstep wire model only" in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()
    r = _hil("check", str(MOTOR), "--faults", str(plan), "--mode", "realtime")
    assert r.returncode == 1
    assert "'overrun' acts on the lockstep wire model only" in r.stdout


def test_a_target_the_plant_lacks_is_refused(tmp_path: Path) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text("[[faults]]\nkind = 'reboot'\nat_s = 0.1\nnode = 7\n")
    r = _hil("run", str(MOTOR), "--faults", str(plan), "--out", str(tmp_path / "r"))
    assert r.returncode == 2, r.stderr
    assert "faults[0].node: no node 7 on this plant (nodes 1)" in r.stderr
    r = _hil("check", str(MOTOR), "--faults", str(plan))
    assert r.returncode == 1
    assert "faults[0].node: no node 7" in r.stdout


# -- on_fault = "recover" and the fault matrix ---------------------------------------------------
DRIVE_FAULT_WINDOW = DRIVE_FAULT + "duration_s = 0.05\n"
RECOVER_WITHIN_S = 0.1  # the [spec] recovered_within_s of the matrix's scenarios
#: the run's outcome per kind under each on_fault: every incident fails a run under "stop" and
#: "continue"; under "recover" only one that was not recovered by the end
MATRIX = {
    "drive_fault_window": (
        DRIVE_FAULT_WINDOW,
        {"stop": "failed", "continue": "failed", "recover": "ok"},
    ),
    "drive_fault": (DRIVE_FAULT, {"stop": "failed", "continue": "failed", "recover": "failed"}),
    "reboot": (REBOOT, {"stop": "failed", "continue": "failed", "recover": "ok"}),
    "crash": (CRASH, {"stop": "failed", "continue": "failed", "recover": "ok"}),
}


def _scenario(tmp_path: Path, on_fault: str) -> Path:
    """motor_step under ``on_fault``, with ``[spec] recovered_within_s``."""
    path = _on_fault(tmp_path, on_fault)
    text = path.read_text()
    assert "\n[spec]" in text
    path.write_text(
        text.replace("\n[spec]", f"\n[spec]\nrecovered_within_s = {RECOVER_WITHIN_S}", 1)
    )
    return path


def _frames(out: Path, cob: int) -> list[tuple[float, bytes]]:
    """The frames on ``cob`` in the run's frames log: (stamp, data)."""
    with can.BLFReader(out / "frames.blf") as log:
        return [(m.timestamp, bytes(m.data)) for m in log if m.arbitration_id == cob]


def _reset_edges(out: Path) -> list[int]:
    """The SYNC cycles in which node 1's RPDO1 carried a fault reset edge (controlword bit 7
    rising): the number of SYNCs on the bus before each."""
    edges, previous, syncs = [], 0, 0
    with can.BLFReader(out / "frames.blf") as log:
        for m in log:
            if m.arbitration_id == 0x080:
                syncs += 1
            elif m.arbitration_id == 0x201:
                cw = int.from_bytes(m.data[:2], "little")
                if cw & 0x80 and not previous & 0x80:
                    edges.append(syncs)
                previous = cw
    return edges


def _recovered(report: dict[str, Any]) -> dict[int, float]:
    """incident index -> after_s of its recovered entry."""
    return {r["incident"]: r["after_s"] for r in report["recovered"]}


def _operational(report: dict[str, Any]) -> dict[str, Any]:
    (v,) = [v for v in report["verdicts"] if v["target"] == "drives_operational"]
    return v


def _within(report: dict[str, Any]) -> dict[str, Any]:
    (v,) = [v for v in report["verdicts"] if v["target"] == "recovered_within_s"]
    return v


@pytest.mark.parametrize("on_fault", ["stop", "continue", "recover"])
@pytest.mark.parametrize("case", list(MATRIX))
def test_the_fault_matrix_outcome_per_kind_under_each_on_fault(
    tmp_path: Path, case: str, on_fault: str
) -> None:
    """Each kind under each ``on_fault`` (:data:`MATRIX`): the outcome, the incident kept in the
    report whatever happens, and under "recover" what the master did: a drive fault whose cause
    cleared at 0.15 s reset (a rising edge of controlword bit 7) and the drive back in OPERATION
    ENABLED, each incident with its ``recovered`` entry, ``drives_operational`` and
    ``recovered_within_s`` passing; a fault that never clears reset again at most every 50 ms
    and the run failed; a rebooted node reconfigured (its TPDO mapping written again, started
    again: PRE-OPERATIONAL, then OPERATIONAL, its TPDOs back in the master's mapping); a crashed
    node the same once it booted again."""
    plan, outcomes = MATRIX[case]
    duration = 0.3 if case.startswith("drive_fault") else 0.2
    code, report, out = _run(
        tmp_path, plan, "--duration", str(duration), scenario=_scenario(tmp_path, on_fault)
    )
    (entry,) = report["fault_plan"]
    assert "made no progress" not in (
        report["error"] or ""
    )  # lockstep never waits on a silent node
    assert report["outcome"] == outcomes[on_fault], report["error"]
    assert code in ((1,) if outcomes[on_fault] == "failed" else (0, 3))
    incidents = report["incidents"]
    assert incidents, "every case is an incident of node 1"
    assert all(i["node"] == 1 for i in incidents)
    assert entry["reaction"]["incident"] is not None
    if on_fault == "stop":
        assert report["cycles"] < duration / PERIOD
        assert report["recovered"] == []
        return
    if on_fault == "continue":
        assert report["recovered"] == []
        assert report["cycles"] == round(duration / PERIOD)
        assert not _operational(report)["pass"]
        assert not _within(report)["pass"]  # not recovered: the target fails too
        return
    # -- recover
    assert report["cycles"] == round(duration / PERIOD)
    recovered = _recovered(report)
    if outcomes["recover"] == "ok":
        assert sorted(recovered) == list(range(len(incidents)))
        assert all(0.0 <= after <= RECOVER_WITHIN_S for after in recovered.values())
        assert _operational(report)["pass"]
        assert _within(report)["pass"]
        assert _within(report)["value"] == max(recovered.values())
        # the drive back in OPERATION ENABLED, as its TPDOs report it (last of the states)
        states = [s["cia402"] for s in report["node_states"] if "cia402" in s]
        assert states[-1] == "OPERATION_ENABLED"
        back = max(r["recovered_t_s"] for r in report["recovered"])
        enabled = [s for s in report["node_states"] if s.get("cia402") == "OPERATION_ENABLED"]
        assert enabled[-1]["t_s"] == pytest.approx(back)
    else:  # the cause never clears: reset again and again, at most every 50 ms, never back
        assert recovered == {}
        assert not _operational(report)["pass"]
        assert "not recovered" in report["error"]
        v = _within(report)
        assert (v["value"], v["pass"]) == (None, False)
        edges = _reset_edges(out)
        assert len(edges) >= 2
        assert min(b - a for a, b in itertools.pairwise(edges)) >= round(0.05 / PERIOD)
        assert "FAULT" in [s.get("cia402") for s in report["node_states"]]
        return
    if case == "drive_fault_window":
        edges = _reset_edges(out)
        assert edges, "no fault reset edge in the RPDOs"
        (first, *_) = incidents
        assert (first["cause"], first["code"]) == ("emcy", 0x2310)
        # the fault cleared at 0.15 s; the reset came after the drive reached FAULT
        faulted = [s["t_s"] for s in report["node_states"] if s.get("cia402") == "FAULT"]
        assert faulted
        assert report["emcy"][-1]["code"] == 0x0000  # the drive's error reset EMCY
        return
    # reboot, crash: the node's configuration written again after its boot-up during the loop
    assert "bootup" in [i["cause"] for i in incidents]
    states = entry["observed"]["states"]
    nmt = [s["nmt"] for s in states]
    assert "PRE_OPERATIONAL" in nmt
    assert nmt[nmt.index("PRE_OPERATIONAL") :].count("OPERATIONAL") >= 1
    loop_start = _frames(out, 0x080)[0][0]  # the first SYNC: the loop's (none at start-up)
    # the boot-ups: at power-on and after the master's resets before the loop, one in the loop
    boots = [t for t, data in _frames(out, 0x701) if data == b"\x00"]
    in_loop = [t for t in boots if t > loop_start]
    assert len(in_loop) == 1
    boots = [boots[0], in_loop[0]]
    # SDO downloads to 0x1A00:00 (TPDO1's number of mapped objects): the start-up's, then again
    # after the boot-up in the loop, the same value (the master's mapping, not the EDS default)
    writes = [
        (t, data[4])
        for t, data in _frames(out, 0x601)
        if data[0] & 0xE0 == 0x20 and data[1:4] == b"\x00\x1a\x00"
    ]
    before = [n for t, n in writes if t < boots[1]]
    after = [n for t, n in writes if t > boots[1]]
    assert before
    assert after
    assert after[-1] == before[-1] != 0
    starts = [t for t, data in _frames(out, 0x000) if data == b"\x01\x01"]
    assert any(t > boots[1] for t in starts)  # NMT start again
    tpdo = _frames(out, 0x181)
    sizes_before = {len(d) for t, d in tpdo if t < boots[1]}
    sizes_after = {len(d) for t, d in tpdo if t > boots[1]}
    assert sizes_after == sizes_before  # the master's mapping again


def test_the_recoveries_give_the_same_frames(tmp_path: Path) -> None:
    """Under "recover", lockstep: a drive fault reset and a reboot reconfigured (its SDO traffic
    between two cycles, no SYNC meanwhile) give the same frames, bit for bit, in two runs."""
    plan = (
        "[[faults]]\nkind = 'drive_fault'\nnode = 1\nat_s = 0.02\nduration_s = 0.02\n"
        "code = 0x4310\n"
        "[[faults]]\nkind = 'reboot'\nnode = 1\nat_s = 0.13\n"
    )
    scenario = _scenario(tmp_path, "recover")
    _, a, out_a = _run(tmp_path, plan, "--duration", "0.16", scenario=scenario, name="a")
    _, b, out_b = _run(tmp_path, plan, "--duration", "0.16", scenario=scenario, name="b")
    assert a["outcome"] == b["outcome"] == "ok", a["error"]
    assert a["cycles"] == b["cycles"] == 160
    assert {r["cause"] for r in a["recovered"]} >= {"emcy", "bootup"}
    assert a["recovered"] == b["recovered"]
    assert _frame_digests(out_a / "frames.blf") == _frame_digests(out_b / "frames.blf")


def test_a_recovery_later_than_the_target_fails_the_run(tmp_path: Path) -> None:
    """The drive fault of 0.1-0.15 s recovered at about 0.176 s, ``[spec] recovered_within_s =
    0.05``: recovered, but too late: failed, both verdicts fail, the entries still there."""
    scenario = _scenario(tmp_path, "recover")
    scenario.write_text(
        scenario.read_text().replace(
            f"recovered_within_s = {RECOVER_WITHIN_S}", "recovered_within_s = 0.05", 1
        )
    )
    code, report, _ = _run(tmp_path, DRIVE_FAULT_WINDOW, "--duration", "0.25", scenario=scenario)
    assert code == 1
    assert report["outcome"] == "failed"
    assert "not recovered within 0.05 s" in report["error"]
    slowest = max(_recovered(report).values())
    assert slowest > 0.05
    assert _within(report)["value"] == slowest
    assert not _within(report)["pass"]
    assert not _operational(report)["pass"]
    assert _operational(report)["value"] == len(report["incidents"])
