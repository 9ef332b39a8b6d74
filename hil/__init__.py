"""The CAN HIL bench, in floors that import one way (checked by import-linter in CI):

- :mod:`hil.commands` and :mod:`hil.cli`: the ``hil`` command line;
- :mod:`hil.processes`: emulator, controller, recorder, supervisor, clocks, the offline run;
- :mod:`hil.results`: the run directory, figures, recordings, plots, report;
- ``controllers`` (laws, estimator, the control cycle);
- ``plant_emulator`` (physics), ``drives`` (the CANopen protocol), :mod:`hil.transport` (the bus);
- :mod:`hil.core`: errors, configuration, specification.

This module imports only :mod:`hil.core` (its errors, re-exported here).
"""

from hil.core.errors import (
    BusError,
    BusTimeoutError,
    ConfigError,
    HilError,
    ModelError,
    ProtocolError,
    SingularityError,
)

__all__ = [
    "BusError",
    "BusTimeoutError",
    "ConfigError",
    "HilError",
    "ModelError",
    "ProtocolError",
    "SingularityError",
    "__version__",
]

__version__ = "0.1.0"
