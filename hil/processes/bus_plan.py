"""The bus plan of a run: the node ids, the PDO set the master maps, the heartbeat periods.

One plan, shared by the three that must agree on it: the emulator (the node ids it hosts), the
controller process (what it configures at start-up and what it routes each cycle) and
``hil check`` (the frames of one SYNC cycle it models on the wire). Every COB-ID is CiA 301's
pre-defined connection set (:mod:`drives.cob_ids`); every frame length comes from the PDO mapping
(:class:`drives.client.PdoConfig`, whose signals' data types :mod:`drives.objects` gives).

Node ids: the drives of the actuated joints 1..n_act (in the order of ``mechanism.actuated``), then
an encoder for each passive joint, the master 100; or those of the bus file
(:class:`hil.core.config.BusConfig`: ``[bus]`` in the scenario or ``--bus-config FILE``, which
also gives the master's heartbeat period, the identities and the reactions to a lost master).
The PDO set, synchronous (every SYNC)::

    drive RPDO1    0x200 + id   controlword 0x6040, target torque 0x6071           4 bytes
    drive TPDO1    0x180 + id   statusword 0x6041, position actual 0x6064,
                                torque actual 0x6077                               8 bytes
    encoder TPDO1  0x180 + id   position value 0x6004 (CiA 406)                    4 bytes

which is the emulated nodes' power-on mapping too (the master writes it anyway, as it would on a
physical drive). Heartbeats: the master produces its own every :data:`HEARTBEAT_MS`, the nodes
theirs on staggered periods (:data:`NODE_HEARTBEAT_MS`), and the nodes consume the master's with
:data:`CONSUMER_HEARTBEAT_MS`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from drives import cob_ids
from drives.cia402 import OperationMode
from drives.client import (
    DriveLimits,
    DriveScaling,
    DriveStartup,
    EncoderStartup,
    Identity,
    PdoConfig,
)
from drives.nmt import NmtState, heartbeat_message, sync_message
from hil.core.config import BusConfig
from hil.core.errors import ConfigError
from hil.transport.bus_timing import Frame, QueuedFrame

__all__ = [
    "BOOT_TIMEOUT_S",
    "CONSUMER_FACTOR",
    "CONSUMER_HEARTBEAT_MS",
    "DRIVE_RPDOS",
    "DRIVE_TPDOS",
    "ENCODER_TPDOS",
    "HEARTBEAT_MS",
    "MASTER_CONSUMER_FACTOR",
    "MASTER_NODE_ID",
    "NODE_HEARTBEAT_MS",
    "STATE_TIMEOUT_S",
    "SYNC_WINDOW_PERIODS",
    "BusPlan",
    "NodeIds",
    "check_joints",
    "node_heartbeat_ms",
]

#: node id of the master (its heartbeat, 0x700 + 100, is what the nodes consume)
MASTER_NODE_ID = 100
#: the master's heartbeat producer period (ms)
HEARTBEAT_MS = 100
#: the nodes' heartbeat periods (ms), staggered so that heartbeats rarely share a SYNC cycle: with
#: every node on 100 ms their heartbeats would all land in the same cycle and, on the gymnast at
#: 1 kHz, push that cycle past 100 % of a 1 Mbit/s wire. Node k of :attr:`NodeIds.all` (drives,
#: then encoders) takes entry ``k % len``.
NODE_HEARTBEAT_MS = (97, 101, 103, 107, 109, 113, 127, 131)
#: the master declares a node's heartbeat lost after this many of its producer periods
MASTER_CONSUMER_FACTOR = 1.5
#: 0x1016: a node reacts when the master's heartbeat is missing this many of its periods ...
CONSUMER_FACTOR = 3
#: ... that is this long (ms) at the bench's :data:`HEARTBEAT_MS`
CONSUMER_HEARTBEAT_MS = CONSUMER_FACTOR * HEARTBEAT_MS
#: 0x1006, the communication cycle the nodes watch SYNC against, in SYNC periods: a node declares
#: SYNC lost after 1.5 x 0x1006 without one (CANopenNode's margin). Declaring 4 periods gives 6
#: periods of tolerance: a noisy host's SYNC lateness (p99 ~0.3 ms, worst ~1 ms here) would
#: otherwise trip 1.5 periods at 1 kHz. Lockstep runs are immune either way.
SYNC_WINDOW_PERIODS = 4
#: how long the master waits for a node's boot-up, and for each confirmation at start-up (s)
BOOT_TIMEOUT_S = 5.0
STATE_TIMEOUT_S = 5.0

#: what the master maps on a drive: RPDO1 (controlword, target torque) ...
DRIVE_RPDOS: tuple[PdoConfig, ...] = (PdoConfig(("controlword", "target_torque")),)
#: ... and TPDO1 (statusword, position actual, torque actual)
DRIVE_TPDOS: tuple[PdoConfig, ...] = (
    PdoConfig(("statusword", "position_actual", "torque_actual")),
)
#: what the master maps on an encoder: TPDO1 (position value)
ENCODER_TPDOS: tuple[PdoConfig, ...] = (PdoConfig(("position_value",)),)


def node_heartbeat_ms(index: int) -> int:
    """Heartbeat producer period (ms) of the ``index``-th node of :attr:`NodeIds.all`."""
    return NODE_HEARTBEAT_MS[index % len(NODE_HEARTBEAT_MS)]


@dataclass(frozen=True)
class NodeIds:
    """Node ids of a plant on the bus.

    Attributes
    ----------
    drives : tuple of int
        The CiA 402 drives, one per actuated joint, in the order of ``mechanism.actuated``.
    encoders : tuple of int
        The CiA 406 encoders, one per passive joint, in the order of ``mechanism.passive``.
    master : int
        The master (the controller process).

    Raises
    ------
    ConfigError
        An id outside 1..127, or one used twice.
    """

    drives: tuple[int, ...]
    encoders: tuple[int, ...]
    master: int = MASTER_NODE_ID

    def __post_init__(self) -> None:
        ids = (*self.drives, *self.encoders, self.master)
        bad = [nid for nid in ids if not 1 <= nid <= cob_ids.MAX_NODE_ID]
        if bad:
            raise ConfigError(f"node ids {bad} outside [1, {cob_ids.MAX_NODE_ID}]")
        if len(set(ids)) != len(ids):
            raise ConfigError(f"node ids {self} name a node twice")

    @classmethod
    def for_plant(cls, n_drives: int, n_encoders: int) -> NodeIds:
        """The bench's ids: drives 1..n_drives, encoders next, the master 100."""
        return cls(
            tuple(range(1, n_drives + 1)), tuple(range(n_drives + 1, n_drives + n_encoders + 1))
        )

    @classmethod
    def for_mechanism(
        cls,
        bus: BusConfig,
        joint_names: Sequence[str],
        actuated: Sequence[int],
        passive: Sequence[int],
    ) -> NodeIds:
        """The ids of the bus file ``bus`` (``[bus.nodes]``, ``master_node_id``), else the
        bench's (:meth:`for_plant`) with the file's master.

        Raises
        ------
        ConfigError
            A joint name the mechanism does not have, a joint without a node id where others
            have one, a drive's key (identity aside) on a passive joint.
        """
        check_joints(bus, joint_names, actuated)
        if not bus.nodes:
            ids = cls.for_plant(len(actuated), len(passive))
            return cls(ids.drives, ids.encoders, bus.master_node_id)
        missing = [joint_names[j] for j in (*actuated, *passive) if joint_names[j] not in bus.nodes]
        if missing:
            raise ConfigError(
                f"{bus.source}: nodes: no node id for joint(s) {', '.join(missing)} (every joint "
                "or none)"
            )
        return cls(
            tuple(bus.nodes[joint_names[j]] for j in actuated),
            tuple(bus.nodes[joint_names[j]] for j in passive),
            bus.master_node_id,
        )

    @property
    def all(self) -> tuple[int, ...]:
        """Every node but the master: the drives, then the encoders."""
        return (*self.drives, *self.encoders)


