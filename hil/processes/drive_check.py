"""The comparison at start-up: the nodes found on the bus against what the controller expects.

What the controller process runs before it configures anything (``hil control --check`` runs it
alone, a dry run): NMT reset communication to all nodes, then canopen's node scan (an SDO upload of
0x1000 to every id, :class:`canopen.network.NodeScanner`) finds who answers; then, by SDO, for each
expected node: device type 0x1000 (CiA 402 drive, CiA 406 encoder), identity 0x1018, error history
0x1003; for a drive the supported modes 0x6502 (CST needed), rated torque 0x6076 and current
0x6075, max torque 0x6072, encoder resolution 0x608F and gear ratio 0x6091 (optional in CiA 402:
absent, they are taken from the design and reported), polarity 0x607E (optional, 0 expected),
and the clock mode 0x2002 (:data:`drives.objects.CLOCK_MODES`; absent on a physical drive, which
runs on the wall clock); for an encoder its resolution 0x6001 and range 0x6002.

Each becomes a :class:`Row`: found, expected, what the start-up will write, and a status. A
``mismatch`` refuses the run; ``absent`` (an optional object taken from the design) and ``info``
do not. Nothing here enables a power stage or writes anything but the NMT reset.

What is expected comes from :func:`expected_nodes`, today from the design model the controller is
built on (the scenario's plant); a scenario's own design table can take its place there alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import canopen

from drives.client import DriveClient, DriveScaling, EncoderClient, Identity, NodeClient
from drives.nmt import ALL_NODES, NmtCommand, nmt_message
from drives.objects import CLOCK_MODE_INDEX, CLOCK_MODES
from hil.core.errors import BusTimeoutError, HilError
from hil.processes.bus_plan import BusPlan
from hil.processes.drive_data import drive_parameters
from hil.transport.bus_load import wire_bits
from plant_emulator.plant import CoupledPlant

__all__ = [
    "DriveExpected",
    "Expected",
    "MismatchError",
    "Row",
    "compare",
    "expected_nodes",
    "format_table",
    "mismatches",
    "refusal",
    "scan",
]

_U8, _U16, _U32, _I8 = 0x0005, 0x0006, 0x0007, 0x0002
#: the most the scan waits for the nodes' answers (s): all of it where an expected node is silent
SCAN_WAIT_S = 0.3
#: a node's time to answer the scan's SDO request, beyond the requests' own wire time (s)
SCAN_ANSWER_S = 0.02
#: the most the scan waits for the expected nodes' boot-ups after its NMT reset (s)
BOOT_WAIT_S = 0.05
#: how often the scan looks whether its answers are in (s)
_SCAN_POLL_S = 0.002
#: relative tolerance of the gear ratio and the encoder resolution
RATIO_TOL = 1e-6

Status = Literal["ok", "mismatch", "absent", "info"]


class MismatchError(HilError):
    """The nodes on the bus are not the ones the scenario expects (every mismatch listed)."""


@dataclass(frozen=True)
class Row:
    """One line of the comparison: ``node`` (None: the bus as a whole), the object, what was
    found, what is expected, what the start-up will write, and the verdict."""

    node: int | None
    item: str
    found: str
    expected: str
    will_write: str = ""
    status: Status = "ok"

    def __str__(self) -> str:
        where = "bus" if self.node is None else f"node {self.node}"
        return f"{where}: {self.item}: found {self.found}, expected {self.expected}"


@dataclass(frozen=True)
class DriveExpected:
    """What one drive must show: its scaling (the design's data sheet) and its identity."""

    rated_torque_mnm: int
    rated_current_ma: int
    max_torque_permille: int
    increments_per_rev: float
    gear_ratio: float
    identity: Identity | None = None

    @property
    def scaling(self) -> DriveScaling:
        """As :class:`~drives.client.DriveScaling`: what an absent 0x608F / 0x6091 is taken as."""
        return DriveScaling(
            rated_torque_nm=self.rated_torque_mnm / 1000.0,
            rated_current_a=self.rated_current_ma / 1000.0,
            max_torque_permille=self.max_torque_permille,
            increments_per_rev=self.increments_per_rev,
            gear_ratio=self.gear_ratio,
        )


@dataclass(frozen=True)
class Expected:
    """What the controller expects on the bus: a drive per actuated joint, an encoder per passive
    joint (its resolution, measuring units per revolution), its own clock mode."""

    drives: tuple[DriveExpected, ...]
    encoder_cpr: tuple[int, ...]
    mode: str
    encoder_identity: tuple[Identity | None, ...] = field(default=())


def expected_nodes(
    design: CoupledPlant,
    encoder_cpr: int,
    mode: str,
    identities: Sequence[Identity | None] = (),
) -> Expected:
    """What the nodes must show, from the controller's design model.

    The one place the comparison takes its expectation from: the design model's drives (their
    data sheet, :func:`hil.processes.drive_data.drive_parameters`), the passive joints' encoder
    resolution, the controller's clock ``mode``, and the identities (0x1018) the bus
    configuration asks for, drives first, then encoders (None: not checked).
    """
    drives = []
    n_act = len(design.drives)
    ids = list(identities) + [None] * (n_act + len(design.mechanism.passive) - len(identities))
    for k, d in enumerate(design.drives):
        p = drive_parameters(d)
        drives.append(
            DriveExpected(
                rated_torque_mnm=p[0x6076],
                rated_current_ma=p[0x6075],
                max_torque_permille=p[0x6072],
                increments_per_rev=p[(0x608F, 1)] / p[(0x608F, 2)],
                gear_ratio=p[(0x6091, 1)] / p[(0x6091, 2)],
                identity=ids[k],
            )
        )
    n_enc = len(design.mechanism.passive)
    return Expected(tuple(drives), (encoder_cpr,) * n_enc, mode, tuple(ids[n_act:]))


def scan(
    network: canopen.Network,
    master: int,
    expected: Sequence[int] = (),
    *,
    bitrate: float = 1e6,
) -> list[int]:
    """NMT reset communication to all nodes, then canopen's node scan: the ids that answer.

    The scan waits for what it needs, not a fixed time: for the boot-ups of the ``expected``
    nodes after the reset (a node that has not booted answers no SDO; at most
    :data:`BOOT_WAIT_S`), then for the answers to the 127 requests until every expected node has
    answered and :data:`SCAN_ANSWER_S` has passed since the last request was on the wire (its
    wire time at ``bitrate``, bit/s, or its hand-over to the bus, the later), so that a node the
    scenario does not have answers in that time too; at most :data:`SCAN_WAIT_S` (all of it
    where an expected node does not answer).
    """
    assert network.bus is not None  # connected
    want = {n for n in expected if n != master}
    booted: set[int] = set()

    def boot_up(can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) == 1 and data[0] == 0:  # a boot-up, not a heartbeat
            booted.add(can_id - 0x700)

    for n in want:
        network.subscribe(0x700 + n, boot_up)
    try:
        t0 = time.monotonic()
        network.bus.send(nmt_message(NmtCommand.RESET_COMMUNICATION, ALL_NODES))
        _wait(lambda: want <= booted, t0, t0 + BOOT_WAIT_S)
    finally:
        for n in want:
            network.unsubscribe(0x700 + n, boot_up)
    network.scanner.reset()
    t1 = time.monotonic()
    network.scanner.search()
    # the requests are on the wire by the later of their wire time (as 8 zero bytes each: the
    # most stuff bits, so never less than theirs) and their hand-over to the bus
    sent = max(t1 + 127 * wire_bits(0x67F, bytes(8), False) / bitrate, time.monotonic())
    _wait(lambda: want <= set(network.scanner.nodes), sent + SCAN_ANSWER_S, t1 + SCAN_WAIT_S)
    return sorted(n for n in network.scanner.nodes if n != master)


def _wait(done: Callable[[], bool], t_min: float, t_max: float) -> None:
    """Until ``done()`` from monotonic time ``t_min`` on, or until ``t_max``."""
    while True:
        now = time.monotonic()
        if now >= t_max or (now >= t_min and done()):
            return
        time.sleep(min(_SCAN_POLL_S, max(0.0, t_max - now)))


def compare(
    network: canopen.Network,
    plan: BusPlan,
    drives: Sequence[DriveClient],
    encoders: Sequence[EncoderClient],
    expected: Expected,
) -> list[Row]:
    """Every row of the comparison (see the module docstring); ``network`` connected, its
    notifier running.

    Raises
    ------
    BusTimeoutError
        No node answers at all, or an expected node stops answering.
    ProtocolError
        An SDO abort on a mandatory object.
    """
    found = scan(network, plan.nodes.master, plan.nodes.all, bitrate=plan.bus.bitrate)
    want = list(plan.nodes.all)
    rows = [
        Row(
            None,
            "nodes",
            _ids(found),
            _ids(want),
            status="ok" if found == want else "mismatch",
        )
    ]
    if not found:
        raise BusTimeoutError(f"no node answers on the bus (expected nodes {_ids(want)})")
    for k, c in enumerate(drives):
        if c.config.node_id in found:
            rows += _drive_rows(c, k, plan, expected.drives[k], expected.mode)
    for e, enc in enumerate(encoders):
        if enc.config.node_id in found:
            ident = expected.encoder_identity[e] if e < len(expected.encoder_identity) else None
            rows += _encoder_rows(enc, plan, expected.encoder_cpr[e], ident)
    return rows


def _ids(ids: Sequence[int]) -> str:
    return f"{len(ids)} ({', '.join(map(str, ids)) or 'none'})"


def _common_rows(c: NodeClient, profile: int, identity: Identity | None) -> list[Row]:
    nid = c.config.node_id
    rows = []
    device_type = c.read(0x1000, 0, _U32)
    rows.append(
        Row(
            nid,
            "0x1000 device type",
            f"0x{device_type:08X} (CiA {device_type & 0xFFFF})",
            f"CiA {profile}",
            status="ok" if device_type & 0xFFFF == profile else "mismatch",
        )
    )
    entries = c.read(0x1018, 0, _U8)
    for sub, name in ((1, "vendor_id"), (2, "product_code"), (3, "revision")):
        got = c.read(0x1018, sub, _U32) if sub <= entries else None
        want = getattr(identity, name) if identity is not None else None
        shown = "absent" if got is None else f"0x{got:08X}"
        if want is None:
            rows.append(Row(nid, f"0x1018:{sub} {name}", shown, "-", status="info"))
        else:
            rows.append(
                Row(
                    nid,
                    f"0x1018:{sub} {name}",
                    shown,
                    f"0x{want:08X}",
                    status="ok" if got == want else "mismatch",
                )
            )
    n_errors = c.read_optional(0x1003, 0, _U8)
    if n_errors is None:
        rows.append(Row(nid, "0x1003 error history", "absent", "-", status="info"))
    else:
        codes = [c.read(0x1003, sub, _U32) & 0xFFFF for sub in range(1, n_errors + 1)]
        shown = ", ".join(f"0x{v:04X}" for v in codes) if codes else "empty"
        rows.append(Row(nid, "0x1003 error history", shown, "-", status="info"))
    return rows


def _drive_rows(c: DriveClient, k: int, plan: BusPlan, want: DriveExpected, mode: str) -> list[Row]:
    nid = c.config.node_id
    cfg = c.config
    rows = _common_rows(c, 402, want.identity)
    modes = c.read(0x6502, 0, _U32)
    cst = bool(modes & (1 << 9))
    rows.append(
        Row(
            nid,
            "0x6502 supported modes",
            f"0x{modes:08X}",
            "CST (bit 9)",
            f"0x6060 = {int(cfg.mode)}",
            "ok" if cst else "mismatch",
        )
    )
    for index, name, unit, got_raw, expected_raw in (
        (0x6076, "rated torque", "mN·m", c.read(0x6076, 0, _U32), want.rated_torque_mnm),
        (0x6075, "rated current", "mA", c.read(0x6075, 0, _U32), want.rated_current_ma),
        (0x6072, "max torque", "‰", c.read(0x6072, 0, _U16), want.max_torque_permille),
    ):
        rows.append(
            Row(
                nid,
                f"0x{index:04X} {name}",
                f"{got_raw} {unit}",
                f"{expected_raw} {unit}",
                status="ok" if got_raw == expected_raw else "mismatch",
            )
        )
    for index, name, expected_value in (
        (0x608F, "encoder increments / motor rev", want.increments_per_rev),
        (0x6091, "gear ratio", want.gear_ratio),
    ):
        num = c.read_optional(index, 1, _U32)
        den = c.read_optional(index, 2, _U32) if num is not None else None
        if num is None or den is None:
            rows.append(
                Row(
                    nid,
                    f"0x{index:04X} {name}",
                    "absent",
                    f"{expected_value:g}",
                    status="absent",
                )
            )
            continue
        value = num / den if den else float("nan")
        same = abs(value - expected_value) <= RATIO_TOL * abs(expected_value)
        rows.append(
            Row(
                nid,
                f"0x{index:04X} {name}",
                f"{num}/{den} = {value:g}",
                f"{expected_value:g}",
                status="ok" if same else "mismatch",
            )
        )
    polarity = c.read_optional(0x607E, 0, _U8)
    rows.append(
        Row(
            nid,
            "0x607E polarity",
            "absent" if polarity is None else f"0x{polarity:02X}",
            "0x00",
            status="absent" if polarity is None else "ok" if polarity == 0 else "mismatch",
        )
    )
    code = c.read_optional(CLOCK_MODE_INDEX, 0, _U8)
    clock = "realtime" if code is None else CLOCK_MODES.get(code, f"unknown ({code})")
    rows.append(
        Row(
            nid,
            f"0x{CLOCK_MODE_INDEX:04X} clock mode",
            clock if code is not None else "absent (wall clock: realtime)",
            mode,
            status="ok" if clock == mode else "mismatch",
        )
    )
    rows.append(
        Row(
            nid,
            "monitoring",
            "-",
            "-",
            _monitoring(plan, cfg.producer_heartbeat_ms),
            "info",
        )
    )
    rows.append(Row(nid, "PDO mapping", "-", "-", _mapping(cfg.rpdos, cfg.tpdos), "info"))
    limits = plan.drive_limits(k, want.scaling)
    if limits is not None:
        parts = []
        if limits.position_inc is not None:
            parts.append(f"0x607D = {list(limits.position_inc)}")
        if limits.velocity_inc_s is not None:
            parts.append(f"0x607F = {limits.velocity_inc_s}")
        if limits.torque_permille is not None:
            parts.append(f"0x6072 = {limits.torque_permille}")
        rows.append(Row(nid, "limits (read back)", "-", "-", ", ".join(parts), "info"))
    etl = plan.bus.enable_torque_limit
    if etl is not None:
        rows.append(Row(nid, "first enable", "-", "-", f"0x6072 at {etl:g} of it", "info"))
    return rows


def _encoder_rows(
    c: EncoderClient, plan: BusPlan, cpr: int, identity: Identity | None
) -> list[Row]:
    nid = c.config.node_id
    rows = _common_rows(c, 406, identity)
    resolution, span = c.read(0x6001, 0, _U32), c.read(0x6002, 0, _U32)
    rows.append(
        Row(
            nid,
            "0x6001 resolution",
            f"{resolution} /rev",
            f"{cpr} /rev",
            status="ok" if resolution == cpr else "mismatch",
        )
    )
    rows.append(Row(nid, "0x6002 measuring range", f"{span}", "-", status="info"))
    cfg = c.config
    rows.append(
        Row(nid, "monitoring", "-", "-", _monitoring(plan, cfg.producer_heartbeat_ms), "info")
    )
    rows.append(Row(nid, "PDO mapping", "-", "-", _mapping(cfg.rpdos, cfg.tpdos), "info"))
    return rows


def _monitoring(plan: BusPlan, producer_ms: int) -> str:
    cfg = plan.drive_startup(0) if plan.nodes.drives else plan.encoder_startup(0)
    return (
        f"0x1017 = {producer_ms} ms, 0x1016:1 = master {plan.nodes.master} "
        f"{cfg.consumer_heartbeat_ms} ms, 0x1006 = {plan.sync_window_us} µs"
    )


def _mapping(rpdos: Sequence[object], tpdos: Sequence[object]) -> str:
    def names(pdos: Sequence[object], kind: str) -> list[str]:
        return [
            f"{kind}{n} {'+'.join(getattr(p, 'signals', ()))}"
            for n, p in enumerate(pdos, 1)
            if p is not None
        ]

    return "; ".join(names(rpdos, "RPDO") + names(tpdos, "TPDO"))


def mismatches(rows: Sequence[Row]) -> list[Row]:
    """The rows that refuse the run."""
    return [r for r in rows if r.status == "mismatch"]


def format_table(rows: Sequence[Row]) -> str:
    """The comparison as a text table: node, object, found, expected, will write, status."""
    head = ("node", "object", "found", "expected", "will write", "status")
    cells = [
        (
            "bus" if r.node is None else str(r.node),
            r.item,
            r.found,
            r.expected,
            r.will_write,
            r.status,
        )
        for r in rows
    ]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(head)]
    widths[4] = min(widths[4], 60)

    def line(c: Sequence[str]) -> str:
        return "  ".join(v.ljust(w) for v, w in zip(c, widths, strict=True)).rstrip()

    out = [line(head), line(["-" * w for w in widths])]
    out += [line(c) for c in cells]
    return "\n".join(out)


def refusal(rows: Sequence[Row]) -> MismatchError:
    """The error that refuses the run, naming every mismatch."""
    bad = mismatches(rows)
    return MismatchError(
        f"{len(bad)} mismatch(es) between the bus and the scenario: "
        + "; ".join(str(r) for r in bad)
    )
