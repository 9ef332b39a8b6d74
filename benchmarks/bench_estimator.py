"""Cost of one estimator update (predict + correct) per shipped plant: the constant-velocity filter
(today's default before issue 14, ``backend = "fast"``) beside the torque-input filter (the
default now: constant-gain form, ``"fast"``) and both in filterpy (``"filterpy"``, the
references). The torque-input filters use the scenario's design model with its
``model_every``. Prints the median µs per update of 5 repeats, side by side; target (issue 14):
the torque-input fast filter costs no more than the constant-velocity one for the motor and the
gymnast, and at most 50 µs for the excavator.

    python benchmarks/bench_estimator.py
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np

from controllers.build import build_estimator
from controllers.estimator import VelocityEstimator
from hil.core.config import default_scenario_path, load_scenario
from hil.results.figures import scalings
from plant_emulator.build import build_plant, initial_state

SCENARIOS = ("motor_step", "gymnast_case1", "excavator_dig")
ROWS = (
    ("constant_velocity", "fast"),
    ("torque_input", "fast"),
    ("constant_velocity", "filterpy"),
    ("torque_input", "filterpy"),
)


def per_update_us(est: VelocityEstimator, z: np.ndarray, tau: np.ndarray, n: int) -> float:
    dt = est.period
    t = time.perf_counter()
    for _ in range(n):
        est.update(z, tau, dt)
    return (time.perf_counter() - t) / n * 1e6


def main() -> None:
    for name in SCENARIOS:
        v = load_scenario(default_scenario_path(name)).variants[-1]
        plant = build_plant(v.plant)
        res, _, _ = scalings(plant, v.plant.passive_encoder_cpr)
        z = initial_state(plant, v.plant)[: plant.n]
        tau = np.full(len(plant.drives), 0.5)
        results: dict[tuple[str, str], list[float]] = {r: [] for r in ROWS}
        for _ in range(5):
            for model, backend in ROWS:
                cfg = dataclasses.replace(v.estimator, model=model, backend=backend)
                est = build_estimator(cfg, res, v.control.period_s, plant)
                est.reset(z)
                est.start(z, z, v.control.period_s)
                results[(model, backend)].append(per_update_us(est, z, tau, 2000))
        base = statistics.median(results[("constant_velocity", "fast")])
        print(f"{name} ({plant.n} joints, model_every = {v.estimator.model_every}):")
        for (model, backend), r in results.items():
            m = statistics.median(r)
            print(
                f"  {model:18s} {backend:9s} median {m:6.1f} us per update "
                f"({m / base:4.2f} x constant_velocity fast)"
            )


if __name__ == "__main__":
    main()
