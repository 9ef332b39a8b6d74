"""Scenario files: one TOML file, loaded by one function into frozen dataclasses.

A scenario describes a plant (mechanism, drives, encoders), the control rate and duration, the
controller, the estimator, the metrics to compute, an optional specification, and any number of
``[[variants]]``: each variant is a partial scenario merged over the base (tables merge key by key,
everything else replaces), so one file can compare controllers or drive models. Every key is
checked: an unknown key, a wrong type, a NaN or a value out of range raises :class:`ConfigError`
naming the file and the dotted key. See ``scenarios/*.toml`` for documented examples.
"""

from __future__ import annotations

import contextlib
import contextvars
import copy
import functools
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError
from hil.core.faults import Fault, parse_faults
from hil.core.spec import check_spec
from hil.core.tomlfile import read_toml

__all__ = [
    "DEFAULT_BITRATE",
    "DEFAULT_HEARTBEAT_MS",
    "DEFAULT_MASTER_NODE_ID",
    "ESTIMATOR_MODELS",
    "MAX_DURATION_S",
    "MECHANISMS",
    "MIN_MAX_STEP_S",
    "BusConfig",
    "ControlConfig",
    "ControllerConfig",
    "DriveModelConfig",
    "EstimatorConfig",
    "IdentityConfig",
    "JointLimitsConfig",
    "MasterLossConfig",
    "MetricsConfig",
    "PlantConfig",
    "Scenario",
    "Variant",
    "default_scenario_path",
    "load_bus_config",
    "load_scenario",
    "scenario_dir",
]

SCHEMA_VERSION = 1
#: what ``[control] on_fault`` may say
ON_FAULT = ("stop", "continue", "recover")


def scenario_dir() -> Path:
    """The shipped ``scenarios/`` folder (next to the packages in a source checkout:
    ``hil/core/config.py`` -> ``scenarios/``)."""
    return Path(__file__).resolve().parents[2] / "scenarios"


def default_scenario_path(name: str = "motor_step") -> Path:
    return scenario_dir() / f"{name}.toml"


#: the longest run a scenario or ``--duration`` may ask for (s)
MAX_DURATION_S = 3600.0
#: the smallest integration step ``plant.max_step`` may ask for (s)
MIN_MAX_STEP_S = 1e-6


# -- small typed readers ---------------------------------------------------------------------
#: problems collected instead of raised (``hil check``: every problem, not only the first)
_COLLECT: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar("collect", default=None)


@contextlib.contextmanager
def _collected() -> Iterator[None]:
    """While collecting (``hil check``), a ConfigError raised inside is recorded, not raised."""
    try:
        yield
    except ConfigError as err:
        sink = _COLLECT.get()
        if sink is None:
            raise
        sink.append(str(err))


def _soft(fallback: Callable[..., Any]) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """While collecting, a reader's ConfigError is recorded and its fallback value returned."""

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def inner(self: _Table, *args: Any, **kw: Any) -> Any:
            with _collected():
                return fn(self, *args, **kw)
            return fallback(*args, **kw)  # the problem was collected

        return inner

    return wrap


def _num_fallback(
    k: str, default: float | None = None, *, lo: float | None = None, **_: Any
) -> float:
    return default if default is not None else (lo + 1.0 if lo is not None else 1.0)


def _int_fallback(k: str, default: int | None = None, *, lo: int | None = None) -> int:
    return default if default is not None else (lo if lo is not None else 1)


def _str_fallback(
    k: str, default: str | None = None, *, choices: tuple[str, ...] | None = None
) -> str:
    return default if default is not None else (choices[0] if choices else "")


