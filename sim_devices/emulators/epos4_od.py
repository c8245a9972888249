"""The object dictionary of one simulated EPOS4 (CiA 301 + CiA 402 subset), built in code.

No public EPOS4 EDS exists (PROTOCOLS.md §3.4), so the objects the rig uses are declared here
with their CiA types and access rights; ``export_eds`` writes the same dictionary as an EDS for
tools that want a file. Software position limits (0x607D) and the maximum profile velocity
(0x607F) come from the robot description, in drive units (increments, rpm).
"""

from __future__ import annotations

import enum
from pathlib import Path

import canopen
from canopen.objectdictionary import (
    INTEGER8,
    INTEGER16,
    INTEGER32,
    UNSIGNED8,
    UNSIGNED16,
    UNSIGNED32,
    VISIBLE_STRING,
    ODArray,
    ODRecord,
    ODVariable,
)

from shared_schema.robot import JointSpec

DEVICE_TYPE_CIA402 = 0x00020192
"""0x1000: CiA 402 drive (0x0192 = 402) with servo-drive bit 17 set, as EPOS4 reports."""
VENDOR_ID_MAXON = 0x000000FB
PRODUCT_CODE_EPOS4 = 0x6050_0000
DEVICE_NAME = "EPOS4 (sarcoscan sim)"
HARDWARE_VERSION = "6050h"
SOFTWARE_VERSION = "0170h sim"
SECONDS_PER_MINUTE = 60.0
N_PDO = 4
PDO_MAX_ENTRIES = 8
PDO_DISABLED = 1 << 31
TRANS_SYNC = 1
TRANS_ASYNC = 255
RPDO_COMM_LAST_SUB = 2
TPDO_COMM_LAST_SUB = 5
ERROR_HISTORY_LENGTH = 8
INTERPOLATION_EXPONENT_MS = -3


class Obj(enum.IntEnum):
    """Object indices the emulator implements."""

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


SUPPORTED_MODES_BITS = 0x0000_0081
"""0x6502: profile position (bit 0) and cyclic synchronous position (bit 7) — what the rig uses."""

CONTROLWORD_AND_TARGET = ((Obj.CONTROLWORD, 0, 16), (Obj.TARGET_POSITION, 0, 32))
DEFAULT_RPDOS: tuple[tuple[tuple[int, int, int], ...], ...] = (
    CONTROLWORD_AND_TARGET, ((Obj.MODES_OF_OPERATION, 0, 8),), (), ())
DEFAULT_TPDOS: tuple[tuple[tuple[int, int, int], ...], ...] = (
    ((Obj.STATUSWORD, 0, 16), (Obj.POSITION_ACTUAL, 0, 32)),
    ((Obj.MODES_DISPLAY, 0, 8), (Obj.VELOCITY_ACTUAL, 0, 32)), (), ())
"""Factory PDO layout of the emulator (EPOS4's own defaults are not public; a master remaps)."""


def rpm_per_unit_s(spec: JointSpec) -> float:
    """Motor rpm per joint unit/s (mm/s or deg/s): EPOS4 velocities are motor rpm."""
    return spec.counts_per_unit / spec.encoder_quadcounts * SECONDS_PER_MINUTE


def _var(name: str, index: int, subindex: int, data_type: int, access: str, default: int | str,
         mappable: bool = False) -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type = data_type
    var.access_type = access
    var.default = default  # type: ignore[assignment]  # strings are valid defaults (VISIBLE_STRING)
    var.pdo_mappable = mappable
    return var


