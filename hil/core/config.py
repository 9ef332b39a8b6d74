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
import sys
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError
from hil.core.spec import check_spec

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "MECHANISMS",
    "ControlConfig",
    "ControllerConfig",
    "DriveModelConfig",
    "EstimatorConfig",
    "MetricsConfig",
    "PlantConfig",
    "Scenario",
    "Variant",
    "default_scenario_path",
    "load_scenario",
    "scenario_dir",
]

SCHEMA_VERSION = 1


def scenario_dir() -> Path:
    """The shipped ``scenarios/`` folder (next to the packages in a source checkout:
    ``hil/core/config.py`` -> ``scenarios/``)."""
    return Path(__file__).resolve().parents[2] / "scenarios"


def default_scenario_path(name: str = "motor_step") -> Path:
    return scenario_dir() / f"{name}.toml"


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
    rate_hz: float
    duration_s: float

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


@dataclass(frozen=True)
class EstimatorConfig:
    """``accel_std`` (rad/s², one or per joint); ``backend``: "fast" (the closed-form filter of
    :mod:`controllers.estimator`) or "filterpy" (the reference)."""

    accel_std: tuple[float, ...]
    backend: str = "fast"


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


@dataclass(frozen=True)
class Scenario:
    path: Path
    name: str
    description: str
    variants: tuple[Variant, ...]
    spec: Mapping[str, Any]
    raw: Mapping[str, Any]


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
        max_step=t.number("max_step", 5e-4, lo=0, lo_open=True, hi=0.1),
    )
    t.done()
    return out


def _variant(
    data: Mapping[str, Any], name: str, labels: Mapping[str, Any], source: str, base_dir: Path
) -> Variant:
    top = _Table(data, "", source)
    plant = _plant(top.table("plant"))
    c = top.table("control")
    control = ControlConfig(
        rate_hz=c.number("rate_hz", 1000.0, lo=1.0, hi=20000.0),
        duration_s=c.number("duration_s", 1.0, lo=0, lo_open=True, hi=3600.0),
    )
    c.done()
    ct = top.table("controller")
    controller = ControllerConfig(
        cls=ct.string("class"), params=ct.free("params"), base_dir=base_dir
    )
    ct.done()
    et = top.table("estimator")
    acc = et.raw("accel_std", 50.0)
    if isinstance(acc, (int, float)) and not isinstance(acc, bool):
        et.taken.discard("accel_std")
        accel: tuple[float, ...] = (et.number("accel_std", 50.0, lo=0, lo_open=True),)
    else:
        et.taken.discard("accel_std")
        vec = et.vector("accel_std")
        assert vec is not None
        if any(v <= 0 for v in vec):
            raise et.err("accel_std", "entries must be > 0")
        accel = vec
    backend = et.string("backend", "fast", choices=("fast", "filterpy"))
    et.done()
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
    for k in ("schema_version", "name", "description", "variants", "spec"):
        top.taken.add(k)
    top.done()
    return Variant(
        name, dict(labels), plant, control, controller, EstimatorConfig(accel, backend), metrics
    )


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
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{source}: scenario file not found") from None
    except OSError as err:
        raise ConfigError(f"{source}: cannot read scenario file: {err}") from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: not valid TOML: {err}") from err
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
    spec = check_spec(spec, source)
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
            if k not in ("plant", "control", "controller", "estimator", "metrics"):
                raise vt.err(k, "is not something a variant can override")
        with _collected():
            variants.append(
                _variant(
                    _merge(base, overrides),
                    vname,
                    labels,
                    f"{source} (variant {vname!r})",
                    p.parent,
                )
            )
    return Scenario(p, name, description, tuple(variants), dict(spec), data)
