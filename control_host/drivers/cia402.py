"""CiA 301 / CiA 402 vocabulary for the EPOS4 driver: objects, controlword, statusword, modes, EMCY.

Values from PROTOCOLS.md §3 (CiA 402 via ``canopen/profiles/p402.py``, maxon EPOS4 manuals).
``master_od`` declares the objects the master touches, with their types, so SDO and PDO access
is typed; a real drive's full dictionary (maxon's XDD) is not needed for that.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping

import canopen
from canopen.objectdictionary import (
    INTEGER8,
    INTEGER32,
    UNSIGNED8,
    UNSIGNED16,
    UNSIGNED32,
    VISIBLE_STRING,
    ODArray,
    ODRecord,
    ODVariable,
)

DEVICE_TYPE_CIA402_PROFILE = 0x0192
"""Low 16 bits of 0x1000 for any CiA 402 drive."""
SECONDS_PER_MINUTE = 60.0
PDO_DISABLED_BIT = 1 << 31
N_PDO = 4
PDO_MAX_ENTRIES = 8


class Obj(enum.IntEnum):
    """Object dictionary indices used by the driver."""

    DEVICE_TYPE = 0x1000
    ERROR_REGISTER = 0x1001
    ERROR_HISTORY = 0x1003
    SYNC_PERIOD = 0x1006
    DEVICE_NAME = 0x1008
    HARDWARE_VERSION = 0x1009
    SOFTWARE_VERSION = 0x100A
    HEARTBEAT_CONSUMER = 0x1016
    HEARTBEAT_PRODUCER = 0x1017
    RPDO_COMM = 0x1400
    RPDO_MAP = 0x1600
    TPDO_COMM = 0x1800
    TPDO_MAP = 0x1A00
    ERROR_CODE = 0x603F
    CONTROLWORD = 0x6040
    STATUSWORD = 0x6041
    MODES_OF_OPERATION = 0x6060
    MODES_DISPLAY = 0x6061
    POSITION_ACTUAL = 0x6064
    VELOCITY_ACTUAL = 0x606C
    TARGET_POSITION = 0x607A
    SOFTWARE_LIMITS = 0x607D
    MAX_PROFILE_VELOCITY = 0x607F
    PROFILE_VELOCITY = 0x6081
    PROFILE_ACCEL = 0x6083
    PROFILE_DECEL = 0x6084
    QUICK_STOP_DECEL = 0x6085
    INTERPOLATION_PERIOD = 0x60C2
    SUPPORTED_MODES = 0x6502


class Controlword(enum.IntFlag):
    """Controlword (0x6040) bits."""

    SWITCH_ON = 0x0001
    ENABLE_VOLTAGE = 0x0002
    QUICK_STOP = 0x0004  # active low: 0 requests a quick stop
    ENABLE_OPERATION = 0x0008
    NEW_SET_POINT = 0x0010  # PPM: rising edge latches 0x607A
    CHANGE_IMMEDIATELY = 0x0020
    RELATIVE = 0x0040
    FAULT_RESET = 0x0080  # rising edge
    HALT = 0x0100


class Command(enum.IntEnum):
    """Controlword values of the state-machine commands."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


class Statusword(enum.IntFlag):
    """Statusword (0x6041) bits."""

    READY_TO_SWITCH_ON = 0x0001
    SWITCHED_ON = 0x0002
    OPERATION_ENABLED = 0x0004
    FAULT = 0x0008
    VOLTAGE_ENABLED = 0x0010
    QUICK_STOP = 0x0020  # active low: 0 while a quick stop is active
    SWITCH_ON_DISABLED = 0x0040
    WARNING = 0x0080
    REMOTE = 0x0200
    TARGET_REACHED = 0x0400
    INTERNAL_LIMIT = 0x0800
    SET_POINT_ACK = 0x1000  # PPM; CSP: drive follows the command value
    FOLLOWING_ERROR = 0x2000