def _pdo_objects(od: canopen.ObjectDictionary, node_id: int) -> None:
    for n in range(N_PDO):
        for comm_base, map_base, cob_base, layout, kind, trans in (
            (Obj.RPDO_COMM, Obj.RPDO_MAP, 0x200, DEFAULT_RPDOS, "Receive", TRANS_ASYNC),
            (Obj.TPDO_COMM, Obj.TPDO_MAP, 0x180, DEFAULT_TPDOS, "Transmit", TRANS_SYNC),
        ):
            entries = layout[n]
            comm = ODRecord(f"{kind} PDO {n + 1} parameter", comm_base + n)
            is_tpdo = comm_base == Obj.TPDO_COMM
            comm.add_member(_var("Highest sub-index supported", comm_base + n, 0, UNSIGNED8, "const",
                                 TPDO_COMM_LAST_SUB if is_tpdo else RPDO_COMM_LAST_SUB))
            cob_id = cob_base + 0x100 * n + node_id
            comm.add_member(_var("COB-ID", comm_base + n, 1, UNSIGNED32, "rw",
                                 cob_id if entries else cob_id | PDO_DISABLED))
            comm.add_member(_var("Transmission type", comm_base + n, 2, UNSIGNED8, "rw", trans))
            if is_tpdo:  # for event-driven TPDOs (transmission type 254/255)
                comm.add_member(_var("Inhibit time", comm_base + n, 3, UNSIGNED16, "rw", 0))
                comm.add_member(_var("Event timer", comm_base + n, 5, UNSIGNED16, "rw", 0))
            od.add_object(comm)
            mapping = ODRecord(f"{kind} PDO {n + 1} mapping", map_base + n)
            mapping.add_member(_var("Number of mapped objects", map_base + n, 0, UNSIGNED8, "rw",
                                    len(entries)))
            for sub in range(1, PDO_MAX_ENTRIES + 1):
                value = 0
                if sub <= len(entries):
                    index, subindex, bits = entries[sub - 1]
                    value = index << 16 | subindex << 8 | bits
                mapping.add_member(_var(f"Mapped object {sub}", map_base + n, sub, UNSIGNED32, "rw", value))
            od.add_object(mapping)


