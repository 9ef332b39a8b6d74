"""The bus plan of a run: the node ids, the PDO set the master maps, the heartbeat periods.

One plan, shared by the three that must agree on it: the emulator (the node ids it hosts), the
controller process (what it configures at start-up and what it routes each cycle) and
``hil check`` (the frames of one SYNC cycle it models on the wire). Every COB-ID is CiA 301's
pre-defined connection set (:mod:`drives.cob_ids`); every frame length comes from the PDO mapping
(:class:`drives.client.PdoConfig`, whose signals' data types :mod:`drives.objects` gives).

Node ids: the drives of the actuated joints 1..n_act (in the order of ``mechanism.actuated``), then
an encoder for each passive joint, the master 100. The PDO set, synchronous (every SYNC)::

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

from dataclasses import dataclass
from typing import Any

from drives import cob_ids
from drives.cia402 import OperationMode
from drives.client import DriveStartup, EncoderStartup, PdoConfig
from drives.nmt import NmtState, heartbeat_message, sync_message
from hil.core.errors import ConfigError
from hil.transport.bus_timing import Frame, QueuedFrame

__all__ = [
    "BOOT_TIMEOUT_S",
    "CONSUMER_HEARTBEAT_MS",
    "DRIVE_RPDOS",
    "DRIVE_TPDOS",
    "ENCODER_TPDOS",
    "HEARTBEAT_MS",
    "MASTER_NODE_ID",
    "NODE_HEARTBEAT_MS",
    "STATE_TIMEOUT_S",
    "SYNC_WINDOW_PERIODS",
    "BusPlan",
    "NodeIds",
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
#: 0x1016: a node reacts when the master's heartbeat is missing this long (ms)
CONSUMER_HEARTBEAT_MS = 3 * HEARTBEAT_MS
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

    @property
    def all(self) -> tuple[int, ...]:
        """Every node but the master: the drives, then the encoders."""
        return (*self.drives, *self.encoders)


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

    @property
    def sync_window_us(self) -> int:
        """0x1006 for every node: :data:`SYNC_WINDOW_PERIODS` SYNC periods (µs)."""
        return round(SYNC_WINDOW_PERIODS * self.period_s * 1e6)

    @property
    def heartbeat_every(self) -> int:
        """SYNC cycles between two heartbeats of the master (the nearest to :data:`HEARTBEAT_MS`,
        at least 1)."""
        return max(1, round(HEARTBEAT_MS * 1e-3 / self.period_s))

    def drive_startup(self, k: int) -> DriveStartup:
        """The start-up configuration of the ``k``-th drive (cyclic synchronous torque)."""
        return DriveStartup(
            self.nodes.drives[k],
            mode=OperationMode.CYCLIC_SYNCHRONOUS_TORQUE,
            rpdos=DRIVE_RPDOS,
            tpdos=DRIVE_TPDOS,
            producer_heartbeat_ms=node_heartbeat_ms(k),
            **self._monitoring(),
        )

    def encoder_startup(self, e: int) -> EncoderStartup:
        """The start-up configuration of the ``e``-th encoder."""
        return EncoderStartup(
            self.nodes.encoders[e],
            tpdos=ENCODER_TPDOS,
            producer_heartbeat_ms=node_heartbeat_ms(len(self.nodes.drives) + e),
            **self._monitoring(),
        )

    def _monitoring(self) -> dict[str, Any]:
        """What drives and encoders share: the master's heartbeat, SYNC window, timeouts."""
        return {
            "master_node_id": self.nodes.master,
            "consumer_heartbeat_ms": CONSUMER_HEARTBEAT_MS,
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


def _worst(cob_id: int, cfg: PdoConfig) -> Frame:
    return Frame(cob_id, b"\xff" * cfg.size)
