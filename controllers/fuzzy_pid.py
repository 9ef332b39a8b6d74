"""Fuzzy-PID dual-mode controller (paper 000, Sec. 2–3, Table 1).

Conventions chosen where the paper is silent or unclear (all configurable):

- **Error sign.** ``e = y − r`` (measured minus reference). Table 1 gives ``u = PB`` for
  ``e = NB, ec = NB``; with ``e = y − r`` a large negative error (output far below the reference)
  then drives the output up: negative feedback. (With ``e = r − y`` the table would be positive
  feedback.)
- **ec** is the rate of change of the error, ``de/dt`` in units of ``e`` per second, from the
  sampled error (``ec_mode = "derivative"``); ``"difference"`` uses ``Δe`` per sample instead.
- **Universes.** ``Ke·e``, ``Kec·ec`` are mapped linearly from their universes (``e_universe``,
  ``ec_universe``, in the units of ``e`` and ``ec`` after the scaling factor; asymmetric
  universes such as the paper's ``[-15, 6]`` are allowed) onto the label axis ``[-3, 3]``, where
  the seven labels NB..PB sit at −3..3 with triangular memberships of half-width 1 and shoulders
  (inputs beyond the universe saturate at NB or PB). The defuzzified label value ``v ∈ [-3, 3]``
  is mapped linearly onto ``u_universe`` and multiplied by ``Ku``.
- **Inference.** Mamdani min for the rule strength, weighted average of the consequents' centres
  (centroid of singletons) for defuzzification.
- **Output.** ``output = "absolute"``: the controller's command is ``Ku·u``; ``"increment"``: the
  command changes by ``Ku·u`` every ``increment_period`` seconds (the paper's wording "u is the
  control change"), i.e. integrated at rate ``Ku·u/increment_period``.
- **Dual mode.** Fuzzy while ``|e| > e0``, PID otherwise, switching without a bump
  (``transfer``): ``"decay"`` (default) carries the difference between the last fuzzy output and
  the PID's first output over as an offset that decays with time constant ``transfer_tau``;
  ``"integrator"`` preloads the PID integrator with it instead (the textbook scheme; it keeps the
  difference until the integral unwinds, which costs overshoot when the fuzzy surface and the PID
  disagree on the derivative action); ``"none"`` switches hard.

- **Per joint.** Every entry of the ``fuzzy`` and ``pid`` tables is either one value for all
  controlled joints or a list with one value per joint (for a universe: one ``[lo, hi]`` pair, or
  a list of pairs), so joints with different loads get their own universes and gains.

Defaults: Ke = 1, Kec = 0.1, Ku = 0.4, e0 = 0.3 (the paper's); the universes and PID gains are
this bench's tuning for paper 000's motor step (README: the offline figures beside the paper's).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from controllers.base import Commands, Controller, JointStates, PlantInfo
from controllers.pid import PID, joint_tf, ultimate_gain, ziegler_nichols
from controllers.reference import Reference, make_reference
from hil.core.errors import ConfigError
from plant_emulator.mechanisms.base import FloatArray
from plant_emulator.plant import CoupledPlant

__all__ = [
    "LABELS",
    "RULES",
    "FuzzyPIDController",
    "FuzzyParams",
    "fuzzy_inference",
    "memberships",
    "per_joint",
]

LABELS: tuple[str, ...] = ("NB", "NM", "NS", "Z", "PS", "PM", "PB")

#: Paper 000, Table 1: rows e from NB to PB, columns ec from NB to PB; "Z" is zero.
RULES: tuple[tuple[str, ...], ...] = (
    ("PB", "PB", "PB", "PB", "PM", "PS", "Z"),
    ("PB", "PB", "PM", "PM", "PS", "Z", "Z"),
    ("PB", "PM", "PM", "PS", "Z", "Z", "NS"),
    ("PM", "PS", "PS", "Z", "NS", "NS", "NM"),
    ("PS", "Z", "Z", "NS", "NM", "NM", "NB"),
    ("Z", "Z", "NS", "NM", "NM", "NB", "NB"),
    ("Z", "NS", "NM", "NB", "NB", "NB", "NB"),
)

_CENTRES = np.arange(-3.0, 4.0)
_RULE_VALUES = np.array([[LABELS.index(c) - 3.0 for c in row] for row in RULES])


def memberships(x: float) -> FloatArray:
    """Membership of ``x`` (on the label axis, clipped to ``[-3, 3]``) in NB..PB, shape (7,).

    Triangles of half-width 1 centred on −3..3; they sum to 1 everywhere.
    """
    x = min(max(x, -3.0), 3.0)
    return np.maximum(0.0, 1.0 - np.abs(x - _CENTRES))


def fuzzy_inference(E: float, EC: float) -> float:
    """Table 1 inference on the label axis: min rule strength, weighted average of centres.

    Parameters
    ----------
    E, EC : float
        Error and error change mapped onto the label axis ``[-3, 3]``.

    Returns
    -------
    float
        Defuzzified output on the label axis, in ``[-3, 3]``.
    """
    w = np.minimum.outer(memberships(E), memberships(EC))
    return float((w * _RULE_VALUES).sum() / w.sum())


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _rate(change: float, dt: float) -> float:
    """``change / dt`` (per s): Python's division, and numpy's where ``dt`` is 0 (inf or NaN, with
    numpy's warning, as the law gave when it computed on arrays: a clock that did not move must
    not raise in the loop)."""
    return change / dt if dt else float(np.float64(change) / dt)


def _to_axis(x: float, lo: float, hi: float) -> float:
    return (2.0 * x - (lo + hi)) / (hi - lo) * 3.0


@dataclass(frozen=True)
class FuzzyParams:
    """Parameters of the fuzzy part (see the module docstring for their meaning)."""

    Ke: float = 1.0
    Kec: float = 0.1
    Ku: float = 0.4
    e0: float = 0.3
    e_universe: tuple[float, float] = (-1.09, 1.09)
    ec_universe: tuple[float, float] = (-6.85, 6.85)
    u_universe: tuple[float, float] = (-69.7, 69.7)
    ec_mode: Literal["derivative", "difference"] = "derivative"
    output: Literal["absolute", "increment"] = "absolute"
    increment_period: float = 1e-3
    transfer: Literal["decay", "integrator", "none"] = "decay"
    transfer_tau: float = 5e-3

    def __post_init__(self) -> None:
        # messages name the key under controller.params (build_controller adds the prefix)
        for name in ("Ke", "Kec", "Ku", "increment_period", "transfer_tau"):
            v = getattr(self, name)
            if not (_is_number(v) and math.isfinite(v) and v > 0):
                raise ConfigError(f"fuzzy.{name} (={v!r}) must be a finite number > 0")
        if not (_is_number(self.e0) and math.isfinite(self.e0) and self.e0 >= 0):
            raise ConfigError(f"fuzzy.e0 (={self.e0!r}) must be a finite number >= 0")
        for name in ("e_universe", "ec_universe", "u_universe"):
            pair = getattr(self, name)
            ok = isinstance(pair, (list, tuple)) and len(pair) == 2 and all(map(_is_number, pair))
            if not (ok and math.isfinite(pair[0]) and math.isfinite(pair[1])):
                raise ConfigError(f"fuzzy.{name} (={pair!r}) must be a pair of numbers [lo, hi]")
            lo, hi = pair
            if not lo < 0 < hi:
                raise ConfigError(f"fuzzy.{name} (={[lo, hi]!r}) must satisfy lo < 0 < hi")
            object.__setattr__(self, name, (float(lo), float(hi)))
        if self.ec_mode not in ("derivative", "difference"):
            raise ConfigError(
                f"fuzzy.ec_mode (={self.ec_mode!r}) must be 'derivative' or 'difference'"
            )
        if self.transfer not in ("decay", "integrator", "none"):
            raise ConfigError(
                f"fuzzy.transfer (={self.transfer!r}) must be 'decay', 'integrator' or 'none'"
            )
        if self.output not in ("absolute", "increment"):
            raise ConfigError(f"fuzzy.output (={self.output!r}) must be 'absolute' or 'increment'")

    def fuzzy_u(self, e: float, ec: float) -> float:
        """Fuzzy output ``Ku·u`` for error ``e`` and error change ``ec`` (not integrated)."""
        E = _to_axis(self.Ke * e, *self.e_universe)
        EC = _to_axis(self.Kec * ec, *self.ec_universe)
        v = fuzzy_inference(E, EC)
        lo, hi = self.u_universe
        u = (v + 3.0) / 6.0 * (hi - lo) + lo
        return self.Ku * u


#: FuzzyParams fields whose one value is a (lo, hi) pair
_PAIR_FIELDS = frozenset({"e_universe", "ec_universe", "u_universe"})


def per_joint(
    table: Mapping[str, Any], joints: Sequence[str], where: str, pairs: frozenset[str] = frozenset()
) -> list[dict[str, Any]]:
    """Split a parameter table into one table per joint.

    Each value is either one value for every joint or a list of ``len(joints)`` values, one per
    joint in order; for the keys in ``pairs`` one value is itself a list (a ``[lo, hi]`` pair),
    so only a list of lists is per joint.

    Raises
    ------
    ConfigError
        If a per-joint list does not have one entry per joint (naming ``where.key``).
    """
    k = len(joints)
    out: list[dict[str, Any]] = [{} for _ in range(k)]
    for key, v in table.items():
        is_list = isinstance(v, (list, tuple))
        split = is_list and (
            key not in pairs or (len(v) > 0 and all(isinstance(x, (list, tuple)) for x in v))
        )
        if not split:
            for d in out:
                d[key] = v
            continue
        if len(v) != k:
            raise ConfigError(
                f"{where}.{key} needs one value or {k} (one per joint: "
                f"{', '.join(joints)}), got a list of {len(v)}"
            )
        for d, x in zip(out, v, strict=True):
            d[key] = x
    return out


class FuzzyPIDController(Controller):
    """Fuzzy-PID dual mode, one independent loop per controlled joint.

    Parameters
    ----------
    plant : PlantInfo
    joints : sequence of str
        The actuated joints to control (default: all).
    reference : dict or Reference
        Reference positions, e.g. ``{"kind": "step", "value": 1.0}`` (rad; see
        :func:`controllers.reference.make_reference`); one value per joint or one for all. A
        ``tip_path`` reference is converted to joint angles with ``model``'s mechanism.
    mode : {"fuzzy_pid", "fuzzy", "pid"}
        Dual mode, fuzzy alone, or PID alone.
    output_unit : {"current", "torque"}
        The loop's command: motor current ``I`` (A, the paper's; converted to joint torque with
        ``N·K_T``) or joint torque (N·m).
    fuzzy : dict
        :class:`FuzzyParams` fields, each one value or one per joint (:func:`per_joint`).
    pid : dict
        ``kp``, ``ki``, ``kd`` (command units per rad, per rad·s, per rad/s), each one value or
        one per joint; or ``tuning = "ziegler_nichols"`` (from ``model``, per joint).
    model : CoupledPlant, optional
        The design model (linearisation for the tuning, kinematics for a tip path).
    """

    name = "fuzzy_pid"

    def __init__(
        self,
        plant: PlantInfo,
        *,
        joints: Sequence[str] | None = None,
        reference: dict[str, Any] | Reference | None = None,
        mode: str = "fuzzy_pid",
        output_unit: str = "current",
        fuzzy: dict[str, Any] | None = None,
        pid: dict[str, Any] | None = None,
        model: CoupledPlant | None = None,
        **params: Any,
    ) -> None:
        super().__init__(plant, **params)
        if mode not in ("fuzzy_pid", "fuzzy", "pid"):
            raise ConfigError(f"mode (={mode!r}) must be 'fuzzy_pid', 'fuzzy' or 'pid'")
        if output_unit not in ("current", "torque"):
            raise ConfigError(f"output_unit (={output_unit!r}) must be 'current' or 'torque'")
        self.name = mode
        self.mode = mode
        names = [plant.joint_names[i] for i in plant.actuated] if joints is None else list(joints)
        self.joints = [plant.index(j) for j in names]
        act = list(plant.actuated)
        for j, name in zip(self.joints, names, strict=True):
            if j not in act:
                raise ConfigError(f"joints: joint {name!r} is not actuated")
        self.slots = [act.index(j) for j in self.joints]
        self.reference = (
            reference
            if isinstance(reference, Reference)
            else make_reference(
                reference,
                len(self.joints),
                mechanism=None if model is None else model.mechanism,
                joints=self.joints,
            )
        )
        fuzzy_tables = per_joint(fuzzy or {}, names, "fuzzy", _PAIR_FIELDS)
        per_joint_params = []
        for name, table in zip(names, fuzzy_tables, strict=True):
            try:
                per_joint_params.append(FuzzyParams(**table))
            except TypeError as err:  # an unknown key: the dataclass names it
                extra = sorted(set(table) - set(FuzzyParams.__dataclass_fields__))
                raise ConfigError(
                    f"fuzzy.{', fuzzy.'.join(extra) or '?'}: unknown fuzzy parameter ({err})"
                ) from err
            except ConfigError as err:
                raise ConfigError(f"{err} (joint {name})") from err
        #: the fuzzy part's parameters, one per controlled joint
        self.fuzzy_params: tuple[FuzzyParams, ...] = tuple(per_joint_params)
        self._ec_difference = np.array([p.ec_mode == "difference" for p in per_joint_params])
        self.scale = (
            plant.torque_per_amp[self.slots]
            if output_unit == "current"
            else np.ones(len(self.slots))
        )
        pid = dict(pid or {})
        tuning = pid.pop("tuning", None)
        if tuning not in (None, "ziegler_nichols"):
            raise ConfigError(f"pid.tuning (={tuning!r}) must be 'ziegler_nichols'")
        unknown = set(pid) - {"kp", "ki", "kd"}
        if unknown:
            raise ConfigError(f"pid.{', pid.'.join(sorted(unknown))}: unknown pid parameter(s)")
        if tuning is None:
            self.pids = [
                PID(**{"kp": 4.43, "ki": 672.0, "kd": 0.698, **table})
                for table in per_joint(pid, names, "pid")
            ]
        else:
            if model is None:
                raise ConfigError("pid.tuning = 'ziegler_nichols' needs the design model")
            self.zn = [
                ultimate_gain(*joint_tf(model, j, s, self.scale[k]))
                for k, (j, s) in enumerate(zip(self.joints, self.slots, strict=True))
            ]
            self.pids = [PID(**ziegler_nichols(ug)) for ug in self.zn]
        self.output_unit = output_unit
        # the law's state per controlled joint, as Python floats: a step works on one scalar
        # at a time, where numpy's scalars and its where() on arrays of one cost several
        # times more (the motor step's control cycle: 97 -> 42-50 us a step, medians, same results)
        self._controlled = [plant.index(j) for j in names]  # self.joints, as a list
        n = len(self._controlled)
        self._e_prev: list[float] = [math.nan] * n
        self._u: list[float] = [0.0] * n
        self._in_pid: list[bool] = [False] * n
        self._offset: list[float] = [0.0] * n
        self._scale: list[float] = self.scale.tolist()
        self._difference: list[bool] = self._ec_difference.tolist()
        self._error_names = [f"e_{k}" for k in range(n)]
        self._mode_names = [f"pid_mode_{k}" for k in range(n)]

    def reset(self, states: JointStates) -> None:
        n = len(self._controlled)
        self._e_prev = [math.nan] * n
        self._u = [0.0] * n
        self._in_pid = [False] * n
        self._offset = [0.0] * n
        for p in self.pids:
            p.reset()

    def _compute(self, states: JointStates, dt: float) -> Commands:
        r = self.reference(states.t).tolist()
        position = states.position.tolist()
        mode, e_prev, u, in_pid, offset = (
            self.mode,
            self._e_prev,
            self._u,
            self._in_pid,
            self._offset,
        )
        tau = np.zeros(self.plant.n_act)
        errors: list[float] = []
        for k, (j, slot) in enumerate(zip(self._controlled, self.slots, strict=True)):
            e = position[j] - r[k]
            de = 0.0 if math.isnan(e_prev[k]) else e - e_prev[k]
            e_prev[k] = e
            fz = self.fuzzy_params[k]
            use_pid = mode == "pid" or (mode == "fuzzy_pid" and abs(e) <= fz.e0)
            if use_pid:
                pid = self.pids[k]
                edot = _rate(de, dt)
                if not in_pid[k] and mode == "fuzzy_pid":
                    if fz.transfer == "integrator":
                        pid.preload(u[k], e, edot)
                    elif fz.transfer == "decay":
                        offset[k] = u[k] - pid.output(e, edot)
                offset[k] *= math.exp(-dt / fz.transfer_tau)
                u[k] = pid.update(e, edot, dt) + offset[k]
            else:
                v = fz.fuzzy_u(e, de if self._difference[k] else _rate(de, dt))
                u[k] = u[k] + v * dt / fz.increment_period if fz.output == "increment" else v
                offset[k] = 0.0
            in_pid[k] = use_pid
            tau[slot] = u[k] * self._scale[k]
            errors.append(e)
        signals = dict(zip(self._error_names, errors, strict=True))
        signals.update(zip(self._mode_names, map(float, in_pid), strict=True))
        return Commands(tau, signals)
