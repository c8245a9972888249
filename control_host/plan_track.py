"""A plan as the control loop follows it: poses as arrays, interpolated linearly in θ.

The loop reads r (mm) and ψ (deg) of the plan at any θ (deg), so the planning step δθ and the
loop rate are independent (docs/control.md, "θ"). Pressed past the plan along r, it reads the ψ
that keeps the probe along its arc's normal through the contact point (:meth:`PlanTrack.pressed`;
docs/control.md, "Pressed along the normal").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from shared_schema.errors import PlanningError


class PlannedPose(Protocol):
    """One planned pose as the planner gives it (θ deg, r mm, ψ deg) and the centre (mm) of the arc
    whose normal it follows (NaN: none; pressed past the plan, ψ then stays as planned)."""

    @property
    def theta_deg(self) -> float: ...
    @property
    def r_mm(self) -> float: ...
    @property
    def psi_deg(self) -> float: ...
    @property
    def center_x_mm(self) -> float: ...
    @property
    def center_y_mm(self) -> float: ...


class PlanLike(Protocol):
    """What the loop needs of a plan: its poses in sweep order."""

    @property
    def poses(self) -> Sequence[PlannedPose]: ...


@dataclass(frozen=True)
class PlanTrack:
    """A plan as arrays, interpolated linearly in θ (deg) for r (mm) and ψ (deg)."""

    theta_deg: np.ndarray
    r_mm: np.ndarray
    psi_deg: np.ndarray
    center_x_mm: np.ndarray = field(default_factory=lambda: np.empty(0))
    """The centre (mm) of each pose's arc (empty or NaN: none, ψ as planned when pressed)."""
    center_y_mm: np.ndarray = field(default_factory=lambda: np.empty(0))
    probe_offset_mm: float = 0.0
    """H (mm) the plan was made with: O' lies H beyond the contact point along the probe axis."""

    @staticmethod
    def from_plan(plan: PlanLike, probe_offset_mm: float) -> PlanTrack:
        """Check the poses are finite and run strictly one way in θ, and keep them as arrays with
        the arcs' centres and the plan's H (mm)."""
        poses = list(plan.poses)
        if not poses:
            raise PlanningError("the plan has no poses")
        theta = np.array([p.theta_deg for p in poses], dtype=np.float64)
        r = np.array([p.r_mm for p in poses], dtype=np.float64)
        psi = np.array([p.psi_deg for p in poses], dtype=np.float64)
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(r)) and np.all(np.isfinite(psi))):
            raise PlanningError("the plan has non-finite poses")
        if len(poses) > 1:
            d = np.diff(theta)
            if not (np.all(d > 0) or np.all(d < 0)):
                raise PlanningError("the plan's θ must run strictly one way")
        if not (math.isfinite(probe_offset_mm) and probe_offset_mm >= 0.0):
            raise PlanningError(f"the probe offset must be a finite length ≥ 0, got {probe_offset_mm}")
        cx = np.array([p.center_x_mm for p in poses], dtype=np.float64)
        cy = np.array([p.center_y_mm for p in poses], dtype=np.float64)
        return PlanTrack(theta, r, psi, cx, cy, probe_offset_mm)

    @property
    def n_poses(self) -> int:
        """How many planned poses the track holds."""
        return len(self.theta_deg)

    @property
    def theta_start_deg(self) -> float:
        """θ of the first pose, deg."""
        return float(self.theta_deg[0])

    @property
    def theta_end_deg(self) -> float:
        """θ of the last pose, deg."""
        return float(self.theta_deg[-1])

    @property
    def direction(self) -> float:
        """+1 if θ increases along the sweep, −1 if it decreases."""
        return 1.0 if self.theta_end_deg >= self.theta_start_deg else -1.0

    def poses_reached(self, theta_deg: float) -> int:
        """How many planned poses lie between the start and ``theta_deg`` (deg) along the sweep (inclusive)."""
        along = (self.theta_deg - self.theta_start_deg) * self.direction
        return int(np.count_nonzero(along <= (theta_deg - self.theta_start_deg) * self.direction + 1e-9))

    def at(self, theta_deg: float) -> tuple[float, float]:
        """(r mm, ψ deg) of the plan at ``theta_deg`` (deg; clamped to the plan's θ range)."""
        return self._between(*self._bracket(theta_deg))

    def pressed(self, theta_deg: float, correction_mm: float) -> tuple[float, float]:
        """(r mm, ψ deg) at ``theta_deg`` (deg) pressed ``correction_mm`` (mm, > 0 into the skin) past
        the plan along r, with the probe turned to stay along the arc's normal through the contact point.

        The probe axis is along the normal of a circle (centre C) through P exactly when it points from
        C to O' (P = O' − H·a), whatever the depth: so ψ turns by the change of the angle of O' − C as
        O' = (r + H)·e_θ moves along r. Pressing along r keeps the force loop's plant what it is on
        the plan (pressing along the normal would make it follow the arc's misfit to the skin along the
        normal, which varies more over a sweep). Lifted (≤ 0) or without arcs: ψ as planned. Between
        two poses the turn of each pose's arc is interpolated like ψ (an arc hand-over is one δθ wide).
        """
        i, j, w = self._bracket(theta_deg)
        r_plan, psi_plan = self._between(i, j, w)
        r = r_plan - correction_mm
        if correction_mm <= 0.0 or self.center_x_mm.size != self.theta_deg.size:
            return r, psi_plan
        turn = (1.0 - w) * self._turn_deg(i, theta_deg, r_plan, r) + w * self._turn_deg(j, theta_deg, r_plan, r)
        return r, psi_plan + turn

    def _bracket(self, theta_deg: float) -> tuple[int, int, float]:
        """Poses i, j around ``theta_deg`` and the weight of j (clamped to the plan's ends)."""
        n = len(self.theta_deg)
        along = (self.theta_deg - self.theta_start_deg) * self.direction
        t = (theta_deg - self.theta_start_deg) * self.direction
        if n == 1 or t <= along[0]:
            return 0, 0, 0.0
        if t >= along[-1]:
            return n - 1, n - 1, 0.0
        j = int(np.searchsorted(along, t, side="right"))
        i = j - 1
        return i, j, float((t - along[i]) / (along[j] - along[i]))

    def _between(self, i: int, j: int, w: float) -> tuple[float, float]:
        """(r mm, ψ deg) between poses i and j, ``w`` the weight of j."""
        return (float((1.0 - w) * self.r_mm[i] + w * self.r_mm[j]),
                float((1.0 - w) * self.psi_deg[i] + w * self.psi_deg[j]))

    def _turn_deg(self, k: int, theta_deg: float, r_from_mm: float, r_to_mm: float) -> float:
        """How far (deg) the normal of pose ``k``'s arc through P turns as r goes from ``r_from_mm`` to ``r_to_mm``."""
        cx, cy = float(self.center_x_mm[k]), float(self.center_y_mm[k])
        if not (math.isfinite(cx) and math.isfinite(cy)):
            return 0.0
        th = math.radians(theta_deg)
        h = self.probe_offset_mm

        def axis(r: float) -> float:
            return math.atan2((r + h) * math.sin(th) - cy, (r + h) * math.cos(th) - cx)

        d = axis(r_to_mm) - axis(r_from_mm)
        return math.degrees(math.atan2(math.sin(d), math.cos(d)))
