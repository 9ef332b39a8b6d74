"""The bus: selection of a python-can bus (:mod:`~hil.transport.bus`), the loopback transport (a
python-can interface, :mod:`~hil.transport.loopback`), the bus timing model
(:mod:`~hil.transport.bus_timing`) and the bus load of recorded frames
(:mod:`~hil.transport.bus_load`).

Imports only :mod:`hil.core`; knows no CANopen beyond the SYNC that delimits a cycle.
"""

__all__: list[str] = []