class _Table:
    """A TOML table being read: every key taken is remembered; leftovers are errors."""

    def __init__(self, data: Mapping[str, Any], where: str, source: str) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: {where or 'top level'} must be a table")
        self.data = dict(data)
        self.where = where
        self.source = source
        self.taken: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.where}.{k}" if self.where else k

    def err(self, k: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.source}: {self.key(k)}: {msg}")

    def raw(self, k: str, default: Any = None) -> Any:
        self.taken.add(k)
        return self.data.get(k, default)

    @_soft(_num_fallback)
    def number(
        self,
        k: str,
        default: float | None = None,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        v = self.raw(k, default)
        if v is None:
            raise self.err(k, "is required")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(k, f"must be a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.err(k, f"must be finite, got {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise self.err(k, f"(={v!r}) must be {'>' if lo_open else '>='} {lo}")
        if hi is not None and v > hi:
            raise self.err(k, f"(={v!r}) must be <= {hi}")
        return v

    @_soft(_int_fallback)
    def integer(self, k: str, default: int | None = None, *, lo: int | None = None) -> int:
        v = self.raw(k, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(k, f"must be an integer, got {v!r}")
        if lo is not None and v < lo:
            raise self.err(k, f"(={v!r}) must be >= {lo}")
        return v

    @_soft(_str_fallback)
    def string(
        self, k: str, default: str | None = None, *, choices: tuple[str, ...] | None = None
    ) -> str:
        v = self.raw(k, default)
        if not isinstance(v, str):
            raise self.err(k, f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.err(k, f"(={v!r}) must be one of {', '.join(choices)}")
        return v

    @_soft(lambda *a, **k: None)
    def vector(self, k: str, n: int | None = None) -> tuple[float, ...] | None:
        v = self.raw(k)
        if v is None:
            return None
        if not isinstance(v, list) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
        ):
            raise self.err(k, f"must be a list of numbers, got {v!r}")
        if n is not None and len(v) != n:
            raise self.err(k, f"needs {n} values, got {len(v)}")
        if not all(math.isfinite(x) for x in v):
            raise self.err(k, f"must be finite, got {v!r}")
        return tuple(float(x) for x in v)

    def table(self, k: str) -> _Table:
        v = self.raw(k, {})
        return _Table(v, self.key(k), self.source)

    def free(self, k: str) -> dict[str, Any]:
        """A table passed on as keyword arguments (checked by its consumer), NaN-checked here."""
        v = self.raw(k, {})
        if not isinstance(v, Mapping):
            raise self.err(k, "must be a table")
        _check_finite(v, self.key(k), self.source)
        return dict(v)

    @_soft(lambda *a, **k: None)
    def done(self) -> None:
        extra = sorted(set(self.data) - self.taken)
        if extra:
            raise ConfigError(
                f"{self.source}: unknown key(s) {', '.join(self.key(e) for e in extra)}"
            )


def _check_finite(v: Any, where: str, source: str) -> None:
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{source}: {where}: must be finite, got {v!r}")
    if isinstance(v, Mapping):
        for k, x in v.items():
            _check_finite(x, f"{where}.{k}", source)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _check_finite(x, f"{where}[{i}]", source)


# -- the mechanisms a scenario may name -------------------------------------------------------
#: ``plant.mechanism`` name -> its number of actuated coordinates (what a scenario's
#: ``[[plant.drives]]`` are checked against at loading); :mod:`plant_emulator.build` maps the same
#: names to the model classes (a test keeps the two in step)
MECHANISMS: Mapping[str, int] = {"shaft": 1, "gymnast": 3, "excavator": 3}


# -- the configuration -----------------------------------------------------------------------
@dataclass(frozen=True)
class DriveModelConfig:
    """The physical model of one drive (see :mod:`plant_emulator.drive`): ``kind`` "servo" or
    "ideal" and its fields. (Its CANopen start-up is :mod:`drives.client`'s business.)"""

    kind: str = "servo"
    gear_ratio: float = 1.0
    current_limit: float = 30.0
    voltage_limit: float = 560.0
    rated_current: float = 10.0
    encoder_cpr: int = 16384
    mapping: str = "back_emf"
    motor: Mapping[str, float] = field(default_factory=dict)
    torque_limit: float = math.inf
    rated_torque: float = 100.0


@dataclass(frozen=True)
class PlantConfig:
    mechanism: str
    mechanism_params: Mapping[str, Any]
    initial_position: tuple[float, ...] | None
    initial_velocity: tuple[float, ...] | None
    drives: tuple[DriveModelConfig, ...]
    passive_encoder_cpr: int
    max_step: float


@dataclass(frozen=True)
class ControlConfig:
    """``rate_hz``, ``duration_s``; ``max_missing_cycles``: consecutive cycles a node's TPDOs may
    miss before it is an incident; ``on_fault``: on an incident, "stop" (safe stop, the run fails),
    "continue" (recorded, the verdicts fail the run) or "recover" (the master resets, reconfigures
    and re-enables the node; an incident not recovered fails the run); ``compute_us``: lockstep,
    the simulated time the master's compute takes in each cycle, from its last TPDO (or its TPDO
    deadline) to its first RPDO on the wire (µs, :mod:`hil.processes.lockstep_wire`)."""

    rate_hz: float
    duration_s: float
    max_missing_cycles: int = 3
    on_fault: str = "stop"
    compute_us: float = 100.0

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def cycles(self) -> int:
        return round(self.duration_s * self.rate_hz)


@dataclass(frozen=True)
class ControllerConfig:
    """``class``: a shipped law's name or ``"package.module:Class"`` / ``"file.py:Class"``;
    ``params`` its keyword arguments; ``base_dir`` the scenario's folder (for file paths)."""

    cls: str
    params: Mapping[str, Any]
    base_dir: Path | None = None


#: what ``[estimator] model`` may say (the first is the default)
ESTIMATOR_MODELS = ("torque_input", "constant_velocity")


@dataclass(frozen=True)
class EstimatorConfig:
    """``model``: "torque_input" (the measured torque through the design model, plus an
    acceleration bias of intensity ``bias_std``, rad/s²/√s, one or per joint; the design model
    evaluated every ``model_every`` updates) or "constant_velocity" (white-noise acceleration
    ``accel_std``, rad/s², one or per joint); ``backend``: "fast" (the closed forms of
    :mod:`controllers.estimator`) or "filterpy" (the reference)."""

    accel_std: tuple[float, ...]
    backend: str = "fast"
    model: str = "torque_input"
    bias_std: tuple[float, ...] = (1000.0,)
    model_every: int = 5


@dataclass(frozen=True)
class MetricsConfig:
    kind: str  # "step" | "balance" | "tracking" | "none"
    joints: tuple[str, ...] | None
    settle_band: float
    angle_tol: float
    speed_tol: float


@dataclass(frozen=True)
class Variant:
    name: str
    labels: Mapping[str, Any]
    plant: PlantConfig
    control: ControlConfig
    controller: ControllerConfig
    estimator: EstimatorConfig
    metrics: MetricsConfig
    #: the design model: ``[plant]`` with ``[design]`` applied over it (what the controller's
    #: side uses: law design, estimator, checks against the drives); ``plant`` itself when the
    #: scenario has no ``[design]``
    design: PlantConfig | None = None
    #: the dotted keys under ``design`` whose values differ from ``plant``'s
    design_keys: tuple[str, ...] = ()

    @property
    def design_plant(self) -> PlantConfig:
        """The design model's configuration (``plant`` where no ``[design]`` differs)."""
        return self.plant if self.design is None else self.design

    #: the fault plan (:mod:`hil.core.faults`): the scenario's, then ``--faults``'
    faults: tuple[Fault, ...] = ()


@dataclass(frozen=True)
class Scenario:
    path: Path
    name: str
    description: str
    variants: tuple[Variant, ...]
    spec: Mapping[str, Any]
    raw: Mapping[str, Any]
    #: the scenario's ``[bus]`` table (None: none; see :class:`BusConfig`)
    bus: BusConfig | None = None


_DRIVE_KEYS = (
    "kind",
    "gear_ratio",
    "current_limit",
    "voltage_limit",
    "rated_current",
    "encoder_cpr",
    "mapping",
    "motor",
    "torque_limit",
    "rated_torque",
)
_MOTOR_KEYS = ("K_pi", "K_E", "K_T", "K_i", "J", "R_s", "L", "B")


def _drive(t: _Table) -> DriveModelConfig:
    kind = t.string("kind", "servo", choices=("servo", "ideal"))
    d = DriveModelConfig()
    out = DriveModelConfig(
        kind=kind,
        gear_ratio=t.number("gear_ratio", d.gear_ratio, lo=0, lo_open=True),
        current_limit=t.number("current_limit", d.current_limit, lo=0, lo_open=True),
        voltage_limit=t.number("voltage_limit", d.voltage_limit, lo=0, lo_open=True),
        rated_current=t.number("rated_current", d.rated_current, lo=0, lo_open=True),
        encoder_cpr=t.integer("encoder_cpr", d.encoder_cpr if kind == "servo" else 1 << 20, lo=1),
        mapping=t.string("mapping", d.mapping, choices=("back_emf", "standstill", "none")),
        motor=_motor(t.table("motor")),
        torque_limit=_inf_number(t, "torque_limit"),
        rated_torque=t.number("rated_torque", d.rated_torque, lo=0, lo_open=True),
    )
    t.done()
    if kind == "ideal" and out.gear_ratio != 1.0:
        raise t.err("gear_ratio", "an ideal drive has no gearbox (must be 1)")
    return out


def _inf_number(t: _Table, k: str) -> float:
    v = t.raw(k, "inf")
    if v == "inf":
        return math.inf
    t.taken.discard(k)
    return t.number(k, lo=0, lo_open=True)


def _motor(t: _Table) -> dict[str, float]:
    out = {k: t.number(k, lo=0) for k in _MOTOR_KEYS if k in t.data}
    t.done()
    return out


def _merge(base: Any, over: Any) -> Any:
    if isinstance(base, Mapping) and isinstance(over, Mapping):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merge(base[k], v) if k in base else copy.deepcopy(v)
        return out
    return copy.deepcopy(over)


def _plant(t: _Table) -> PlantConfig:
    mechanism = t.string("mechanism", choices=tuple(MECHANISMS))
    params = t.free("mechanism_params")
    initial_position = t.vector("initial_position")
    initial_velocity = t.vector("initial_velocity")
    default = t.raw("drive", {})
    drives_raw = t.raw("drives", None)
    if drives_raw is not None and not isinstance(drives_raw, list):
        raise t.err("drives", "must be an array of tables ([[plant.drives]])")
    n_act = MECHANISMS[mechanism]
    if drives_raw is None:
        drives_raw = [{}] * n_act
    if len(drives_raw) != n_act:
        raise t.err(
            "drives", f"needs {n_act} entries for mechanism {mechanism!r}, got {len(drives_raw)}"
        )
    if not isinstance(default, Mapping):
        raise t.err("drive", "must be a table")
    drives = tuple(
        _drive(_Table(_merge(default, d), t.key(f"drives[{i}]"), t.source))
        for i, d in enumerate(drives_raw)
    )
    out = PlantConfig(
        mechanism=mechanism,
        mechanism_params=params,
        initial_position=initial_position,
        initial_velocity=initial_velocity,
        drives=drives,
        passive_encoder_cpr=t.integer("passive_encoder_cpr", 65536, lo=1),
        max_step=t.number("max_step", 5e-4, lo=MIN_MAX_STEP_S, hi=0.1),
    )
    t.done()
    return out


def _positive_vector(t: _Table, k: str, default: float) -> tuple[float, ...]:
    """One positive number or a list of them (per joint) under ``k``."""
    v = t.raw(k, default)
    t.taken.discard(k)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (t.number(k, default, lo=0, lo_open=True),)
    vec = t.vector(k)
    if vec is None:
        return (default,)
    if not vec or any(x <= 0 for x in vec):
        with _collected():
            raise t.err(k, "entries must be > 0")
    return vec


def _estimator(t: _Table) -> EstimatorConfig:
    """The ``[estimator]`` table."""
    d = EstimatorConfig(accel_std=(50.0,))
    out = EstimatorConfig(
        accel_std=_positive_vector(t, "accel_std", 50.0),
        backend=t.string("backend", "fast", choices=("fast", "filterpy")),
        model=t.string("model", ESTIMATOR_MODELS[0], choices=ESTIMATOR_MODELS),
        bias_std=_positive_vector(t, "bias_std", d.bias_std[0]),
        model_every=t.integer("model_every", d.model_every, lo=1),
    )
    t.done()
    return out


def _flat(t: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested table's leaves by dotted key."""
    out: dict[str, Any] = {}
    for k, v in t.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _design(top: _Table, plant: PlantConfig) -> tuple[PlantConfig | None, tuple[str, ...]]:
    """The ``[design]`` table (the same keys as ``[plant]``) applied over ``[plant]``: the
    design model's configuration and the keys that differ from the plant's (None, () where none
    differs)."""
    raw = top.raw("design", {})
    if not isinstance(raw, Mapping):
        raise top.err("design", "must be a table")
    if not raw:
        return None, ()
    base = top.data.get("plant", {})
    flat_plant = _flat(base) if isinstance(base, Mapping) else {}
    differ = tuple(f"design.{k}" for k, v in _flat(raw).items() if flat_plant.get(k, _MISSING) != v)
    merged = _merge(base, raw)
    if merged.get("mechanism", plant.mechanism) != plant.mechanism:
        raise top.err("design.mechanism", "must be the plant's mechanism")
    design = _plant(_Table(merged, "design", top.source))
    return (design, differ) if differ else (None, ())


_MISSING = object()


def _variant(
    data: Mapping[str, Any],
    name: str,
    labels: Mapping[str, Any],
    source: str,
    base_dir: Path,
    scenario: str = "",
) -> Variant:
    top = _Table(data, "", source)
    plant = _plant(top.table("plant"))
    c = top.table("control")
    rate = c.number("rate_hz", 1000.0, lo=1.0, hi=20000.0)
    control = ControlConfig(  # at least one control period, at most an hour
        rate_hz=rate,
        duration_s=c.number("duration_s", 1.0, lo=1.0 / rate, hi=MAX_DURATION_S),
        max_missing_cycles=c.integer("max_missing_cycles", 3, lo=0),
        on_fault=c.string("on_fault", "stop", choices=ON_FAULT),
        compute_us=c.number("compute_us", 100.0, lo=0.0, hi=1e6 / rate),
    )
    c.done()
    if plant.max_step > control.period_s:
        with _collected():
            raise top.err(
                "plant.max_step",
                f"(={plant.max_step!r}) must be at most one control period "
                f"(1 / control.rate_hz = {control.period_s!r} s)",
            )
    ct = top.table("controller")
    controller = ControllerConfig(
        cls=ct.string("class"), params=ct.free("params"), base_dir=base_dir
    )
    ct.done()
    estimator = _estimator(top.table("estimator"))
    design, design_keys = _design(top, plant)
    mt = top.table("metrics")
    kind = mt.string("kind", "step", choices=("step", "balance", "tracking", "none"))
    joints_raw = mt.raw("joints")
    if joints_raw is not None and not (
        isinstance(joints_raw, list) and all(isinstance(j, str) for j in joints_raw)
    ):
        raise mt.err("joints", "must be a list of joint names")
    metrics = MetricsConfig(
        kind=kind,
        joints=tuple(joints_raw) if joints_raw is not None else None,
        settle_band=mt.number("settle_band", 0.02, lo=0, lo_open=True, hi=1.0),
        angle_tol=mt.number("angle_tol", 1e-3, lo=0, lo_open=True),
        speed_tol=mt.number("speed_tol", 1e-2, lo=0, lo_open=True),
    )
    mt.done()
    faults = _faults(top, scenario)
    for k in ("schema_version", "name", "description", "variants", "spec", "bus"):
        top.taken.add(k)
    top.done()
    return Variant(
        name,
        dict(labels),
        plant,
        control,
        controller,
        estimator,
        metrics,
        design=design,
        design_keys=design_keys,
        faults=faults,
    )


# -- the fault plan (issue 16) ----------------------------------------------------------------
def _faults(top: _Table, scenario: str) -> tuple[Fault, ...]:
    """``[[faults]]`` (:mod:`hil.core.faults`): every problem named by its key (collected, or
    raised together)."""
    faults, problems = parse_faults(top.raw("faults"), top.source, scenario)
    if problems and _COLLECT.get() is not None:
        for p in problems:
            with _collected():
                raise ConfigError(p)
    elif problems:
        raise ConfigError("; ".join(problems))
    return faults


def load_scenario(path: str | Path, *, collect: list[str] | None = None) -> Scenario:
    """Load and validate a scenario file.

    With ``collect`` (a list), problems are appended to it instead of raised, so that one call
    names every problem (``hil check``); the file-level ones (missing, not TOML) still raise.

    Raises
    ------
    ConfigError
        If the file is missing or unreadable, is not valid TOML, or any key is unknown, of the
        wrong type, NaN or out of range; the message names the file and the key.
    """
    token = _COLLECT.set(collect)
    try:
        return _load(Path(path))
    finally:
        _COLLECT.reset(token)


def _load(p: Path) -> Scenario:
    source = str(p)
    data = read_toml(p, "scenario file")
    with _collected():
        _check_finite(data, "scenario", source)
    top = _Table(data, "", source)
    version = top.integer("schema_version", SCHEMA_VERSION, lo=1)
    if version != SCHEMA_VERSION:
        raise top.err(
            "schema_version", f"(={version}) is not supported; this bench reads {SCHEMA_VERSION}"
        )
    name = top.string("name", p.stem)
    description = top.string("description", "")
    spec = top.raw("spec", {})
    if not isinstance(spec, Mapping):
        raise top.err("spec", "must be a table")
    checked: dict[str, float] = {}
    with _collected():  # a [spec] problem does not hide the others (hil check)
        checked = check_spec(spec, source)
    spec = checked
    variants_raw = top.raw("variants", None)
    base = {k: v for k, v in data.items() if k != "variants"}
    if variants_raw is None:
        variants_raw = [{"name": name}]
    if not isinstance(variants_raw, list) or not variants_raw:
        raise top.err("variants", "must be a non-empty array of tables ([[variants]])")
    variants = []
    seen: set[str] = set()
    for i, vr in enumerate(variants_raw):
        vt = _Table(vr, f"variants[{i}]", source)
        vname = vt.string("name")
        if vname in seen:
            raise vt.err("name", f"{vname!r} is used twice")
        seen.add(vname)
        labels = vt.free("labels")
        overrides = {k: v for k, v in vr.items() if k not in ("name", "labels")}
        for k in overrides:
            if k not in (
                "plant",
                "design",
                "control",
                "controller",
                "estimator",
                "metrics",
                "faults",
            ):
                raise vt.err(k, "is not something a variant can override")
        with _collected():
            variants.append(
                _variant(
                    _merge(base, overrides),
                    vname,
                    labels,
                    f"{source} (variant {vname!r})",
                    p.parent,
                    name,
                )
            )
    bus = None
    if "bus" in data:
        with _collected():
            bus = _bus(top.table("bus"))
    return Scenario(p, name, description, tuple(variants), dict(spec), data, bus)


# -- the bus file: [bus] in the scenario, or --bus-config FILE -------------------------------
#: the bench's master node id, and its heartbeat period (ms), where the bus file names none
DEFAULT_MASTER_NODE_ID = 100
DEFAULT_HEARTBEAT_MS = 100
DEFAULT_BITRATE = 1e6
_BUS_KEYS = (
    "master_node_id",
    "bitrate",
    "nodes",
    "heartbeat_ms",
    "identity",
    "on_master_loss",
    "limits",
    "zero_offset",
    "enable_torque_limit",
)


@dataclass(frozen=True)
class IdentityConfig:
    """``[bus.identity.<joint>]``: what the node's 0x1018 must say (revision None: any)."""

    vendor_id: int
    product_code: int
    revision: int | None = None


@dataclass(frozen=True)
class MasterLossConfig:
    """``[bus.on_master_loss]``: what a drive does when the master is lost (None: as it is).

    ``abort_connection`` 0x6007 (0..3), ``quick_stop`` 0x605A (0..8), ``fault_reaction`` 0x605E
    (0..4), ``error_behaviour`` 0x1029 sub 1 (0 pre-operational, 1 no change, 2 stopped).
    """

    abort_connection: int | None = None
    quick_stop: int | None = None
    fault_reaction: int | None = None
    error_behaviour: int | None = None


@dataclass(frozen=True)
class JointLimitsConfig:
    """``[bus.limits.<joint>]``, joint side: positions (rad), speed (rad/s), torque (N·m)."""

    position_min: float | None = None
    position_max: float | None = None
    velocity_max: float | None = None
    torque_max: float | None = None


@dataclass(frozen=True)
class BusConfig:
    """The bus file: what both sides of the bus must agree on (as ros2_canopen's bus.yml).

    Attributes
    ----------
    master_node_id : int
        The master's node id (its heartbeat is what the nodes consume).
    bitrate : float
        Bit/s of the wire the timing model assumes (the emulator's load, ``hil check``).
    nodes : mapping of str to int
        Joint name -> node id (empty: the bench's, 1..n). Every joint, or none.
    heartbeat_ms : int
        The master's heartbeat producer period; the nodes consume it with three times as much.
    identity : mapping of str to IdentityConfig
        Per joint: what 0x1018 must say (checked at start-up; the emulator reports it).
    on_master_loss : MasterLossConfig
    limits : mapping of str to JointLimitsConfig
        Per joint: written at start-up through the drive's scaling (0x607D, 0x607F, 0x6072),
        read back; the emulated drive enforces them.
    zero_offset : mapping of str to float
        Per joint: the joint angle (rad) at the drive's position 0, as measured.
    enable_torque_limit : float or None
        A fraction in (0, 1] of each drive's max torque the first enable runs at.
    source : str
        Where it was read from (for messages).
    """

    master_node_id: int = DEFAULT_MASTER_NODE_ID
    bitrate: float = DEFAULT_BITRATE
    nodes: Mapping[str, int] = field(default_factory=dict)
    heartbeat_ms: int = DEFAULT_HEARTBEAT_MS
    identity: Mapping[str, IdentityConfig] = field(default_factory=dict)
    on_master_loss: MasterLossConfig = MasterLossConfig()
    limits: Mapping[str, JointLimitsConfig] = field(default_factory=dict)
    zero_offset: Mapping[str, float] = field(default_factory=dict)
    enable_torque_limit: float | None = None
    source: str = "(defaults)"

    def joints_named(self) -> dict[str, list[str]]:
        """Every joint name the file uses, by the dotted key it is under (for the caller to
        check against the mechanism's joints)."""
        out: dict[str, list[str]] = {}
        for key in ("nodes", "identity", "limits", "zero_offset"):
            for joint in getattr(self, key):
                out.setdefault(joint, []).append(f"bus.{key}.{joint}")
        return out


def _node_id(t: _Table, k: str) -> int:
    v = t.integer(k)
    if not 1 <= v <= 127:
        raise t.err(k, f"(={v}) must be a node id in [1, 127]")
    return v


def _optional_int(t: _Table, k: str, hi: int) -> int | None:
    if t.data.get(k) is None:
        t.taken.add(k)
        return None
    v = t.integer(k, lo=0)
    if v > hi:
        raise t.err(k, f"(={v}) must be in [0, {hi}]")
    return v


def _optional_number(t: _Table, k: str, *, positive: bool = False) -> float | None:
    if t.data.get(k) is None:
        t.taken.add(k)
        return None
    return t.number(k, lo=0 if positive else None, lo_open=positive)


def _per_joint(t: _Table, k: str) -> dict[str, _Table]:
    raw = t.raw(k, {})
    if not isinstance(raw, Mapping):
        raise t.err(k, "must be a table of joints")
    return {j: _Table(v, t.key(f"{k}.{j}"), t.source) for j, v in raw.items()}


def _bus(t: _Table) -> BusConfig:
    """``[bus]`` (``t``) into a :class:`BusConfig`, every key checked."""
    nodes_t = t.table("nodes")
    nodes = {j: _node_id(nodes_t, j) for j in nodes_t.data}
    if len(set(nodes.values())) != len(nodes):
        raise t.err("nodes", f"names a node id twice: {nodes}")
    identity = {}
    for j, it in _per_joint(t, "identity").items():
        revision = it.raw("revision")
        if revision is not None:
            it.taken.discard("revision")
        identity[j] = IdentityConfig(
            vendor_id=it.integer("vendor_id", lo=0),
            product_code=it.integer("product_code", lo=0),
            revision=None if revision is None else it.integer("revision", lo=0),
        )
        it.done()
    lt = t.table("on_master_loss")
    loss = MasterLossConfig(
        abort_connection=_optional_int(lt, "abort_connection", 3),
        quick_stop=_optional_int(lt, "quick_stop", 8),
        fault_reaction=_optional_int(lt, "fault_reaction", 4),
        error_behaviour=_optional_int(lt, "error_behaviour", 2),
    )
    lt.done()
    limits = {}
    for j, jt in _per_joint(t, "limits").items():
        lim = JointLimitsConfig(
            position_min=_optional_number(jt, "position_min"),
            position_max=_optional_number(jt, "position_max"),
            velocity_max=_optional_number(jt, "velocity_max", positive=True),
            torque_max=_optional_number(jt, "torque_max", positive=True),
        )
        jt.done()
        if (
            lim.position_min is not None
            and lim.position_max is not None
            and lim.position_min >= lim.position_max
        ):
            raise jt.err("position_min", f"(={lim.position_min}) must be < position_max")
        limits[j] = lim
    zt = t.table("zero_offset")
    zero = {j: zt.number(j) for j in zt.data}
    etl = t.raw("enable_torque_limit")
    if etl is not None:
        t.taken.discard("enable_torque_limit")
        etl = t.number("enable_torque_limit", lo=0, lo_open=True, hi=1.0)
    master = t.integer("master_node_id", DEFAULT_MASTER_NODE_ID)
    if not 1 <= master <= 127:
        raise t.err("master_node_id", f"(={master}) must be a node id in [1, 127]")
    if master in nodes.values():
        raise t.err("master_node_id", f"(={master}) is also the node id of a joint")
    out = BusConfig(
        master_node_id=master,
        bitrate=t.number("bitrate", DEFAULT_BITRATE, lo=10e3, hi=1e6),
        nodes=nodes,
        heartbeat_ms=t.integer("heartbeat_ms", DEFAULT_HEARTBEAT_MS, lo=1),
        identity=identity,
        on_master_loss=loss,
        limits=limits,
        zero_offset=zero,
        enable_torque_limit=etl,
        source=f"{t.source}: [{t.where}]",
    )
    if out.heartbeat_ms > 0xFFFF // 3:
        raise t.err("heartbeat_ms", f"(={out.heartbeat_ms}) must be at most {0xFFFF // 3}")
    t.done()
    return out


def load_bus_config(path: str | Path) -> BusConfig:
    """The ``[bus]`` table of a bus file (``--bus-config FILE``; a scenario has the same table).

    Raises
    ------
    ConfigError
        Missing or unreadable file, not TOML, no ``[bus]`` table, or a bad key (named).
    """
    p = Path(path)
    source = str(p)
    data = read_toml(p, "bus file")
    _check_finite(data, "bus", source)
    top = _Table(data, "", source)
    if "bus" not in data:
        raise ConfigError(f"{source}: no [bus] table")
    bus = _bus(top.table("bus"))
    top.done()
    return bus