def check_joints(bus: BusConfig, joint_names: Sequence[str], actuated: Sequence[int]) -> None:
    """Every joint the bus file names is one of the mechanism's; limits, zero offsets only on
    the joints a drive moves.

    Raises
    ------
    ConfigError
        Names the key and the joints the mechanism has.
    """
    drives = {joint_names[j] for j in actuated}
    for joint, keys in bus.joints_named().items():
        if joint not in joint_names:
            raise ConfigError(
                f"{bus.source}: {keys[0]}: no joint {joint!r}; the mechanism has "
                f"{', '.join(joint_names)}"
            )
        drive_only = [k for k in keys if k.split(".")[1] in ("limits", "zero_offset")]
        if joint not in drives and drive_only:
            raise ConfigError(
                f"{bus.source}: {drive_only[0]}: joint {joint!r} has no drive (passive); "
                f"the drives move {', '.join(sorted(drives))}"
            )


@dataclass(frozen=True)
class BusPlan:
    """The plan of one run: its nodes at its SYNC period.

    Attributes
    ----------
    nodes : NodeIds
        Who is on the bus.
    period_s : float
        SYNC period (s).
    """

    nodes: NodeIds
    period_s: float
    #: the bus file (identity, reactions to a lost master, heartbeat period)
    bus: BusConfig = field(default_factory=BusConfig)
    #: the joint of each node of :attr:`NodeIds.all` (drives, then encoders); empty: unnamed
    joints: tuple[str, ...] = ()

    @property
    def heartbeat_ms(self) -> int:
        """The master's heartbeat producer period (ms), the bus file's."""
        return self.bus.heartbeat_ms

    def node_heartbeat_ms(self, index: int) -> int:
        """The ``index``-th node's heartbeat period (ms): :func:`node_heartbeat_ms`, scaled by
        the bus file's period over :data:`HEARTBEAT_MS`."""
        return max(1, round(node_heartbeat_ms(index) * self.heartbeat_ms / HEARTBEAT_MS))

    def identity(self, index: int) -> Identity | None:
        """What 0x1018 of the ``index``-th node must say (the bus file's), or None."""
        if index >= len(self.joints) or self.joints[index] not in self.bus.identity:
            return None
        it = self.bus.identity[self.joints[index]]
        return Identity(it.vendor_id, it.product_code, it.revision)

    def zero_offset(self, k: int) -> float:
        """The joint angle (rad) at the ``k``-th drive's position 0 (the bus file's, else 0)."""
        return float(self.bus.zero_offset.get(self.joints[k], 0.0)) if self.joints else 0.0

    def drive_limits(self, k: int, scaling: DriveScaling) -> DriveLimits | None:
        """The ``k``-th drive's ``[bus.limits.<joint>]`` in its own units (None: none given).

        Joint side to the drive through its scaling: a position ``q`` (rad) is the increment
        ``(q - zero_offset) / joint_rad_per_increment`` (the range rounded inward), a speed
        (rad/s) increments/s rounded down, a torque (N·m) per mille of 0x6076 at the joint
        (``gear_ratio * rated_torque``) rounded down and at most the drive's own 0x6072.

        Raises
        ------
        ConfigError
            A position limit outside INTEGER32 once converted (names the key).
        """
        if not self.joints or self.joints[k] not in self.bus.limits:
            return None
        joint = self.joints[k]
        lim = self.bus.limits[joint]
        rad = scaling.joint_rad_per_increment
        zero = self.zero_offset(k)
        position = None
        if lim.position_min is not None or lim.position_max is not None:
            low = (
                -(1 << 31)
                if lim.position_min is None
                else math.ceil((lim.position_min - zero) / rad)
            )
            high = (
                (1 << 31) - 1
                if lim.position_max is None
                else math.floor((lim.position_max - zero) / rad)
            )
            if not -(1 << 31) <= low <= high <= (1 << 31) - 1:
                raise ConfigError(
                    f"{self.bus.source}: limits.{joint}: positions [{lim.position_min}, "
                    f"{lim.position_max}] rad are increments [{low}, {high}], outside INTEGER32"
                )
            position = (low, high)
        velocity = None
        if lim.velocity_max is not None:
            velocity = min(0x7FFFFFFF, math.floor(lim.velocity_max / rad))
        torque = None
        if lim.torque_max is not None:
            torque = min(
                scaling.max_torque_permille,
                math.floor(lim.torque_max / scaling.joint_nm_per_permille),
            )
        return DriveLimits(position, velocity, torque)

    @property
    def sync_window_us(self) -> int:
        """0x1006 for every node: :data:`SYNC_WINDOW_PERIODS` SYNC periods (µs)."""
        return round(SYNC_WINDOW_PERIODS * self.period_s * 1e6)

    @property
    def heartbeat_every(self) -> int:
        """SYNC cycles between two heartbeats of the master (the nearest to :data:`HEARTBEAT_MS`,
        at least 1)."""
        return max(1, round(self.heartbeat_ms * 1e-3 / self.period_s))

    @property
    def master_consumer_s(self) -> dict[int, float]:
        """The master's heartbeat consumer time of each node (s): :data:`MASTER_CONSUMER_FACTOR`
        times its producer period."""
        return {
            nid: MASTER_CONSUMER_FACTOR * self.node_heartbeat_ms(i) * 1e-3
            for i, nid in enumerate(self.nodes.all)
        }

    def drive_startup(self, k: int) -> DriveStartup:
        """The start-up configuration of the ``k``-th drive (cyclic synchronous torque)."""
        return DriveStartup(
            self.nodes.drives[k],
            mode=OperationMode.CYCLIC_SYNCHRONOUS_TORQUE,
            rpdos=DRIVE_RPDOS,
            tpdos=DRIVE_TPDOS,
            producer_heartbeat_ms=self.node_heartbeat_ms(k),
            identity=self.identity(k),
            abort_connection_option=self.bus.on_master_loss.abort_connection,
            quick_stop_option=self.bus.on_master_loss.quick_stop,
            fault_reaction_option=self.bus.on_master_loss.fault_reaction,
            **self._monitoring(),
        )

    def encoder_startup(self, e: int) -> EncoderStartup:
        """The start-up configuration of the ``e``-th encoder."""
        return EncoderStartup(
            self.nodes.encoders[e],
            tpdos=ENCODER_TPDOS,
            producer_heartbeat_ms=self.node_heartbeat_ms(len(self.nodes.drives) + e),
            identity=self.identity(len(self.nodes.drives) + e),
            **self._monitoring(),
        )

    def _monitoring(self) -> dict[str, Any]:
        """What drives and encoders share: the master's heartbeat, SYNC window, timeouts."""
        return {
            "master_node_id": self.nodes.master,
            "consumer_heartbeat_ms": CONSUMER_FACTOR * self.heartbeat_ms,
            "error_behaviour": self.bus.on_master_loss.error_behaviour,
            "sync_period_us": self.sync_window_us,
            "boot_timeout_s": BOOT_TIMEOUT_S,
            "state_timeout_s": STATE_TIMEOUT_S,
        }

    def cycle_frames(self) -> list[QueuedFrame]:
        """The frames of one SYNC cycle, worst-case data (all ones), in the senders' order.

        The master queues the SYNC and every drive's RPDOs; each node its TPDOs. COB-IDs from
        :mod:`drives.cob_ids`, data lengths from :data:`DRIVE_RPDOS`, :data:`DRIVE_TPDOS` and
        :data:`ENCODER_TPDOS`. Heartbeats are not in it (see :meth:`heartbeat_frame`).
        """
        sync = sync_message()
        frames = [QueuedFrame(Frame(sync.arbitration_id, bytes(sync.data)), "master")]
        for nid in self.nodes.drives:
            for n, cfg in enumerate(DRIVE_RPDOS, 1):
                frames.append(QueuedFrame(_worst(cob_ids.rpdo(nid, n), cfg), "master"))
            for n, cfg in enumerate(DRIVE_TPDOS, 1):
                frames.append(QueuedFrame(_worst(cob_ids.tpdo(nid, n), cfg), f"node {nid}"))
        for nid in self.nodes.encoders:
            for n, cfg in enumerate(ENCODER_TPDOS, 1):
                frames.append(QueuedFrame(_worst(cob_ids.tpdo(nid, n), cfg), f"node {nid}"))
        return frames

    def heartbeat_frame(self) -> Frame:
        """The master's heartbeat (OPERATIONAL), as the timing model sees it; a node's heartbeat
        has the same length."""
        msg = heartbeat_message(self.nodes.master, NmtState.OPERATIONAL)
        return Frame(msg.arbitration_id, bytes(msg.data))


_I32_MIN, _I32_MAX = -(1 << 31), (1 << 31) - 1


def _worst(cob_id: int, cfg: PdoConfig) -> Frame:
    return Frame(cob_id, b"\xff" * cfg.size)
