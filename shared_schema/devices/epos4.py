"""The EPOS4 object dictionary: the shipped EDS, loaded once per node, with the rig's values written in.

``epos4.eds`` (CiA 306 format, next to this module) declares every object the rig uses with its
type, access right and a neutral default. :func:`load_od` reads it with ``canopen.import_od`` for
one node id; :func:`rig_od` also writes the values that depend on the robot description
(software position limits, velocity and acceleration limits converted from joint units through
the gear ratio and encoder counts, the heartbeat period) into the loaded dictionary. The driver
downloads exactly those values by SDO at start-up (:data:`RIG_OBJECTS`); the emulator boots with
them as a commissioned drive would. The bus cycle (SYNC and CSP interpolation periods,
:data:`CYCLE_OBJECTS`) is not the robot's: it is the master's control period, which the driver
writes after them (:func:`cycle_values`); a drive boots with the dictionary's defaults for it.
docs/protocols.md §3.
"""

from __future__ import annotations

import copy
import functools
from importlib import resources
from typing import Any

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from shared_schema.devices.cia402 import Obj, interpolation_period, rpm_per_unit_s
from shared_schema.errors import ConfigError
from shared_schema.robot import CanSpec, JointSpec

EDS_NAME = "epos4.eds"

RIG_OBJECTS: tuple[tuple[int, int], ...] = (
    (Obj.SOFTWARE_LIMITS, 1),
    (Obj.SOFTWARE_LIMITS, 2),
    (Obj.MAX_PROFILE_VELOCITY, 0),
    (Obj.PROFILE_VELOCITY, 0),
    (Obj.PROFILE_ACCEL, 0),
    (Obj.PROFILE_DECEL, 0),
    (Obj.QUICK_STOP_DECEL, 0),
    (Obj.HEARTBEAT_PRODUCER, 0),
)
"""(index, sub-index) of every object whose value comes from the robot description, in the order
the driver downloads them (limits first: the drive's own limit stops a bad command even if the
master dies mid-configuration)."""
CYCLE_OBJECTS: tuple[tuple[int, int], ...] = (
    (Obj.SYNC_PERIOD, 0),
    (Obj.INTERPOLATION_PERIOD, 1),
    (Obj.INTERPOLATION_PERIOD, 2),
)
"""(index, sub-index) of the bus cycle's objects: the communication cycle period (0x1006) and the CSP
interpolation period (0x60C2), both the master's SYNC period, written by the driver after :data:`RIG_OBJECTS`."""


@functools.cache
def _template() -> canopen.ObjectDictionary:
    # Parsed once per process with node id 0: the EDS parse (configparser) costs tens of times
    # more than copying the result, and a rig loads one dictionary per drive on each side.
    with resources.as_file(resources.files(__name__.rpartition(".")[0]).joinpath(EDS_NAME)) as path:
        return canopen.import_od(str(path), node_id=0)


def _copy_for(var: ODVariable, node_id: int) -> ODVariable:
    clone = copy.copy(var)
    if var.relative and isinstance(var.default, int):  # "$NODEID+…" in the EDS (COB-IDs)
        clone.default = var.default + node_id
    return clone


def load_od(node_id: int) -> canopen.ObjectDictionary:
    """The EPOS4 dictionary for ``node_id`` (``$NODEID`` COB-IDs resolved), EDS defaults only.

    Each call returns a dictionary of its own: writing a default into it changes no other."""
    template = _template()
    od = canopen.ObjectDictionary()  # type: ignore[no-untyped-call]
    od.node_id = node_id  # import_od sets it only from a [DeviceComissioning] section
    od.device_information = template.device_information
    od.comments = template.comments
    for index in template:
        entry: Any = template[index]
        if isinstance(entry, ODVariable):
            od.add_object(_copy_for(entry, node_id))
            continue
        group: ODRecord | ODArray = type(entry)(entry.name, entry.index)
        group.storage_location = entry.storage_location
        for subindex in entry:
            group.add_member(_copy_for(entry[subindex], node_id))
        od.add_object(group)
    return od


