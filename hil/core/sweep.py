"""The sweep file of ``hil sweep``: a scenario, the axes to vary, and the points they make.

A sweep file (TOML)::

    scenario = "../scenarios/gymnast_case1.toml"   # relative to this file, or absolute
    variant = "servo_coupled"                       # optional: the scenario's first by default
    seeds = [1, 2]                                  # optional: each point once per seed
    samples = 16                                    # optional: random points instead of the grid
    sample_seed = 0                                 # optional: the draw of those points

    [set]                                           # optional: fixed for every point
    "control.duration_s" = 5.0

    [axes]                                          # quoted dotted keys of the scenario
    "faults.0.delay_us" = [0, 500, 1000]            # a list: the first value is the nominal one
    "faults.0.jitter_us" = { start = 0, stop = 500, num = 6 }   # or a range (linspace)

    [[faults]]                                      # optional: appended to the variant's faults
    kind = "delay"
    node = 1

Every point is the scenario's variant, flattened into one scenario file of one variant, with
``[set]`` and the point's axis values written at their dotted keys (``faults.N`` indexes the
variant's fault plan, the sweep file's ``[[faults]]`` after the scenario's own) and, with
``seeds``, every fault's ``seed`` set to the point's seed. This module only builds those files'
contents (pure data); running them is :mod:`hil.commands.sweep`'s.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.core.config import _merge
from hil.core.errors import ConfigError
from hil.core.tomlfile import read_toml

__all__ = [
    "Axis",
    "Point",
    "Sweep",
    "load_sweep",
    "point_scenario",
    "set_dotted",
]

_TOP_KEYS = ("scenario", "variant", "seeds", "samples", "sample_seed", "set", "axes", "faults")
#: the scenario tables a dotted key may start with (those a variant can override)
_ROOTS = ("plant", "design", "control", "controller", "estimator", "metrics", "faults")
#: the most points one sweep may make (a typo in ``num`` should not start a million runs)
MAX_POINTS = 10_000


@dataclass(frozen=True)
class Axis:
    """One axis: a dotted key of the scenario and its values, the first the nominal one."""

    key: str
    values: tuple[Any, ...]

    @property
    def nominal(self) -> Any:
        return self.values[0]

    @property
    def numeric(self) -> bool:
        """Every value a real number (not a bool): the axis has an order, plots and margins."""
        return all(_is_number(v) for v in self.values)

    @property
    def integer(self) -> bool:
        return all(isinstance(v, int) and not isinstance(v, bool) for v in self.values)


@dataclass(frozen=True)
class Point:
    """One run of the sweep: the axes' values (by key), and the seed (None: the scenario's)."""

    index: int
    values: Mapping[str, Any]
    seed: int | None = None
    #: made by ``--refine`` (bisection), not by the grid or the samples
    refined: bool = False

    @property
    def name(self) -> str:
        """The point's directory name: ``p0007`` (``r0002`` for a refinement)."""
        return f"{'r' if self.refined else 'p'}{self.index:04d}"

    def same(self, other: Mapping[str, Any]) -> bool:
        """True when ``other`` (a row's ``{"axes": .., "seed": ..}``) is this point."""
        return dict(other.get("axes", {})) == dict(self.values) and other.get("seed") == self.seed


