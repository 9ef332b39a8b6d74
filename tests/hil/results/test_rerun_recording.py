"""Rerun recordings: read back with rerun's own reader (``rerun.chunk.RrdReader``).

The bus-run tests start real ``hil run`` processes (recorder, emulator, controller on the loopback
bus); the live test streams to a headless ``rerun --save`` server on 127.0.0.1.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, cast

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from hil.commands.run import RunPlan
from hil.core.config import load_scenario
from hil.processes.offline import run_variant
from hil.processes.supervisor import Supervisor
from hil.results.drawing import drawing
from hil.results.rerun_recording import (
    CYCLE,
    SIM_TIME,
    BatchSender,
    ControllerLog,
    TruthLog,
    application_id,
    close_recording,
    drive_names,
    open_for_variant,
    record_trace,
    recording_id,
    start_rerun,
    write_emulator_recording,
)
from plant_emulator.build import build_plant
from plant_emulator.mechanisms import Excavator, Gymnast

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"


# -- reading back ----------------------------------------------------------------------------------
class Rrd:
    """What an .rrd file holds: its recordings, and per entity the rows, timelines, columns."""

    def __init__(self, path: Path) -> None:
        with warnings.catch_warnings():
            # a server's file (rerun --save) has no footer until the server ends: rerun warns
            # that it reads it by a whole-file scan, which is what is wanted here
            warnings.filterwarnings("ignore", message="RRD file has no footer")
            reader = RrdReader(path)
        self.recordings = [(s.application_id, s.recording_id) for s in reader.recordings()]
        self.blueprints = len(reader.blueprints())
        self.rows: dict[str, int] = {}
        self.chunks: dict[str, int] = {}
        self.timelines: dict[str, set[str]] = {}
        self.static: set[str] = set()
        self._columns: dict[str, dict[str, list[Any]]] = {}
        for chunk in reader.stream():
            path_ = chunk.entity_path
            if chunk.is_static:
                self.static.add(path_)
                continue
            self.rows[path_] = self.rows.get(path_, 0) + chunk.num_rows
            self.chunks[path_] = self.chunks.get(path_, 0) + 1
            self.timelines.setdefault(path_, set()).update(chunk.timeline_names)
            batch = chunk.to_record_batch()
            cols = self._columns.setdefault(path_, {})
            for name in batch.schema.names:
                col = batch.column(name)
                if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
                    col = col.cast(pa.int64())  # ns; Python timedelta would need whole µs
                cols.setdefault(name, []).extend(col.to_pylist())

    def scalars(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        """``(cycle, value)`` of a Scalars entity, sorted by cycle."""
        cols = self._columns[entity]
        cyc = np.array(cols[CYCLE])
        val = np.array([v[0] for v in cols["Scalars:scalars"]])
        order = np.argsort(cyc, kind="stable")
        return cyc[order], val[order]

    def column(self, entity: str, name: str) -> list[Any]:
        return self._columns[entity][name]


# -- units -----------------------------------------------------------------------------------------
def test_recording_ids_are_unique_and_name_the_run() -> None:
    a = recording_id("motor_step", "fuzzy_pid", "lockstep")
    b = recording_id("motor_step", "fuzzy_pid", "lockstep")
    assert a != b
    assert a.startswith("motor_step.fuzzy_pid.lockstep.")
    assert application_id("my scenario.v2") == "can_hil_bench_my_scenario_v2"


def test_excavator_drawing_splits_moving_and_fixed_parts() -> None:
    exc = Excavator()
    q = exc.home
    d = drawing(exc, q)
    pts = exc.joints(q)
    assert (len(d.links), len(d.tool), len(d.frame)) == (6, 1, 1)
    np.testing.assert_allclose(d.ground, pts[[0, 3, 6]])  # O1, O4, O6: the frame's pivots
    assert d.tip is not None
    np.testing.assert_allclose(d.tip, exc.tip_pose(q)[:2])
    # the bucket outline closes on its pivot D and passes through the tip T
    np.testing.assert_allclose(d.tool[0][0], pts[5])
    assert np.min(np.linalg.norm(d.tool[0] - d.tip, axis=1)) < 1e-12
    q2 = q + np.array([0.05, -0.05, 0.05])
    assert np.allclose(drawing(exc, q2).ground, d.ground)  # fixed parts do not move
    assert not np.allclose(drawing(exc, q2).joints, d.joints)


def test_gymnast_drawing_hangs_from_the_bar() -> None:
    g = Gymnast()
    d = drawing(g, g.home)
    np.testing.assert_allclose(d.ground, [[0.0, 0.0]])
    assert d.tip is not None
    np.testing.assert_allclose(d.tip, g.joints(g.home)[-1])


def test_batch_sender_sends_from_its_thread_and_the_rest_at_close(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Every row once, in order: batches from its thread while the rows come, then the rest at
    close, in batches of at most CLOSE_BATCH_ROWS, the recording flushed after each."""
    import hil.results.rerun_recording as rrmod

    monkeypatch.setattr(rrmod, "CLOSE_BATCH_ROWS", 7)
    rows: list[int] = []
    sent: list[tuple[int, int]] = []
    threads: set[str] = set()
    flushed: list[int] = []

    def send_new(max_rows: int | None) -> bool:
        threads.add(threading.current_thread().name)
        a = sum(b - a for a, b in sent)
        end = len(rows)
        b = end if max_rows is None else min(end, a + max_rows)
        if b > a:
            sent.append((a, b))
        return b < end

    sender = BatchSender(send_new, interval_s=0.02)
    sender.start()
    for k in range(40):
        rows.append(k)
        time.sleep(0.005)
    rows.extend(range(40, 70))  # 30 rows the thread never saw: the close's, 7 at a time
    sender.close(lambda: flushed.append(sum(b - a for a, b in sent)))
    assert sum(b - a for a, b in sent) == 70  # every row once, in order
    assert all(sent[i][1] == sent[i + 1][0] for i in range(len(sent) - 1))
    assert len(sent) >= 3 + 5  # several batches while the rows came, then 5 at close
    assert all(b - a <= 7 for a, b in sent[-5:])
    assert flushed[-1] == 70 - sent[-1][1] + sent[-1][0]  # flushed after each batch but the last
    assert "rerun-batches" in threads