class DriveState(enum.Enum):
    """CiA 402 states, each with its (mask, value) on the statusword."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @classmethod
    def from_statusword(cls, statusword: int) -> DriveState:
        """The state a statusword reports (bits 4 and 7 are ignored, as CiA 402 says)."""
        for state in cls:
            mask, value = state.value
            if statusword & mask == value:
                return state
        return cls.NOT_READY_TO_SWITCH_ON


class OpMode(enum.IntEnum):
    """Modes of operation (0x6060 / 0x6061)."""

    NONE = 0
    PROFILE_POSITION = 1
    PROFILE_VELOCITY = 3
    HOMING = 6
    INTERPOLATED_POSITION = 7
    CYCLIC_SYNC_POSITION = 8
    CYCLIC_SYNC_VELOCITY = 9
    CYCLIC_SYNC_TORQUE = 10


SUPPORTED_MODE_BIT: Mapping[OpMode, int] = {
    OpMode.PROFILE_POSITION: 0x0001, OpMode.PROFILE_VELOCITY: 0x0004, OpMode.HOMING: 0x0020,
    OpMode.INTERPOLATED_POSITION: 0x0040, OpMode.CYCLIC_SYNC_POSITION: 0x0080,
    OpMode.CYCLIC_SYNC_VELOCITY: 0x0100, OpMode.CYCLIC_SYNC_TORQUE: 0x0200,
}
"""0x6502 bit of each mode."""


class NmtState(enum.IntEnum):
    """Heartbeat state byte (CiA 301)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class EmcyCode(enum.IntEnum):
    """EMCY / 0x603F error codes with a readable meaning (CiA 301 generic + maxon EPOS4)."""

    NO_ERROR = 0x0000
    GENERIC = 0x1000
    OVER_CURRENT = 0x2310
    OVER_VOLTAGE = 0x3210
    UNDER_VOLTAGE = 0x3220
    OVER_TEMPERATURE = 0x4210
    SUPPLY_VOLTAGE_LOW = 0x5113
    SOFTWARE_PARAMETER = 0x6320
    POSITION_SENSOR = 0x7320
    CAN_OVERRUN = 0x8110
    CAN_PASSIVE = 0x8120
    HEARTBEAT_ERROR = 0x8130
    CAN_BUS_OFF = 0x81FD
    PDO_LENGTH = 0x8210
    RPDO_TIMEOUT = 0x8250
    FOLLOWING_ERROR = 0x8611
    SOFTWARE_POSITION_LIMIT = 0x8612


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


def emcy_text(code: int) -> str:
    """A readable text for EMCY / 0x603F ``code``."""
    if code in EMCY_TEXT:
        return EMCY_TEXT[code]
    for value, mask, text in _EMCY_GROUP_TEXT:
        if code & mask == value:
            return f"{text} error"
    return "unknown error"


def rpm_per_unit_s(counts_per_unit: float, quadcounts_per_rev: int) -> float:
    """Motor rpm per joint unit/s: EPOS4 velocities (0x6081, 0x606C) are motor rpm."""
    return counts_per_unit / quadcounts_per_rev * SECONDS_PER_MINUTE


def pdo_entry(index: int, subindex: int, bits: int) -> int:
    """A PDO mapping entry (``index << 16 | sub << 8 | bits``)."""
    return index << 16 | subindex << 8 | bits


def _var(name: str, index: int, subindex: int, data_type: int, access: str = "rw") -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type = data_type
    var.access_type = access
    var.pdo_mappable = True
    return var