@dataclass(frozen=True)
class Sweep:
    """A loaded sweep file."""

    path: Path
    scenario: Path
    variant: str | None
    axes: tuple[Axis, ...]
    seeds: tuple[int, ...] = ()
    samples: int | None = None
    sample_seed: int = 0
    fixed: Mapping[str, Any] = field(default_factory=dict)
    faults: tuple[Mapping[str, Any], ...] = ()

    @property
    def name(self) -> str:
        return self.path.stem

    def axis(self, key: str) -> Axis:
        for a in self.axes:
            if a.key == key:
                return a
        raise ConfigError(
            f"{self.path}: no axis {key!r} (axes: {', '.join(a.key for a in self.axes)})"
        )

    @property
    def nominal(self) -> dict[str, Any]:
        return {a.key: a.nominal for a in self.axes}

    def points(self) -> list[Point]:
        """The grid (every combination, the first axis slowest), or ``samples`` random points
        of it (drawn without replacement, numpy's PCG64 seeded by ``sample_seed``; the nominal
        point first), each once per seed."""
        if self.samples is None:
            combos = [
                dict(zip([a.key for a in self.axes], vs, strict=True))
                for vs in itertools.product(*(a.values for a in self.axes))
            ]
        else:
            import numpy as np

            rng = np.random.Generator(np.random.PCG64(self.sample_seed))
            sizes = [len(a.values) for a in self.axes]
            # grid indices 1.. without replacement (a lockstep point twice is the same run);
            # index 0, every axis at its first value, is the nominal point
            picked = [
                0,
                *(
                    int(i) + 1
                    for i in rng.choice(math.prod(sizes) - 1, self.samples - 1, replace=False)
                ),
            ]
            combos = []
            for flat in picked:
                values = {}
                for a, n in zip(reversed(self.axes), reversed(sizes), strict=True):
                    flat, i = divmod(flat, n)
                    values[a.key] = a.values[i]
                combos.append({a.key: values[a.key] for a in self.axes})
        seeds: Sequence[int | None] = self.seeds or (None,)
        return [
            Point(i, values, seed)
            for i, (values, seed) in enumerate((c, s) for c in combos for s in seeds)
        ]


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def load_sweep(path: str | Path) -> Sweep:
    """Load and check a sweep file; every problem names the file and the key.

    Raises
    ------
    ConfigError
        The file is missing or not TOML, a key is unknown or of the wrong type, an axis is
        empty or its key is not a scenario key, the scenario file is missing, or the grid is
        larger than :data:`MAX_POINTS`.
    """
    p = Path(path)
    data = read_toml(p, "sweep file")
    where = str(p)

    def err(key: str, msg: str) -> ConfigError:
        return ConfigError(f"{where}: {key}: {msg}")

    unknown = [k for k in data if k not in _TOP_KEYS]
    if unknown:
        raise err(unknown[0], f"unknown key (a sweep file has {', '.join(_TOP_KEYS)})")
    scen = data.get("scenario")
    if not isinstance(scen, str) or not scen:
        raise err("scenario", "is required: the scenario file's path (relative to this file)")
    scenario = Path(scen) if Path(scen).is_absolute() else (p.parent / scen)
    if not scenario.is_file():
        raise err("scenario", f"(={scen!r}) no such file: {scenario}")
    variant = data.get("variant")
    if variant is not None and not isinstance(variant, str):
        raise err("variant", "must be a variant's name (a string)")
    seeds = data.get("seeds", [])
    if not isinstance(seeds, list) or not all(
        isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**63 for s in seeds
    ):
        raise err("seeds", "must be a list of integers in [0, 2^63)")
    if len(set(seeds)) != len(seeds):
        raise err("seeds", "has a seed twice")
    samples = data.get("samples")
    if samples is not None and (
        not isinstance(samples, int) or isinstance(samples, bool) or samples < 1
    ):
        raise err("samples", f"(={samples!r}) must be an integer >= 1")
    sample_seed = data.get("sample_seed", 0)
    if not isinstance(sample_seed, int) or isinstance(sample_seed, bool) or sample_seed < 0:
        raise err("sample_seed", f"(={sample_seed!r}) must be an integer >= 0")
    fixed = data.get("set", {})
    if not isinstance(fixed, Mapping):
        raise err("set", 'must be a table of dotted keys ("control.duration_s" = 5.0)')
    for k in fixed:
        _check_key(k, err, f"set.{_quote(k)}")
    faults = data.get("faults", [])
    if not isinstance(faults, list) or not all(isinstance(f, Mapping) for f in faults):
        raise err("faults", "must be an array of tables ([[faults]])")
    axes_raw = data.get("axes")
    if not isinstance(axes_raw, Mapping) or not axes_raw:
        raise err("axes", 'is required: a table of quoted dotted keys ("control.rate_hz" = [..])')
    axes = []
    for k, v in axes_raw.items():
        name = f"axes.{_quote(k)}"
        _check_key(k, err, name)
        if k in fixed:
            raise err(name, f"is also in [set] (set.{_quote(k)}): a key is fixed or an axis")
        axes.append(Axis(k, _values(v, lambda msg, name=name: err(name, msg))))
    grid = math.prod(len(a.values) for a in axes)
    if samples is not None and samples > grid:
        raise err("samples", f"(={samples}) is more than the grid's {grid} points: drop samples")
    n = (grid if samples is None else samples) * max(1, len(seeds))
    if n > MAX_POINTS:
        raise err(
            "axes" if samples is None else "samples", f"makes {n} runs (at most {MAX_POINTS})"
        )
    return Sweep(
        p,
        scenario,
        variant,
        tuple(axes),
        tuple(seeds),
        samples,
        sample_seed,
        dict(fixed),
        tuple(dict(f) for f in faults),
    )


