"""``hil dbc [SCENARIO] --out FILE.dbc [--variant V] [--rate HZ]``: the bench's frames as a DBC.

Writes, with cantools, the CAN database of a scenario's bus, so that a user's CAN tools (cantools
itself, SavvyCAN, Vector's CANalyzer, Wireshark's DBC plugin ...) decode the bench's frames by
name and in SI units: for each node (a drive per actuated joint, an encoder per passive joint,
the node ids of the bus plan) the PDOs the master maps (:mod:`hil.processes.bus_plan`), its
heartbeat (NMT state, with the states' names) and its EMCY, the master's SYNC and heartbeat.

Every PDO signal carries the scaling of the drive's own objects (the emulated drive's power-on
values, as a physical drive's data sheet gives them: 0x6076 rated torque, 0x608F encoder
increments, 0x6091 gear ratio, 0x6075 rated current; 0x6001 for an encoder): a position in rad
at the joint, a torque in N·m at the joint (``Nm``), a current in A. Byte order is CANopen's,
little endian. The message comments name the node, the joint and the CiA object of each signal;
the cycle time of a synchronous PDO is the control period (``--rate`` overrides the scenario's).
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path
from typing import Any

from hil.commands._common import add_bus_config_argument
from hil.core.errors import ConfigError

__all__ = ["NMT_STATE_NAMES", "pdo_database", "register"]

#: the NMT states a heartbeat carries (CiA 301), as the DBC's value table names them
NMT_STATE_NAMES = {0: "boot_up", 4: "stopped", 5: "operational", 127: "pre_operational"}
#: DBC units (ASCII: the DBC files of most tools are cp1252 text)
_RAD, _RAD_S, _NM, _AMP = "rad", "rad/s", "Nm", "A"
_IDENT = re.compile(r"[^A-Za-z0-9_]")


def register(sub: Any, name: str, help_text: str) -> None:
    p: argparse.ArgumentParser = sub.add_parser(name, help=help_text, description=__doc__)
    p.add_argument(
        "scenario", nargs="?", type=Path, help="scenario file (default: scenarios/motor_step.toml)"
    )
    p.add_argument("--out", type=Path, required=True, metavar="FILE.dbc", help="the DBC to write")
    p.add_argument("--variant", help="scenario variant (default: the first)")
    p.add_argument("--rate", type=float, help="override control.rate_hz (Hz): the PDOs' cycle time")
    add_bus_config_argument(p)
    # what select_variant reads besides: no duration override, no polling
    p.set_defaults(func=run, default_scenario="motor_step", duration=None, poll_us=0.0)


def run(args: argparse.Namespace) -> int:
    import cantools

    from hil.commands._common import bus_config_of, select_variant

    if args.out.suffix.lower() != ".dbc":
        raise ConfigError(f"--out {args.out}: a DBC file's name ends in .dbc")
    scenario, variant = select_variant(args)
    db = pdo_database(variant, bus_config_of(args, scenario))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cantools.database.dump_file(db, str(args.out), database_format="dbc")
    nodes = ", ".join(str(n.comment).split(":")[0] + f" {n.name}" for n in db.nodes)
    print(f"hil dbc: {args.out}: {len(db.messages)} messages; {nodes}")
    return 0


def _name(text: str) -> str:
    """A DBC identifier (C identifier) made of ``text``."""
    name = _IDENT.sub("_", text)
    return name if name[:1].isalpha() or name[:1] == "_" else f"n_{name}"


def _node_ids(plant: Any, bus: Any) -> Any:
    """The node ids of the plant on the bus: those of the bus file (``[bus.nodes]``,
    ``master_node_id``), else the bench's (drives 1..n, encoders next, the master 100)."""
    from hil.core.config import BusConfig
    from hil.processes.bus_plan import NodeIds

    mech = plant.mechanism
    config = bus if bus is not None else BusConfig()
    return NodeIds.for_mechanism(config, mech.joint_names, mech.actuated, mech.passive)


