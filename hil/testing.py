"""Helpers for tests that put the bench's parts on a bus together (this repository's, or a user's
own tests of a controller against emulated drives). Imports pytest, so only tests import this.

- :func:`socketcan_spec`: a SocketCAN interface, or the test skipped saying why there is none;
- :func:`boot` and :func:`remote_node`: a python ``canopen`` master's view of an emulated node,
  booted (reset communication, then the boot-up message awaited);
- :func:`base_node_402`: canopen's own CiA 402 client of a drive, set up and OPERATIONAL, and
  :data:`CYCLIC_MODES` to walk it through the cyclic synchronous modes.
"""

from __future__ import annotations

import threading

import canopen
from canopen.profiles.p402 import BaseNode402

from drives.nmt import BOOTUP_STATE, NmtCommand
from drives.objects import eds_path
from hil.transport.bus import BusSpec, socketcan_interfaces, socketcan_support

__all__ = [
    "CYCLIC_MODES",
    "assert_sdo_abort",
    "base_node_402",
    "boot",
    "remote_node",
    "socketcan_spec",
]

#: canopen's names of the cyclic synchronous modes, each one after the other and back to torque
CYCLIC_MODES = (
    "CYCLIC SYNCHRONOUS TORQUE",
    "CYCLIC SYNCHRONOUS VELOCITY",
    "CYCLIC SYNCHRONOUS POSITION",
    "CYCLIC SYNCHRONOUS TORQUE",
)


def socketcan_spec(name: str) -> BusSpec:
    """``socketcan:NAME``, or skip the test saying why this machine has none."""
    import pytest

    supported, why = socketcan_support()
    if not supported:
        pytest.skip(f"socketcan:{name} not testable here: {why}")
    if name not in socketcan_interfaces():
        pytest.skip(f"socketcan:{name} not testable here: no interface {name} (see docs/bus.md)")
    return BusSpec("socketcan", name)


def boot(node: canopen.RemoteNode, timeout: float = 2.0) -> None:
    """NMT reset communication of ``node``, then wait for its boot-up message (AssertionError if
    none comes within ``timeout`` s)."""
    booted = threading.Event()
    node.nmt.add_heartbeat_callback(lambda state: booted.set() if state == BOOTUP_STATE else None)
    # reset communication: canopen sees the boot-up message
    node.nmt.send_command(NmtCommand.RESET_COMMUNICATION)
    assert booted.wait(timeout), f"node {node.id}: no boot-up message"


def remote_node(network: canopen.Network, node_id: int, kind: str = "drive") -> canopen.RemoteNode:
    """A booted ``canopen.RemoteNode`` of an emulated drive or encoder (its EDS: ``kind``)."""
    node = canopen.RemoteNode(node_id, str(eds_path(kind)))
    network.add_node(node)
    boot(node)
    return node


def base_node_402(network: canopen.Network, node_id: int) -> BaseNode402:
    """canopen's CiA 402 client of drive ``node_id``: booted, its quick stop option 6 (stay in
    QUICK STOP ACTIVE, so that canopen can see the state), its PDOs read, NMT OPERATIONAL. The
    caller starts SYNC and RPDO 1 (and stops them)."""
    node = BaseNode402(node_id, str(eds_path()))
    network.add_node(node)
    boot(node)
    node.sdo[0x605A].raw = 6
    node.setup_402_state_machine(read_pdos=True)
    node.nmt.state = "OPERATIONAL"
    return node


def assert_sdo_abort(
    node: canopen.RemoteNode, index: int, subindex: int, data: bytes | None, code: int
) -> None:
    """An SDO upload of ``index``/``subindex`` (``data`` None) or a download of ``data`` is
    aborted by the node with the abort ``code`` (AssertionError otherwise)."""
    import pytest

    def access() -> None:
        if data is None:
            node.sdo.upload(index, subindex)
        else:
            node.sdo.download(index, subindex, data)

    with pytest.raises(canopen.SdoAbortedError) as caught:
        access()
    assert caught.value.code == code, f"abort 0x{caught.value.code:08X}, expected 0x{code:08X}"
