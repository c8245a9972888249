"""Fault injection: the names and arguments of ``sarcoscan rig-fault`` (docs/cli.md), parsed and validated.

``NAME[:ARG[:ARG]]``: ``ft_stall``, ``ahrs_stall``, ``igtl_stall``, ``can_silent:<joint>``,
``drive_fault:<joint>``, ``tissue_stiffen:<factor>[:<ramp_s>]``, ``patient_move:<mm>:<mm_per_s>``,
``clear``. Parsing never touches a device; the rig routes a parsed :class:`FaultSpec` to the
emulator it concerns, and hands the tissue faults to the world (``World.apply_tissue_fault``),
which keeps their physics in :mod:`sim_devices.world.disturbance`. The fault layer sits above the
world: it imports the world's tissue-fault kinds, never the other way round.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from shared_schema.errors import InputError
from shared_schema.parsing import NumberError, finite_float
from shared_schema.robot import JOINT_NAMES
from sim_devices.world.disturbance import TissueFaultKind

MAX_STIFFEN_FACTOR = 20.0
MAX_MOVE_MM = 50.0
MAX_MOVE_SPEED_MM_S = 200.0


class FaultName(enum.StrEnum):
    """Every fault the rig can inject."""

    FT_STALL = "ft_stall"
    AHRS_STALL = "ahrs_stall"
    IGTL_STALL = "igtl_stall"
    CAN_SILENT = "can_silent"
    DRIVE_FAULT = "drive_fault"
    TISSUE_STIFFEN = TissueFaultKind.STIFFEN.value
    PATIENT_MOVE = TissueFaultKind.PATIENT_MOVE.value
    CLEAR = TissueFaultKind.CLEAR.value


_ARITY: dict[FaultName, tuple[int, int]] = {
    FaultName.FT_STALL: (0, 0), FaultName.AHRS_STALL: (0, 0), FaultName.IGTL_STALL: (0, 0),
    FaultName.CAN_SILENT: (1, 1), FaultName.DRIVE_FAULT: (1, 1),
    FaultName.TISSUE_STIFFEN: (1, 2), FaultName.PATIENT_MOVE: (2, 2), FaultName.CLEAR: (0, 0),
}
_USAGE: dict[FaultName, str] = {
    FaultName.FT_STALL: "ft_stall", FaultName.AHRS_STALL: "ahrs_stall", FaultName.IGTL_STALL: "igtl_stall",
    FaultName.CAN_SILENT: "can_silent:<joint>", FaultName.DRIVE_FAULT: "drive_fault:<joint>",
    FaultName.TISSUE_STIFFEN: "tissue_stiffen:<factor>[:<ramp_s>]",
    FaultName.PATIENT_MOVE: "patient_move:<mm>:<mm_per_s>", FaultName.CLEAR: "clear",
}


@dataclass(frozen=True)
class FaultSpec:
    """A validated fault: its name, raw args, and the parsed values the name needs."""

    name: FaultName
    args: tuple[str, ...] = ()
    joint: str | None = None         # can_silent, drive_fault
    factor: float | None = None      # tissue_stiffen
    ramp_s: float = 0.0              # tissue_stiffen
    distance_mm: float | None = None  # patient_move
    speed_mm_s: float | None = None   # patient_move

    @property
    def label(self) -> str:
        """``name:arg:…`` as given (the truth log's ``faults`` entries)."""
        return ":".join((self.name.value, *self.args))


def _number(text: str, what: str, usage: str) -> float:
    try:
        return finite_float(text)
    except NumberError as exc:
        wanted = "finite" if exc.is_number else "a number"
        raise InputError(f"{what} must be {wanted}, got {text!r} (usage: {usage})") from None


def make_fault(name: str, args: tuple[str, ...] | list[str] = ()) -> FaultSpec:
    """Validate a fault name and its arguments; InputError (one clear line) if they are wrong."""
    try:
        kind = FaultName(name.strip())
    except ValueError:
        raise InputError(f"unknown fault {name!r}; faults are "
                         f"{', '.join(_USAGE[k] for k in FaultName)}") from None
    args = tuple(a.strip() for a in args)
    usage = _USAGE[kind]
    lo, hi = _ARITY[kind]
    if not lo <= len(args) <= hi:
        raise InputError(f"fault {kind.value} takes {lo}" + (f"-{hi}" if hi != lo else "")
                         + f" argument(s), got {len(args)} (usage: {usage})")
    if kind in (FaultName.CAN_SILENT, FaultName.DRIVE_FAULT):
        if args[0] not in JOINT_NAMES:
            raise InputError(f"{kind.value}: joint must be one of {', '.join(JOINT_NAMES)}, got {args[0]!r}")
        return FaultSpec(kind, args, joint=args[0])
    if kind is FaultName.TISSUE_STIFFEN:
        factor = _number(args[0], "stiffening factor", usage)
        if not 0.0 < factor <= MAX_STIFFEN_FACTOR:
            raise InputError(f"stiffening factor must be in (0, {MAX_STIFFEN_FACTOR}], got {factor}")
        ramp = _number(args[1], "ramp_s", usage) if len(args) > 1 else 0.0
        if ramp < 0.0:
            raise InputError(f"ramp_s must be >= 0 s, got {ramp}")
        return FaultSpec(kind, args, factor=factor, ramp_s=ramp)
    if kind is FaultName.PATIENT_MOVE:
        dist = _number(args[0], "distance (mm)", usage)
        speed = _number(args[1], "speed (mm/s)", usage)
        if not abs(dist) <= MAX_MOVE_MM:
            raise InputError(f"patient_move distance must be within ±{MAX_MOVE_MM} mm, got {dist}")
        if not 0.0 < speed <= MAX_MOVE_SPEED_MM_S:
            raise InputError(f"patient_move speed must be in (0, {MAX_MOVE_SPEED_MM_S}] mm/s, got {speed}")
        return FaultSpec(kind, args, distance_mm=dist, speed_mm_s=speed)
    return FaultSpec(kind, args)


def parse_fault(text: str) -> FaultSpec:
    """Parse ``NAME[:ARG[:ARG]]`` (the ``rig-fault`` argument) into a :class:`FaultSpec`."""
    name, *args = text.strip().split(":")
    return make_fault(name, tuple(args))
