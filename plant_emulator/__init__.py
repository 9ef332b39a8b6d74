"""Physics of the plants: the servo motor and drive (paper 000), the mechanisms, the coupled plant
and its integrator. Pure functions of arrays, SI units and rad; no bus, clock or recording.

Imports only :mod:`hil.core`; the emulator process that puts these models on the bus is
:mod:`hil.processes.emulator`.
"""

__all__: list[str] = []