def velocity_rpm(spec: JointSpec, units_per_s: float) -> int:
    """Motor rpm (EPOS4 velocity unit, ≥ 1) of a joint speed in mm/s or deg/s; also rpm/s of mm/s²."""
    return max(1, round(units_per_s * rpm_per_unit_s(spec.counts_per_unit, spec.encoder_quadcounts)))


def rig_values(spec: JointSpec, can_spec: CanSpec) -> dict[tuple[int, int], int]:
    """The value of each of :data:`RIG_OBJECTS` for the drive of joint ``spec``.

    Limits in increments; velocities in rpm, accelerations in rpm/s; the default profile
    velocity is half the joint's maximum; the quick-stop ramp brakes twice as hard as the profile.
    """
    return {
        (Obj.SOFTWARE_LIMITS, 1): spec.to_counts(spec.min),
        (Obj.SOFTWARE_LIMITS, 2): spec.to_counts(spec.max),
        (Obj.MAX_PROFILE_VELOCITY, 0): velocity_rpm(spec, spec.max_velocity),
        (Obj.PROFILE_VELOCITY, 0): velocity_rpm(spec, spec.max_velocity / 2.0),
        (Obj.PROFILE_ACCEL, 0): velocity_rpm(spec, spec.max_accel),
        (Obj.PROFILE_DECEL, 0): velocity_rpm(spec, spec.max_accel),
        (Obj.QUICK_STOP_DECEL, 0): velocity_rpm(spec, 2.0 * spec.max_accel),
        (Obj.HEARTBEAT_PRODUCER, 0): can_spec.heartbeat_producer_ms,
    }


def cycle_values(cycle_s: float) -> dict[tuple[int, int], int]:
    """The value of each of :data:`CYCLE_OBJECTS` for a bus cycle of ``cycle_s`` (s): 0x1006 in µs, 0x60C2
    as value × 10^index s. In CSP a drive reaches each target within one interpolation period after the
    SYNC that latches it; with the period equal to the master's cycle it moves all the cycle long rather
    than in bursts. ConfigError if 0x60C2 cannot hold the period."""
    period_ms = cycle_s * 1000.0
    try:
        interp_value, interp_index = interpolation_period(period_ms)
    except ValueError as exc:
        raise ConfigError(f"the bus cycle: {exc}") from exc
    return {
        (Obj.SYNC_PERIOD, 0): round(period_ms * 1000.0),
        (Obj.INTERPOLATION_PERIOD, 1): interp_value,
        (Obj.INTERPOLATION_PERIOD, 2): interp_index,
    }


def variable(od: canopen.ObjectDictionary, index: int, subindex: int = 0) -> ODVariable:
    """The variable at ``index``/``subindex`` of ``od`` (a plain VAR for sub-index 0 of a VAR)."""
    entry: Any = od[index]
    var = entry if isinstance(entry, ODVariable) else entry[subindex]
    if not isinstance(var, ODVariable):
        raise KeyError(f"0x{index:04X} sub {subindex} is not a variable")
    return var


def set_default(od: canopen.ObjectDictionary, index: int, subindex: int, value: int | str) -> None:
    """Write ``value`` as the default of ``index``/``subindex`` (what the node boots with)."""
    variable(od, index, subindex).default = value  # type: ignore[assignment]  # VISIBLE_STRING takes str


def rig_defaults(od: canopen.ObjectDictionary) -> dict[tuple[int, int], int]:
    """The values of :data:`RIG_OBJECTS` in ``od`` (written there by :func:`rig_od`)."""
    values: dict[tuple[int, int], int] = {}
    for index, subindex in RIG_OBJECTS:
        value = variable(od, index, subindex).default
        if not isinstance(value, int):
            raise ConfigError(f"0x{index:04X} sub {subindex} has no rig value in this dictionary")
        values[index, subindex] = value
    return values


def rig_od(spec: JointSpec, can_spec: CanSpec) -> canopen.ObjectDictionary:
    """:func:`load_od` for joint ``spec``'s node, with :func:`rig_values` written in as defaults."""
    od = load_od(spec.node_id)
    for (index, subindex), value in rig_values(spec, can_spec).items():
        set_default(od, index, subindex, value)
    return od