def test_batch_sender_reraises_the_threads_error() -> None:
    def send_new(max_rows: int | None) -> bool:
        raise ValueError("bad column")

    sender = BatchSender(send_new, interval_s=0.01)
    sender.start()
    time.sleep(0.05)
    with pytest.raises(ValueError, match="bad column"):
        sender.close()


def test_batches_and_one_send_record_the_same_values(tmp_path: Path) -> None:
    """Rows sent in uneven batches read back as if sent at once; NaN rows are left out."""
    sc = load_scenario(SCENARIOS / "gymnast_case1.toml")
    v = sc.variants[0]
    plant = build_plant(v.plant)
    mech = plant.mechanism
    rng = np.random.default_rng(1)
    m = 37
    q = mech.home + 0.01 * rng.standard_normal((m, mech.n))
    qd = rng.standard_normal((m, mech.n))
    pos = q + 1e-4
    pos[5, 2] = np.nan  # a cycle whose hip measurement is missing (joints: wrist, shoulder, hip..)
    tau = rng.standard_normal((m, len(plant.drives)))
    period = v.control.period_s
    files = {}
    for name, cuts in (("once", [m]), ("batches", [1, 10, 20, m])):
        path = tmp_path / f"{name}.rrd"
        rec = open_for_variant(
            v,
            sc.name,
            "lockstep",
            mechanism=mech,
            q0=mech.home,
            path=path,
            recording=f"rid-{name}",
        )
        truth = TruthLog(rec, mech, drive_names(mech), plant.servo, period, q0=q[0])
        ctl = ControllerLog(rec, mech.joint_names, drive_names(mech), period)
        a = 0
        for b in cuts:
            truth.send(q[a:b], qd[a:b], None, tau[a:b])
            ctl.send(pos[a:b], qd[a:b], qd[a:b], tau[a:b], tau[a:b])
            a = b
        truth.finish()
        close_recording(rec)
        files[name] = Rrd(path)
    once, batches = files["once"], files["batches"]
    assert once.recordings == [(application_id(sc.name), "rid-once")]
    assert batches.chunks["/joints/hip/position_true"] == 4
    for ent in ("/joints/hip/position_true", "/joints/wrist/velocity_true", "/joints/hip/position"):
        c1, v1 = once.scalars(ent)
        c2, v2 = batches.scalars(ent)
        np.testing.assert_array_equal(c1, c2)
        np.testing.assert_array_equal(v1, v2)
    cyc, val = once.scalars("/joints/hip/position")
    np.testing.assert_array_equal(cyc, np.delete(np.arange(m), 5))
    np.testing.assert_allclose(val, np.delete(pos[:, 2], 5))
    cyc, val = once.scalars("/drives/knee/torque_true")
    np.testing.assert_array_equal(cyc, np.arange(m))
    np.testing.assert_allclose(val, tau[:, mech.actuated.index(mech.joint_names.index("knee"))])
    every = round(0.005 / period)
    assert once.rows["/mechanism/links"] == len(range(0, m, every))
    assert once.timelines["/joints/hip/position_true"] == {SIM_TIME, CYCLE}
    assert once.blueprints == 1


