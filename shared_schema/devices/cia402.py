"""CiA 301 / CiA 402 vocabulary, once: COB-IDs, objects, controlword, statusword, states, modes, EMCY.

Both the EPOS4 driver (``control_host/drivers``) and the emulator (``sim_devices/emulators``) use
these names; the object dictionary itself (types, access rights, defaults) is data, in
``epos4.eds`` next to this module. Where ``canopen`` already has a value — the controlword
commands and statusword masks of ``canopen.profiles.p402.State402``, the mode numbers of
``OperationMode``, the NMT command and state codes of ``canopen.nmt`` — it is taken from there
rather than typed again. Facts and their sources: docs/protocols.md §3.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping

from canopen.nmt import NMT_COMMANDS, NMT_STATES
from canopen.profiles.p402 import OperationMode, State402

# ---------------------------------------------------------------------------------------------
# CiA 301: the predefined connection set (docs/protocols.md §3.1, §3.2)

NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
"""Default SYNC COB-ID (0x1005); a master may move it."""
EMCY_COB_BASE = 0x080
TPDO_COB_BASE = 0x180
RPDO_COB_BASE = 0x200
PDO_COB_STEP = 0x100
"""TPDO n / RPDO n use base + 0x100·(n - 1) + node id."""
SDO_TX_COB_BASE = 0x580
"""Server → client (the drive's SDO responses)."""
SDO_RX_COB_BASE = 0x600
"""Client → server (the master's SDO requests)."""
HEARTBEAT_COB_BASE = 0x700
STANDARD_ID_MASK = 0x7FF
FUNCTION_MASK = 0x780
NODE_ID_MASK = 0x7F

N_PDO = 4
PDO_MAX_ENTRIES = 8
PDO_DISABLED_BIT = 1 << 31
"""COB-ID bit 31 of a PDO communication parameter: the PDO is not valid."""
TRANS_EVERY_SYNC = 1
TRANS_SYNC_MAX = 240
"""Transmission types 1…240: synchronous (every n-th SYNC)."""
TRANS_EVENT_MIN = 254
TRANS_EVENT = 255
"""Event-driven (device-profile specific), for a TPDO on change, for an RPDO applied on arrival."""
INHIBIT_TIME_UNIT_S = 100e-6
"""0x18xx sub 3 counts in 100 µs."""
COMM_AREA = range(0x1000, 0x2000)
"""The communication profile area (reset by NMT reset communication)."""


def rpdo_cob_id(n: int, node_id: int) -> int:
    """Default COB-ID of RPDO ``n`` (1…4) of ``node_id``."""
    return RPDO_COB_BASE + PDO_COB_STEP * (n - 1) + node_id


def tpdo_cob_id(n: int, node_id: int) -> int:
    """Default COB-ID of TPDO ``n`` (1…4) of ``node_id``."""
    return TPDO_COB_BASE + PDO_COB_STEP * (n - 1) + node_id


class NmtCommand(enum.IntEnum):
    """NMT command specifiers (byte 0 of a frame on COB-ID 0x000), from ``canopen.nmt``."""

    START = NMT_COMMANDS["OPERATIONAL"]
    STOP = NMT_COMMANDS["STOPPED"]
    ENTER_PRE_OPERATIONAL = NMT_COMMANDS["PRE-OPERATIONAL"]
    RESET_NODE = NMT_COMMANDS["RESET"]
    RESET_COMMUNICATION = NMT_COMMANDS["RESET COMMUNICATION"]


def _nmt_state(name: str) -> int:
    return next(code for code, text in NMT_STATES.items() if text == name)


class NmtState(enum.IntEnum):
    """Heartbeat state byte (COB-ID 0x700 + node id), from ``canopen.nmt``."""

    BOOT_UP = _nmt_state("INITIALISING")
    STOPPED = _nmt_state("STOPPED")
    OPERATIONAL = _nmt_state("OPERATIONAL")
    PRE_OPERATIONAL = _nmt_state("PRE-OPERATIONAL")


class SdoAbort(enum.IntEnum):
    """SDO abort codes (CiA 301) the rig raises or checks."""

    WRITE_READ_ONLY = 0x06010002
    OBJECT_DOES_NOT_EXIST = 0x06020000
    PARAMETER_INCOMPATIBLE = 0x06040043
    VALUE_RANGE = 0x06090030


class ErrorRegister(enum.IntFlag):
    """0x1001 error register bits (CiA 301)."""

    GENERIC = 0x01
    CURRENT = 0x02
    VOLTAGE = 0x04
    TEMPERATURE = 0x08
    COMMUNICATION = 0x10
    DEVICE_PROFILE = 0x20
    MANUFACTURER = 0x80


def error_register_for(code: int) -> int:
    """The 0x1001 bits that go with EMCY ``code``: generic, plus the category of its group."""
    register = ErrorRegister.GENERIC
    group = code & 0xF000
    if group == 0x2000:
        register |= ErrorRegister.CURRENT
    elif group == 0x3000:
        register |= ErrorRegister.VOLTAGE
    elif group == 0x4000:
        register |= ErrorRegister.TEMPERATURE
    elif code & 0xFF00 == 0x8100:
        register |= ErrorRegister.COMMUNICATION
    else:
        register |= ErrorRegister.DEVICE_PROFILE
    return int(register)


class EmcyCode(enum.IntEnum):
    """EMCY / 0x603F error codes the rig knows (CiA 301 generic codes + maxon EPOS4's)."""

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


ERROR_HISTORY_LENGTH = 8
"""Sub-indices of 0x1003 (newest error first)."""

# ---------------------------------------------------------------------------------------------
# CiA 402 (docs/protocols.md §3.3)

DEVICE_TYPE_CIA402_PROFILE = 0x0192
"""Low 16 bits of 0x1000 for any CiA 402 drive (402 = 0x192)."""
IDENTITY_SERIAL_SUB = 4
"""0x1018 sub 4: the device's serial number (CiA 301 identity object)."""


class Obj(enum.IntEnum):
    """Object dictionary indices the rig uses (all declared in ``epos4.eds``)."""

    DEVICE_TYPE = 0x1000
    ERROR_REGISTER = 0x1001
    ERROR_HISTORY = 0x1003
    SYNC_COB_ID = 0x1005
    SYNC_PERIOD = 0x1006
    DEVICE_NAME = 0x1008
    HARDWARE_VERSION = 0x1009
    SOFTWARE_VERSION = 0x100A
    EMCY_COB_ID = 0x1014
    HEARTBEAT_CONSUMER = 0x1016
    HEARTBEAT_PRODUCER = 0x1017
    IDENTITY = 0x1018
    RPDO_COMM = 0x1400
    RPDO_MAP = 0x1600
    TPDO_COMM = 0x1800
    TPDO_MAP = 0x1A00
    ERROR_CODE = 0x603F
    CONTROLWORD = 0x6040
    STATUSWORD = 0x6041
    QUICK_STOP_OPTION = 0x605A
    MODES_OF_OPERATION = 0x6060
    MODES_DISPLAY = 0x6061
    POSITION_DEMAND = 0x6062
    POSITION_ACTUAL = 0x6064
    FOLLOWING_ERROR_WINDOW = 0x6065
    VELOCITY_ACTUAL = 0x606C
    TARGET_POSITION = 0x607A
    SOFTWARE_LIMITS = 0x607D
    MAX_PROFILE_VELOCITY = 0x607F
    PROFILE_VELOCITY = 0x6081
    PROFILE_ACCEL = 0x6083
    PROFILE_DECEL = 0x6084
    QUICK_STOP_DECEL = 0x6085
    MOTION_PROFILE_TYPE = 0x6086
    INTERPOLATION_PERIOD = 0x60C2
    SUPPORTED_MODES = 0x6502


PDO_AREA = range(Obj.RPDO_COMM, Obj.TPDO_MAP + 0x200)
"""0x1400…0x1BFF: PDO communication and mapping parameters."""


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
    """Controlword values of the state-machine commands (``State402.CW_*``)."""

    DISABLE_VOLTAGE = State402.CW_DISABLE_VOLTAGE
    QUICK_STOP = State402.CW_QUICK_STOP
    SHUTDOWN = State402.CW_SHUTDOWN
    SWITCH_ON = State402.CW_SWITCH_ON
    ENABLE_OPERATION = State402.CW_OPERATION_ENABLED
    FAULT_RESET = State402.CW_SWITCH_ON_DISABLED  # canopen names it after the state it leads to


COMMAND_MASK: Mapping[Command, int] = {
    Command.DISABLE_VOLTAGE: 0x0082,
    Command.QUICK_STOP: 0x0086,
    Command.SHUTDOWN: 0x0087,
    Command.SWITCH_ON: 0x008F,
    Command.ENABLE_OPERATION: 0x008F,
}
"""The controlword bits each command is decoded from (CiA 402 command table; bit 7 low for all)."""


def decode_command(controlword: int) -> Command | None:
    """The state-machine command a controlword carries (fault reset is an edge, not decoded here)."""
    for command, mask in COMMAND_MASK.items():
        if controlword & mask == command.value:
            return command
    return None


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
    """CiA 402 states, each with its (mask, value) on the statusword (``State402.SW_MASK``)."""

    NOT_READY_TO_SWITCH_ON = State402.SW_MASK["NOT READY TO SWITCH ON"]
    SWITCH_ON_DISABLED = State402.SW_MASK["SWITCH ON DISABLED"]
    READY_TO_SWITCH_ON = State402.SW_MASK["READY TO SWITCH ON"]
    SWITCHED_ON = State402.SW_MASK["SWITCHED ON"]
    OPERATION_ENABLED = State402.SW_MASK["OPERATION ENABLED"]
    QUICK_STOP_ACTIVE = State402.SW_MASK["QUICK STOP ACTIVE"]
    FAULT_REACTION_ACTIVE = State402.SW_MASK["FAULT REACTION ACTIVE"]
    FAULT = State402.SW_MASK["FAULT"]

    @property
    def mask(self) -> int:
        """The statusword bits that tell this state apart."""
        mask: int = self.value[0]
        return mask

    @property
    def bits(self) -> int:
        """The statusword value of this state under :attr:`mask`."""
        bits: int = self.value[1]
        return bits

    @property
    def text(self) -> str:
        """canopen's name of the state (``BaseNode402.state``), e.g. ``"OPERATION ENABLED"``."""
        return self.name.replace("_", " ")

    @classmethod
    def from_statusword(cls, statusword: int) -> DriveState:
        """The state a statusword reports (bits 4 and 7 are ignored, as CiA 402 says)."""
        for state in cls:
            if statusword & state.mask == state.bits:
                return state
        return cls.NOT_READY_TO_SWITCH_ON


class OpMode(enum.IntEnum):
    """Modes of operation (0x6060 / 0x6061), from ``canopen.profiles.p402.OperationMode``."""

    NONE = OperationMode.NO_MODE
    PROFILE_POSITION = OperationMode.PROFILED_POSITION
    PROFILE_VELOCITY = OperationMode.PROFILED_VELOCITY
    HOMING = OperationMode.HOMING
    INTERPOLATED_POSITION = OperationMode.INTERPOLATED_POSITION
    CYCLIC_SYNC_POSITION = OperationMode.CYCLIC_SYNCHRONOUS_POSITION
    CYCLIC_SYNC_VELOCITY = OperationMode.CYCLIC_SYNCHRONOUS_VELOCITY
    CYCLIC_SYNC_TORQUE = OperationMode.CYCLIC_SYNCHRONOUS_TORQUE


class QuickStopOption(enum.IntEnum):
    """0x605A quick stop option codes the rig uses."""

    RAMP_THEN_DISABLED = 2
    RAMP_THEN_STAY = 6


# ---------------------------------------------------------------------------------------------
# Units (docs/protocols.md §3.5): positions in increments (encoder quadcounts), velocities in
# motor rpm, accelerations in rpm/s — EPOS4's defaults.

SECONDS_PER_MINUTE = 60.0
UINT8_MAX = 0xFF


def rpm_per_unit_s(counts_per_unit: float, quadcounts_per_rev: int) -> float:
    """Motor rpm per joint unit/s (mm/s or deg/s), given increments per joint unit and per motor turn."""
    return counts_per_unit / quadcounts_per_rev * SECONDS_PER_MINUTE


def inc_s_from_rpm(rpm: float, quadcounts_per_rev: int) -> float:
    """Increments/s of a motor speed in rpm (or increments/s² of rpm/s)."""
    return rpm * quadcounts_per_rev / SECONDS_PER_MINUTE


def rpm_from_inc_s(inc_s: float, quadcounts_per_rev: int) -> float:
    """Motor rpm of a speed in increments/s."""
    return inc_s / quadcounts_per_rev * SECONDS_PER_MINUTE


def interpolation_period(period_ms: float) -> tuple[int, int]:
    """0x60C2 (value, index) for a period in ms: value × 10^index s with value a u8, in the
    finest unit that fits. ValueError if none does."""
    for index in range(-6, 0):
        value = round(period_ms * 10.0 ** (-3 - index))
        if 0 < value <= UINT8_MAX:
            return value, index
    raise ValueError(f"a period of {period_ms} ms cannot be written to 0x60C2")


def interpolation_period_s(value: int, index: int) -> float:
    """The period (s) 0x60C2 sub 1 ``value`` and sub 2 ``index`` describe: value × 10^index."""
    return float(value * 10.0 ** index)
