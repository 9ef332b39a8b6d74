"""What the cyclic PDO path costs: canopen's PdoMap against the precompiled codecs, side by side.

Run: ``.venv/bin/python benchmarks/bench_pdo_codec.py`` (about 5 s). Prints median microseconds per
call over repeated batches, measured in the same process on the same machine, and the ratios.

Mappings are the emulated drive's defaults: RPDO1 = controlword + target torque (4 bytes, the
encode side of a controller), TPDO1 = statusword + position actual + torque actual (8 bytes, its
decode side). canopen is measured two ways: by signal name (its usual API) and through
pre-fetched ``PdoVariable`` handles (its fastest use).
"""

from __future__ import annotations

import statistics
import struct
import timeit
from collections.abc import Callable

import can
import canopen

from drives import cob_ids
from drives.client import DriveClient, DriveStartup, Setpoint
from drives.codec import PdoCodec, PdoEntry
from drives.device import Cia402Drive
from drives.nmt import NmtCommand, nmt_message, sync_message
from drives.objects import eds_path

NUMBER = 2000
REPEAT = 15
NODE = 5


def median_us(func: Callable[[], object]) -> float:
    """Median over REPEAT batches of NUMBER calls, in microseconds per call."""
    times = timeit.Timer(func).repeat(repeat=REPEAT, number=NUMBER)
    return statistics.median(times) / NUMBER * 1e6


def main() -> None:
    network = canopen.Network()  # no bus: only the PDO objects are exercised
    node = canopen.RemoteNode(5, str(eds_path()))
    network.add_node(node)
    node.pdo.read(from_od=True)
    rpdo, tpdo = node.rpdo[1], node.tpdo[1]
    cw_var, torque_var = rpdo["Controlword"], rpdo["Target torque"]
    tpdo_vars = list(tpdo.map)

    rx_codec = PdoCodec("RPDO1", [PdoEntry.signal("controlword"), PdoEntry.signal("target_torque")])
    tx_codec = PdoCodec(
        "TPDO1",
        [PdoEntry.signal(n) for n in ("statusword", "position_actual", "torque_actual")],
    )
    frame = tx_codec.encode((0x1237, -123_456, 250))
    # the structs the codecs compile for these mappings (drives.codec: little endian, in order)
    rx_struct, tx_struct = struct.Struct("<Hh"), struct.Struct("<Hih")
    assert (rx_struct.size, tx_struct.size) == (rx_codec.size, tx_codec.size)
    assert tx_struct.unpack_from(frame) == tx_codec.decode(frame)
    bare_rx, bare_tx = rx_struct.pack, tx_struct.unpack_from

    def canopen_encode_by_name() -> bytes:
        rpdo["Controlword"].raw = 0x000F
        rpdo["Target torque"].raw = -250
        return bytes(rpdo.data)

    def canopen_encode_handles() -> bytes:
        cw_var.raw = 0x000F
        torque_var.raw = -250
        return bytes(rpdo.data)

    def canopen_decode_by_name() -> tuple[int, int, int]:
        tpdo.data = bytearray(frame)
        return (
            tpdo["Statusword"].raw,
            tpdo["Position actual value"].raw,
            tpdo["Torque actual value"].raw,
        )

    def canopen_decode_handles() -> list[int]:
        tpdo.data = bytearray(frame)
        return [v.raw for v in tpdo_vars]

    assert canopen_encode_handles() == rx_codec.encode((0x000F, -250))
    assert tuple(canopen_decode_handles()) == tx_codec.decode(frame)

    rows = [
        (
            "canopen PdoMap, by signal name",
            median_us(canopen_encode_by_name),
            median_us(canopen_decode_by_name),
        ),
        (
            "canopen PdoMap, PdoVariable handles",
            median_us(canopen_encode_handles),
            median_us(canopen_decode_handles),
        ),
        (
            "drives.codec.PdoCodec (range-checked)",
            median_us(lambda: rx_codec.encode((0x000F, -250))),
            median_us(lambda: tx_codec.decode(frame)),
        ),
        (
            "bare struct.Struct pack / unpack_from",
            median_us(lambda: bare_rx(0x000F, -250)),
            median_us(lambda: bare_tx(frame)),
        ),
    ]

    client = DriveClient(canopen.Network(), DriveStartup(NODE))
    setpoint = Setpoint(controlword=0x000F, target_torque=-250)
    message = can.Message(arbitration_id=cob_ids.tpdo(NODE), data=frame, is_extended_id=False)
    client_encode = median_us(lambda: client.encode_rpdo(setpoint))
    client_decode = median_us(lambda: client.decode_tpdo(message))

    now = [0.0]
    drive = Cia402Drive(NODE, clock=lambda: now[0], send=lambda msg: None)
    drive.tick(0.0)
    sdo = cob_ids.sdo_request(NODE)
    for text in ("2F60600A00000000", "2B40600006000000", "2B4060000F000000"):
        drive.handle(
            can.Message(arbitration_id=sdo, data=bytes.fromhex(text), is_extended_id=False)
        )
    drive.handle(nmt_message(NmtCommand.START, NODE))
    sync = sync_message()
    rx = can.Message(
        arbitration_id=cob_ids.rpdo(NODE), data=b"\x0f\x00\x06\xff", is_extended_id=False
    )

    def drive_cycle() -> None:
        drive.handle(rx)
        drive.handle(sync)
        now[0] += 0.001
        drive.tick(now[0])

    cycle = median_us(drive_cycle)

    print(f"PDO codecs: median of {REPEAT} batches x {NUMBER} calls, microseconds per call")
    print(f"{'':42s} {'encode RPDO1':>13s} {'decode TPDO1':>13s}")
    for name, enc, dec in rows:
        print(f"{name:42s} {enc:13.2f} {dec:13.2f}")
    fast = rows[2]
    for name, enc, dec in rows[:2]:
        print(f"ratio {name[8:]:36s} {enc / fast[1]:12.1f}x {dec / fast[2]:12.1f}x")
    print()
    print(f"{'client: Setpoint -> can.Message':42s} {client_encode:13.2f}")
    print(f"{'client: can.Message -> Feedback':42s} {'':13s} {client_decode:13.2f}")
    print(
        f"emulated drive, one cycle (RPDO in, SYNC: latch, state machine, TPDO out, tick): "
        f"{cycle:.1f} us"
    )


if __name__ == "__main__":
    main()
