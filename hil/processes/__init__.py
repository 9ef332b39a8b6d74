"""The OS processes of a bus run and what they share.

:mod:`~hil.processes.emulator` (the emulated nodes on the bus, driven by SYNC),
:mod:`~hil.processes.controller` (the CANopen master: read, update, write, record),
:mod:`~hil.processes.frames_recorder` (every frame into the frames log),
:mod:`~hil.processes.supervisor` (starts, watches and stops the three), the clocks
(:mod:`~hil.processes.clock`), the offline run (:mod:`~hil.processes.offline`) and the bus plan
(:mod:`~hil.processes.bus_plan`: node ids, PDO set, heartbeats) that the emulator, the controller
and ``hil check`` share. May import every floor below; the emulator and the controller never
import each other.
"""

__all__: list[str] = []
