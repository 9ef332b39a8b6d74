"""The fault plan: ``[[faults]]`` tables of a scenario (or of ``hil run --faults FILE.toml``),
loaded and checked once.

Each fault is one table::

    [[faults]]
    kind = "drive_fault"     # what happens (see KINDS)
    at_s = 0.2               # simulated time from t = 0 (the plant's release), s
    duration_s = 0.05        # optional, s; default: to the end of the run
    node = 1                 # target: a node id, or a list of them ...
    # joint = "shaft"        # ... or a joint name (load_torque)
    code = 0x2310            # the kind's own keys
    # seed = 7               # random kinds; default: derived from the scenario name and index

Every problem is named by its key (``faults[2].probability``); a kind this bench names but does not
implement yet is refused by name, listing the kinds that are (:data:`IMPLEMENTED_KINDS`). The node
ids and joint names are checked against the plant where it is built (:func:`check_targets`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

from hil.core.errors import ConfigError
from hil.core.tomlfile import read_toml

__all__ = [
    "CORRUPT_CLASSES",
    "DELAY_CLASSES",
    "ENCODER_MODES",
    "FRAME_CLASSES",
    "IMPLEMENTED_KINDS",
    "JITTERS",
    "KINDS",
    "LOCKSTEP_ONLY_KINDS",
    "REALTIME_ONLY_KINDS",
    "Fault",
    "check_mode",
    "check_targets",
    "derived_seed",
    "load_fault_file",
    "parse_faults",
    "with_fault_file",
]

#: every kind of fault the plan names (issue 16)
KINDS = (
    "drop",
    "delay",
    "corrupt",
    "bus_off",
    "crash",
    "reboot",
    "drive_fault",
    "encoder",
    "load_torque",
    "babble",
    "overrun",
    "stall",
)
#: the kinds this bench applies (the others are refused by name)
IMPLEMENTED_KINDS = (
    "babble",
    "bus_off",
    "corrupt",
    "crash",
    "delay",
    "drive_fault",
    "drop",
    "encoder",
    "load_torque",
    "overrun",
    "reboot",
    "stall",
)
#: the kinds that act on the wall clock, around the controller process: realtime runs only
REALTIME_ONLY_KINDS = ("stall",)
#: the kinds that act on the lockstep wire and timing model (:mod:`hil.processes.lockstep_wire`):
#: lockstep runs only
LOCKSTEP_ONLY_KINDS = ("delay", "babble", "overrun")
#: ``encoder.mode``
ENCODER_MODES = ("freeze", "offset", "noise")
#: ``drop.frames``: the classes of frames to or from a node
FRAME_CLASSES = ("tpdo", "rpdo", "sync", "heartbeat", "emcy", "sdo", "all")
#: ``delay.frames``: a delayed SYNC or SDO exchange is not modelled
DELAY_CLASSES = ("tpdo", "rpdo", "heartbeat", "emcy", "all")
#: ``corrupt.frames``: the frames a node sends (its transmit error counter counts them)
CORRUPT_CLASSES = ("tpdo", "heartbeat", "emcy", "sdo", "all")
#: ``delay.jitter``
JITTERS = ("uniform", "normal", "exponential")

_COMMON = ("kind", "at_s", "duration_s", "node", "joint", "seed")
#: per kind: its own keys, and its target ("node", "joint", or None: the controller process)
_KIND_KEYS: Mapping[str, tuple[str | None, tuple[str, ...]]] = {
    "drive_fault": ("node", ("code",)),
    "encoder": ("node", ("mode", "value")),
    "load_torque": ("joint", ("torque_nm",)),
    "reboot": ("node", ()),
    "crash": ("node", ()),
    "drop": ("node", ("frames", "probability", "every")),
    "delay": ("node", ("frames", "delay_us", "jitter", "jitter_us")),
    "corrupt": ("node", ("frames", "probability")),
    "bus_off": ("node", ()),
    "babble": ("node", ("can_id", "rate_hz")),
    "stall": (None, ()),
    "overrun": (None, ("extra_us",)),
}


@dataclass(frozen=True)
class Fault:
    """One fault of a plan.

    Attributes
    ----------
    index : int
        Its place in the plan (the scenario's faults first, then ``--faults``'), 0-based.
    kind : str
        One of :data:`IMPLEMENTED_KINDS`.
    at_s : float
        Start, simulated time from t = 0 (s).
    duration_s : float or None
        Length of the window (s); None: to the end of the run. None for ``reboot`` (an instant).
    nodes : tuple of int
        Target node ids (empty for a joint target).
    joint : str or None
        Target joint name (``load_torque``).
    seed : int
        Seed of its random draws (``encoder`` noise); given, or :func:`derived_seed`.
    params : mapping
        The kind's own keys (``code``, ``mode``, ``value``, ``torque_nm``).
    where : str
        Where it was given (file and key), for messages.
    """

    index: int
    kind: str
    at_s: float
    duration_s: float | None
    nodes: tuple[int, ...]
    joint: str | None
    seed: int
    params: Mapping[str, Any] = field(default_factory=dict)
    where: str = ""

    @property
    def target(self) -> str:
        """``node 1``, ``nodes 1, 2``, ``joint shaft`` or ``controller`` (``stall``)."""
        if not self.nodes and self.joint is None:
            return "controller"
        if self.joint is not None:
            return f"joint {self.joint}"
        s = "s" if len(self.nodes) > 1 else ""
        return f"node{s} {', '.join(map(str, self.nodes))}"

    def window_cycles(self, period_s: float) -> tuple[int, int | None]:
        """The control cycles it acts in: from the first SYNC at or after ``at_s`` to the first
        at or after ``at_s + duration_s`` (exclusive; None: to the end). A window shorter than a
        period still acts for one period (an impulse)."""
        start = math.ceil(self.at_s / period_s - 1e-9)
        if self.duration_s is None:
            return start, None
        end = math.ceil((self.at_s + self.duration_s) / period_s - 1e-9)
        return start, max(end, start + 1)


def derived_seed(scenario: str, index: int) -> int:
    """The seed of fault ``index`` of scenario ``scenario`` when none is given: the first 8 bytes
    of SHA-256 of ``"<scenario>:<index>"`` (stable across processes, unlike ``hash()``)."""
    digest = hashlib.sha256(f"{scenario}:{index}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def parse_faults(
    raw: Any, source: str, scenario: str, *, first_index: int = 0, key: str = "faults"
) -> tuple[tuple[Fault, ...], list[str]]:
    """The faults of an array of tables, and every problem found (each naming file and key).

    Parameters
    ----------
    raw : Any
        The TOML value of ``faults`` (None: no plan).
    source : str
        The file (and variant) it came from, for messages.
    scenario : str
        The scenario's name (the derived seeds).
    first_index : int
        Index of its first fault in the whole plan (a ``--faults`` file continues the
        scenario's).
    """
    if raw is None:
        return (), []
    if not isinstance(raw, list) or not all(isinstance(t, Mapping) for t in raw):
        return (), [f"{source}: {key}: must be an array of tables ([[faults]])"]
    faults: list[Fault] = []
    problems: list[str] = []
    for i, table in enumerate(raw):
        fault = _fault(table, f"{key}[{i}]", source, scenario, first_index + i, problems)
        if fault is not None:
            faults.append(fault)
    return tuple(faults), problems


def _fault(
    t: Mapping[str, Any], where: str, source: str, scenario: str, index: int, problems: list[str]
) -> Fault | None:
    n_before = len(problems)

    def bad(k: str, msg: str) -> None:
        problems.append(f"{source}: {where}.{k}: {msg}")

    kind = t.get("kind")
    if kind is None:
        bad("kind", f"is required (one of {', '.join(IMPLEMENTED_KINDS)})")
        return None
    if kind not in KINDS:
        bad("kind", f"(={kind!r}) must be one of {', '.join(KINDS)}")
        return None
    if kind not in IMPLEMENTED_KINDS:
        implemented = ", ".join(IMPLEMENTED_KINDS)
        bad("kind", f"{kind!r} is not implemented yet (implemented: {implemented})")
        return None
    target_key, own = _KIND_KEYS[kind]
    extra = sorted(set(t) - set(_COMMON) - set(own))
    if extra:
        problems.append(
            f"{source}: unknown key(s) {', '.join(f'{where}.{e}' for e in extra)} "
            f"(kind {kind!r} takes {', '.join((*_COMMON, *own))})"
        )
    at: Any = t.get("at_s")
    if at is None:
        bad("at_s", "is required (s from t = 0)")
    elif not _number(at) or at < 0:
        bad("at_s", f"(={at!r}) must be a finite number of seconds >= 0")
    duration = t.get("duration_s")
    if kind == "reboot" and duration is not None:
        bad("duration_s", "a reboot is an instant: it takes no duration_s")
    elif duration is not None and (not _number(duration) or duration <= 0):
        bad("duration_s", f"(={duration!r}) must be a finite number of seconds > 0")
    nodes: tuple[int, ...] = ()
    joint = t.get("joint")
    node = t.get("node")
    if kind == "stall" and duration is None:
        bad("duration_s", "is required: a stall must end (s)")
    if target_key is None:  # the controller process itself
        for k in ("node", "joint"):
            if t.get(k) is not None:
                article = "an" if kind[0] in "aeiou" else "a"
                bad(k, f"{article} {kind} acts on the controller process: no node or joint")
        joint = None
    elif target_key == "node":
        if joint is not None:
            bad("joint", f"a {kind} fault targets a node, not a joint")
        ids: Any = node if isinstance(node, list) else [node]
        if node is None:
            bad("node", "is required (a node id or a list of them)")
        elif not ids or not all(
            isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= 127 for n in ids
        ):
            bad("node", f"(={node!r}) must be a node id in [1, 127] or a non-empty list of them")
        elif len(set(ids)) != len(ids):
            bad("node", f"(={node!r}) names a node twice")
        else:
            nodes = tuple(ids)
        joint = None
    else:
        if node is not None:
            bad("node", f"a {kind} fault targets a joint, not a node")
        if not isinstance(joint, str) or not joint:
            bad("joint", f"(={joint!r}) is required: a joint name")
    seed = t.get("seed")
    if seed is None:
        seed = derived_seed(scenario, index)
    elif isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        bad("seed", f"(={seed!r}) must be an integer >= 0")
    params = _params(kind, t, bad)
    if len(problems) > n_before:
        return None
    return Fault(
        index=index,
        kind=kind,
        at_s=float(at),
        duration_s=None if duration is None else float(duration),
        nodes=nodes,
        joint=joint,
        seed=int(seed),
        params=params,
        where=f"{source}: {where}",
    )


def _params(kind: str, t: Mapping[str, Any], bad: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if kind == "drive_fault":
        code: Any = t.get("code")
        if isinstance(code, bool) or not isinstance(code, int) or not 0x0001 <= code <= 0xFFFF:
            bad("code", f"(={code!r}) must be a CiA 402 error code in [0x0001, 0xFFFF]")
        else:
            out["code"] = code
    elif kind == "encoder":
        mode = t.get("mode")
        value: Any = t.get("value")
        if mode not in ENCODER_MODES:
            bad("mode", f"(={mode!r}) must be one of {', '.join(ENCODER_MODES)}")
        elif mode == "freeze":
            if value is not None:
                bad("value", "a frozen encoder takes no value")
        elif not _number(value):
            bad("value", f"(={value!r}) is required: a number of increments")
        elif mode == "noise" and value <= 0:
            bad("value", f"(={value!r}) the noise's standard deviation must be > 0 increments")
        else:
            out["value"] = float(value)
        if mode in ENCODER_MODES:
            out["mode"] = mode
    elif kind == "overrun":
        extra: Any = t.get("extra_us")
        if not _number(extra) or extra <= 0:
            bad("extra_us", f"(={extra!r}) is required: simulated compute added per cycle, µs > 0")
        else:
            out["extra_us"] = float(extra)
    elif kind == "load_torque":
        torque: Any = t.get("torque_nm")
        if not _number(torque):
            bad("torque_nm", f"(={torque!r}) is required: a torque in N·m")
        else:
            out["torque_nm"] = float(torque)
    elif kind == "babble":
        can_id: Any = t.get("can_id")
        if isinstance(can_id, bool) or not isinstance(can_id, int) or not 0 <= can_id <= 0x7FF:
            bad("can_id", f"(={can_id!r}) is required: an 11-bit identifier in [0x000, 0x7FF]")
        else:
            out["can_id"] = can_id
        rate: Any = t.get("rate_hz")
        if not _number(rate) or not 0 < rate <= 1e6:
            bad("rate_hz", f"(={rate!r}) is required: frames per second in (0, 1e6]")
        else:
            out["rate_hz"] = float(rate)
    elif kind == "corrupt":
        frames = t.get("frames", "all")
        if frames not in CORRUPT_CLASSES:
            bad("frames", f"(={frames!r}) must be one of {', '.join(CORRUPT_CLASSES)}")
        else:
            out["frames"] = frames
        p: Any = t.get("probability")
        if not _number(p) or not 0 < p <= 1:
            bad("probability", f"(={p!r}) is required: a number in (0, 1]")
        else:
            out["probability"] = float(p)
    elif kind in ("drop", "delay"):
        classes = FRAME_CLASSES if kind == "drop" else DELAY_CLASSES
        frames = t.get("frames", "all")
        if frames not in classes:
            bad("frames", f"(={frames!r}) must be one of {', '.join(classes)}")
        else:
            out["frames"] = frames
        if kind == "drop":
            _drop_params(t, bad, out)
        else:
            _delay_params(t, bad, out)
    return out


def _drop_params(t: Mapping[str, Any], bad: Any, out: dict[str, Any]) -> None:
    p: Any = t.get("probability")
    every: Any = t.get("every")
    if p is not None and every is not None:
        bad("every", "takes either probability or every, not both")
    elif p is not None:
        if not _number(p) or not 0 < p <= 1:
            bad("probability", f"(={p!r}) must be a number in (0, 1]")
        else:
            out["probability"] = float(p)
    elif every is not None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            bad("every", f"(={every!r}) must be an integer >= 1 (every Nth frame is lost)")
        else:
            out["every"] = every


def _delay_params(t: Mapping[str, Any], bad: Any, out: dict[str, Any]) -> None:
    delay: Any = t.get("delay_us", 0.0)
    if not _number(delay) or delay < 0:
        bad("delay_us", f"(={delay!r}) must be a number of µs >= 0")
    else:
        out["delay_us"] = float(delay)
    jitter = t.get("jitter")
    spread: Any = t.get("jitter_us")
    if jitter is None:
        if spread is not None:
            bad("jitter_us", f"needs jitter (one of {', '.join(JITTERS)})")
        elif delay == 0:
            bad("delay_us", "a delay of 0 µs without jitter delays nothing")
    elif jitter not in JITTERS:
        bad("jitter", f"(={jitter!r}) must be one of {', '.join(JITTERS)}")
    elif not _number(spread) or spread < 0:
        # 0 is allowed: no jitter (the nominal point of a jitter sweep, hil sweep)
        bad("jitter_us", f"(={spread!r}) is required with jitter: a number of µs >= 0")
    else:
        out["jitter"] = jitter
        out["jitter_us"] = float(spread)


def load_fault_file(path: str | Path, scenario: str, *, first_index: int) -> tuple[Fault, ...]:
    """The faults of a ``--faults`` file (``[[faults]]`` tables and nothing else).

    Raises
    ------
    ConfigError
        The file is missing or not TOML, or any fault has a problem (every one is named).
    """
    p = Path(path)
    data = read_toml(p, "file", label=f"--faults {p}")
    problems = []
    extra = sorted(set(data) - {"faults"})
    if extra:
        problems.append(
            f"{p}: unknown key(s) {', '.join(extra)} (a --faults file holds [[faults]] only)"
        )
    faults, found = parse_faults(data.get("faults", []), str(p), scenario, first_index=first_index)
    problems += found
    if problems:
        raise ConfigError("; ".join(problems))
    return faults


class _HasFaults(Protocol):
    @property
    def faults(self) -> tuple[Fault, ...]: ...


_V = TypeVar("_V", bound=_HasFaults)


def with_fault_file(variant: _V, path: str | Path | None, scenario: str) -> _V:
    """``variant`` (a :class:`hil.core.config.Variant`) with the faults of a ``--faults`` file
    appended after its own (``path`` None: as it is)."""
    if path is None:
        return variant
    extra = load_fault_file(path, scenario, first_index=len(variant.faults))
    return dataclasses.replace(variant, faults=(*variant.faults, *extra))  # type: ignore[type-var]


def check_mode(faults: Sequence[Fault], mode: str) -> list[str]:
    """The problems of a plan in a run of clock ``mode`` ("lockstep" or "realtime"): a kind of
    :data:`REALTIME_ONLY_KINDS` in lockstep (a ``stall`` stops the controller process on the
    wall clock, which a lockstep run does not follow), one of :data:`LOCKSTEP_ONLY_KINDS` in
    realtime (``delay``, ``babble`` and ``overrun`` act on the lockstep wire and timing model,
    which a realtime run has not: its wire and its controller's compute are the host's own)."""
    if mode == "realtime":
        return [
            f"{f.where}.kind: {f.kind!r} acts on the lockstep wire model only "
            "(run with --mode lockstep)"
            for f in faults
            if f.kind in LOCKSTEP_ONLY_KINDS
        ]
    return [
        f"{f.where}.kind: {f.kind!r} stops the controller process on the wall clock: realtime "
        f"runs only (the run checked is {mode}: --mode realtime)"
        for f in faults
        if f.kind in REALTIME_ONLY_KINDS
    ]


def check_targets(
    faults: Sequence[Fault],
    node_ids: Sequence[int],
    joints: Sequence[str],
    *,
    drive_ids: Sequence[int] | None = None,
    source: str = "",
) -> list[str]:
    """The problems of a plan's targets on a plant: node ids it does not host (a drive_fault:
    that are not drives, ``drive_ids``), joints it does not have (an empty list when every target
    exists)."""
    problems = []
    for f in faults:
        hosts = drive_ids if f.kind == "drive_fault" and drive_ids is not None else node_ids
        missing = [n for n in f.nodes if n not in hosts]
        if missing:
            problems.append(
                f"{f.where}.node: no {'drive' if hosts is drive_ids else 'node'} "
                f"{', '.join(map(str, missing))} on this plant "
                f"({'drives' if hosts is drive_ids else 'nodes'} {', '.join(map(str, hosts))})"
            )
        if f.joint is not None and f.joint not in joints:
            problems.append(
                f"{f.where}.joint: (={f.joint!r}) no such joint (joints: {', '.join(joints)})"
            )
    return [f"{source}{p}" for p in problems]
