"""Fault injection: the names and arguments of DESIGN §6, parsed and validated, and the tissue faults.

``NAME[:ARG[:ARG]]``: ``ft_stall``, ``ahrs_stall``, ``igtl_stall``, ``can_silent:<joint>``,
``drive_fault:<joint>``, ``tissue_stiffen:<factor>[:<ramp_s>]``, ``patient_move:<mm>:<mm_per_s>``,
``clear``. Parsing never touches a device; the rig routes a parsed :class:`FaultSpec` to the
emulator it concerns, and the world applies the two tissue faults through :class:`TissueFaults`.
"""

from __future__ import annotations

import enum
import math
import threading
from dataclasses import dataclass

from shared_schema.errors import InputError
from shared_schema.robot import JOINT_NAMES
from sim_devices.world.phantom import Phantom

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
    TISSUE_STIFFEN = "tissue_stiffen"
    PATIENT_MOVE = "patient_move"
    CLEAR = "clear"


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
        value = float(text)
    except ValueError:
        raise InputError(f"{what} must be a number, got {text!r} (usage: {usage})") from None
    if not math.isfinite(value):
        raise InputError(f"{what} must be finite, got {text!r} (usage: {usage})")
    return value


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


# ---------------------------------------------------------------------- tissue faults in the world

@dataclass(frozen=True)
class Stiffening:
    """The stiffness factor ramps linearly from ``start`` to ``target`` over ``ramp_s`` from ``t0_s``."""

    start: float
    target: float
    ramp_s: float
    t0_s: float

    def factor_at(self, t_s: float) -> float:
        """Stiffness multiplier at time ``t_s`` (epoch s)."""
        if self.ramp_s <= 0.0 or t_s >= self.t0_s + self.ramp_s:
            return self.target
        frac = max(0.0, (t_s - self.t0_s) / self.ramp_s)
        return self.start + (self.target - self.start) * frac


@dataclass(frozen=True)
class PatientMove:
    """The body translates by ``distance_mm`` along ``direction`` at ``speed_mm_s``, from ``t0_s``."""

    distance_mm: float
    speed_mm_s: float
    direction: tuple[float, float]
    t0_s: float

    def offset_at(self, t_s: float) -> tuple[float, float]:
        """Translation (dx, dy) mm at time ``t_s``."""
        travelled = min(abs(self.distance_mm), max(0.0, t_s - self.t0_s) * self.speed_mm_s)
        signed = math.copysign(travelled, self.distance_mm)
        return signed * self.direction[0], signed * self.direction[1]


class TissueFaults:
    """Thread-safe holder of the active tissue faults; turns a base phantom into the current one."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._stiffening: Stiffening | None = None
        self._moves: list[PatientMove] = []
        self._labels: list[str] = []

    def stiffen(self, spec: FaultSpec, t_s: float) -> None:
        """Start a stiffening ramp (from the factor in force now) to ``spec.factor``."""
        assert spec.factor is not None
        with self._lock:
            start = self._stiffening.factor_at(t_s) if self._stiffening else 1.0
            self._stiffening = Stiffening(start, spec.factor, spec.ramp_s, t_s)
            self._labels = [x for x in self._labels if not x.startswith(FaultName.TISSUE_STIFFEN.value)]
            self._labels.append(spec.label)

    def move(self, spec: FaultSpec, t_s: float, direction: tuple[float, float]) -> None:
        """Start moving the body along the unit ``direction`` (towards the probe), adding to earlier moves."""
        assert spec.distance_mm is not None and spec.speed_mm_s is not None
        with self._lock:
            self._moves.append(PatientMove(spec.distance_mm, spec.speed_mm_s, direction, t_s))
            self._labels.append(spec.label)

    def clear(self) -> None:
        """Back to the undisturbed phantom."""
        with self._lock:
            self._stiffening = None
            self._moves.clear()
            self._labels.clear()

    def labels(self) -> tuple[str, ...]:
        """The active tissue faults as ``name:args`` strings."""
        with self._lock:
            return tuple(self._labels)

    def apply(self, base: Phantom, t_s: float) -> Phantom:
        """``base`` as the faults make it at time ``t_s``: stiffened and moved."""
        with self._lock:
            stiffening = self._stiffening
            moves = tuple(self._moves)
        phantom = base
        if stiffening is not None:
            phantom = phantom.stiffened(stiffening.factor_at(t_s))
        if moves:
            dx = dy = 0.0
            for m in moves:
                ox, oy = m.offset_at(t_s)
                dx, dy = dx + ox, dy + oy
            phantom = phantom.moved(dx, dy)
        return phantom