def test_offline_excavator_recording_draws_bucket_and_tip_path(tmp_path: Path) -> None:
    sc = load_scenario(SCENARIOS / "excavator_dig.toml")
    v = sc.variants[0]
    v = dataclasses.replace(v, control=dataclasses.replace(v.control, duration_s=0.1))
    run = run_variant(v)
    tr, law = run.trace, cast(Any, run.law)  # a fuzzy-PID law: it has a reference
    path = tmp_path / "dig.rrd"
    mech = run.plant.mechanism
    rec = open_for_variant(
        v, sc.name, "offline", mechanism=mech, q0=tr.q_true[0], path=path, recording="dig-1"
    )
    record_trace(rec, v, tr, plant=run.plant, law=run.reference)
    close_recording(rec)
    rrd = Rrd(path)
    assert rrd.recordings == [(application_id("excavator_dig"), "dig-1")]
    for ent in ("links", "joints", "bucket", "tip", "tip_trail", "reference_tip"):
        assert rrd.rows[f"/mechanism/{ent}"] == 20, ent  # every 5 ms of 0.1 s
    assert {"/mechanism", "/mechanism/frame", "/mechanism/ground", "/mechanism/tip_path"} <= (
        rrd.static
    )
    # the tip drawn is the model's tip of the true state at that cycle
    exc = mech
    tips = rrd.column("/mechanism/tip", "Points2D:positions")
    cycles = rrd.column("/mechanism/tip", CYCLE)
    k = cycles.index(10)
    np.testing.assert_allclose(tips[k][0], exc.tip_pose(tr.q_true[10])[:2], atol=1e-6)  # type: ignore[attr-defined]
    # the reference the law follows, one per joint and cycle
    cyc, ref = rrd.scalars("/joints/theta1/reference")
    np.testing.assert_allclose(ref, [law.reference(c * v.control.period_s)[0] for c in cyc])
    cyc, comp = rrd.scalars("/timing/compute_us")
    np.testing.assert_allclose(comp, tr.compute_s * 1e6)


# -- bus runs --------------------------------------------------------------------------------------
@pytest.fixture
def bus_run(motor_bus_run: tuple[dict[str, Any], Path]) -> tuple[dict[str, Any], Path]:
    return motor_bus_run


def test_bus_run_recordings_share_one_recording_id(bus_run: Any) -> None:
    _, out = bus_run
    rid = json.loads((out / "run.json").read_text())["recording_id"]
    files = sorted(p.name for p in out.glob("*.rrd"))
    assert files == ["controller.rrd", "emulator.rrd", "offline.rrd"]
    for f in files:
        rrd = Rrd(out / f)
        assert rrd.recordings == [(application_id("motor_step"), rid)], f
        assert rrd.blueprints == 1


