"""Bad input to ``hil run`` and ``hil check``: a message naming the key or flag, exit 2, no
traceback; a run directory that holds an earlier run; a disk that fills up during a run."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from hil.testing import run_hil

REPO = Path(__file__).resolve().parents[3]
SCENARIOS = REPO / "scenarios"
MOTOR = SCENARIOS / "motor_step.toml"


def _scenario(tmp_path: Path, *edits: tuple[str, str], base: Path = MOTOR) -> Path:
    text = base.read_text()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("value", ["inf", "nan", "1e-9", "1e300", "-1", "3601"])
def test_duration_flag_out_of_range_is_refused(tmp_path: Path, value: str) -> None:
    out = tmp_path / "run"
    r = run_hil("run", str(MOTOR), "--duration", value, "--out", str(out), "--no-offline")
    assert r.returncode == 2, r.stderr
    assert "--duration" in r.stderr
    assert "must be in [0.001, 3600] s" in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()  # refused before anything ran


def test_a_duration_of_one_period_is_allowed_at_the_rate_given(tmp_path: Path) -> None:
    # 1 ms is one period at 1 kHz but not at 100 Hz: the bound follows --rate
    r = run_hil("run", str(MOTOR), "--duration", "0.001", "--rate", "100", "--out", str(tmp_path))
    assert r.returncode == 2
    assert "--duration (=0.001) must be in [0.01, 3600] s" in r.stderr


@pytest.mark.parametrize(
    ("edit", "key", "words"),
    [
        (("duration_s = 0.5", "duration_s = 1e-9"), "control.duration_s", "must be >= 0.001"),
        (("duration_s = 0.5", "duration_s = 4000.0"), "control.duration_s", "must be <= 3600"),
        (("max_step = 5e-4", "max_step = 1e-12"), "plant.max_step", "must be >= 1e-06"),
        (("max_step = 5e-4", "max_step = 0.002"), "plant.max_step", "at most one control period"),
        (("Ke = 1.0", 'Ke = "1"'), "controller.params.fuzzy.Ke", "must be a finite number > 0"),
        (("kp = 4.43", "kp = true"), "controller.params.pid.kp", "must be a finite number >= 0"),
        (("Ku = 0.4", "Ku = 0.4\nbogus = 1"), "controller.params.fuzzy.bogus", "unknown"),
    ],
)
def test_bad_scenario_values_name_their_key(
    tmp_path: Path, edit: tuple[str, str], key: str, words: str
) -> None:
    path = _scenario(tmp_path, edit)
    r = run_hil("run", str(path), "--out", str(tmp_path / "run"))
    assert r.returncode == 2, r.stderr
    assert key in r.stderr
    assert words in r.stderr
    assert "Traceback" not in r.stderr
    check = run_hil("check", str(path))
    assert check.returncode == 1
    assert key in check.stdout


def test_lqr_parameter_errors_name_their_key(tmp_path: Path) -> None:
    path = _scenario(
        tmp_path,
        ("Q = [1000, 1000, 1000, 1000, 100, 100, 100, 100, 0, 0, 0]", 'Q = "heavy"'),
        base=SCENARIOS / "gymnast_case1.toml",
    )
    r = run_hil("check", str(path))
    # the variants with gain = "design" have it (the paper's K needs no Q)
    assert "controller.params.Q (='heavy') must be numbers (variant 'servo_coupled')" in r.stdout


def test_check_names_every_problem_once(tmp_path: Path) -> None:
    """A [spec] typo no longer hides the rest; a problem of the common part is named once, not
    once per variant (motor_step has three)."""
    path = _scenario(
        tmp_path,
        ("overshoot_pct_max = 20.0", "overshot_pct_max = 20.0"),
        ("max_step = 5e-4", "max_step = 1e-12"),
        ("duration_s = 0.5", "duration_s = 1e-9"),
        ("Ke = 1.0", 'Ke = "1"'),
    )
    r = run_hil("check", str(path))
    assert r.returncode == 1
    problems = [line for line in r.stdout.splitlines() if line.startswith("  - ")]
    assert len(problems) == 4, r.stdout
    for key in ("spec.overshot_pct_max", "plant.max_step", "control.duration_s", "fuzzy.Ke"):
        assert sum(key in p for p in problems) == 1, (key, r.stdout)
    assert "variant" not in "".join(problems)  # every variant has them: named once, no variant


def test_check_names_the_variant_of_a_problem_only_some_have(tmp_path: Path) -> None:
    path = _scenario(
        tmp_path, ('controller.params.mode = "fuzzy"\n', 'controller.params.mode = "x"\n')
    )
    r = run_hil("check", str(path))
    assert (
        "controller.params.mode (='x') must be 'fuzzy_pid', 'fuzzy' or 'pid' (variant 'fuzzy')"
        in (r.stdout)
    )


def _earlier_run(out: Path) -> None:
    """What an earlier (passing) run left in ``out``."""
    (out / "plots").mkdir(parents=True)
    (out / "plots" / "step.png").write_bytes(b"png")
    (out / "report.json").write_text(json.dumps({"outcome": "ok", "cycles": 123456}))
    (out / "control.npz").write_bytes(b"stale")
    (out / "emulator.log").write_text("earlier")


def test_an_out_holding_an_earlier_run_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _earlier_run(out)
    r = run_hil("run", str(MOTOR), "--out", str(out), "--no-offline")
    assert r.returncode == 2
    assert f"--out {out}: not empty" in r.stderr
    assert "--overwrite" in r.stderr
    assert (out / "control.npz").read_bytes() == b"stale"  # nothing touched


def test_overwrite_clears_the_earlier_run_first(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _earlier_run(out)
    # a short run into it: its report, not the earlier one's, and none of the earlier files
    r = run_hil(
        "run",
        str(MOTOR),
        *("--out", str(out), "--overwrite", "--no-offline", "--no-recording", "--json"),
        *("--duration", "0.05", "--quiet"),
    )
    report = json.loads(r.stdout)
    assert report["cycles"] == 50
    assert not (out / "plots" / "step.png").exists()
    assert "earlier" not in (out / "emulator.log").read_text()


def test_overwrite_refuses_a_folder_that_is_not_a_run(tmp_path: Path) -> None:
    out = tmp_path / "home"
    _earlier_run(out)
    (out / "thesis.tex").write_text("mine")
    r = run_hil("run", str(MOTOR), "--out", str(out), "--overwrite", "--no-offline")
    assert r.returncode == 2
    assert "not a run directory (it holds thesis.tex)" in r.stderr
    assert (out / "thesis.tex").read_text() == "mine"
    assert (out / "control.npz").exists()  # nothing removed


def test_a_full_disk_ends_the_run_with_a_clear_message(small_disk: Path) -> None:
    out = small_disk / "run"
    r = run_hil(
        "run",
        str(MOTOR),
        *("--out", str(out), "--no-offline", "--no-recording", "--duration", "2", "--quiet"),
    )
    assert r.returncode == 1
    assert "Traceback" not in r.stderr, r.stderr
    assert "No space left on device" in r.stdout + r.stderr
    # whatever fitted: run.json describes the run and says it failed
    run = json.loads((out / "run.json").read_text())
    assert run["failure"]


def test_a_second_realtime_run_is_refused_unless_forced(tmp_path: Path) -> None:
    """The machine-wide lock of realtime runs: held here (as a running ``hil run --mode realtime``
    holds it), a realtime run is refused, exit 2, naming the holder; ``--force`` runs anyway."""
    from hil.processes.supervisor import realtime_lock

    lock = realtime_lock(f"test {tmp_path}")
    assert lock is not None
    try:
        args = ("run", str(MOTOR), "--mode", "realtime", "--no-offline", "--no-recording")
        r = run_hil(*args, "--duration", "0.05", "--out", str(tmp_path / "a"))
        assert r.returncode == 2
        assert f"another realtime run holds this machine (pid {os.getpid()}, test" in r.stderr
        assert "--force" in r.stderr
        assert not (tmp_path / "a").exists()
        forced = run_hil(*args, "--duration", "0.05", "--out", str(tmp_path / "b"), "--force")
        assert "another realtime run is running" in forced.stderr
        report = json.loads((tmp_path / "b" / "report.json").read_text())
        # realtime: the recorder at SCHED_IDLE (else nice 19), the controller as it got
        recorder = report["processes"]["recorder"]
        assert recorder["policy"] == "idle" or recorder["nice"] == 19
    finally:
        lock.close()
