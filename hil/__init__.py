"""The CAN HIL bench, in floors that import one way (checked by import-linter in CI):

- :mod:`hil.commands` and :mod:`hil.cli`: the ``hil`` command line;
- :mod:`hil.processes`: emulator, controller, recorder, supervisor, clocks, the offline run;
- :mod:`hil.results`: the run directory, figures, recordings, plots, report;
- ``controllers`` (laws, estimator, the control cycle);
- ``plant_emulator`` (physics), ``drives`` (the CANopen protocol), :mod:`hil.transport` (the bus);
- :mod:`hil.core`: errors, configuration, specification.

This module imports only :mod:`hil.core` (its errors, re-exported here).

It also pins the BLAS kernel on x86-64 (``OPENBLAS_CORETYPE=Haswell``, unless the environment
sets it), before anything of the bench loads numpy: numpy's and scipy's OpenBLAS pick their
kernels by the host's CPU, and the kernels round differently, so the same lockstep run settled
0.009 s apart on two kinds of host (the gymnast's Case 1, paper 001's K: 3.486 s with the Haswell
kernels, 3.477 s with Prescott's). Pinned, a run's figures are the same on any x86-64 host with
AVX2 (every x86-64 CI runner), which the README's figures and the golden runs rely on. A program
that loads numpy before it imports ``hil`` keeps its host's kernels.
"""

import os as _os
import platform as _platform

if _platform.machine().lower() in ("x86_64", "amd64"):
    _os.environ.setdefault("OPENBLAS_CORETYPE", "Haswell")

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
