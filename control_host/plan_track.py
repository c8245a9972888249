"""A plan as the control loop follows it: poses as arrays, interpolated linearly in θ.

The loop reads r (mm) and ψ (deg) of the plan at any θ (deg), so the planning step δθ and the
loop rate are independent (docs/control.md, "θ").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from shared_schema.errors import PlanningError


class PlannedPose(Protocol):
    """One planned pose as the planner gives it (θ deg, r mm, ψ deg)."""

    @property
    def theta_deg(self) -> float: ...
    @property
    def r_mm(self) -> float: ...
    @property
    def psi_deg(self) -> float: ...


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

    @staticmethod
    def from_plan(plan: PlanLike) -> PlanTrack:
        """Check the poses are finite and run strictly one way in θ, and keep them as arrays."""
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
        return PlanTrack(theta, r, psi)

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
        if len(self.theta_deg) == 1:
            return float(self.r_mm[0]), float(self.psi_deg[0])
        if self.direction > 0:
            xs, rs, ps = self.theta_deg, self.r_mm, self.psi_deg
        else:
            xs, rs, ps = self.theta_deg[::-1], self.r_mm[::-1], self.psi_deg[::-1]
        return float(np.interp(theta_deg, xs, rs)), float(np.interp(theta_deg, xs, ps))
