"""Disturbances of the tissue, as the world applies them: stiffening and patient movement.

The world owns the physics of a disturbance — how the stiffness factor ramps, how far the body
has moved by a given time — and which ones are active. What a disturbance is *called* on the
command line, and how its arguments are parsed, belongs to the fault layer above
(:mod:`sim_devices.faults`); it uses the kinds named here, and the world accepts anything shaped
like a :class:`TissueFault`, so the world never imports the fault layer.
"""

from __future__ import annotations

import enum
import math
import threading
from dataclasses import dataclass
from typing import Protocol

from sim_devices.world.phantom import Phantom


class TissueFaultKind(enum.StrEnum):
    """The faults the world applies to the tissue (their names on the wire and on the command line)."""

    STIFFEN = "tissue_stiffen"
    PATIENT_MOVE = "patient_move"
    CLEAR = "clear"


class TissueFault(Protocol):
    """What the world needs of a tissue fault (a validated fault spec of the fault layer)."""

    @property
    def name(self) -> str:
        """One of the :class:`TissueFaultKind` values (others are not tissue faults)."""
        ...

    @property
    def label(self) -> str:
        """``name:arg:…`` as given: the truth log's ``faults`` entry."""
        ...

    @property
    def factor(self) -> float | None:
        """Target stiffness multiplier (``tissue_stiffen``)."""
        ...

    @property
    def ramp_s(self) -> float:
        """Time over which the stiffness reaches ``factor`` (s; 0 = at once)."""
        ...

    @property
    def distance_mm(self) -> float | None:
        """How far the body moves along the skin normal (mm, ``patient_move``)."""
        ...

    @property
    def speed_mm_s(self) -> float | None:
        """How fast it moves (mm/s, ``patient_move``)."""
        ...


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

    def stiffen(self, factor: float, ramp_s: float, label: str, t_s: float) -> None:
        """Ramp the stiffness multiplier from the one in force at ``t_s`` to ``factor`` over ``ramp_s`` (s)."""
        with self._lock:
            start = self._stiffening.factor_at(t_s) if self._stiffening else 1.0
            self._stiffening = Stiffening(start, factor, ramp_s, t_s)
            # a new stiffening replaces the old one, so only the newest label stays
            self._labels = [x for x in self._labels if not x.startswith(TissueFaultKind.STIFFEN.value)]
            self._labels.append(label)

    def move(self, distance_mm: float, speed_mm_s: float, direction: tuple[float, float],
             label: str, t_s: float) -> None:
        """Move the body ``distance_mm`` at ``speed_mm_s`` along the unit ``direction``, adding to earlier moves."""
        with self._lock:
            self._moves.append(PatientMove(distance_mm, speed_mm_s, direction, t_s))
            self._labels.append(label)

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
