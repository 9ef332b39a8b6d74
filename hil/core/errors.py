"""One error tree for the whole bench.

Every error the bench raises on purpose derives from :class:`HilError`; each leaf also derives
from the builtin exception a caller would expect (``ConfigError`` is a ``ValueError``,
``BusTimeoutError`` a ``TimeoutError``), so ``except ValueError`` keeps working for code that
does not know the bench.
Foreign errors are wrapped with ``raise ... from err`` so that the original traceback survives.
"""

from __future__ import annotations

__all__ = [
    "BusError",
    "BusTimeoutError",
    "ConfigError",
    "ControlError",
    "HilError",
    "ModelError",
    "ProtocolError",
    "SingularityError",
]


class HilError(Exception):
    """Root of every error the bench raises on purpose."""


class ConfigError(HilError, ValueError):
    """A scenario, a parameter or a command-line value is wrong.

    The message names the culprit: the file, the key (dotted path) and what is allowed.
    """


class ModelError(HilError, ValueError):
    """A physical model was given a state or parameter it cannot work with."""


class SingularityError(ModelError):
    """A mechanism configuration cannot be assembled or lies too close to a singularity."""


class ControlError(HilError, ArithmeticError):
    """The control law gave a command no drive can take (not finite: the loop diverged)."""


class BusError(HilError, OSError):
    """The CAN bus could not be opened, or a frame could not be sent or received."""


class BusTimeoutError(BusError, TimeoutError):
    """An expected frame did not arrive in time."""


class ProtocolError(HilError, ValueError):
    """A frame or an object dictionary access broke the CANopen protocol."""
