"""What the EPOS4 driver tells an operator about a drive error: readable EMCY texts.

The CiA 301/402 vocabulary itself (objects, controlword, statusword, states, modes, EMCY codes)
is in :mod:`shared_schema.devices.cia402`, shared with the emulator; only the driver turns codes
into advice for someone standing at the rig.
"""

from __future__ import annotations

from collections.abc import Mapping

from shared_schema.devices.cia402 import EmcyCode

EMCY_TEXT: Mapping[int, str] = {
    EmcyCode.GENERIC: "generic error",
    EmcyCode.OVER_CURRENT: "over-current: check the motor wiring and the load",
    EmcyCode.OVER_VOLTAGE: "over-voltage of the power supply",
    EmcyCode.UNDER_VOLTAGE: "under-voltage of the power supply",
    EmcyCode.OVER_TEMPERATURE: "drive over-temperature",
    EmcyCode.SUPPLY_VOLTAGE_LOW: "logic supply voltage too low",
    EmcyCode.SOFTWARE_PARAMETER: "software parameter error (a parameter out of range)",
    EmcyCode.POSITION_SENSOR: "position sensor (encoder) error",
    EmcyCode.CAN_OVERRUN: "CAN overrun: frames lost",
    EmcyCode.CAN_PASSIVE: "CAN error-passive",
    EmcyCode.HEARTBEAT_ERROR: "heartbeat error: the drive stopped hearing the master",
    EmcyCode.CAN_BUS_OFF: "CAN bus off",
    EmcyCode.PDO_LENGTH: "PDO length error",
    EmcyCode.RPDO_TIMEOUT: "RPDO timeout",
    EmcyCode.FOLLOWING_ERROR: "following error: the motor could not follow the command (blocked?)",
    EmcyCode.SOFTWARE_POSITION_LIMIT: "software position limit reached",
}

_EMCY_GROUP_TEXT: tuple[tuple[int, int, str], ...] = (
    (0x2000, 0xF000, "current"), (0x3000, 0xF000, "voltage"), (0x4000, 0xF000, "temperature"),
    (0x5000, 0xFF00, "device hardware"), (0x6000, 0xF000, "device software"),
    (0x7000, 0xFF00, "additional modules"), (0x8100, 0xFF00, "communication"),
    (0x8000, 0xF000, "monitoring"), (0x9000, 0xFF00, "external error"), (0xFF00, 0xFF00, "device specific"),
)
"""CiA 301 error code groups (value, mask, text), most specific first."""


def emcy_text(code: int) -> str:
    """A readable text for EMCY / 0x603F ``code``."""
    if code in EMCY_TEXT:
        return EMCY_TEXT[code]
    for value, mask, text in _EMCY_GROUP_TEXT:
        if code & mask == value:
            return f"{text} error"
    return "unknown error"