def master_od(node_id: int) -> canopen.ObjectDictionary:
    """The objects the master reads or writes on an EPOS4 ``node_id``, with their types."""
    od = canopen.ObjectDictionary()  # type: ignore[no-untyped-call]
    od.node_id = node_id
    for index, name, dtype, access in (
        (Obj.DEVICE_TYPE, "Device type", UNSIGNED32, "ro"),
        (Obj.ERROR_REGISTER, "Error register", UNSIGNED8, "ro"),
        (Obj.SYNC_PERIOD, "Communication cycle period", UNSIGNED32, "rw"),
        (Obj.DEVICE_NAME, "Manufacturer device name", VISIBLE_STRING, "ro"),
        (Obj.HARDWARE_VERSION, "Manufacturer hardware version", VISIBLE_STRING, "ro"),
        (Obj.SOFTWARE_VERSION, "Manufacturer software version", VISIBLE_STRING, "ro"),
        (Obj.HEARTBEAT_PRODUCER, "Producer heartbeat time", UNSIGNED16, "rw"),
        (Obj.ERROR_CODE, "Error code", UNSIGNED16, "ro"),
        (Obj.CONTROLWORD, "Controlword", UNSIGNED16, "rw"),
        (Obj.STATUSWORD, "Statusword", UNSIGNED16, "ro"),
        (Obj.MODES_OF_OPERATION, "Modes of operation", INTEGER8, "rw"),
        (Obj.MODES_DISPLAY, "Modes of operation display", INTEGER8, "ro"),
        (Obj.POSITION_ACTUAL, "Position actual value", INTEGER32, "ro"),
        (Obj.VELOCITY_ACTUAL, "Velocity actual value", INTEGER32, "ro"),
        (Obj.TARGET_POSITION, "Target position", INTEGER32, "rw"),
        (Obj.MAX_PROFILE_VELOCITY, "Max profile velocity", UNSIGNED32, "rw"),
        (Obj.PROFILE_VELOCITY, "Profile velocity", UNSIGNED32, "rw"),
        (Obj.PROFILE_ACCEL, "Profile acceleration", UNSIGNED32, "rw"),
        (Obj.PROFILE_DECEL, "Profile deceleration", UNSIGNED32, "rw"),
        (Obj.QUICK_STOP_DECEL, "Quick stop deceleration", UNSIGNED32, "rw"),
        (Obj.SUPPORTED_MODES, "Supported drive modes", UNSIGNED32, "ro"),
    ):
        od.add_object(_var(name, index, 0, dtype, access))
    consumer = ODArray("Consumer heartbeat time", Obj.HEARTBEAT_CONSUMER)
    consumer.add_member(_var("Number of entries", Obj.HEARTBEAT_CONSUMER, 0, UNSIGNED8, "ro"))
    consumer.add_member(_var("Consumer heartbeat time 1", Obj.HEARTBEAT_CONSUMER, 1, UNSIGNED32))
    od.add_object(consumer)
    history = ODArray("Pre-defined error field", Obj.ERROR_HISTORY)
    history.add_member(_var("Number of errors", Obj.ERROR_HISTORY, 0, UNSIGNED8))
    for sub in range(1, 9):
        history.add_member(_var(f"Standard error field {sub}", Obj.ERROR_HISTORY, sub, UNSIGNED32, "ro"))
    od.add_object(history)
    limits = ODRecord("Software position limit", Obj.SOFTWARE_LIMITS)
    limits.add_member(_var("Highest sub-index supported", Obj.SOFTWARE_LIMITS, 0, UNSIGNED8, "ro"))
    limits.add_member(_var("Min position limit", Obj.SOFTWARE_LIMITS, 1, INTEGER32))
    limits.add_member(_var("Max position limit", Obj.SOFTWARE_LIMITS, 2, INTEGER32))
    od.add_object(limits)
    interp = ODRecord("Interpolation time period", Obj.INTERPOLATION_PERIOD)
    interp.add_member(_var("Highest sub-index supported", Obj.INTERPOLATION_PERIOD, 0, UNSIGNED8, "ro"))
    interp.add_member(_var("Interpolation time period value", Obj.INTERPOLATION_PERIOD, 1, UNSIGNED8))
    interp.add_member(_var("Interpolation time index", Obj.INTERPOLATION_PERIOD, 2, INTEGER8))
    od.add_object(interp)
    for n in range(N_PDO):
        for comm_base, map_base, kind in ((Obj.RPDO_COMM, Obj.RPDO_MAP, "Receive"),
                                          (Obj.TPDO_COMM, Obj.TPDO_MAP, "Transmit")):
            comm = ODRecord(f"{kind} PDO {n + 1} parameter", comm_base + n)
            comm.add_member(_var("Highest sub-index supported", comm_base + n, 0, UNSIGNED8, "ro"))
            comm.add_member(_var("COB-ID", comm_base + n, 1, UNSIGNED32))
            comm.add_member(_var("Transmission type", comm_base + n, 2, UNSIGNED8))
            od.add_object(comm)
            mapping = ODRecord(f"{kind} PDO {n + 1} mapping", map_base + n)
            mapping.add_member(_var("Number of mapped objects", map_base + n, 0, UNSIGNED8))
            for sub in range(1, PDO_MAX_ENTRIES + 1):
                mapping.add_member(_var(f"Mapped object {sub}", map_base + n, sub, UNSIGNED32))
            od.add_object(mapping)
    return od
