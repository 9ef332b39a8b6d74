"""Control laws (LQR, PID, fuzzy-PID dual mode), the velocity estimator and the control cycle.

Typed joint states in, joint torques out; they never see the bus. They may use the pure models of
``plant_emulator`` as design models. The process that runs them on the bus is
:mod:`hil.processes.controller`.
"""

__all__: list[str] = []
