"""What one emulated period costs: the physics of each plant, and a whole lockstep SYNC cycle.

Run: ``.venv/bin/python benchmarks/bench_emulator.py`` (about 10 s). Prints, per plant, the median
wall time of one RK4 physics period at the scenario's rate (``CoupledPlant.step`` in sub-steps of
``plant.max_step``) and of one lockstep SYNC cycle of the emulator (physics, the drives' and
encoders' SYNC processing, the TPDOs built and sent; on python-can's in-process ``virtual`` bus,
so no transport cost), as a fraction of the period: the share of real time a realtime emulator
spends before it can serve the bus.
"""

from __future__ import annotations

import statistics
import timeit
from pathlib import Path

import can
import numpy as np

from drives.trace import parse_frame
from hil.core.config import load_scenario
from hil.processes.emulator import Emulator
from hil.testing import released_lockstep_emulator
from plant_emulator.build import build_plant, initial_state

REPO = Path(__file__).resolve().parent.parent
PLANTS = {
    "shaft (motor_step)": REPO / "scenarios" / "motor_step.toml",
    "gymnast (gymnast_case1, ideal)": REPO / "scenarios" / "gymnast_case1.toml",
    "excavator (3 servo drives)": REPO / "scenarios" / "excavator_step.toml",
}
NUMBER = 50
REPEAT = 9


def median_s(func: object) -> float:
    times = timeit.Timer(func).repeat(repeat=REPEAT, number=NUMBER)  # type: ignore[arg-type]
    return statistics.median(times) / NUMBER


def main() -> None:
    print(f"{'plant':34} {'physics/period':>16} {'SYNC cycle':>12} {'of the period':>14}")
    for name, path in PLANTS.items():
        variant = load_scenario(path).variants[0]
        period = variant.control.period_s
        plant = build_plant(variant.plant)
        x0 = initial_state(plant, variant.plant)
        u = np.zeros(len(plant.drives))
        physics = median_s(lambda plant=plant, x0=x0, u=u, period=period: plant.step(x0, u, period))

        emu, master = released_lockstep_emulator(variant)  # the next SYNC releases the plant
        sync = parse_frame("080#")

        def cycle(
            emu: Emulator = emu, master: can.BusABC = master, sync: can.Message = sync
        ) -> None:
            emu.serve(sync)
            while master.recv(0.0) is not None:
                pass

        per_cycle = median_s(cycle)
        assert emu.released
        print(
            f"{name:34} {physics * 1e6:13.0f} us {per_cycle * 1e6:9.0f} us "
            f"{per_cycle / period:13.0%}"
        )
        emu.bus.shutdown()
        master.shutdown()


if __name__ == "__main__":
    main()
