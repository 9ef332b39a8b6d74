"""When a CAN frame would leave a real wire: exact frame lengths and one SYNC cycle's schedule.

Pure functions and frozen dataclasses; no clock, no socket, no logging. The emulator uses them to
say when each frame of a cycle would have left a real bus, what the cycle's bus load is, and
whether the schedule fits in the SYNC period.

Bit layout (ISO 11898-1:2015), most significant bit first, 0 = dominant, 1 = recessive::

    Classical base frame (CBFF), 11-bit identifier
    SOF | ID[10:0] | RTR | IDE=0 | r0=0 | DLC[3:0] | DATA | CRC15 | CD | ACK | AD | EOF
     1      11        1     1       1       4       8n     15     1    1    1    7
    '------------------ dynamically stuffed -----------------'

    Classical extended frame (CEFF), 29-bit identifier
    SOF | ID[28:18] | SRR=1 | IDE=1 | ID[17:0] | RTR | r1=0 | r0=0 | DLC | DATA | CRC15 | ...
     1      11         1       1       18       1      1      1      4    8n     15

    FD base frame (FBFF)
    SOF | ID[10:0] | RRS=0 | IDE=0 | FDF=1 | res=0 | BRS | ESI | DLC | DATA | FSB SBC CRC | CD ...
     1      11        1       1       1       1      1     1     4    8n
    '------------------ dynamically stuffed ---------------------------'
                                                    '--- data bit rate when BRS=1 ---'

    FD extended frame (FEFF)
    SOF | ID[28:18] | SRR=1 | IDE=1 | ID[17:0] | RRS=0 | FDF=1 | res=0 | BRS | ESI | DLC | DATA ...

    CD = CRC delimiter (1), ACK slot (1), AD = ACK delimiter (1), EOF = end of frame (7 recessive),
    then the interframe space: 3 recessive bits of intermission (``INTERFRAME_SPACE_BITS``).

Bit stuffing:

- Classical CAN: after five consecutive bits of equal value a complementary stuff bit is inserted,
  from SOF to the last CRC bit; stuff bits count towards the next run. CRC-15
  (x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1, initial value 0) is computed over the unstuffed
  bits from SOF to the end of the data field.
- CAN FD: the same dynamic stuffing from SOF to the end of the data field. The CRC field then
  carries the stuff count (number of dynamic stuff bits modulo 8, 3-bit Gray code, plus an even
  parity bit: 4 bits) and the CRC sequence (CRC-17 for up to 16 data bytes, CRC-21 above), stuffed
  at fixed positions: a fixed stuff bit (FSB) before the stuff count and one after every fourth bit
  of stuff count + CRC (6 FSBs with CRC-17, 7 with CRC-21). Where the dynamic rule would put a stuff
  bit right after the last data bit, only the fixed stuff bit is sent (ISO 11898-1:2015, 10.5).
  Because the CRC field is stuffed at fixed positions, an FD frame's length does not depend on its
  CRC value, so FD CRCs are not computed here.

Worst case: a stuffed region of ``L`` bits holds at most ``floor((L - 1) / 4)`` dynamic stuff bits
(one after the first five bits, then one after every four: the pattern 00000 1111 0000 1111 ...);
in FD one fewer when the last one would fall right after the data field. This gives the classical
textbook figures: 135 bits for an 8-byte base frame, 160 for an 8-byte extended frame (with the
interframe space).

With BRS, the bits from ESI to the last CRC bit (and every stuff bit after BRS) run at the data bit
rate; BRS and the CRC delimiter are counted whole at the nominal rate (the real switch happens at
their sample points, so the error is under one bit of each rate).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from hil.core.errors import ConfigError

__all__ = [
    "CRC15_POLYNOMIAL",
    "FD_DATA_LENGTHS",
    "INTERFRAME_SPACE_BITS",
    "CycleSchedule",
    "Departure",
    "Frame",
    "FrameLength",
    "QueuedFrame",
    "arbitration_key",
    "crc15",
    "frame_bits",
    "frame_duration",
    "frame_length",
    "max_frame_rate",
    "schedule_cycle",
    "stuff",
    "stuffed_region",
]

#: Intermission between two frames, in bits (part of every frame's cost on a busy bus).
INTERFRAME_SPACE_BITS = 3
#: CRC-15 generator of classical CAN without the x^15 term.
CRC15_POLYNOMIAL = 0x4599
#: Payload lengths an FD frame can have, indexed by DLC code.
FD_DATA_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: Highest nominal bit rate of ISO 11898-2, bit/s.
MAX_NOMINAL_BITRATE = 1_000_000
#: Highest data-phase bit rate accepted, bit/s (transceivers stop well below this).
MAX_DATA_BITRATE = 16_000_000

# CD + ACK slot + ACK delimiter + EOF, all at the nominal rate, never stuffed.
_TRAILER_BITS = 1 + 1 + 1 + 7
_GRAY3 = (0b000, 0b001, 0b011, 0b010, 0b110, 0b111, 0b101, 0b100)
_FD_CODE = {length: code for code, length in enumerate(FD_DATA_LENGTHS)}


def _bits(value: int, width: int) -> list[int]:
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


@dataclass(frozen=True)
class Frame:
    """One CAN frame as it goes on the wire (what the timing model needs of it).

    Attributes
    ----------
    arbitration_id : int
        11-bit (``0..0x7FF``) or 29-bit (``0..0x1FFFFFFF``) identifier.
    data : bytes
        Payload: 0..8 bytes (classical), one of ``FD_DATA_LENGTHS`` (FD); empty for remote frames.
    is_extended_id : bool
        29-bit identifier.
    is_remote_frame : bool
        Classical remote frame (RTR recessive, no data field).
    dlc : int or None
        Data length code, 0..15. ``None`` derives it from ``data`` (always so for data frames);
        for a remote frame it is the requested length code (default 0).
    is_fd : bool
        CAN FD frame (FDF recessive).
    bitrate_switch : bool
        FD only: BRS recessive, the data phase runs at the data bit rate.
    error_state_indicator : bool
        FD only: ESI recessive (transmitter error passive).

    Raises
    ------
    ConfigError
        A field out of range, named with its value and the allowed range.
    """

    arbitration_id: int
    data: bytes = b""
    is_extended_id: bool = False
    is_remote_frame: bool = False
    dlc: int | None = None
    is_fd: bool = False
    bitrate_switch: bool = False
    error_state_indicator: bool = False

    def __post_init__(self) -> None:
        limit = 0x1FFFFFFF if self.is_extended_id else 0x7FF
        if not 0 <= self.arbitration_id <= limit:
            kind = "29-bit" if self.is_extended_id else "11-bit"
            raise ConfigError(
                f"frame arbitration_id (={self.arbitration_id:#x}) must be in [0, {limit:#x}] "
                f"for a {kind} identifier"
            )
        object.__setattr__(self, "data", bytes(self.data))
        n = len(self.data)
        if self.is_fd:
            if self.is_remote_frame:
                raise ConfigError(
                    f"frame {self.arbitration_id:#x}: CAN FD has no remote frames "
                    "(is_fd and is_remote_frame both set)"
                )
            if n not in _FD_CODE:
                raise ConfigError(
                    f"frame {self.arbitration_id:#x}: FD data length (={n}) must be one of "
                    f"{list(FD_DATA_LENGTHS)}"
                )
            code = _FD_CODE[n]
        else:
            if self.bitrate_switch or self.error_state_indicator:
                raise ConfigError(
                    f"frame {self.arbitration_id:#x}: bitrate_switch/error_state_indicator are FD "
                    "bits; set is_fd"
                )
            if self.is_remote_frame and n:
                raise ConfigError(
                    f"frame {self.arbitration_id:#x}: a remote frame carries no data (got {n} B)"
                )
            if n > 8:
                raise ConfigError(
                    f"frame {self.arbitration_id:#x}: classical data length (={n}) must be 0..8"
                )
            code = n
        if self.dlc is None:
            object.__setattr__(self, "dlc", 0 if self.is_remote_frame else code)
        elif not 0 <= self.dlc <= 15:
            raise ConfigError(
                f"frame {self.arbitration_id:#x}: dlc (={self.dlc}) must be in [0, 15]"
            )
        elif not self.is_remote_frame and self.dlc != code and not (n == 8 and self.dlc > 8):
            raise ConfigError(
                f"frame {self.arbitration_id:#x}: dlc (={self.dlc}) does not match the "
                f"{n}-byte payload (dlc {code})"
            )

    @classmethod
    def from_message(cls, msg: Any) -> Frame:
        """Build a frame from a :class:`can.Message` (read by attribute, no import of python-can).

        python-can's ``Message.dlc`` is a length in bytes; it is taken as the length code of a
        remote frame only.

        Raises
        ------
        ConfigError
            ``msg`` is an error frame (a controller's report, not a frame sent on purpose) or
            breaks a rule of :class:`Frame`.
        """
        if getattr(msg, "is_error_frame", False):
            raise ConfigError(
                f"frame {msg.arbitration_id:#x}: an error frame has no fixed length on the wire; "
                "the timing model takes data and remote frames only"
            )
        remote = bool(msg.is_remote_frame)
        return cls(
            arbitration_id=int(msg.arbitration_id),
            data=b"" if remote else bytes(msg.data),
            is_extended_id=bool(msg.is_extended_id),
            is_remote_frame=remote,
            dlc=int(msg.dlc) if remote else None,
            is_fd=bool(msg.is_fd),
            bitrate_switch=bool(msg.bitrate_switch),
            error_state_indicator=bool(msg.error_state_indicator),
        )

    def header_bits(self) -> tuple[list[int], int]:
        """Unstuffed bits from SOF to the end of the control field, and the arbitration length.

        Returns
        -------
        bits : list of int
            SOF .. DLC (see the module docstring for the layout).
        nominal : int
            How many of these bits are sent at the nominal rate even with BRS (SOF .. BRS); equals
            ``len(bits)`` for a classical frame.
        """
        dlc = self.dlc if self.dlc is not None else 0
        rtr = 1 if self.is_remote_frame else 0
        if self.is_extended_id:
            ident = [
                0,
                *_bits(self.arbitration_id >> 18, 11),
                1,
                1,
                *_bits(self.arbitration_id & 0x3FFFF, 18),
            ]
        else:
            ident = [0, *_bits(self.arbitration_id, 11)]
        if self.is_fd:
            # RRS, (IDE for base format), FDF, res, BRS | ESI, DLC
            arb = (
                ident + ([0] if self.is_extended_id else [0, 0]) + [1, 0, int(self.bitrate_switch)]
            )
            return [*arb, int(self.error_state_indicator), *_bits(dlc, 4)], len(arb)
        # RTR, then IDE r0 (base) or r1 r0 (extended)
        bits = [*ident, rtr, 0, 0, *_bits(dlc, 4)]
        return bits, len(bits)


def crc15(bits: Sequence[int]) -> int:
    """CRC-15 of classical CAN over ``bits`` (shift register, initial value 0).

    Parameters
    ----------
    bits : sequence of int
        Unstuffed bits, SOF first, each 0 or 1.

    Returns
    -------
    int
        The 15-bit CRC sequence, sent most significant bit first.
    """
    crc = 0
    for bit in bits:
        feedback = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= CRC15_POLYNOMIAL
    return crc


def stuff(bits: Sequence[int]) -> tuple[list[int], list[int]]:
    """Apply dynamic bit stuffing: a complementary bit after every run of five equal bits.

    Parameters
    ----------
    bits : sequence of int
        Bits to send, each 0 or 1.

    Returns
    -------
    stuffed : list of int
        The bits as sent, stuff bits included.
    positions : list of int
        Index in ``stuffed`` of every stuff bit (a stuff bit starts the next run).
    """
    out: list[int] = []
    positions: list[int] = []
    last = -1
    run = 0
    for bit in bits:
        out.append(bit)
        if bit == last:
            run += 1
        else:
            last, run = bit, 1
        if run == 5:
            last = 1 - bit
            run = 1
            positions.append(len(out))
            out.append(last)
    return out, positions


def stuffed_region(frame: Frame) -> list[int]:
    """The dynamically stuffed bits of ``frame`` as they go on the wire.

    Classical frames: SOF .. last CRC bit (CRC-15 computed). FD frames: SOF .. last data bit,
    without a stuff bit right after the last data bit (the fixed stuff bit takes its place).
    """
    header, _ = frame.header_bits()
    raw = header + [b for byte in frame.data for b in _bits(byte, 8)]
    if not frame.is_fd:
        raw += _bits(crc15(raw), 15)
    out, positions = stuff(raw)
    if frame.is_fd and positions and positions[-1] == len(out) - 1:
        out.pop()
    return out


@dataclass(frozen=True)
class FrameLength:
    """A frame's length on the wire, split by bit rate.

    Attributes
    ----------
    nominal_bits : int
        Bits sent at the nominal bit rate, interframe space included.
    data_bits : int
        Bits sent at the data bit rate (FD with BRS only; else 0).
    stuff_bits : int
        Dynamic stuff bits (included in the two counts above).
    fixed_stuff_bits : int
        FD fixed stuff bits of the CRC field (included above; 0 for classical frames).
    """

    nominal_bits: int
    data_bits: int
    stuff_bits: int
    fixed_stuff_bits: int

    @property
    def total_bits(self) -> int:
        """All bits of the frame, interframe space included."""
        return self.nominal_bits + self.data_bits

    def duration(self, bitrate: float, data_bitrate: float | None = None) -> float:
        """Time on the wire in s, interframe space included.

        Parameters
        ----------
        bitrate : float
            Nominal bit rate, bit/s, in (0, 1e6].
        data_bitrate : float, optional
            FD data-phase bit rate, bit/s, in [bitrate, 16e6]; required when ``data_bits > 0``.

        Raises
        ------
        ConfigError
            A bit rate out of range, or ``data_bitrate`` missing for a BRS frame.
        """
        _check_bitrates(bitrate, data_bitrate)
        if self.data_bits == 0:
            return self.nominal_bits / bitrate
        if data_bitrate is None:
            raise ConfigError("data_bitrate is required for an FD frame with bitrate_switch")
        return self.nominal_bits / bitrate + self.data_bits / data_bitrate


def _check_bitrates(bitrate: float, data_bitrate: float | None) -> None:
    if not (math.isfinite(bitrate) and 0 < bitrate <= MAX_NOMINAL_BITRATE):
        raise ConfigError(f"bitrate (={bitrate}) must be in (0, {MAX_NOMINAL_BITRATE}] bit/s")
    if data_bitrate is not None and not (
        math.isfinite(data_bitrate) and bitrate <= data_bitrate <= MAX_DATA_BITRATE
    ):
        raise ConfigError(
            f"data_bitrate (={data_bitrate}) must be in [bitrate={bitrate}, {MAX_DATA_BITRATE}]"
        )


def frame_length(frame: Frame, *, worst_case: bool = False) -> FrameLength:
    """Exact length of ``frame`` on the wire, from its actual bits or for the worst stuffing.

    Parameters
    ----------
    frame : Frame
        The frame.
    worst_case : bool
        Count the most stuff bits a frame of this format and length can hold, instead of the
        stuff bits of this frame's actual identifier and data.

    Returns
    -------
    FrameLength
        Bit counts per rate, interframe space (3 bits) included.
    """
    header, arb_len = frame.header_bits()
    unstuffed = len(header) + 8 * len(frame.data) + (0 if frame.is_fd else 15)
    if worst_case:
        # stuff bit k (k >= 1) follows unstuffed bit 1 + 4k
        if frame.is_fd:
            stuff_total = max(0, (unstuffed - 2) // 4)
        else:
            stuff_total = max(0, (unstuffed - 1) // 4)
        # stuff bits following one of the first arb_len - 1 bits stay in the arbitration phase
        stuff_arb = max(0, (arb_len - 2) // 4)
    else:
        stuff_total = len(stuffed_region(frame)) - unstuffed
        # stuffing is causal: the stuff bits among SOF .. BRS are those of that prefix alone,
        # except one right after BRS, which goes out at the data rate
        arb_stuffed, arb_positions = stuff(header[:arb_len])
        stuff_arb = sum(1 for p in arb_positions if p < len(arb_stuffed) - 1)
    trailer = _TRAILER_BITS + INTERFRAME_SPACE_BITS
    if not frame.is_fd:
        return FrameLength(unstuffed + stuff_total + trailer, 0, stuff_total, 0)
    crc_len = 17 if len(frame.data) <= 16 else 21
    crc_field = 4 + crc_len  # stuff count + CRC sequence
    fixed = 1 + crc_field // 4
    data_phase_bits = (unstuffed - arb_len) + (stuff_total - stuff_arb) + crc_field + fixed
    arb_phase_bits = arb_len + stuff_arb
    if frame.bitrate_switch:
        return FrameLength(arb_phase_bits + trailer, data_phase_bits, stuff_total, fixed)
    return FrameLength(arb_phase_bits + data_phase_bits + trailer, 0, stuff_total, fixed)


def frame_bits(frame: Frame, *, worst_case: bool = False) -> int:
    """Total bits of ``frame`` on the wire, interframe space included (see :func:`frame_length`)."""
    return frame_length(frame, worst_case=worst_case).total_bits


def frame_duration(
    frame: Frame,
    bitrate: float,
    data_bitrate: float | None = None,
    *,
    worst_case: bool = False,
) -> float:
    """Time ``frame`` holds the bus, in s, interframe space included.

    Parameters
    ----------
    frame : Frame
        The frame.
    bitrate : float
        Nominal bit rate, bit/s.
    data_bitrate : float, optional
        FD data bit rate, bit/s (needed for BRS frames).
    worst_case : bool
        Worst-case stuffing instead of the frame's actual bits.
    """
    return frame_length(frame, worst_case=worst_case).duration(bitrate, data_bitrate)


def max_frame_rate(
    frame: Frame,
    bitrate: float,
    data_bitrate: float | None = None,
    *,
    worst_case: bool = False,
) -> float:
    """Frames per second a bus saturated with copies of ``frame`` carries, 1/s."""
    return 1.0 / frame_duration(frame, bitrate, data_bitrate, worst_case=worst_case)


def arbitration_key(frame: Frame) -> tuple[int, ...]:
    """The bits a frame sends during arbitration (plus FDF), for comparison: lower wins.

    SOF is common to all and left out. Base format: ID[10:0], RTR/RRS, IDE(0), then FDF for the
    tie between a classical and an FD frame of the same identifier; extended: ID[28:18], SRR(1),
    IDE(1), ID[17:0], RTR/RRS, FDF. A dominant (0) bit wins, so the tuple that compares lower wins:
    a base frame beats an extended one with the same 11 leading identifier bits, a data frame
    beats a remote frame of the same identifier.
    """
    rtr = 1 if frame.is_remote_frame else 0
    fdf = 1 if frame.is_fd else 0
    if frame.is_extended_id:
        return (
            *_bits(frame.arbitration_id >> 18, 11),
            1,
            1,
            *_bits(frame.arbitration_id & 0x3FFFF, 18),
            rtr,
            fdf,
        )
    return (*_bits(frame.arbitration_id, 11), rtr, 0, fdf)


@dataclass(frozen=True)
class QueuedFrame:
    """A frame put into a node's transmit queue during the cycle.

    Attributes
    ----------
    frame : Frame
        The frame.
    node : str
        The sending node (its transmit queue: FIFO, a frame never overtakes an earlier one of
        the same node).
    enqueue_time : float
        When the node queues it, s after the start of the cycle (>= 0).
    """

    frame: Frame
    node: str
    enqueue_time: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.enqueue_time) and self.enqueue_time >= 0.0):
            raise ConfigError(
                f"frame {self.frame.arbitration_id:#x} of node {self.node!r}: enqueue_time "
                f"(={self.enqueue_time}) must be finite and >= 0 s"
            )


@dataclass(frozen=True)
class Departure:
    """When one queued frame held the bus.

    Attributes
    ----------
    queued : QueuedFrame
        The frame and its node.
    start : float
        SOF, s after the cycle start.
    end : float
        End of its interframe space, s (the bus is free for the next SOF).
    bits : int
        Its length, interframe space included.
    """

    queued: QueuedFrame
    start: float
    end: float
    bits: int

    @property
    def latency(self) -> float:
        """From enqueueing to the end of the frame, s (queueing, lost arbitration, transmission)."""
        return self.end - self.queued.enqueue_time


@dataclass(frozen=True)
class CycleSchedule:
    """One cycle on the wire.

    Attributes
    ----------
    departures : tuple of Departure
        In the order the frames went on the wire.
    period : float
        The SYNC period, s.
    bus_time : float
        Sum of the frames' durations, s (idle gaps left out).
    end_time : float
        When the last frame's interframe space ends, s after the cycle start (0 for no frames).
    """

    departures: tuple[Departure, ...]
    period: float
    bus_time: float
    end_time: float

    @property
    def load(self) -> float:
        """Bus load of the cycle: ``bus_time / period`` (1.0 = 100 %)."""
        return self.bus_time / self.period

    @property
    def fits(self) -> bool:
        """Whether every frame has left the wire within the period."""
        return self.end_time <= self.period * (1.0 + 1e-12)


def schedule_cycle(
    frames: Iterable[QueuedFrame],
    *,
    bitrate: float,
    period: float,
    data_bitrate: float | None = None,
    worst_case: bool = False,
) -> CycleSchedule:
    """Simulate arbitration for one cycle: when each frame would leave the wire.

    Whenever the bus is free, every node offers the head of its FIFO transmit queue if that frame
    has been enqueued by then; the lowest :func:`arbitration_key` wins and holds the bus for its
    :func:`frame_duration`. If no node has a frame ready the bus idles until the next enqueue
    time. The bus is free at t = 0.

    Parameters
    ----------
    frames : iterable of QueuedFrame
        The cycle's frames (SYNC included), any order; within a node, ties in ``enqueue_time``
        keep the given order.
    bitrate : float
        Nominal bit rate, bit/s.
    period : float
        SYNC period, s (> 0).
    data_bitrate : float, optional
        FD data bit rate, bit/s.
    worst_case : bool
        Use worst-case stuffing for every frame.

    Returns
    -------
    CycleSchedule

    Raises
    ------
    ConfigError
        Bad bit rate or period, or two nodes sending frames that would win arbitration at the same
        time with the same identifier (a misconfigured COB-ID: on a real bus both would send and
        then see bit errors).
    """
    _check_bitrates(bitrate, data_bitrate)
    if not (math.isfinite(period) and period > 0.0):
        raise ConfigError(f"period (={period}) must be finite and > 0 s")
    items = list(frames)
    owner: dict[tuple[int, ...], str] = {}
    for q in items:
        key = arbitration_key(q.frame)
        other = owner.setdefault(key, q.node)
        if other != q.node:
            raise ConfigError(
                f"frame {q.frame.arbitration_id:#x} is sent by two nodes ({other!r} and "
                f"{q.node!r}); identifiers must be unique per sender"
            )
    queues: dict[str, deque[tuple[int, QueuedFrame]]] = {}
    for index, q in sorted(enumerate(items), key=lambda iq: (iq[1].enqueue_time, iq[0])):
        queues.setdefault(q.node, deque()).append((index, q))
    lengths = [frame_length(q.frame, worst_case=worst_case) for q in items]
    keys = [arbitration_key(q.frame) for q in items]
    departures: list[Departure] = []
    t = 0.0
    bus_time = 0.0
    while queues:
        heads = [queue[0] for queue in queues.values()]
        ready = [h for h in heads if h[1].enqueue_time <= t]
        if not ready:
            t = min(h[1].enqueue_time for h in heads)
            continue
        index, q = min(ready, key=lambda h: (keys[h[0]], h[0]))
        length = lengths[index]
        duration = length.duration(bitrate, data_bitrate)
        departures.append(Departure(q, t, t + duration, length.total_bits))
        t += duration
        bus_time += duration
        queue = queues[q.node]
        queue.popleft()
        if not queue:
            del queues[q.node]
    return CycleSchedule(tuple(departures), period, bus_time, t)
