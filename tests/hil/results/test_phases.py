"""``phases_s`` from the run's stamps (:func:`hil.results.phases.run_phases`)."""

from __future__ import annotations

from hil.results.phases import PHASES, run_phases

RUN = {
    "offline_s": 1.5,
    "recording_s": 0.2,
    "timeline": {
        "started": 100.0,
        "recorder_ready": 100.4,
        "emulator_ready": 101.2,
        "controller_started": 101.2,
        "controller_exited": 110.0,
        "stopped": 110.5,
    },
}
CONTROL = {"loop_started_at": 103.0, "loop_wall_s": 6.0}


def test_each_phase_is_the_time_between_its_two_stamps() -> None:
    phases = run_phases(RUN, CONTROL, report_s=0.7, plots_s=2.25, extra={"reference_run": 4.0})
    assert phases == {
        "offline": 1.5,
        "start_up": 3.0,  # the supervisor's start to the loop's first cycle
        "loop": 6.0,
        "records": 1.0,  # the loop's end (109) to the controller's exit
        "shutdown": 0.5,
        "recording": 0.2,  # hil run's emulator.rrd, from the truth (run.json's recording_s)
        "reference_run": 4.0,
        "report": 0.7,
        "plots": 2.25,
    }
    assert list(phases) == list(PHASES)


def test_a_run_that_never_reached_its_loop_has_no_loop_phases() -> None:
    run = {"timeline": {"started": 100.0, "stopped": 131.0}}  # an emulator that never came up
    phases = run_phases(run, None, report_s=0.2, plots_s=None)
    assert phases == {"report": 0.2}


def test_a_controller_run_alone_has_its_loop_and_report() -> None:
    phases = run_phases(None, CONTROL, report_s=0.3, plots_s=1.0)
    assert phases == {"loop": 6.0, "report": 0.3, "plots": 1.0}


def test_clocks_a_little_apart_never_give_a_negative_phase() -> None:
    run = {"timeline": {"started": 100.0, "controller_exited": 108.999}}
    phases = run_phases(run, CONTROL, report_s=0.1, plots_s=None)
    assert phases["records"] == 0.0
