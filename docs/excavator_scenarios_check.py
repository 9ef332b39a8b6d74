"""Print the checks of the excavator scenarios that docs/excavator.md quotes beside their figures.

For every variant of ``scenarios/excavator_step.toml`` and ``scenarios/excavator_dig.toml``: the
smallest transmission angle along the motion (the workspace keeps >= 15 deg), the peak motor
currents, the share of cycles the fuzzy-PID spends in its PID mode; the Ziegler-Nichols gains of
the ``pid_zn`` variant; and the figures again with the bus's one-period actuation delay (the
command computed from the samples of SYNC k acts from SYNC k+1), with and without the position
prediction of :class:`controllers.cycle.ControlCycle`.

Run from anywhere: ``python docs/excavator_scenarios_check.py`` (about a minute).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, cast

import numpy as np

from hil.core.config import Variant, load_scenario
from hil.processes.offline import OfflineRun, run_variant
from hil.results.figures import figures
from plant_emulator.mechanisms import Excavator

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def run_delayed(v: Variant, compensate: bool) -> OfflineRun:
    """``hil.processes.offline.run_variant`` with each command acting one period late."""
    return run_variant(v, pdo_delay=True, compensate=compensate)


def _brief(rec: dict[str, Any]) -> str:
    if rec["kind"] == "step":
        st = rec["settling_time_s"]
        settling = "-" if st is None else f"{st:.3f} s"
        return (
            f"{rec['joint']}: overshoot {rec['overshoot_pct']:.2f} %, settling {settling}, "
            f"ss error {rec['steady_state_error_pct']:.3f} %"
        )
    return (
        f"tip RMS {rec['rms_error_m'] * 1e3:.2f} mm, max {rec['max_error_m'] * 1e3:.2f} mm, "
        f"angle RMS {math.degrees(rec['rms_angle_error_rad']):.2f} deg, "
        f"max {math.degrees(rec['max_angle_error_rad']):.2f} deg"
    )


def main() -> None:
    exc = Excavator()
    for name in ("excavator_step", "excavator_dig"):
        print(f"== {name}")
        for v in load_scenario(SCENARIOS / f"{name}.toml").variants:
            run = run_variant(v)
            tr, c = run.trace, cast(Any, run.law)
            ta = np.degrees([exc.transmission_angles(q).min() for q in tr.q_true])
            r = np.array([c.reference(t) for t in tr.t])
            e0 = np.array([p.e0 for p in c.fuzzy_params])
            in_pid = np.mean(np.abs(tr.q_meas - r) <= e0, axis=0)
            print(
                f"{v.name}: smallest transmission angle {ta.min():.1f} deg, peak currents "
                f"{np.round(np.abs(tr.current).max(axis=0), 2)} A, share of cycles with |e| <= e0 "
                f"{np.round(in_pid, 2)}"
            )
            if getattr(c, "zn", None):
                for j, (ug, p) in enumerate(zip(c.zn, c.pids, strict=True)):
                    print(
                        f"   Z-N joint {j}: Ku {ug.Ku:.1f} A/rad, Tu {ug.Tu * 1e3:.1f} ms -> "
                        f"kp {p.kp:.1f}, ki {p.ki:.0f}, kd {p.kd:.2f}"
                    )
            for compensate in (True, False):
                d = run_delayed(v, compensate)
                what = "predicted" if compensate else "not predicted"
                for rec in figures(v, d.trace, d.plant, d.reference)[0]:
                    print(f"   one-period delay, {what}: {_brief(rec)}")


if __name__ == "__main__":
    main()
