"""``hil run`` end to end: three OS processes on the loopback bus, the report, the verdicts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import can
import pytest
from rerun.chunk import RrdReader

from hil.results.rundir import load_records

REPO = Path(__file__).resolve().parents[3]
SCENARIOS = REPO / "scenarios"


def _run(*args: str, timeout: float = 120) -> tuple[int, dict[str, Any]]:
    out = subprocess.run(
        [sys.executable, "-m", "hil", "run", *args, "--json", "--quiet"],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )
    assert out.stdout.strip(), out.stderr
    return out.returncode, json.loads(out.stdout)


def _cycles_of(log: Path) -> list[list[int]]:
    """COB-IDs of every SYNC cycle of a frames log (frames after each SYNC, up to the next)."""
    cycles: list[list[int]] = []
    with can.LogReader(str(log)) as reader:
        for m in reader:
            if m.arbitration_id == 0x080:
                cycles.append([])
            elif cycles:
                cycles[-1].append(m.arbitration_id)
    return cycles


@pytest.fixture(scope="module")
def motor_lockstep(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("motor") / "run"
    started = time.monotonic()
    code, report = _run(str(SCENARIOS / "motor_step.toml"), "--mode", "lockstep", "--out", str(out))
    report["_test_wall_s"] = time.monotonic() - started
    return code, report, out


def test_lockstep_motor_step_meets_the_targets_over_the_bus(motor_lockstep: Any) -> None:
    code, report, _ = motor_lockstep
    assert code == 0, report.get("error")
    assert report["outcome"] == "ok"
    assert report["mode"] == "lockstep"
    assert report["bus"].startswith("loopback:hil-")
    (rec,) = report["metrics"]
    assert rec["overshoot_pct"] <= 20.0
    assert rec["rise_time_s"] <= 0.025
    assert rec["steady_state_error_pct"] <= 2.0
    assert all(v["pass"] for v in report["verdicts"])
    assert {v["target"] for v in report["verdicts"]} >= {"overshoot_pct_max", "deadline_misses_max"}
    # the bus run beside the offline run: within the effect of the one-cycle PDO delay
    (off,) = report["offline"]["metrics"]
    assert abs(rec["overshoot_pct"] - off["overshoot_pct"]) < 3.0
    assert abs(rec["rise_time_s"] - off["rise_time_s"]) < 0.003
    assert set(report["timing"]) == {
        "sync_lateness_us",
        "tpdo_latency_us",
        "compute_us",
        "rpdo_latency_us",
    }
    assert report["deadline_misses"] == 0
    assert report["missing_frames"] == 0
    assert 0 < report["bus_load_pct"]["mean"] < 80
    # the bus load by the emulator's account of its wire model, not regrouped from the log
    assert report["frames_log"]["bus_load_source"] == "emulator"


def test_lockstep_motor_step_velocity_estimate_beats_the_finite_difference(
    motor_lockstep: Any,
) -> None:
    """The shipped motor step (fuzzy-PID, torque-input estimator): issue 14's bound over the bus,
    and a torque command whose step-to-step RMS stays below what the constant-velocity filter's
    noise gave it (6 N·m and more)."""
    _, report, _ = motor_lockstep
    (e,) = report["estimator"]
    assert e["ratio"] <= 0.3, e
    assert e["chatter_nm"] < 4.0, e


def test_the_report_says_where_the_wall_time_went(motor_lockstep: Any) -> None:
    """``phases_s``: every phase of a default ``hil run``, in the order it went through them,
    none empty, together no more than the command took (and most of it)."""
    _, report, out = motor_lockstep
    phases = report["phases_s"]
    assert list(phases) == [
        "offline",
        "start_up",
        "loop",
        "records",
        "shutdown",
        "recording",
        "report",
        "plots",
    ]
    assert all(v > 0 for v in phases.values()), phases
    took = report["_test_wall_s"]
    assert 0.6 * took < sum(phases.values()) < took, (phases, took)
    # the loop's phase is the controller's loop, which the realtime factor is measured over
    assert phases["loop"] == pytest.approx(
        report["cycles"] * report["period_s"] / report["realtime_factor"], abs=2e-3
    )
    assert "Where the wall time went: offline" in (out / "report.md").read_text()


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one CPU: nothing to pin apart")
def test_lockstep_runs_the_emulator_and_the_controller_on_a_cpu_each(motor_lockstep: Any) -> None:
    """They poll the bus: each on a CPU of its own (the report's processes say so, as each
    process found itself); the recorder and the supervisor are left to the OS."""
    _, report, _ = motor_lockstep
    procs = report["processes"]
    allowed = sorted(os.sched_getaffinity(0))
    (emulator,), (controller,) = procs["emulator"]["affinity"], procs["controller"]["affinity"]
    assert emulator != controller
    assert {emulator, controller} <= set(allowed)
    assert procs["recorder"]["affinity"] == allowed
    assert procs["supervisor"]["affinity"] == allowed


def test_nothing_runs_beside_a_polling_lockstep_loop(motor_lockstep: Any) -> None:
    """``hil run``'s work beside its processes (the report's modules, the offline recording)
    waits for the end of a polling lockstep loop (the supervisor's ``loop_over``: the
    controller's progress file says every planned cycle done), by the controller's own clock,
    and is done before the report (the plots are drawn, the offline recording is there)."""
    _, report, out = motor_lockstep
    timeline = json.loads((out / "run.json").read_text())["timeline"]
    control = json.loads((out / "control.json").read_text())
    loop_end = control["loop_started_at"] + control["loop_wall_s"]
    assert loop_end <= timeline["loop_over"] <= timeline["beside_work"], (timeline, loop_end)
    assert (out / "offline.rrd").stat().st_size > 0
    assert report["plots"], report.get("not_written")


def test_a_lockstep_run_paces_its_emulator_by_its_recorder(motor_lockstep: Any) -> None:
    """In lockstep the recorder and the emulator share the recorder's pace flag
    (hil.processes.pacing): the emulator opened it, says how long it waited for a recorder
    behind the bus (the truth's sidecar), and the flag's file is gone after the run; a
    realtime run has none."""
    from hil.commands.run import RunPlan

    _, _, out = motor_lockstep
    assert "paced by the recorder" in (out / "emulator.log").read_text()
    side = json.loads((out / "truth.npz.json").read_text())
    assert side["recorder_wait_s"] >= 0.0
    assert side["recorder_waits"] >= 0
    assert not (out / ".recorder.pace").exists()
    for mode, paced in (("lockstep", True), ("realtime", False)):
        plan = RunPlan(SCENARIOS / "motor_step.toml", None, mode, "loopback:t", out)
        recorder, emulator, _ = plan.children()
        for child in (recorder, emulator):
            assert ("--pace-file" in child.argv) is paced, (mode, child.argv)
            if paced:
                assert child.argv[child.argv.index("--pace-file") + 1] == str(
                    out / ".recorder.pace"
                )


def test_the_lockstep_controller_loops_with_its_start_up_frozen(motor_lockstep: Any) -> None:
    """The collector stays on in lockstep, with the objects of start-up out of its sight (a full
    collection of them held a loop for ~100 ms); realtime disables it (the test above)."""
    _, report, _ = motor_lockstep
    settings = report["realtime_settings"]
    assert settings["gc_frozen"] is True
    assert settings["gc_disabled"] is False
    assert settings["sched_fifo"] is False


def test_lockstep_frames_every_cycle(motor_lockstep: Any) -> None:
    """One SYNC per control cycle, and every node's TPDO in every cycle, in the frames log."""
    _, report, out = motor_lockstep
    cycles = _cycles_of(out / "frames.blf")
    n = report["cycles"]
    assert n == 500
    assert len(cycles) >= n  # the safe stop after the run adds a few cycles of its own
    for k, ids in enumerate(cycles[:n]):
        assert 0x181 in ids, f"cycle {k}: no TPDO from node 1; recorder: {report.get('recorder')}"
        assert 0x201 in ids, f"cycle {k}: no RPDO to node 1"
    assert report["frames_logged"] == sum(len(c) + 1 for c in cycles) + _before_first_sync(out)
    assert (out / "report.md").read_text().count("| shaft |") >= 5


def _before_first_sync(out: Path) -> int:
    n = 0
    with can.LogReader(str(out / "frames.blf")) as reader:
        for m in reader:
            if m.arbitration_id == 0x080:
                break
            n += 1
    return n


def test_gymnast_lockstep_all_nodes_every_cycle(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code, report = _run(
        str(SCENARIOS / "gymnast_case1.toml"),
        "--variant",
        "servo_coupled",
        "--duration",
        "0.3",
        "--out",
        str(out),
        "--no-offline",
        "--pin",
        "none",
    )
    assert report["outcome"] == "ok", report.get("error")
    assert report["variant"] == "servo_coupled"
    allowed = sorted(os.sched_getaffinity(0))  # --pin none: the OS's choice, for both
    assert report["processes"]["emulator"]["affinity"] == allowed
    assert report["processes"]["controller"]["affinity"] == allowed
    cycles = _cycles_of(out / "frames.blf")
    for k, ids in enumerate(cycles[: report["cycles"]]):
        assert {0x181, 0x182, 0x183, 0x184} <= set(ids), f"cycle {k}: {sorted(map(hex, ids))}"
    assert report["bus_load_pct"]["max"] < 100.0
    assert code in (0, 3)  # 0.3 s is too short to settle: the balance target may fail


def test_short_realtime_run_gives_a_complete_report(tmp_path: Path) -> None:
    """A realtime run's report, complete. At 250 Hz: the drives' SYNC watchdog (1.5 x 0x1006,
    6 periods: bus_plan.SYNC_WINDOW_PERIODS) is 24 ms, a margin a shared CI host keeps; at 1 kHz
    its 6 ms is not always (one such stall of the SYNC producer on CI faulted the drive, EMCY
    0x8100, and the run rightly failed)."""
    code, report = _run(
        str(SCENARIOS / "motor_step.toml"),
        "--mode",
        "realtime",
        "--rate",
        "250",
        "--duration",
        "0.4",
        "--out",
        str(tmp_path / "rt"),
        "--no-offline",
    )
    assert report["outcome"] == "ok", report.get("error")
    assert report["cycles"] == 100
    for name in ("sync_lateness_us", "tpdo_latency_us", "compute_us", "rpdo_latency_us"):
        p = report["timing"][name]
        assert p["p50"] is not None
        assert 0 <= p["p50"] <= p["p99"] <= p["max"]
    assert report["baseline"]["sync_lateness_us"]["p50"] is not None
    assert isinstance(report["deadline_misses"], int)
    assert isinstance(report["missing_frames"], int)
    assert report["realtime_settings"]["gc_disabled"] is True
    # realtime pins nothing (--pin is lockstep's, where the two processes poll)
    allowed = sorted(os.sched_getaffinity(0))
    assert report["processes"]["emulator"]["affinity"] == allowed
    assert report["processes"]["controller"]["affinity"] == allowed
    assert report["frames_logged"] > 3 * report["cycles"]  # SYNC, TPDO, RPDO each cycle, + start-up
    assert code in (0, 3)  # a noisy host may miss deadlines: then the spec says so


def test_failing_specification_exits_non_zero(tmp_path: Path) -> None:
    strict = tmp_path / "strict.toml"
    text = (
        (SCENARIOS / "motor_step.toml")
        .read_text()
        .replace("overshoot_pct_max = 20.0", "overshoot_pct_max = 1.0")
    )
    strict.write_text(text)
    code, report = _run(str(strict), "--out", str(tmp_path / "run"), "--no-offline")
    assert report["outcome"] == "ok"
    assert code == 3
    failed = [v for v in report["verdicts"] if not v["pass"]]
    assert [v["target"] for v in failed] == ["overshoot_pct_max"]


def test_user_controller_from_a_file(tmp_path: Path) -> None:
    code, report = _run(str(REPO / "examples" / "joint_pd.toml"), "--out", str(tmp_path / "run"))
    assert code == 0, report.get("error")
    (rec,) = report["metrics"]
    assert rec["controller"] == "joint_pd"
    assert rec["reference"] == 0.5
    assert rec["steady_state_error_pct"] < 2.0


def _pid_of(role: str, out: Path) -> int | None:
    for cmd in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            # NUL-separated, or one title (a forked child's, set by setproctitle)
            argv = cmd.read_bytes().replace(b"\0", b" ").split()
        except OSError:
            continue
        if role.encode() in argv and str(out).encode() in b" ".join(argv):
            return int(cmd.parent.name)
    return None


def _cycles_done(out: Path) -> int:
    """The cycles the run's progress file says are done (0 before it is written)."""
    try:
        return int((out / ".progress").read_text().split()[0])
    except (OSError, IndexError, ValueError):
        return 0


def test_killed_emulator_ends_the_run_with_a_report(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hil",
            "run",
            str(SCENARIOS / "gymnast_case1.toml"),
            "--duration",
            "30",
            "--out",
            str(out),
            "--no-offline",
            "--json",
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
    )
    try:
        deadline = time.monotonic() + 60
        # some cycles in: the emulator has written truth rows (every 250 cycles at 1 kHz)
        while _cycles_done(out) < 600:
            assert time.monotonic() < deadline, "the run never started cycling"
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        pid = _pid_of("emulate", out)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        t_kill, wall_kill = time.monotonic(), time.time()
        stdout, _ = proc.communicate(timeout=30)
        took = time.monotonic() - t_kill
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1
    report = json.loads(stdout)
    assert report["outcome"] == "failed"
    assert "emulator" in report["error"]
    # every process is stopped within 3 s (the supervisor writes run.json once they are); the
    # report and its plots follow, and the run ends (the communicate timeout above): how long the
    # plots take is a speed figure of the machine, not asserted here
    stopped = (out / "run.json").stat().st_mtime - wall_kill
    assert stopped < 3.0, f"the processes took {stopped:.1f} s to stop after the emulator died"
    assert took > stopped
    # the frames log reads to the end, and the report counts it
    with can.LogReader(str(out / "frames.blf")) as reader:
        n = sum(1 for _ in reader)
    assert n == report["frames_logged"] > 0
    assert (out / "report.md").exists()
    # the emulator's part of the recording, from the truth rows it wrote before it was killed
    # (hil run writes emulator.rrd from them: a killed emulator leaves its rows, not its file)
    truth, complete = load_records(out / "truth.npz")
    assert truth is not None
    assert not complete
    assert len(truth["t"]) > 0
    rows = Counter(
        c.entity_path
        for c in RrdReader(out / "emulator.rrd").stream()
        for _ in range(c.num_rows)
        if not c.is_static and c.entity_path.endswith("/position_true")
    )
    assert len(rows) == truth["q"].shape[1], rows  # every joint
    assert set(rows.values()) == {len(truth["t"])}, rows


def test_what_runs_beside_the_processes_gives_way_and_says_what_failed() -> None:
    """``hil run``'s thread beside its processes (the report's modules, a lockstep run's offline
    recording) runs at nice 19, and a recording that fails is said (in the report's
    ``not_written``), not raised past the run's report."""
    import threading

    from hil.commands.run import _meanwhile

    seen: dict[str, int] = {}

    def record() -> None:
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        raise OSError(28, "No space left on device")

    errors: list[str] = []
    after = threading.Event()
    timeline: dict[str, float] = {}
    t = threading.Thread(
        target=_meanwhile,
        args=(["json"], record, errors),
        kwargs={"after": after, "timeline": timeline},
        daemon=True,
    )
    t.start()
    try:
        t.join(0.2)
        assert t.is_alive()  # it waits for the loop's end
        assert not seen
        assert not timeline
        set_at = time.time()
    finally:
        after.set()
    t.join()
    assert timeline["beside_work"] >= set_at
    assert seen["nice"] == 19
    assert errors == ["offline recording: OSError: [Errno 28] No space left on device"]
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) != 19  # this thread not
    # after a second signal the recording is left out (the report is wanted at once), and said
    seen.clear()
    errors.clear()
    t = threading.Thread(
        target=_meanwhile, args=(["json"], record, errors), kwargs={"hurried": lambda: True}
    )
    t.start()
    t.join(10)
    assert not seen
    assert errors == ["offline recording: not written (a second signal)"]
