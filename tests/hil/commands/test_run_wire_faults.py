"""``hil run`` lockstep with the wire faults ``drop``, ``delay``, ``corrupt``, ``bus_off``,
``babble`` and the controller's ``overrun`` (real processes over the loopback bus): what the
master misses and when, the outcome under ``on_fault``, the same frames from the same plan, and
the delay and overrun staircases (within the cycle's slack nothing changes, past it a period is
lost)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from hil.testing import run_hil
from hil.transport.bus_load import wire_bits

REPO = Path(__file__).resolve().parents[3]
MOTOR = REPO / "scenarios" / "motor_step.toml"
PERIOD = 1e-3  # motor_step's
BITRATE = 1e6  # motor_step's bus: the default


def _frame_digests(log: Path) -> Any:
    from tests.hil.commands.test_run_faults import _frame_digests as digests

    return digests(log)


def _run(
    tmp_path: Path, plan: str | None, name: str, *args: str, scenario: Path = MOTOR
) -> tuple[int, dict[str, Any], Path]:
    out = tmp_path / name
    cmd = ["run", str(scenario), "--mode", "lockstep"]
    cmd += ["--out", str(out), "--no-offline", "--no-recording", "--quiet", "--json"]
    if plan is not None:
        faults = tmp_path / f"{name}.faults.toml"
        faults.write_text(plan)
        cmd += ["--faults", str(faults)]
    r = run_hil(*cmd, *args, timeout=240)
    assert (out / "report.json").exists(), r.stderr
    return r.returncode, json.loads((out / "report.json").read_text()), out


def _on_fault(tmp_path: Path, value: str) -> Path:
    from tests.hil.commands.test_run_faults import _on_fault as on_fault

    return on_fault(tmp_path, value)


def _missing(out: Path) -> np.ndarray:
    with np.load(out / "control.npz") as z:
        return np.asarray(z["missing"])


def test_every_third_tpdo_dropped_is_missing_in_exactly_those_cycles(tmp_path: Path) -> None:
    """From 0.1 s every 3rd TPDO of node 1 is lost: the master misses cycles 102, 105, ... (no
    wall-clock wait: the end-of-cycle frame tells it the cycle is complete), never three in a
    row, so no incident."""
    plan = "[[faults]]\nkind='drop'\nnode=1\nframes='tpdo'\nat_s=0.1\nevery=3\n"
    code, report, out = _run(tmp_path, plan, "every3", "--duration", "0.2")
    missing = _missing(out)
    assert np.flatnonzero(missing).tolist() == list(range(102, 200, 3))
    assert report["missing_frames"] == len(range(102, 200, 3))
    assert report["incidents"] == []
    (entry,) = report["fault_plan"]
    assert entry["observed"]["dropped"] >= len(range(102, 200, 3))
    assert code == 3  # the spec's missing_frames_max = 0 fails; the run itself went through


@pytest.mark.parametrize("on_fault", ["stop", "continue"])
def test_tpdos_lost_for_a_window_are_an_incident_after_max_missing_cycles(
    tmp_path: Path, on_fault: str
) -> None:
    """Every TPDO of node 1 lost from 0.05 s for 20 ms: after max_missing_cycles (3) missing
    cycles the fourth is the incident (cycle 53); "stop" ends there, "continue" runs on and the
    TPDOs come back at 0.07 s."""
    plan = "[[faults]]\nkind='drop'\nnode=1\nframes='tpdo'\nat_s=0.05\nduration_s=0.02\n"
    code, report, out = _run(
        tmp_path, plan, on_fault, "--duration", "0.1", scenario=_on_fault(tmp_path, on_fault)
    )
    assert code == 1
    first = report["incidents"][0]
    assert (first["node"], first["cause"]) == (1, "missing_tpdo")
    assert first["cycle"] == 53
    missing = _missing(out)
    assert np.flatnonzero(missing)[0] == 50
    if on_fault == "stop":
        assert report["cycles"] == 54
    else:
        assert report["cycles"] == 100
        assert np.flatnonzero(missing).tolist() == list(range(50, 70))


LOSSY = (
    "[[faults]]\nkind='drop'\nnode=1\nframes='tpdo'\nat_s=0.02\nprobability=0.05\n"
    "[[faults]]\nkind='delay'\nnode=1\nframes='all'\nat_s=0.02\ndelay_us=100\n"
    "jitter='exponential'\njitter_us=300\n"
)


def test_the_same_plan_gives_the_same_frames_bit_for_bit(tmp_path: Path) -> None:
    """Random drops and exponential jitter, seeded from the scenario: two runs, the same frames
    (every COB-ID's frames in order) and the same missing cycles; some were lost, some late."""
    runs = [_run(tmp_path, LOSSY, f"lossy{i}", "--duration", "0.15") for i in range(2)]
    (_, r0, out0), (_, r1, out1) = runs
    assert _frame_digests(out0 / "frames.blf") == _frame_digests(out1 / "frames.blf")
    assert np.array_equal(_missing(out0), _missing(out1))
    assert r0["fault_plan"] == r1["fault_plan"]
    assert r0["fault_plan"][0]["observed"]["dropped"] > 0
    assert r0["fault_plan"][1]["observed"]["delayed"] > 0
    assert r0["missing_frames"] > r0["fault_plan"][0]["observed"]["dropped"] // 2


def _first_torque_row(out: Path) -> int:
    with np.load(out / "truth.npz") as z:
        tau = np.asarray(z["tau"])
    return int(np.flatnonzero(np.abs(tau[:, 0]) > 1e-9)[0])


def _rpdo_slack_us() -> float:
    """What the motor step's cycle leaves after its SYNC, its TPDO (8 bytes), ``compute_us``
    (100 µs default) and its RPDO (4 bytes) on the bus timing model (µs): an RPDO later than
    that arrives after the next SYNC."""
    sync = wire_bits(0x080, b"", False)
    tpdo = wire_bits(0x181, bytes(8), False)
    rpdo = wire_bits(0x201, bytes(4), False)
    return (PERIOD - (sync + tpdo + rpdo) / BITRATE - 100e-6) * 1e6


def test_rpdo_delay_staircase(tmp_path: Path) -> None:
    """RPDOs to node 1 delayed from t = 0. The slack to the next SYNC is computed from the bus
    timing model: the SYNC, the TPDO (8 bytes), compute_us (100 µs default), the RPDO (4
    bytes). 100 µs short of it: the frames are those of the healthy run, bit for bit; 100 µs
    past it: the step's first torque acts one period later (the RPDO governs from one SYNC
    later)."""
    slack_us = _rpdo_slack_us()

    def plan(delay_us: float) -> str:
        return f"[[faults]]\nkind='delay'\nnode=1\nframes='rpdo'\nat_s=0\ndelay_us={delay_us}\n"

    _, healthy, out_h = _run(tmp_path, None, "healthy", "--duration", "0.05")
    _, within, out_w = _run(tmp_path, plan(slack_us - 100), "within", "--duration", "0.05")
    _, _, out_p = _run(tmp_path, plan(slack_us + 100), "past", "--duration", "0.05")
    assert _frame_digests(out_w / "frames.blf") == _frame_digests(out_h / "frames.blf")
    assert within["metrics"] == healthy["metrics"]
    assert _frame_digests(out_p / "frames.blf") != _frame_digests(out_h / "frames.blf")
    assert _first_torque_row(out_p) == _first_torque_row(out_h) + 1
    assert _first_torque_row(out_w) == _first_torque_row(out_h)


def test_overrun_staircase(tmp_path: Path) -> None:
    """The master's compute overrun from t = 0 (``extra_us`` on top of ``compute_us``, the
    lockstep timing model), with the slack to the next SYNC computed from the bus timing model
    as for the RPDO delay: 100 µs short of it, the frames of the healthy run, bit for bit, and
    no RPDO late; 100 µs past it, every RPDO governs one SYNC later: the step's first torque
    acts one period later; a period more, two periods later. Two runs of the same overrun give
    the same frames. No incident: the controller process is not told, the drives see nothing
    wrong, only late targets (the run's figures say what they cost)."""
    slack_us = _rpdo_slack_us()

    def plan(extra_us: float) -> str:
        return f"[[faults]]\nkind='overrun'\nat_s=0\nextra_us={extra_us}\n"

    _, healthy, out_h = _run(tmp_path, None, "healthy", "--duration", "0.05")
    _, within, out_w = _run(tmp_path, plan(slack_us - 100), "within", "--duration", "0.05")
    _, past, out_p = _run(tmp_path, plan(slack_us + 100), "past", "--duration", "0.05")
    _, again, out_a = _run(tmp_path, plan(slack_us + 100), "again", "--duration", "0.05")
    _, _, out_2 = _run(tmp_path, plan(slack_us + 1100), "two", "--duration", "0.05")
    assert _frame_digests(out_w / "frames.blf") == _frame_digests(out_h / "frames.blf")
    assert within["metrics"] == healthy["metrics"]
    (entry,) = within["fault_plan"]
    assert (entry["kind"], entry["target"]) == ("overrun", "controller")
    assert entry["observed"]["cycles"] >= 50
    assert entry["observed"]["late_rpdos"] == 0
    assert _first_torque_row(out_w) == _first_torque_row(out_h)
    assert _first_torque_row(out_p) == _first_torque_row(out_h) + 1
    assert _first_torque_row(out_2) == _first_torque_row(out_h) + 2
    assert _frame_digests(out_p / "frames.blf") == _frame_digests(out_a / "frames.blf")
    assert past["metrics"] == again["metrics"] != healthy["metrics"]
    (entry,) = past["fault_plan"]
    assert entry["observed"]["late_rpdos"] == entry["observed"]["cycles"] >= 50  # every one
    assert entry["reaction"]["incident"] is None
    assert past["incidents"] == []


def test_tpdo_delay_past_the_deadline_is_missing_past_the_period_costs_a_period(
    tmp_path: Path,
) -> None:
    """TPDOs of node 1 delayed from 0.02 s: past the deadline (0.6 of the period) each is
    missing from its cycle (late, after the end-of-cycle frame: the node is alive, no incident);
    past a whole period plus the slack each comes in time for the next cycle: nothing missing
    but the cycle the delay began in."""
    sync = wire_bits(0x080, b"", False)
    tpdo = wire_bits(0x181, bytes(8), False)
    slack_us = (0.6 * PERIOD - (sync + tpdo) / BITRATE) * 1e6

    def plan(delay_us: float) -> str:
        return f"[[faults]]\nkind='delay'\nnode=1\nframes='tpdo'\nat_s=0.02\ndelay_us={delay_us}\n"

    _, late, out_l = _run(tmp_path, plan(slack_us + 50), "late", "--duration", "0.06")
    _, next_, out_n = _run(tmp_path, plan(1000 + slack_us - 50), "next", "--duration", "0.06")
    assert np.flatnonzero(_missing(out_l)).tolist() == list(range(20, 60))
    assert late["incidents"] == []
    assert np.flatnonzero(_missing(out_n)).tolist() == [20]
    assert next_["incidents"] == []


def _emcy(entry: dict[str, Any]) -> list[tuple[float, int, int]]:
    return [(e["t"], e["code"], e["register"]) for e in entry["observed"]["emcy"]]


@pytest.mark.parametrize("on_fault", ["stop", "continue"])
def test_every_attempt_corrupted_error_passive_then_bus_off_then_recovery(
    tmp_path: Path, on_fault: str
) -> None:
    """From 0.05 s every TPDO node 1 sends fails its CRC: its first TPDO there is retried until
    its transmit error counter passes 255 (32 errors of +8): EMCY 0x8120 (error passive, error
    register 0x11: generic + communication) at the 16th, then bus off: the TPDO is lost, the node
    silent for 128 x 11 bit times (2 periods at 1 Mbit/s, 1 kHz), then EMCY 0x8140 (recovered)
    and PRE-OPERATIONAL (0x1029 = 0). The master: incident emcy in cycle 50; stop ends there."""
    plan = "[[faults]]\nkind='corrupt'\nnode=1\nframes='tpdo'\nat_s=0.05\nprobability=1.0\n"
    code, report, _ = _run(
        tmp_path, plan, on_fault, "--duration", "0.1", scenario=_on_fault(tmp_path, on_fault)
    )
    assert code == 1
    (entry,) = report["fault_plan"]
    first = report["incidents"][0]
    assert (first["node"], first["cause"], first["code"], first["cycle"]) == (1, "emcy", 0x8120, 50)
    assert first["error_register"] == 0x11
    emcy = _emcy(entry)
    assert emcy[0] == (0.05, 0x8120, 0x11)
    if on_fault == "stop":
        assert report["cycles"] == 51
        return
    assert report["cycles"] == 100
    assert (0.052, 0x8140, 0x11) in emcy
    assert entry["observed"]["bus_off"] >= 1
    assert entry["observed"]["corrupted"] >= 32
    nmt = [(s["t"], s["nmt"]) for s in entry["observed"]["states"]]
    assert (0.051, "SILENT") in nmt  # bus off in the middle of cycle 50: seen at the next SYNC
    assert (0.052, "PRE_OPERATIONAL") in nmt


def test_bus_off_window_silent_then_recovered_with_emcy_8140(tmp_path: Path) -> None:
    """Node 1 bus off from 0.05 s for 10 ms (on_fault continue): no TPDO in cycles 50..59
    (missing_tpdo after max_missing_cycles: cycle 53), then EMCY 0x8140 with error register
    0x11 at 0.06 s and PRE-OPERATIONAL."""
    plan = "[[faults]]\nkind='bus_off'\nnode=1\nat_s=0.05\nduration_s=0.01\n"
    code, report, out = _run(
        tmp_path, plan, "busoff", "--duration", "0.1", scenario=_on_fault(tmp_path, "continue")
    )
    assert code == 1
    first = report["incidents"][0]
    assert (first["node"], first["cause"], first["cycle"]) == (1, "missing_tpdo", 53)
    assert np.flatnonzero(_missing(out))[:10].tolist() == list(range(50, 60))
    (entry,) = report["fault_plan"]
    assert (0.06, 0x8140, 0x11) in _emcy(entry)
    nmt = [(s["t"], s["nmt"]) for s in entry["observed"]["states"]]
    assert (0.05, "SILENT") in nmt
    assert (0.06, "PRE_OPERATIONAL") in nmt


def test_babble_below_the_sync_starves_the_cycle(tmp_path: Path) -> None:
    """Node 1 babbles identifier 0x001 at 20 kHz (faster than the 1 Mbit/s wire carries it)
    from 0.05 s for 10 ms: the SYNC (0x080) and the TPDO lose every arbitration, nothing
    of cycles 50..59 reaches the master; missing_tpdo after max_missing_cycles (cycle 53)."""
    plan = "[[faults]]\nkind='babble'\nnode=1\nat_s=0.05\nduration_s=0.01\ncan_id=1\nrate_hz=2e4\n"
    code, report, out = _run(
        tmp_path, plan, "babble", "--duration", "0.1", scenario=_on_fault(tmp_path, "continue")
    )
    assert code == 1
    first = report["incidents"][0]
    assert (first["node"], first["cause"], first["cycle"]) == (1, "missing_tpdo", 53)
    assert np.flatnonzero(_missing(out))[:10].tolist() == list(range(50, 60))
    (entry,) = report["fault_plan"]
    assert entry["observed"]["babbled"] > 10 * 7  # about 7.7 frames of 130 bits a period


# -- the fault matrix of the wire kinds: the outcome under each on_fault ---------------------------
RECOVER_WITHIN_S = 0.1  # the [spec] recovered_within_s of test_run_faults' matrix
MATRIX_DURATION_S = 0.16  # a drive out of bus off: its fault reaction (70 ms), then the reset
DROP_WINDOW = "[[faults]]\nkind='drop'\nnode=1\nframes='tpdo'\nat_s=0.05\nduration_s=0.02\n"
#: past the master's deadline (0.6 of the period), before the next SYNC: late, never lost
DELAY_LATE = (
    "[[faults]]\nkind='delay'\nnode=1\nframes='tpdo'\nat_s=0.05\nduration_s=0.02\ndelay_us=700\n"
)
CORRUPT_WINDOW = (
    "[[faults]]\nkind='corrupt'\nnode=1\nframes='tpdo'\nat_s=0.05\nduration_s=0.01\n"
    "probability=1.0\n"
)
BUS_OFF_WINDOW = "[[faults]]\nkind='bus_off'\nnode=1\nat_s=0.05\nduration_s=0.01\n"
BABBLE_WINDOW = (
    "[[faults]]\nkind='babble'\nnode=1\nat_s=0.05\nduration_s=0.01\ncan_id=1\nrate_hz=2e4\n"
)
#: per case: the plan, the window's end (s), the first incident (cause, cycle; None: none) and
#: the run's outcome per on_fault. Under "recover" the master brings a node back once its TPDOs
#: come again and it is OPERATIONAL and OPERATION ENABLED: after a drop or a babble the node
#: never left that state; after a corrupt plan's bus off, or a bus_off, the node recovers from
#: bus off with EMCY 0x8140 into PRE-OPERATIONAL (its 0x1029 reaction) and the drive into its
#: fault reaction (its 0x6007): the master, seeing it PRE-OPERATIONAL without a boot-up (its
#: configuration kept), starts it (NMT start) and resets the drive's fault
WIRE_MATRIX: dict[str, tuple[str, float, tuple[str, int] | None, dict[str, str]]] = {
    "drop": (
        DROP_WINDOW,
        0.07,
        ("missing_tpdo", 53),
        {"stop": "failed", "continue": "failed", "recover": "ok"},
    ),
    "delay": (DELAY_LATE, 0.07, None, {"stop": "ok", "continue": "ok", "recover": "ok"}),
    "corrupt": (
        CORRUPT_WINDOW,
        0.06,
        ("emcy", 50),
        {"stop": "failed", "continue": "failed", "recover": "ok"},
    ),
    "bus_off": (
        BUS_OFF_WINDOW,
        0.06,
        ("missing_tpdo", 53),
        {"stop": "failed", "continue": "failed", "recover": "ok"},
    ),
    "babble": (
        BABBLE_WINDOW,
        0.06,
        ("missing_tpdo", 53),
        {"stop": "failed", "continue": "failed", "recover": "ok"},
    ),
}


#: the kinds after which the node comes back from bus off, PRE-OPERATIONAL
BUS_OFF_KINDS = ("corrupt", "bus_off")


def _verdict(report: dict[str, Any], target: str) -> dict[str, Any]:
    (v,) = [v for v in report["verdicts"] if v["target"] == target]
    return v


def _nmt_starts_after(out: Path, t: float) -> int:
    """NMT start commands (``000#01..``) in the frames log after the stamp ``t``."""
    with can.BLFReader(out / "frames.blf") as log:
        return sum(
            1
            for m in log
            if m.arbitration_id == 0x000 and bytes(m.data[:1]) == b"\x01" and m.timestamp > t
        )


@pytest.mark.parametrize("on_fault", ["stop", "continue", "recover"])
@pytest.mark.parametrize("case", list(WIRE_MATRIX))
def test_the_wire_fault_matrix_outcome_per_kind_under_each_on_fault(
    tmp_path: Path, case: str, on_fault: str
) -> None:
    """Each wire kind under each ``on_fault`` (:data:`WIRE_MATRIX`): the first incident (the
    cycle the standards and ``max_missing_cycles`` fix), the outcome, and what the master did:
    "stop" ends the run in the incident's cycle, "continue" runs to the end and fails, "recover"
    recovers a node whose TPDOs come back after the window (each incident its ``recovered``
    entry, ``drives_operational`` and ``recovered_within_s`` passing; after a bus off with an
    NMT start from the master, which found it PRE-OPERATIONAL). A delay past the deadline
    only makes TPDOs late: no incident under any ``on_fault``."""
    from tests.hil.commands.test_run_faults import _scenario

    plan, window_end, first, outcomes = WIRE_MATRIX[case]
    code, report, out = _run(
        tmp_path,
        plan,
        case,
        "--duration",
        str(MATRIX_DURATION_S),
        scenario=_scenario(tmp_path, on_fault),
    )
    full = round(MATRIX_DURATION_S / PERIOD)
    assert report["outcome"] == outcomes[on_fault], report["error"]
    assert code in ((1,) if outcomes[on_fault] == "failed" else (0, 3))
    (entry,) = report["fault_plan"]
    if first is None:  # late frames: the node is alive, nothing to recover
        assert report["incidents"] == []
        assert report["recovered"] == []
        assert report["cycles"] == full
        assert np.flatnonzero(_missing(out)).tolist() == list(range(50, 70))
        assert entry["reaction"]["incident"] is None
        return
    incident = report["incidents"][0]
    assert (incident["node"], incident["cause"], incident["cycle"]) == (1, *first)
    assert all(i["node"] == 1 for i in report["incidents"])
    assert (entry["reaction"]["incident"], entry["reaction"]["node"]) == (first[0], 1)
    if on_fault == "stop":
        assert report["cycles"] == first[1] + 1
        assert report["recovered"] == []
        return
    assert report["cycles"] == full
    if on_fault == "continue":
        assert report["recovered"] == []
        assert not _verdict(report, "drives_operational")["pass"]
        return
    recovered = report["recovered"]
    if outcomes["recover"] == "ok":
        assert sorted(r["incident"] for r in recovered) == list(range(len(report["incidents"])))
        assert all(window_end <= r["recovered_t_s"] for r in recovered)
        assert all(0.0 <= r["after_s"] <= RECOVER_WITHIN_S for r in recovered)
        assert _verdict(report, "drives_operational")["pass"]
        assert _verdict(report, "recovered_within_s")["pass"]
        states = [s["cia402"] for s in report["node_states"] if "cia402" in s]
        assert states[-1] == "OPERATION_ENABLED"
        # out of bus off in PRE-OPERATIONAL: the master's NMT start brought it back
        assert (_nmt_starts_after(out, min(_sync_stamps(out))) > 0) == (case in BUS_OFF_KINDS)
        return
    # a bus off: back on the bus in PRE-OPERATIONAL, the drive faulting, never started again
    assert recovered == []
    assert "not recovered" in report["error"]
    assert not _verdict(report, "drives_operational")["pass"]
    (back,) = [
        e["t"] for e in entry["observed"]["emcy"] if (e["code"], e["register"]) == (0x8140, 0x11)
    ]
    after = [
        (s["nmt"], s["cia402"])
        for s in entry["observed"]["states"]
        if back <= s["t"] < MATRIX_DURATION_S  # to the loop's end (then the safe stop)
    ]
    assert after[0] == ("PRE_OPERATIONAL", "FAULT_REACTION_ACTIVE")  # 0x1029, 0x6007
    assert {nmt for nmt, _ in after} == {"PRE_OPERATIONAL"}
    loop_start = min(_sync_stamps(out))
    assert _nmt_starts_after(out, loop_start) == 0


def _sync_stamps(out: Path) -> list[float]:
    with can.BLFReader(out / "frames.blf") as log:
        return [m.timestamp for m in log if m.arbitration_id == 0x080]
