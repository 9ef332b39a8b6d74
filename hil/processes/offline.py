"""Offline runs (model in the loop): plant, estimator and control law in one process, no bus.

The loop samples the plant exactly as the drives would (encoder increments, torque actual values
in per mille), hands those raw values to the same :class:`~controllers.cycle.ControlCycle` the
controller process uses, and applies the commands for one period (zero-order hold, no transport
delay). Figures (:mod:`hil.results.figures`) are computed from what the controller measured, as
they are for bus runs; the true states are kept beside them for scoring the estimator.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from controllers.build import build_controller, build_estimator
from controllers.cycle import ControlCycle
from hil.core.config import Scenario, Variant
from hil.results.figures import figures, scalings
from hil.results.rundir import SCHEMA_VERSION, Trace
from plant_emulator.build import build_plant, initial_state
from plant_emulator.sensors import encoder_counts, torque_permille

__all__ = ["run_variant", "simulate"]


def run_variant(
    v: Variant, *, pdo_delay: bool = False, compensate: bool = True
) -> tuple[Trace, Any]:
    """Run one variant offline; returns its trace and its controller.

    With ``pdo_delay`` each command acts one period late, as over the bus (synchronous PDOs), and
    the controller predicts over that delay when ``compensate`` (as the controller process does):
    a quick way to see the cost of the bus's timing without the bus.
    """
    plant = build_plant(v.plant)
    x = initial_state(plant, v.plant)
    controller = build_controller(v.controller, plant)
    period = v.control.period_s
    res, nm_per_pm, gear_rated = scalings(plant, v.plant.passive_encoder_cpr)
    estimator = build_estimator(v.estimator, res, period)
    delay = period if (pdo_delay and compensate) else 0.0
    cycle = ControlCycle(controller, estimator, res, nm_per_pm, period, actuation_delay=delay)
    n, n_act, m = plant.n, len(plant.drives), v.control.cycles
    tr = Trace(
        t=np.arange(m) * period,
        q_true=np.empty((m, n)),
        qd_true=np.empty((m, n)),
        q_meas=np.empty((m, n)),
        v_kf=np.empty((m, n)),
        v_fd=np.empty((m, n)),
        tau_cmd=np.empty((m, n_act)),
        tau_meas=np.empty((m, n_act)),
        current=np.empty((m, len(plant.servo))),
        compute_s=np.empty(m),
    )
    u = np.zeros(n_act)
    for k in range(m):
        q, qd, i = plant.split(x)
        counts = encoder_counts(q, res)
        tpm = torque_permille(plant.joint_torque(x, u), np.ones(n_act), gear_rated)
        out = cycle.step(k * period, counts, tpm)
        tr.q_true[k], tr.qd_true[k], tr.current[k] = q, qd, i
        tr.q_meas[k], tr.v_kf[k], tr.v_fd[k] = out.position, out.velocity, out.velocity_fd
        tr.tau_cmd[k], tr.tau_meas[k], tr.compute_s[k] = (
            out.torque,
            out.measured_torque,
            out.compute_s,
        )
        # with pdo_delay the previous cycle's command acts in this period, as over the bus
        x = plant.step(x, u if pdo_delay else out.torque, period)
        u = out.torque
    return tr, controller


def simulate(scenario: Scenario) -> tuple[dict[str, Any], dict[str, Trace]]:
    """Run every variant of ``scenario`` offline; returns the report object and the traces."""
    metrics: list[dict[str, Any]] = []
    estimator: list[dict[str, Any]] = []
    traces: dict[str, Trace] = {}
    variants = []
    for v in scenario.variants:
        t0 = time.perf_counter()
        tr, controller = run_variant(v)
        wall = time.perf_counter() - t0
        m, e = figures(v, tr, controller)
        metrics += m
        estimator += e
        traces[v.name] = tr
        variants.append(
            {
                "name": v.name,
                "labels": dict(v.labels),
                "cycles": len(tr.t),
                "period_s": v.control.period_s,
                "wall_s": wall,
                "realtime_factor": (len(tr.t) * v.control.period_s) / wall if wall > 0 else None,
                "saturated_cycles": controller.saturated_cycles,
                "drives": [type(d).__name__ for d in build_plant(v.plant).drives],
            }
        )
    report = {
        "schema_version": SCHEMA_VERSION,
        "scenario": scenario.name,
        "scenario_path": str(scenario.path),
        "mode": "offline",
        "metrics": metrics,
        "estimator": estimator,
        "variants": variants,
    }
    return report, traces
