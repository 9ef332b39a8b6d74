"""The controller contract: typed joint states in, typed joint commands out, never the bus.

A control law is written as a subclass of :class:`Controller` and overrides :meth:`_compute`.
The public :meth:`Controller.step` (template method) does the bookkeeping every law needs: it checks
nothing in the hot loop (shapes are fixed at construction), saturates the commands to the drives'
torque limits and counts how often they saturate. The same class runs offline (``hil simulate``),
in the controller process over the bus (``hil run``/``hil control``) and against physical drives:
what a law may know of the plant is in :class:`PlantInfo`, and all of it can be read from a real
CiA 402 drive (rated torque and current 0x6076/0x6075, gear ratio 0x6091, encoder resolution
0x608F, max torque 0x6072).

A user controller is any importable subclass, named in a scenario as
``controller = "package.module:ClassName"`` (see :func:`load_controller_class`).
"""

from __future__ import annotations

import importlib
import importlib.util
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hil.core.errors import ConfigError
from plant_emulator.mechanisms.base import FloatArray

__all__ = [
    "Commands",
    "Controller",
    "JointStates",
    "PlantInfo",
    "ReferenceFunction",
    "Regulating",
    "TipPath",
    "Tracking",
    "all_finite",
    "any_nan",
    "load_controller_class",
    "wrap_angle",
]


def any_nan(a: FloatArray) -> bool:
    """Whether the float array ``a`` holds a NaN, as ``np.isnan(a).any()`` says, on its
    Python floats: on a joint vector that costs a quarter (numpy's reduction dispatch: 2.5
    against 0.55 µs, timeit), and the control cycle asks it of every sample."""
    return any(map(math.isnan, a.ravel().tolist()))


def all_finite(a: FloatArray) -> bool:
    """Whether every element of the float array ``a`` is finite, as ``np.isfinite(a).all()``
    says (see :func:`any_nan`)."""
    return all(map(math.isfinite, a.ravel().tolist()))


def wrap_angle(a: FloatArray | float) -> Any:
    """Wrap angles (rad) into ``[-π, π)``; used for every angle error."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


class ReferenceFunction(Protocol):
    """``r(t)``: the target (rad) of each controlled joint at time ``t`` (s), shape ``(k,)``.

    :class:`controllers.reference.Reference` is one; it also evaluates all times at once
    (``series(t)``, shape ``(len(t), k)``), which the recordings and plots use where offered.
    """

    def __call__(self, t: float) -> FloatArray: ...


@runtime_checkable
class Tracking(Protocol):
    """A law that follows a reference: ``reference`` for the coordinates ``joints`` (indices
    into :attr:`PlantInfo.joint_names`; a law without ``joints`` controls the actuated ones)."""

    reference: ReferenceFunction


@runtime_checkable
class Regulating(Protocol):
    """A law that holds an equilibrium ``q_eq`` (rad, every coordinate), reached through wrapped
    angle errors (``q_eq`` and ``q_eq ± 2π`` are the same target), as the LQR does."""

    q_eq: FloatArray


@runtime_checkable
class TipPath(Protocol):
    """A reference given in task space: the tool tip's pose ``(x, y, ψ)`` (m, m, rad) at times
    ``t`` (s), shape ``(len(t), 3)``, defined between the first and last ``waypoint_times``."""

    waypoint_times: FloatArray

    def pose(self, t: FloatArray) -> FloatArray: ...


@dataclass(frozen=True)
class PlantInfo:
    """What a controller may know about the plant it drives.

    Attributes
    ----------
    joint_names : tuple of str
        All measured coordinates, in order (actuated and passive).
    actuated : tuple of int
        Indices (into ``joint_names``) of the driven coordinates, in command order.
    torque_limit : ndarray, shape (n_act,)
        Largest joint torque each drive delivers (N·m).
    torque_per_amp : ndarray, shape (n_act,)
        Joint torque per ampere of motor current, ``N·K_T`` (N·m/A); from 0x6076/0x6075 and 0x6091.
    """

    joint_names: tuple[str, ...]
    actuated: tuple[int, ...]
    torque_limit: FloatArray
    torque_per_amp: FloatArray

    @property
    def n(self) -> int:
        return len(self.joint_names)

    @property
    def n_act(self) -> int:
        return len(self.actuated)

    def index(self, joint: str) -> int:
        """Index of a joint by name; :class:`ConfigError` naming the known joints otherwise."""
        try:
            return self.joint_names.index(joint)
        except ValueError:
            raise ConfigError(
                f"unknown joint {joint!r}; this plant has {', '.join(self.joint_names)}"
            ) from None


@dataclass(frozen=True)
class JointStates:
    """What the controller knows at one control cycle.

    Attributes
    ----------
    t : float
        Time since the first control cycle (s).
    position : ndarray, shape (n,)
        Measured positions (rad), quantised by the encoders.
    velocity : ndarray, shape (n,)
        Estimated velocities (rad/s), from the velocity estimator.
    torque : ndarray, shape (n_act,)
        Measured joint torques (N·m), from each drive's torque actual value; for a drive whose
        sample did not come this cycle, its last measured one (0 before the first).
    disturbance : ndarray, shape (n,), optional
        The estimator's acceleration bias (rad/s²): what the design model's accelerations miss,
        a disturbance estimate (zeros for the constant-velocity estimator; None where no
        estimator ran).
    """

    t: float
    position: FloatArray
    velocity: FloatArray
    torque: FloatArray
    disturbance: FloatArray | None = None


@dataclass(frozen=True)
class Commands:
    """Joint torque commands (N·m), one per actuated coordinate, and the law's own signals."""

    torque: FloatArray
    signals: Mapping[str, float] = field(default_factory=dict)