def _drive_scales(parameters: dict[Any, Any]) -> dict[str, tuple[float, str]]:
    """Per PDO signal of a drive: (SI units per raw unit, unit), from its scaling objects."""
    increments = parameters[(0x608F, 1)] / parameters[(0x608F, 2)]  # per motor revolution
    gear = parameters[(0x6091, 1)] / parameters[(0x6091, 2)]  # motor revolutions per joint rev
    rad = 2.0 * math.pi / (increments * gear)  # rad at the joint per increment
    nm = gear * parameters[0x6076] / 1e6  # N·m at the joint per per mille of 0x6076 (mN·m)
    amp = parameters[0x6075] / 1e6  # A per per mille of 0x6075 (mA)
    return {
        "position_actual": (rad, _RAD),
        "target_position": (rad, _RAD),
        "velocity_actual": (rad, _RAD_S),
        "target_velocity": (rad, _RAD_S),
        "torque_actual": (nm, _NM),
        "target_torque": (nm, _NM),
        "max_torque": (nm, _NM),
        "current_actual": (amp, _AMP),
    }


def _pdo_message(
    cantools: Any,
    *,
    frame_id: int,
    name: str,
    joint: str,
    signals: tuple[str, ...],
    scales: dict[str, tuple[float, str]],
    sender: str,
    receiver: str,
    comment: str,
    cycle_ms: int | None,
) -> Any:
    from cantools.database.conversion import BaseConversion

    from drives.objects import SIGNALS

    out = []
    start = 0
    for sig_name in signals:
        sig = SIGNALS[sig_name]
        dtype = sig.type
        scale, unit = scales.get(sig_name, (1.0, ""))
        signed = dtype.low < 0
        out.append(
            cantools.database.Signal(
                f"{joint}_{sig_name}",
                start=start,
                length=dtype.bits,
                byte_order="little_endian",
                is_signed=signed,
                conversion=BaseConversion.factory(scale=scale, offset=0.0),
                minimum=dtype.low * scale,
                maximum=dtype.high * scale,
                unit=unit or None,
                comment=f"0x{sig.index:04X} sub {sig.subindex}: {sig.description}, raw in "
                f"{sig.unit}" + (f"; 1 raw = {scale:.9g} {unit}" if unit else ""),
                receivers=[receiver],
            )
        )
        start += dtype.bits
    return cantools.database.Message(
        frame_id=frame_id,
        name=name,
        length=(start + 7) // 8,
        signals=out,
        senders=[sender],
        comment=comment,
        cycle_time=cycle_ms,
    )


def _heartbeat(cantools: Any, nid: int, node: str) -> Any:
    from cantools.database.conversion import BaseConversion

    from drives import cob_ids

    state = cantools.database.Signal(
        f"{node}_nmt_state",
        start=0,
        length=7,
        conversion=BaseConversion.factory(choices=dict(NMT_STATE_NAMES)),  # type: ignore[arg-type]
        minimum=0,
        maximum=127,
        comment="NMT state (CiA 301 heartbeat)",
    )
    return cantools.database.Message(
        frame_id=cob_ids.heartbeat(nid),
        name=f"{node}_heartbeat",
        length=1,
        signals=[state],
        senders=[node],
        comment=f"node {nid}: heartbeat (NMT error control)",
    )


def _emcy(cantools: Any, nid: int, node: str) -> Any:
    from drives import cob_ids

    def field(name: str, start: int, length: int, comment: str) -> Any:
        return cantools.database.Signal(
            f"{node}_{name}", start=start, length=length, comment=comment
        )

    return cantools.database.Message(
        frame_id=cob_ids.emcy(nid),
        name=f"{node}_EMCY",
        length=8,
        signals=[
            field("emcy_error_code", 0, 16, "CiA 301 / 402 error code (0 = error reset)"),
            field("emcy_error_register", 16, 8, "0x1001 error register"),
            field("emcy_manufacturer", 24, 40, "manufacturer-specific error field"),
        ],
        senders=[node],
        comment=f"node {nid}: emergency object",
    )