def build_od(spec: JointSpec, heartbeat_producer_ms: int, sync_period_ms: float) -> canopen.ObjectDictionary:
    """The object dictionary of the drive of joint ``spec`` (software limits in increments)."""
    node_id = spec.node_id
    od = canopen.ObjectDictionary()  # type: ignore[no-untyped-call]
    od.node_id = node_id
    for index, name, dtype, access, default, mappable in (
        (Obj.DEVICE_TYPE, "Device type", UNSIGNED32, "ro", DEVICE_TYPE_CIA402, False),
        (Obj.ERROR_REGISTER, "Error register", UNSIGNED8, "ro", 0, True),
        (Obj.SYNC_COB_ID, "COB-ID SYNC", UNSIGNED32, "rw", 0x80, False),
        (Obj.SYNC_PERIOD, "Communication cycle period", UNSIGNED32, "rw", int(sync_period_ms * 1000), False),
        (Obj.DEVICE_NAME, "Manufacturer device name", VISIBLE_STRING, "const", DEVICE_NAME, False),
        (Obj.HARDWARE_VERSION, "Manufacturer hardware version", VISIBLE_STRING, "const", HARDWARE_VERSION,
         False),
        (Obj.SOFTWARE_VERSION, "Manufacturer software version", VISIBLE_STRING, "const", SOFTWARE_VERSION,
         False),
        (Obj.EMCY_COB_ID, "COB-ID EMCY", UNSIGNED32, "rw", 0x80 + node_id, False),
        (Obj.HEARTBEAT_PRODUCER, "Producer heartbeat time", UNSIGNED16, "rw", heartbeat_producer_ms, False),
        (Obj.ERROR_CODE, "Error code", UNSIGNED16, "ro", 0, True),
        (Obj.CONTROLWORD, "Controlword", UNSIGNED16, "rw", 0, True),
        (Obj.STATUSWORD, "Statusword", UNSIGNED16, "ro", 0, True),
        (Obj.QUICK_STOP_OPTION, "Quick stop option code", INTEGER16, "rw", 2, False),
        (Obj.MODES_OF_OPERATION, "Modes of operation", INTEGER8, "rw", 0, True),
        (Obj.MODES_DISPLAY, "Modes of operation display", INTEGER8, "ro", 0, True),
        (Obj.POSITION_DEMAND, "Position demand value", INTEGER32, "ro", 0, True),
        (Obj.POSITION_ACTUAL, "Position actual value", INTEGER32, "ro", 0, True),
        (Obj.FOLLOWING_ERROR_WINDOW, "Following error window", UNSIGNED32, "rw", 2000, False),
        (Obj.VELOCITY_ACTUAL, "Velocity actual value", INTEGER32, "ro", 0, True),
        (Obj.TARGET_POSITION, "Target position", INTEGER32, "rw", 0, True),
        (Obj.MAX_PROFILE_VELOCITY, "Max profile velocity", UNSIGNED32, "rw",
         round(spec.max_velocity * rpm_per_unit_s(spec)), False),
        (Obj.PROFILE_VELOCITY, "Profile velocity", UNSIGNED32, "rw",
         round(spec.max_velocity * rpm_per_unit_s(spec) / 2), True),
        (Obj.PROFILE_ACCEL, "Profile acceleration", UNSIGNED32, "rw",
         round(spec.max_accel * rpm_per_unit_s(spec)), True),
        (Obj.PROFILE_DECEL, "Profile deceleration", UNSIGNED32, "rw",
         round(spec.max_accel * rpm_per_unit_s(spec)), True),
        (Obj.QUICK_STOP_DECEL, "Quick stop deceleration", UNSIGNED32, "rw",
         round(2 * spec.max_accel * rpm_per_unit_s(spec)), False),
        (Obj.MOTION_PROFILE_TYPE, "Motion profile type", INTEGER16, "rw", 0, False),
        (Obj.SUPPORTED_MODES, "Supported drive modes", UNSIGNED32, "ro", SUPPORTED_MODES_BITS, False),
    ):
        od.add_object(_var(name, index, 0, dtype, access, default, mappable))

    history = ODArray("Pre-defined error field", Obj.ERROR_HISTORY)
    history.add_member(_var("Number of errors", Obj.ERROR_HISTORY, 0, UNSIGNED8, "rw", 0))
    for sub in range(1, ERROR_HISTORY_LENGTH + 1):
        history.add_member(_var(f"Standard error field {sub}", Obj.ERROR_HISTORY, sub, UNSIGNED32, "ro", 0))
    od.add_object(history)

    consumer = ODArray("Consumer heartbeat time", Obj.HEARTBEAT_CONSUMER)
    consumer.add_member(_var("Number of entries", Obj.HEARTBEAT_CONSUMER, 0, UNSIGNED8, "const", 1))
    # 0 = consumer off: a real EPOS4 does not watch the master until it is told to (0x1016).
    consumer.add_member(_var("Consumer heartbeat time 1", Obj.HEARTBEAT_CONSUMER, 1, UNSIGNED32, "rw", 0))
    od.add_object(consumer)

    identity = ODRecord("Identity object", Obj.IDENTITY)
    identity.add_member(_var("Highest sub-index supported", Obj.IDENTITY, 0, UNSIGNED8, "const", 4))
    for sub, name, value in ((1, "Vendor-ID", VENDOR_ID_MAXON), (2, "Product code", PRODUCT_CODE_EPOS4),
                             (3, "Revision number", 0x0170_0000), (4, "Serial number", 0x5A5C_0000 + node_id)):
        identity.add_member(_var(name, Obj.IDENTITY, sub, UNSIGNED32, "ro", value))
    od.add_object(identity)

    limits = ODRecord("Software position limit", Obj.SOFTWARE_LIMITS)
    limits.add_member(_var("Highest sub-index supported", Obj.SOFTWARE_LIMITS, 0, UNSIGNED8, "const", 2))
    limits.add_member(_var("Min position limit", Obj.SOFTWARE_LIMITS, 1, INTEGER32, "rw", spec.to_counts(spec.min)))
    limits.add_member(_var("Max position limit", Obj.SOFTWARE_LIMITS, 2, INTEGER32, "rw", spec.to_counts(spec.max)))
    od.add_object(limits)

    interp = ODRecord("Interpolation time period", Obj.INTERPOLATION_PERIOD)
    interp.add_member(_var("Highest sub-index supported", Obj.INTERPOLATION_PERIOD, 0, UNSIGNED8, "const", 2))
    interp.add_member(_var("Interpolation time period value", Obj.INTERPOLATION_PERIOD, 1, UNSIGNED8, "rw",
                           round(sync_period_ms)))
    interp.add_member(_var("Interpolation time index", Obj.INTERPOLATION_PERIOD, 2, INTEGER8, "rw",
                           INTERPOLATION_EXPONENT_MS))
    od.add_object(interp)

    _pdo_objects(od, node_id)
    return od


def export_eds(spec: JointSpec, path: str | Path, heartbeat_producer_ms: int = 50,
               sync_period_ms: float = 10.0) -> Path:
    """Write the dictionary of ``spec``'s drive as an EDS file; returns the path."""
    target = Path(path)
    canopen.export_od(build_od(spec, heartbeat_producer_ms, sync_period_ms), str(target))
    return target