class Controller(ABC):
    """Base of every control law.

    Parameters
    ----------
    plant : PlantInfo
        What the law may know of the plant.
    **params
        Law-specific parameters (from the scenario's ``[controller.params]`` table).

    Subclasses override :meth:`_compute` (and :meth:`reset` if they keep state). A law that
    follows a reference exposes it as :class:`Tracking` says (``self.reference``, a
    :class:`controllers.reference.Reference`, one value per controlled joint, and ``self.joints``
    the indices it controls); a regulator its equilibrium as :class:`Regulating` says
    (``self.q_eq``). The run records what the law followed beside its records, and the figures
    of the run are computed against it.
    """

    #: short name used in reports (``fuzzy_pid``, ``lqr``, ...)
    name: str = "controller"
    #: the coordinates a tracking law controls (indices into ``plant.joint_names``), one per
    #: value of its reference; None: the actuated ones (:attr:`PlantInfo.actuated`)
    joints: Sequence[int] | None = None

    def __init__(self, plant: PlantInfo, **params: Any) -> None:
        if params:
            raise ConfigError(  # the keys under controller.params (build_controller's prefix)
                f"{', '.join(sorted(params))}: unknown parameter(s) of {type(self).__name__}"
            )
        self.plant = plant
        self.saturated_cycles = 0
        self.cycles = 0

    def reset(self, states: JointStates) -> None:  # noqa: B027 - optional hook
        """Called once before the first cycle with the first measured states."""

    @abstractmethod
    def _compute(self, states: JointStates, dt: float) -> Commands:
        """The control law: joint torque commands (N·m) for these states; ``dt`` the measured
        period since the previous cycle (s)."""

    def step(self, states: JointStates, dt: float) -> Commands:
        """One control cycle: the law, then saturation to the drives' limits and bookkeeping."""
        cmd = self._compute(states, dt)
        lim = self.plant.torque_limit
        tau = np.minimum(np.maximum(cmd.torque, -lim), lim)  # np.clip costs 4x more here
        self.cycles += 1
        raw = cmd.torque
        # as Python floats where the law gave float64 of tau's shape: 0.25 µs against 1.8 for
        # np.any(tau != raw); a NaN is unequal in both (each tolist() makes its own float
        # objects, and a list compares its items by ==, after identity)
        if (
            tau.tolist() != raw.tolist()
            if isinstance(raw, np.ndarray) and raw.shape == tau.shape and raw.dtype == np.float64
            else bool(np.any(tau != raw))
        ):
            self.saturated_cycles += 1
            return Commands(tau, cmd.signals)
        return cmd


def load_controller_class(
    spec: str, *, where: str = "controller", base_dir: Path | None = None
) -> type[Controller]:
    """Import ``"package.module:ClassName"`` (or ``"path/to/file.py:ClassName"``, relative to
    ``base_dir``, the scenario's folder) and check it is a :class:`Controller` subclass.

    Raises
    ------
    ConfigError
        Naming ``where`` (the scenario key) and what is wrong with ``spec``.
    """
    module_name, sep, attr = spec.rpartition(":")
    if not sep or not module_name or not attr:
        raise ConfigError(f"{where}: {spec!r} must have the form 'package.module:ClassName'")
    if module_name.endswith(".py"):
        path = Path(module_name)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        if not path.is_file():
            raise ConfigError(f"{where}: controller file {str(path)!r} not found")
        mod_spec = importlib.util.spec_from_file_location(f"hil_user_{path.stem}", path)
        if mod_spec is None or mod_spec.loader is None:
            raise ConfigError(f"{where}: cannot load {str(path)!r} as a Python module")
        module = importlib.util.module_from_spec(mod_spec)
        try:
            mod_spec.loader.exec_module(module)
        except Exception as err:
            raise ConfigError(
                f"{where}: {str(path)!r} failed to import: {type(err).__name__}: {err}"
            ) from err
    else:
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:
            raise ConfigError(f"{where}: cannot import module {module_name!r}: {err}") from err
    cls = getattr(module, attr, None)
    if cls is None:
        raise ConfigError(f"{where}: module {module_name!r} has no attribute {attr!r}")
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ConfigError(f"{where}: {spec!r} is not a subclass of controllers.base.Controller")
    return cls