def pdo_database(variant: Any, bus: Any = None) -> Any:
    """The cantools database of ``variant``'s bus (see the module's docstring).

    Parameters
    ----------
    variant : hil.core.config.Variant
        Its plant (drives, encoders, joint names) and its control rate (cycle times).
    bus : hil.core.config.BusConfig, optional
        The bus file (its node ids); None: the bench's defaults.

    Returns
    -------
    cantools.database.can.Database
    """
    import cantools

    from drives import cob_ids
    from hil.processes.bus_plan import DRIVE_RPDOS, DRIVE_TPDOS, ENCODER_TPDOS
    from hil.processes.emulator import drive_parameters, encoder_parameters
    from plant_emulator.build import build_plant

    plant = build_plant(variant.plant)
    mech = plant.mechanism
    ids = _node_ids(plant, bus)
    period_ms = 1e3 / variant.control.rate_hz
    cycle_ms = round(period_ms) if abs(period_ms - round(period_ms)) < 1e-9 else None
    master = "master"
    nodes = [cantools.database.Node(master, comment=f"node {ids.master}: CANopen master")]
    messages = [
        cantools.database.Message(
            frame_id=cob_ids.SYNC,
            name="SYNC",
            length=0,
            signals=[],
            senders=[master],
            comment=f"SYNC, every control period ({period_ms:g} ms)",
            cycle_time=cycle_ms,
        ),
        _heartbeat(cantools, ids.master, master),
    ]

    def pdos(
        kind: str, configs: tuple[Any, ...], *, nid: int, node: str, joint: str, scales: Any
    ) -> None:
        for n, pdo in enumerate(configs, start=1):
            frame_id = pdo.cob_id if pdo.cob_id is not None else _pdo_cob(kind, n, nid)
            tx = kind == "TPDO"
            messages.append(
                _pdo_message(
                    cantools,
                    frame_id=frame_id,
                    name=f"{node}_{kind}{n}",
                    joint=node,
                    signals=pdo.signals,
                    scales=scales,
                    sender=node if tx else master,
                    receiver=master if tx else node,
                    comment=f"node {nid}, joint {joint}: {kind}{n}, synchronous "
                    f"(transmission type {pdo.transmission_type})",
                    cycle_ms=cycle_ms if 1 <= pdo.transmission_type <= 240 else None,
                )
            )

    for nid, drive, j in zip(ids.drives, plant.drives, mech.actuated, strict=True):
        joint = mech.joint_names[j]
        node = _name(joint)
        nodes.append(cantools.database.Node(node, comment=f"node {nid}: CiA 402 drive of {joint}"))
        scales = _drive_scales(drive_parameters(drive))
        pdos("RPDO", DRIVE_RPDOS, nid=nid, node=node, joint=joint, scales=scales)
        pdos("TPDO", DRIVE_TPDOS, nid=nid, node=node, joint=joint, scales=scales)
        messages += [_heartbeat(cantools, nid, node), _emcy(cantools, nid, node)]
    cpr = variant.plant.passive_encoder_cpr
    for nid, j in zip(ids.encoders, mech.passive, strict=True):
        joint = mech.joint_names[j]
        node = _name(f"{joint}_encoder")
        nodes.append(
            cantools.database.Node(node, comment=f"node {nid}: CiA 406 encoder of {joint}")
        )
        parameters = encoder_parameters(cpr)
        scale = 2.0 * math.pi / parameters[0x6001]
        scales = {"position_value": (scale, _RAD)}
        pdos("TPDO", ENCODER_TPDOS, nid=nid, node=node, joint=joint, scales=scales)
        # the position counts modulo the encoder's total range 0x6002: that is its maximum
        value = messages[-1].get_signal_by_name(f"{node}_position_value")
        value.maximum = (parameters[0x6002] - 1) * scale
        value.comment = (
            f"{value.comment}; counts modulo 0x6002 = {parameters[0x6002]} "
            f"({parameters[0x6002] // parameters[0x6001]} revolutions)"
        )
        messages += [_heartbeat(cantools, nid, node), _emcy(cantools, nid, node)]
    return cantools.database.Database(messages=messages, nodes=nodes)


def _pdo_cob(kind: str, n: int, nid: int) -> int:
    """CiA 301's pre-defined COB-ID of PDO ``n`` (1..4) of node ``nid``."""
    from drives import cob_ids

    return cob_ids.tpdo(nid, n) if kind == "TPDO" else cob_ids.rpdo(nid, n)