def _quote(key: str) -> str:
    return f'"{key}"' if "." in key else key


def _check_key(key: str, err: Any, name: str) -> None:
    parts = key.split(".")
    if not all(parts):
        raise err(name, "is not a dotted key (an empty part)")
    if parts[0] not in _ROOTS:
        raise err(
            name,
            f"{parts[0]!r} is not a scenario table a point may set (one of {', '.join(_ROOTS)})",
        )
    if parts[0] == "faults" and (len(parts) < 3 or not parts[1].isdigit()):
        raise err(name, "a fault's key is faults.<index>.<key> (faults.0.delay_us)")


def _values(v: Any, err: Any) -> tuple[Any, ...]:
    """An axis's values: a non-empty list, or ``{start, stop, num}`` (numpy's linspace; integers
    where start, stop and every step are)."""
    if isinstance(v, list):
        if not v:
            raise err("is empty (the first value is the nominal one)")
        for i, x in enumerate(v):
            if isinstance(x, float) and not math.isfinite(x):
                raise err(f"value {i} (={x!r}) is not finite")
        if len({repr(x) for x in v}) != len(v):
            raise err("has a value twice")
        return tuple(v)
    if isinstance(v, Mapping):
        extra = set(v) - {"start", "stop", "num"}
        if extra:
            raise err(f"unknown key {sorted(extra)[0]!r} (a range has start, stop, num)")
        start, stop, num = v.get("start"), v.get("stop"), v.get("num")
        if not (_is_number(start) and _is_number(stop)):
            raise err("a range needs numbers start and stop")
        assert isinstance(start, int | float)
        assert isinstance(stop, int | float)
        if not isinstance(num, int) or isinstance(num, bool) or num < 2:
            raise err(f"num (={num!r}) must be an integer >= 2")
        if start == stop:
            raise err("start and stop are equal")
        step = (stop - start) / (num - 1)
        if all(isinstance(x, int) for x in (start, stop)) and float(step).is_integer():
            return tuple(int(start + i * int(step)) for i in range(num))
        return tuple(float(start + i * step) for i in range(num))
    raise err("must be a list of values or a range { start = .., stop = .., num = .. }")


