"""The ground floor: the error tree, the scenario configuration and its validation, the spec.

Imports nothing of the bench; every other package may import it.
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
]
