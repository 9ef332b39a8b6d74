"""CiA 301 / CiA 402 emergency error codes and the error register bits they set.

Shared by both sides: the device sends these codes, the client names them in its errors.
"""

from __future__ import annotations

__all__ = [
    "EMCY_DESCRIPTIONS",
    "ERR_HEARTBEAT",
    "ERR_NMT_STOP",
    "ERR_OVER_CURRENT",
    "ERR_OVER_TEMPERATURE",
    "ERR_OVER_VOLTAGE",
    "ERR_RESET",
    "ERR_RPDO_LENGTH",
    "ERR_RPDO_LENGTH_EXCEEDED",
    "ERR_RPDO_TIMEOUT",
    "ERR_SYNC_LENGTH",
    "ERR_SYNC_TIMEOUT",
    "REG_COMMUNICATION",
    "REG_CURRENT",
    "REG_GENERIC",
    "REG_MANUFACTURER",
    "REG_PROFILE",
    "REG_TEMPERATURE",
    "REG_VOLTAGE",
    "describe_emcy",
    "register_bits",
]

# error register 0x1001 bits (CiA 301 7.5.2.2)
REG_GENERIC = 0x01
REG_CURRENT = 0x02
REG_VOLTAGE = 0x04
REG_TEMPERATURE = 0x08
REG_COMMUNICATION = 0x10
REG_PROFILE = 0x20
REG_MANUFACTURER = 0x80

#: "error reset or no error": sent when an error has gone.
ERR_RESET = 0x0000
#: over-current (CiA 402: 0x2310 continuous over-current); plants report it through Actuals.
ERR_OVER_CURRENT = 0x2310
#: DC link over-voltage.
ERR_OVER_VOLTAGE = 0x3210
#: excess ambient / device temperature.
ERR_OVER_TEMPERATURE = 0x4310
#: generic communication error. The SYNC consumer reports a missing SYNC with it, as the
#: CiA 301 reference stack CANopenNode does (CO_EM_SYNC_TIME_OUT / CO_EMC_COMMUNICATION);
#: CiA 301 defines no code of its own for a SYNC timeout.
ERR_SYNC_TIMEOUT = 0x8100
#: CAN in error passive mode (the transmit error counter reached 128).
ERR_CAN_PASSIVE = 0x8120
#: life guard or heartbeat error (a monitored heartbeat is lost).
ERR_HEARTBEAT = 0x8130
#: recovered from bus off.
ERR_BUS_OFF_RECOVERED = 0x8140
#: PDO not processed due to length error (RPDO shorter than mapped).
ERR_RPDO_LENGTH = 0x8210
#: PDO length exceeded (RPDO longer than mapped; the mapped part is used).
ERR_RPDO_LENGTH_EXCEEDED = 0x8220
#: unexpected SYNC data length.
ERR_SYNC_LENGTH = 0x8240
#: RPDO timeout (event timer of an RPDO expired: deadline missed).
ERR_RPDO_TIMEOUT = 0x8250
#: the NMT master stopped or reset the node's communication while the power stage was on
#: (the CiA 402 "abort connection" events of 0x6007); reported as a generic communication error.
ERR_NMT_STOP = 0x8100
#: manufacturer-specific (this bench's emulated drives): the emulated mechanism reached the edge
#: of its model (a singular configuration); on a physical rig it would be at its end stop. The
#: mechanism stays jammed there and the fault cannot be reset.
ERR_MECHANISM_JAMMED = 0xFF01

EMCY_DESCRIPTIONS: dict[int, str] = {
    ERR_RESET: "error reset / no error",
    ERR_OVER_CURRENT: "continuous over-current",
    ERR_OVER_VOLTAGE: "DC link over-voltage",
    ERR_OVER_TEMPERATURE: "excess temperature",
    0x8100: "communication error (SYNC timeout, NMT stop / reset while enabled)",
    ERR_HEARTBEAT: "heartbeat lost",
    ERR_RPDO_LENGTH: "RPDO not processed: shorter than mapped",
    ERR_RPDO_LENGTH_EXCEEDED: "RPDO longer than mapped",
    ERR_SYNC_LENGTH: "unexpected SYNC data length",
    ERR_RPDO_TIMEOUT: "RPDO deadline missed (event timer)",
    ERR_MECHANISM_JAMMED: "emulated mechanism jammed at the edge of its model (a singularity)",
}


def register_bits(code: int) -> int:
    """Error register bits (0x1001) an active error ``code`` sets, generic bit included."""
    if code == ERR_RESET:
        return 0
    group = code >> 12
    bits = {0x2: REG_CURRENT, 0x3: REG_VOLTAGE, 0x4: REG_TEMPERATURE}.get(group, 0)
    if code & 0xFF00 in (0x8100, 0x8200):
        bits = REG_COMMUNICATION
    elif group == 0x8:
        bits = REG_PROFILE
    elif group == 0xF or code >= 0xFF00:
        bits = REG_MANUFACTURER
    return REG_GENERIC | bits


def describe_emcy(code: int) -> str:
    """``"0x8130 (heartbeat lost)"``."""
    text = EMCY_DESCRIPTIONS.get(code)
    return f"0x{code:04X} ({text})" if text else f"0x{code:04X}"
