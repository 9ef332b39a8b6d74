"""The fault plan as loaded (:mod:`hil.core.faults`): every problem named by its key, every kind
the issue names implemented, the kinds of one clock refused in the other, stable derived seeds,
windows in whole cycles, variants that replace the plan, and ``--faults`` files appended after
the scenario's."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest

from hil.core.config import load_scenario
from hil.core.errors import ConfigError
from hil.core.faults import (
    IMPLEMENTED_KINDS,
    KINDS,
    Fault,
    check_mode,
    check_targets,
    derived_seed,
    load_fault_file,
    parse_faults,
    with_fault_file,
)

REPO = Path(__file__).resolve().parents[3]
MOTOR = REPO / "scenarios" / "motor_step.toml"


def _scenario(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "scenario.toml"
    path.write_text(MOTOR.read_text() + "\n" + extra)
    return path


def test_a_scenario_plan_is_read_with_its_keys() -> None:
    faults, problems = parse_faults(
        [
            {"kind": "drive_fault", "at_s": 0.2, "duration_s": 0.1, "node": 1, "code": 0x3210},
            {"kind": "load_torque", "at_s": 0.4, "joint": "shaft", "torque_nm": -2.5, "seed": 9},
            {"kind": "encoder", "at_s": 0.0, "node": [1, 2], "mode": "noise", "value": 4},
        ],
        "s.toml",
        "demo",
    )
    assert problems == []
    a, b, c = faults
    assert (a.kind, a.nodes, a.params, a.duration_s) == ("drive_fault", (1,), {"code": 0x3210}, 0.1)
    assert (b.joint, b.nodes, b.params, b.seed, b.duration_s) == (
        "shaft",
        (),
        {"torque_nm": -2.5},
        9,
        None,
    )
    assert c.nodes == (1, 2)
    assert c.seed == derived_seed("demo", 2)


def test_every_problem_is_named_by_its_key() -> None:
    _, problems = parse_faults(
        [
            {"kind": "drive_fault", "at_s": -0.1, "node": 200, "code": 0},
            {"kind": "encoder", "node": 1, "mode": "wobble", "probability": 0.5},
            {"kind": "load_torque", "at_s": 0.1, "node": 1, "torque_nm": "a lot"},
            {"kind": "reboot", "at_s": 0.1, "node": 1, "duration_s": 1.0, "seed": -3},
        ],
        "plan.toml",
        "demo",
    )
    text = "\n".join(problems)
    for key in (
        "faults[0].at_s",
        "faults[0].node",
        "faults[0].code",
        "faults[1].at_s",
        "faults[1].mode",
        "faults[1].probability",
        "faults[2].node",
        "faults[2].joint",
        "faults[2].torque_nm",
        "faults[3].duration_s",
        "faults[3].seed",
    ):
        assert f"plan.toml: {key}" in text or f"{key} " in text, (key, text)
    assert len(problems) == 11


def test_every_kind_is_implemented() -> None:
    """Every kind of issue 16 is applied (none is refused as not implemented yet)."""
    assert sorted(KINDS) == list(IMPLEMENTED_KINDS)
    for kind in KINDS:
        _, problems = parse_faults([{"kind": kind, "at_s": 0.0}], "p.toml", "demo")
        assert not any("not implemented" in p for p in problems), problems


def test_an_unknown_kind_lists_the_kinds() -> None:
    _, problems = parse_faults([{"kind": "meteor", "at_s": 0.0}], "p.toml", "demo")
    assert "faults[0].kind: (='meteor') must be one of drop, delay" in problems[0]


def test_the_derived_seed_is_sha256_of_name_and_index_in_any_process() -> None:
    want = int.from_bytes(hashlib.sha256(b"motor_step:3").digest()[:8], "little")
    assert derived_seed("motor_step", 3) == want
    code = "from hil.core.faults import derived_seed; print(derived_seed('motor_step', 3))"
    for seed in ("0", "12345"):  # another interpreter, another hash() seed: the same
        out = subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            env={"PYTHONHASHSEED": seed, "PATH": ""},
            cwd=REPO,
        )
        assert int(out.stdout) == want
    assert derived_seed("motor_step", 4) != want


def test_windows_are_whole_cycles_and_a_short_one_is_an_impulse() -> None:
    def fault(at: float, duration: float | None) -> Fault:
        return Fault(0, "load_torque", at, duration, (), "shaft", 0, {"torque_nm": 1.0})

    assert fault(0.4, 0.2).window_cycles(1e-3) == (400, 600)
    assert fault(0.4, None).window_cycles(1e-3) == (400, None)
    assert fault(0.0004, 1e-5).window_cycles(1e-3) == (1, 2)  # the next SYNC, one period
    assert fault(0.005, 0.001).window_cycles(1e-3) == (5, 6)


def test_a_scenario_plan_is_loaded_and_a_variant_may_replace_it(tmp_path: Path) -> None:
    path = _scenario(
        tmp_path,
        "[[faults]]\nkind = 'drive_fault'\nat_s = 0.1\nnode = 1\ncode = 0x2310\n",
    )
    text = path.read_text().replace(
        'controller.params.mode = "fuzzy"\n',
        'controller.params.mode = "fuzzy"\n'
        "faults = [{ kind = 'reboot', at_s = 0.2, node = 1 }]\n",
        1,
    )
    path.write_text(text)
    variants = {v.name: v for v in load_scenario(path).variants}
    assert [f.kind for f in variants["fuzzy_pid"].faults] == ["drive_fault"]
    assert [f.kind for f in variants["fuzzy"].faults] == ["reboot"]
    assert variants["fuzzy_pid"].faults[0].seed == derived_seed("motor_step", 0)
    assert load_scenario(MOTOR).variants[0].faults == ()


def test_a_bad_plan_in_a_scenario_names_file_and_key(tmp_path: Path) -> None:
    path = _scenario(
        tmp_path,
        "[[faults]]\nkind = 'drive_fault'\nat_s = 0.1\nnode = 1\ncode = 0x2310\n"
        "[[faults]]\nkind = 'encoder'\nat_s = 0.1\nnode = 1\nmode = 'offset'\n",
    )
    with pytest.raises(ConfigError, match=r"scenario\.toml.*faults\[1\]\.value: .* is required"):
        load_scenario(path)
    collected: list[str] = []
    load_scenario(path, collect=collected)
    assert any("faults[1].value" in p for p in collected)


def test_a_fault_file_is_appended_after_the_scenarios(tmp_path: Path) -> None:
    path = _scenario(tmp_path, "[[faults]]\nkind = 'reboot'\nat_s = 0.1\nnode = 1\n")
    plan = tmp_path / "plan.toml"
    plan.write_text("[[faults]]\nkind = 'crash'\nat_s = 0.2\nduration_s = 0.1\nnode = 1\n")
    variant = load_scenario(path).variants[0]
    both = with_fault_file(variant, plan, "motor_step")
    assert [(f.kind, f.index) for f in both.faults] == [("reboot", 0), ("crash", 1)]
    assert both.faults[1].seed == derived_seed("motor_step", 1)
    plan.write_text("speed = 3\n[[faults]]\nkind = 'overrun'\nat_s = 0.0\nnode = 1\n")
    with pytest.raises(ConfigError) as err:
        load_fault_file(plan, "motor_step", first_index=0)
    assert "unknown key(s) speed" in str(err.value)
    assert "faults[0].node: an overrun acts on the controller process" in str(err.value)
    assert "faults[0].extra_us: (=None) is required" in str(err.value)
    with pytest.raises(ConfigError, match="file not found"):
        load_fault_file(tmp_path / "none.toml", "motor_step", first_index=0)


def test_targets_are_checked_against_the_plant() -> None:
    faults, _ = parse_faults(
        [
            {"kind": "drive_fault", "at_s": 0.0, "node": 4, "code": 0x2310},
            {"kind": "reboot", "at_s": 0.0, "node": [3, 9]},
            {"kind": "load_torque", "at_s": 0.0, "joint": "elbow", "torque_nm": 1.0},
        ],
        "p.toml",
        "demo",
    )
    problems = check_targets(faults, [1, 2, 3, 4], ["q1", "q2", "q3", "q4"], drive_ids=[1, 2, 3])
    assert len(problems) == 3
    assert "faults[0].node: no drive 4 on this plant (drives 1, 2, 3)" in problems[0]
    assert "faults[1].node: no node 9 on this plant" in problems[1]
    assert "faults[2].joint: (='elbow') no such joint" in problems[2]


def test_a_stall_acts_on_the_controller_must_end_and_is_realtime_only() -> None:
    """A ``stall`` has no node or joint (it stops the controller process), needs its duration,
    and is refused in lockstep by its key; in realtime it passes."""
    (f,), problems = parse_faults(
        [{"kind": "stall", "at_s": 0.2, "duration_s": 0.05}], "p.toml", "demo"
    )
    assert problems == []
    assert (f.target, f.nodes, f.joint, f.duration_s) == ("controller", (), None, 0.05)
    (problem,) = check_mode([f], "lockstep")
    assert problem.startswith("p.toml: faults[0].kind: 'stall' stops the controller process")
    assert "realtime runs only" in problem
    assert check_mode([f], "realtime") == []
    _, problems = parse_faults(
        [{"kind": "stall", "at_s": 0.2, "node": 1}, {"kind": "stall", "at_s": 0.1, "joint": "q"}],
        "p.toml",
        "demo",
    )
    text = "; ".join(problems)
    assert "faults[0].duration_s: is required: a stall must end" in text
    assert "faults[0].node: a stall acts on the controller process" in text
    assert "faults[1].joint: a stall acts on the controller process" in text


def test_an_overrun_acts_on_the_controller_with_extra_us_and_is_lockstep_only() -> None:
    """An ``overrun`` has no node or joint (it is the controller's compute), needs its
    ``extra_us`` (µs > 0), and is refused in realtime by its key (its timing model is
    lockstep's), as are ``delay`` and ``babble``; in lockstep they pass."""
    faults, problems = parse_faults(
        [
            {"kind": "overrun", "at_s": 0.2, "duration_s": 0.05, "extra_us": 1500},
            {"kind": "delay", "at_s": 0.0, "node": 1, "delay_us": 50.0},
            {"kind": "babble", "at_s": 0.0, "node": 1, "can_id": 1, "rate_hz": 1e3},
        ],
        "p.toml",
        "demo",
    )
    assert problems == []
    f = faults[0]
    assert (f.target, f.nodes, f.joint, f.params) == ("controller", (), None, {"extra_us": 1500.0})
    assert check_mode(faults, "lockstep") == []
    realtime = check_mode(faults, "realtime")
    assert realtime == [
        f"p.toml: faults[{i}].kind: {kind!r} acts on the lockstep wire model only "
        "(run with --mode lockstep)"
        for i, kind in enumerate(("overrun", "delay", "babble"))
    ]
    _, problems = parse_faults(
        [
            {"kind": "overrun", "at_s": 0.0, "extra_us": 0},
            {"kind": "overrun", "at_s": 0.0, "extra_us": "1 ms", "joint": "q1"},
        ],
        "p.toml",
        "demo",
    )
    text = "; ".join(problems)
    assert "faults[0].extra_us: (=0) is required: simulated compute added per cycle" in text
    assert "faults[1].extra_us: (='1 ms') is required" in text
    assert "faults[1].joint: an overrun acts on the controller process" in text


@pytest.mark.parametrize(
    ("plan", "refused_in", "message"),
    [
        (
            "kind = 'stall'\nat_s = 0.2\nduration_s = 0.05\n",
            "lockstep",
            "faults[0].kind: 'stall' stops the controller process",
        ),
        (
            "kind = 'overrun'\nat_s = 0.2\nextra_us = 300.0\n",
            "realtime",
            "faults[0].kind: 'overrun' acts on the lockstep wire model only",
        ),
    ],
    ids=["stall", "overrun"],
)
def test_hil_check_refuses_a_kind_in_the_one_mode_it_cannot_act_in(
    tmp_path: Path, plan: str, refused_in: str, message: str
) -> None:
    """``hil check``: a stall (the controller process stopped on the wall clock) is realtime
    only, an overrun (the lockstep timing model's compute) lockstep only: refused by name in the
    other mode (exit 1), passed in its own."""
    path = tmp_path / "plan.toml"
    path.write_text("[[faults]]\n" + plan)
    base = [sys.executable, "-m", "hil", "check", str(MOTOR), "--faults", str(path)]
    for mode in ("lockstep", "realtime"):
        done = subprocess.run(
            [*base, "--mode", mode], capture_output=True, text=True, timeout=120, check=False
        )
        if mode == refused_in:
            assert done.returncode == 1, done.stdout
            assert message in done.stdout
        else:
            assert done.returncode == 0, done.stdout


def test_drop_and_delay_keys_are_checked_by_name() -> None:
    raw = [
        {"kind": "drop", "at_s": 0.0, "node": 1, "frames": "tpdos", "probability": 1.5},
        {"kind": "drop", "at_s": 0.0, "node": 1, "probability": 0.1, "every": 3},
        {"kind": "drop", "at_s": 0.0, "node": 1, "every": 0},
        {"kind": "delay", "at_s": 0.0, "node": 1, "frames": "sync", "delay_us": 10},
        {"kind": "delay", "at_s": 0.0, "node": 1, "jitter": "pink", "jitter_us": 5},
        {"kind": "delay", "at_s": 0.0, "node": 1, "jitter": "normal"},
        {"kind": "delay", "at_s": 0.0, "node": 1},
        {"kind": "delay", "at_s": 0.0, "node": 1, "delay_us": -1},
    ]
    _, problems = parse_faults(raw, "p.toml", "demo")
    text = "\n".join(problems)
    for key in (
        "faults[0].frames",
        "faults[0].probability",
        "faults[1].every",
        "faults[2].every",
        "faults[3].frames",
        "faults[4].jitter",
        "faults[5].jitter_us",
        "faults[6].delay_us",
        "faults[7].delay_us",
    ):
        assert f"p.toml: {key}" in text, (key, text)
    assert len(problems) == 9


def test_drop_and_delay_parse_with_their_defaults() -> None:
    raw = [
        {"kind": "drop", "at_s": 0.1, "node": [1, 2]},
        {"kind": "delay", "at_s": 0.0, "node": 1, "jitter": "exponential", "jitter_us": 300},
    ]
    (drop, delay), problems = parse_faults(raw, "p.toml", "demo")
    assert problems == []
    assert drop.params == {"frames": "all"}
    assert drop.nodes == (1, 2)
    assert delay.params == {
        "frames": "all",
        "delay_us": 0.0,
        "jitter": "exponential",
        "jitter_us": 300.0,
    }