def test_each_process_logs_what_only_it_knows(bus_run: Any) -> None:
    report, out = bus_run
    n = report["cycles"]
    emu, ctl = Rrd(out / "emulator.rrd"), Rrd(out / "controller.rrd")
    truth = np.load(out / "truth.npz")
    control = np.load(out / "control.npz")
    # the emulator: the truth (and the safe stop's cycles after the controller's last one)
    cyc, q = emu.scalars("/joints/shaft/position_true")
    np.testing.assert_array_equal(cyc, np.arange(len(truth["t"])))
    np.testing.assert_allclose(q, truth["q"][:, 0])
    _, cur = emu.scalars("/drives/shaft/current")
    np.testing.assert_allclose(cur, truth["current"][:, 0])
    assert emu.rows["/mechanism/links"] == len(range(0, len(truth["t"]), 5))
    assert emu.rows["/bus/load_pct"] >= n
    assert not [e for e in emu.rows if e.startswith("/timing") or e == "/joints/shaft/position"]
    # the controller: measurements, estimates, reference, commands, drive state, timing
    for ent, key in (
        ("/joints/shaft/position", "position"),
        ("/joints/shaft/velocity_kf", "velocity"),
        ("/joints/shaft/velocity_fd", "velocity_fd"),
        ("/drives/shaft/torque_cmd", "torque_cmd"),
        ("/drives/shaft/torque_meas", "torque_meas"),
        ("/drives/shaft/statusword", "statusword"),
    ):
        cyc, val = ctl.scalars(ent)
        np.testing.assert_array_equal(cyc, np.arange(n))
        np.testing.assert_allclose(val, control[key][:, 0], err_msg=ent)
    for name in ("sync_lateness_us", "tpdo_latency_us", "compute_us", "rpdo_latency_us"):
        _, val = ctl.scalars(f"/timing/{name}")
        np.testing.assert_allclose(val, control[name])
    _, ref = ctl.scalars("/joints/shaft/reference")
    assert np.all(ref == 1.0)
    states = ctl.column("/drives/shaft/state", "TextLog:text")
    assert any("OPERATION ENABLED" in s[0] for s in states)
    assert "/joints/shaft/position_true" not in ctl.rows
    for rrd in (emu, ctl):
        assert all(tl == {SIM_TIME, CYCLE} for tl in rrd.timelines.values())
    # the offline run beside it, under /offline
    off = Rrd(out / "offline.rrd")
    assert off.rows["/offline/joints/shaft/position"] == n
    assert not any(e.startswith("/mechanism") for e in off.rows)


def test_the_plan_passes_the_recording_to_both_children_with_a_viewer(tmp_path: Path) -> None:
    rid = "motor_step.fuzzy_pid.lockstep.x"
    plan = RunPlan(SCENARIOS / "motor_step.toml", "fuzzy_pid", "lockstep", "loopback:t", tmp_path)
    assert plan.recording_args("emulator") == []  # --no-recording: nothing to pass
    # no viewer: the controller writes its own part, hil run the emulator's (from its truth)
    plan = dataclasses.replace(plan, recording_id=rid)
    _, emulator, controller = plan.children()
    assert "--rrd" not in emulator.argv
    assert "--recording-id" not in emulator.argv
    assert controller.argv[controller.argv.index("--rrd") + 1] == str(tmp_path / "controller.rrd")
    assert plan.emulator_records is False
    plan = dataclasses.replace(plan, recording_id=rid, viewer_url="rerun+http://127.0.0.1:1/proxy")
    recorder, emulator, controller = plan.children()
    for child, role in ((emulator, "emulator"), (controller, "controller")):
        argv = child.argv
        assert argv[argv.index("--rrd") + 1] == str(tmp_path / f"{role}.rrd")
        assert argv[argv.index("--recording-id") + 1] == rid
        assert argv[argv.index("--viewer") + 1] == "rerun+http://127.0.0.1:1/proxy"
    assert "--rrd" not in recorder.argv
    sup = Supervisor(
        recorder,
        emulator,
        controller,
        run_json=tmp_path / "run.json",
        described=plan.describe(),
        progress_file=tmp_path / ".progress",
    )
    sup.write_run_json(failure=None)
    described = json.loads((tmp_path / "run.json").read_text())
    assert described["recording_id"] == rid
    assert Path(described["scenario_path"]).is_absolute()


