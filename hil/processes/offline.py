"""Offline runs (model in the loop): plant, estimator and control law in one process, no bus.

The loop samples the plant exactly as the drives would (encoder increments, torque actual values
in per mille), hands those raw values to the same :class:`~controllers.cycle.ControlCycle` the
controller process uses, and applies the commands for one period (zero-order hold, no transport
delay). Figures (:mod:`hil.results.figures`) are computed from what the controller measured, as
they are for bus runs; the true states are kept beside them for scoring the estimator.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.base import Controller
from controllers.build import build_controller, build_estimator
from controllers.cycle import ControlCycle
from hil.core.config import Scenario, Variant
from hil.results.figures import figures, scalings
from hil.results.offline_report import VariantRun
from hil.results.references import LawReference
from hil.results.rundir import SCHEMA_VERSION, Trace
from plant_emulator.build import build_plant, initial_state
from plant_emulator.plant import CoupledPlant
from plant_emulator.sensors import encoder_counts, torque_permille

__all__ = ["OfflineRun", "run_variant", "simulate"]


@dataclass(frozen=True)
class OfflineRun(VariantRun):
    """One variant run offline: the plant and the law built for it, its trace, and what the law
    followed (sampled at the trace's times), for the figures, recordings and plots."""

    reference: LawReference
    variant: Variant
    law: Controller


def run_variant(
    v: Variant,
    *,
    plant: CoupledPlant | None = None,
    pdo_delay: bool = False,
    compensate: bool = True,
) -> OfflineRun:
    """Run one variant offline, on ``plant`` (its plant model, built from the variant if not
    given).

    With ``pdo_delay`` each command acts one period late, as over the bus (synchronous PDOs), and
    the controller predicts over that delay when ``compensate`` (as the controller process does):
    a quick way to see the cost of the bus's timing without the bus.
    """
    plant = build_plant(v.plant) if plant is None else plant
    x = initial_state(plant, v.plant)
    # the controller's side (law design, estimator) uses the design model, never the plant's state
    design = plant if v.design is None else build_plant(v.design)
    controller = build_controller(v.controller, design)
    period = v.control.period_s
    res, nm_per_pm, gear_rated = scalings(plant, v.plant.passive_encoder_cpr)
    estimator = build_estimator(v.estimator, res, period, design)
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
        nis=np.full((m, n), np.nan),
    )
    u = np.zeros(n_act)
    for k in range(m):
        q, qd, i = plant.split(x)
        counts = encoder_counts(q, res)
        tpm = torque_permille(plant.joint_torque(x, u), np.ones(n_act), gear_rated)
        out = cycle.step(k * period, counts, tpm)
        tr.q_true[k], tr.qd_true[k], tr.current[k] = q, qd, i
        tr.q_meas[k], tr.v_kf[k], tr.v_fd[k] = out.position, out.velocity, out.velocity_fd
        if out.nis is not None:
            tr.nis[k] = out.nis
        tr.tau_cmd[k], tr.tau_meas[k], tr.compute_s[k] = (
            out.torque,
            out.measured_torque,
            out.compute_s,
        )
        # with pdo_delay the previous cycle's command acts in this period, as over the bus
        x = plant.step(x, u if pdo_delay else out.torque, period)
        u = out.torque
    return OfflineRun(
        plant=plant,
        trace=tr,
        reference=LawReference.of(controller, tr.t),
        variant=v,
        law=controller,
    )


def simulate(
    scenario: Scenario, *, plants: Mapping[str, CoupledPlant] | None = None
) -> tuple[dict[str, Any], dict[str, OfflineRun]]:
    """Run every variant of ``scenario`` offline (on ``plants[variant]`` where given, else on a
    plant built for it); returns the report object and the runs."""
    metrics: list[dict[str, Any]] = []
    estimator: list[dict[str, Any]] = []
    runs: dict[str, OfflineRun] = {}
    variants = []
    for v in scenario.variants:
        t0 = time.perf_counter()
        run = run_variant(v, plant=(plants or {}).get(v.name))
        wall = time.perf_counter() - t0
        tr, controller = run.trace, run.law
        m, e = figures(v, tr, run.plant, run.reference)
        metrics += m
        estimator += e
        runs[v.name] = run
        variants.append(
            {
                "name": v.name,
                "labels": dict(v.labels),
                "cycles": len(tr.t),
                "period_s": v.control.period_s,
                "wall_s": wall,
                "realtime_factor": (len(tr.t) * v.control.period_s) / wall if wall > 0 else None,
                "saturated_cycles": controller.saturated_cycles,
                "drives": [type(d).__name__ for d in run.plant.drives],
                "design_keys": list(v.design_keys),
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
    return report, runs
