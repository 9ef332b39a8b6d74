"""A sweep row's error is one line: the run's first line and the process's own ERROR line, not
the warnings of the log's tail that the report quotes (hil/processes/sweep_point.py)."""

from __future__ import annotations

from hil.processes.sweep_point import _one_line


def test_a_quoted_log_tail_becomes_its_error_line() -> None:
    error = (
        "controller exited with status 1:\n"
        "/x/controllers/estimator.py:703: RuntimeWarning: overflow encountered in multiply\n"
        "  self.nis = y * y / s\n"
        "control: ERROR controller: ControlError: cycle 1329: the loop diverged\n"
        "control: INFO 1329 cycles, failed: ControlError: cycle 1329: the loop diverged\n"
    )
    assert _one_line(error) == (
        "controller exited with status 1: control: ERROR controller: ControlError: cycle 1329: "
        "the loop diverged"
    )


def test_without_an_error_line_the_last_line_is_kept_and_one_line_stays() -> None:
    assert _one_line("emulator died (exit status -9) during the run:\nlast words\n") == (
        "emulator died (exit status -9) during the run: last words"
    )
    assert _one_line("controller made no progress for 4.0 s") == (
        "controller made no progress for 4.0 s"
    )