def set_dotted(data: dict[str, Any], key: str, value: Any, where: str) -> None:
    """Set ``data[a][b][c] = value`` for ``key`` = ``"a.b.c"``, creating tables on the way; a
    number part indexes a list (``faults.0.delay_us``).

    Raises
    ------
    ConfigError
        A part walks into what is not a table, or an index past the list's end (``where``
        names the key's origin, e.g. the sweep file's ``axes."faults.2.delay_us"``).
    """
    parts = key.split(".")
    node: Any = data
    for i, part in enumerate(parts[:-1]):
        here = ".".join(parts[: i + 1])
        if isinstance(node, list):
            idx = int(part) if part.isdigit() else -1
            if not 0 <= idx < len(node):
                raise ConfigError(
                    f"{where}: {here}: no such entry (the list has {len(node)}: indices "
                    f"0..{len(node) - 1})"
                )
            node = node[idx]
            continue
        if not isinstance(node, dict):
            raise ConfigError(f"{where}: {here}: is not a table")
        nxt = node.get(part)
        if nxt is None:
            nxt = [] if parts[i + 1].isdigit() else {}
            node[part] = nxt
        elif not isinstance(nxt, dict | list):
            raise ConfigError(f"{where}: {here}: (={nxt!r}) is not a table")
        node = nxt
    last = parts[-1]
    if isinstance(node, list):
        raise ConfigError(f"{where}: {key}: a list's entry is a table, not a value")
    if not isinstance(node, dict):
        raise ConfigError(f"{where}: {'.'.join(parts[:-1])}: is not a table")
    node[last] = copy.deepcopy(value)


def point_scenario(sweep: Sweep, point: Point) -> dict[str, Any]:
    """The scenario document of ``point``: the sweep's variant flattened into a scenario of one
    variant (same name, same labels), the sweep's ``[[faults]]`` appended to the variant's,
    ``[set]`` and the point's values at their dotted keys, and the point's seed on every fault.
    A relative ``controller.class`` file (``laws/mine.py:Law``) is made absolute, so that the
    point's file may live anywhere.

    Raises
    ------
    ConfigError
        The scenario has no such variant, a key does not fit the scenario's shape, or seeds are
        given for a variant without faults.
    """
    data = read_toml(sweep.scenario, "scenario file")
    variants = data.get("variants")
    base = {k: v for k, v in data.items() if k != "variants"}
    name = data.get("name", sweep.scenario.stem)
    chosen: Mapping[str, Any] = {"name": name}
    if isinstance(variants, list) and variants:
        names = [v.get("name") for v in variants if isinstance(v, Mapping)]
        if sweep.variant is None:
            chosen = variants[0]
        elif sweep.variant in names:
            chosen = variants[names.index(sweep.variant)]
        else:
            raise ConfigError(
                f"{sweep.path}: variant: {sweep.variant!r} is not a variant of "
                f"{sweep.scenario} (it has {', '.join(map(str, names))})"
            )
    elif sweep.variant is not None and sweep.variant != name:
        raise ConfigError(
            f"{sweep.path}: variant: {sweep.variant!r}: {sweep.scenario} has no [[variants]] "
            f"(its one variant is {name!r})"
        )
    overrides = {k: v for k, v in chosen.items() if k not in ("name", "labels")}
    doc: dict[str, Any] = _merge(base, overrides)
    doc["variants"] = [
        {
            "name": chosen.get("name", name),
            **({"labels": chosen["labels"]} if "labels" in chosen else {}),
        }
    ]
    if sweep.faults:
        own = doc.get("faults", [])
        doc["faults"] = [*(own if isinstance(own, list) else []), *map(dict, sweep.faults)]
    for k, v in sweep.fixed.items():
        set_dotted(doc, k, v, f"{sweep.path}: set.{_quote(k)}")
    for k, v in point.values.items():
        set_dotted(doc, k, v, f"{sweep.path}: axes.{_quote(k)}")
    if point.seed is not None:
        faults = doc.get("faults") or []
        if not faults:
            raise ConfigError(
                f"{sweep.path}: seeds: the variant has no [[faults]], so a seed changes nothing"
            )
        for f in faults:
            if isinstance(f, dict):
                f["seed"] = point.seed
    cls = (
        doc.get("controller", {}).get("class") if isinstance(doc.get("controller"), dict) else None
    )
    if isinstance(cls, str) and ":" in cls:
        file, _, obj = cls.rpartition(":")
        if file.endswith(".py") and not Path(file).is_absolute():
            doc["controller"]["class"] = f"{(sweep.scenario.parent / file).resolve()}:{obj}"
    return doc