@pytest.fixture
def rerun_server(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A headless rerun server on 127.0.0.1 that saves what it receives."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    saved = tmp_path / "live.rrd"
    proc = start_rerun(port, "--save", str(saved))
    try:
        yield f"rerun+http://127.0.0.1:{port}/proxy", saved
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # the wrapper and the binary it started
        proc.wait(10)


def test_live_viewer_gets_the_run_in_batches(
    tmp_path: Path, rerun_server: Any, hil_run: Callable[..., dict[str, Any]]
) -> None:
    url, saved = rerun_server
    out = tmp_path / "run"
    report = hil_run(
        str(SCENARIOS / "motor_step.toml"),
        "--duration",
        "2.0",  # long enough for several 0.25 s batches, however fast lockstep runs
        "--no-offline",
        "--viewer-url",
        url,
        "--out",
        str(out),
    )
    rid = json.loads((out / "run.json").read_text())["recording_id"]
    # the files got the same batches the viewer got: several per entity, every row once
    ctl = Rrd(out / "controller.rrd")
    assert ctl.chunks["/joints/shaft/position"] >= 2
    assert ctl.rows["/joints/shaft/position"] == report["cycles"]
    deadline = time.monotonic() + 10
    while True:  # the server writes as it receives
        try:
            live = Rrd(saved)
            if live.rows.get("/joints/shaft/position") == report["cycles"]:
                break
        except (OSError, ValueError, RuntimeError):
            pass
        assert time.monotonic() < deadline, "the server did not get the whole run"
        time.sleep(0.2)
    assert (application_id("motor_step"), rid) in live.recordings
    assert live.rows["/joints/shaft/position_true"] >= report["cycles"]  # the emulator's part
    assert live.rows["/mechanism/links"] > 0
    # with a viewer the emulator writes emulator.rrd itself; without one hil run writes it from
    # the emulator's truth records: the two hold the same rows, value for value
    own = Rrd(out / "emulator.rrd")
    copy = tmp_path / "from_truth"
    copy.mkdir()
    for name in ("truth.npz", "truth.npz.json"):
        shutil.copy(out / name, copy / name)
    sc = load_scenario(SCENARIOS / "motor_step.toml")
    variant = dataclasses.replace(
        sc.variants[0], control=dataclasses.replace(sc.variants[0].control, duration_s=2.0)
    )
    plant = build_plant(variant.plant)
    assert write_emulator_recording(copy, sc.name, variant, plant, mode="lockstep", rid=rid) is None
    written = Rrd(copy / "emulator.rrd")
    assert written.recordings == own.recordings
    assert written.rows == own.rows
    assert written.static == own.static
    for entity in own.rows:
        if "Scalars:scalars" in own._columns[entity]:
            cyc, val = own.scalars(entity)
            cyc2, val2 = written.scalars(entity)
            np.testing.assert_array_equal(cyc2, cyc, err_msg=entity)
            np.testing.assert_array_equal(val2, val, err_msg=entity)
    assert own.rows["/bus/load_pct"] >= report["cycles"]


def test_the_emulators_recording_from_a_truth_whose_sidecar_does_not_read(
    bus_run: Any, tmp_path: Path
) -> None:
    """A sidecar cut short or malformed costs the recording its bus load, not its rows; no
    truth at all, no file (and nothing said: the run's failure says why)."""
    _, out = bus_run
    rid = json.loads((out / "run.json").read_text())["recording_id"]
    sc = load_scenario(SCENARIOS / "motor_step.toml")
    variant = dataclasses.replace(
        sc.variants[0], control=dataclasses.replace(sc.variants[0].control, duration_s=0.2)
    )
    plant = build_plant(variant.plant)
    truth = np.load(out / "truth.npz")
    for sidecar in ('{"bits": [1, 2], "frames": [1], "bitrate": 1e6, "cycles": 2}', "{not json"):
        copy = tmp_path / f"run{len(sidecar)}"
        copy.mkdir()
        shutil.copy(out / "truth.npz", copy / "truth.npz")
        (copy / "truth.npz.json").write_text(sidecar)
        assert (
            write_emulator_recording(copy, sc.name, variant, plant, mode="lockstep", rid=rid)
            is None
        )
        rrd = Rrd(copy / "emulator.rrd")
        assert rrd.rows["/joints/shaft/position_true"] == len(truth["t"])
        assert "/bus/load_pct" not in rrd.rows
    empty = tmp_path / "empty"
    empty.mkdir()
    assert (
        write_emulator_recording(empty, sc.name, variant, plant, mode="lockstep", rid=rid) is None
    )
    assert not (empty / "emulator.rrd").exists()


def test_a_viewer_that_is_not_there_costs_the_files_nothing(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with socket.socket() as s:  # a port on loopback where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sc = load_scenario(SCENARIOS / "motor_step.toml")
    v = sc.variants[0]
    path = tmp_path / "r.rrd"
    t0 = time.monotonic()
    with caplog.at_level("WARNING", logger="hil.results.rerun_recording"):
        mech = build_plant(v.plant).mechanism
        rec = open_for_variant(
            v,
            sc.name,
            "lockstep",
            mechanism=mech,
            q0=mech.home,
            path=path,
            recording="r",
            viewer_url=f"rerun+http://127.0.0.1:{port}/proxy",
        )
        ctl = ControllerLog(rec, ["shaft"], ["shaft"], 1e-3)
        ctl.send(
            np.zeros((10, 1)),
            np.zeros((10, 1)),
            np.zeros((10, 1)),
            np.ones((10, 1)),
            np.ones((10, 1)),
        )
        close_recording(rec)
    assert time.monotonic() - t0 < 2.0
    assert f"no rerun viewer listens at rerun+http://127.0.0.1:{port}/proxy" in caplog.text
    assert Rrd(path).rows["/drives/shaft/torque_cmd"] == 10
