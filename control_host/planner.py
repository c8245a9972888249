"""The θ-sweep planner: joint poses that keep the probe on the fitted arcs and along their normals.

Two methods (docs/control.md):

* ``exact`` — for each joint θ the closed-form pose of :func:`kinematics.pose_on_arc`: the
  contact point lies on the arc and the probe axis along its outward normal, to rounding.
* ``paper`` — the paper's incremental Jacobian stepping (§2.2.2, Eq. 6–19) with its
  approximations: the target point is put on the ray at θ (Eq. 6), the current point is taken as
  r_i (cos θ_i, sin θ_i) (Eq. 16), the θ row of J⁻¹ is nulled and δθ forced (Eq. 17). Where the
  printed equations are not self-consistent this follows :class:`PaperOptions` (defaults: the true
  inverse instead of the misprinted Eq. 5; the sign of ψ restored in Eq. 14). Every interpretation
  is listed in docs/paper-notes.md (kinematics).

θ is always the joint angle (where O' stands); the sweep steps it by δθ. The whole trajectory is
checked against the robot's joint limits before it is returned (:class:`PlanningError` names the
joint, the limit and the θ). Angles in the public API are degrees, lengths mm.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from control_host import kinematics as kin
from shared_schema.errors import PlanningError
from shared_schema.messages import Arc
from shared_schema.robot import Robot

# A θ grid point closer than this to the end B is merged with B (floating-point steps).
_GRID_TOL_DEG = 1e-9


class PlanMethod(enum.StrEnum):
    """How poses are computed."""

    EXACT = "exact"
    PAPER = "paper"


class PaperInverse(enum.StrEnum):
    """Which J⁻¹ the paper method steps with."""

    CORRECTED = "corrected"  # the true inverse of Eq. 4
    PRINTED = "printed"      # Eq. 5 as printed ((3,3) entry misprinted)


@dataclass(frozen=True)
class PaperOptions:
    """Interpretations of the paper's stepping where the printed equations are inconsistent."""

    inverse: PaperInverse = PaperInverse.CORRECTED
    signed_psi: bool = True
    """Eq. 14 is an acos (ψ ≥ 0 always); True gives it the sign of e_θ × (P − C)."""


@dataclass(frozen=True)
class PlannedPose:
    """One planned pose: joints (θ deg, r mm, ψ deg), the arc used (index into the input), the
    forward kinematics of the joints (contact point x, y mm; probe angle φ deg, Eq. 3), and the
    centre (mm) of the arc used (what the force loop keeps the probe normal to when it presses)."""

    theta_deg: float
    r_mm: float
    psi_deg: float
    arc: int
    x_mm: float
    y_mm: float
    phi_deg: float
    center_x_mm: float = math.nan
    center_y_mm: float = math.nan

    def to_json(self) -> dict[str, Any]:
        """The pose as the ``plan --json`` pose object."""
        return {"theta_deg": self.theta_deg, "r_mm": self.r_mm, "psi_deg": self.psi_deg,
                "arc": self.arc, "x_mm": self.x_mm, "y_mm": self.y_mm, "phi_deg": self.phi_deg}


@dataclass(frozen=True)
class Plan:
    """A checked sweep: poses in sweep order (θ monotone), the method and H (mm) used."""

    method: PlanMethod
    probe_offset_mm: float
    poses: tuple[PlannedPose, ...] = field(repr=False)

    def __post_init__(self) -> None:
        if not self.poses:
            raise PlanningError("a plan needs at least one pose")
        steps = np.diff(self._theta_key)
        if (steps <= 0.0).any():
            raise PlanningError("a plan's θ must run monotonically in one direction")

    @functools.cached_property
    def _theta_key(self) -> np.ndarray[Any, Any]:
        # θ (deg) times the sweep's direction: increasing along the sweep, for bisection
        thetas = np.array([p.theta_deg for p in self.poses])
        return thetas if thetas[-1] >= thetas[0] else -thetas

    def to_json(self) -> dict[str, Any]:
        """The ``plan --json`` object: ``{"method", "probe_offset_mm", "poses": [...]}``."""
        return {"method": str(self.method), "probe_offset_mm": self.probe_offset_mm,
                "poses": [p.to_json() for p in self.poses]}


# --------------------------------------------------------------------------- θ grid and arcs


def theta_grid_deg(theta_from_deg: float, theta_to_deg: float, dtheta_deg: float) -> np.ndarray[Any, Any]:
    """θ values (deg) from A to B inclusive of both ends, stepping |δθ| toward B; the last step
    is shorter when |B − A| is not a multiple of δθ."""
    if not (math.isfinite(theta_from_deg) and math.isfinite(theta_to_deg)):
        raise PlanningError(f"θ range must be finite, got {theta_from_deg}:{theta_to_deg}")
    if not (math.isfinite(dtheta_deg) and dtheta_deg > 0.0):
        raise PlanningError(f"δθ must be a positive angle in degrees, got {dtheta_deg}")
    span = theta_to_deg - theta_from_deg
    n_full = math.floor(abs(span) / dtheta_deg + _GRID_TOL_DEG)
    step = math.copysign(dtheta_deg, span) if span else 0.0
    grid = theta_from_deg + step * np.arange(n_full + 1, dtype=np.float64)
    if abs(grid[-1] - theta_to_deg) > _GRID_TOL_DEG:
        grid = np.append(grid, theta_to_deg)
    grid[-1] = theta_to_deg
    return grid


@dataclass(frozen=True)
class _ArcGeom:
    index: int
    cx: float
    cy: float
    radius: float
    end_rad: float  # polar angle about the arc's centre of its counter-clockwise end


def _ccw_end_rad(arc: Arc) -> float:
    # from/to are the polar angles about the arc's own centre of its first/last point, with
    # to_deg − from_deg the signed sweep through the points (CCW positive; imaging_host.arcfit's
    # polar_span_deg), so the counter-clockwise end is whichever the sign says.
    a, b = math.radians(arc.from_deg), math.radians(arc.to_deg)
    return b if b >= a else a


def _angle_about_o_rad(x_mm: float, y_mm: float) -> float:
    """The angle (rad) of a point seen from O, in [−π/2, 3π/2): cut straight down, under the table, so that
    the thigh's upper surface (θ about 0…180°, its edges a little below the axis) is never split. With
    atan2's cut at ±180° an arc whose middle sat a hair below the axis at the thigh's left edge sorted
    first instead of last, and the sweep was planned on its circle (17° off on one of 400 fits of the
    development subjects, bench.arc_normals)."""
    a = math.atan2(y_mm, x_mm)
    return a + 2.0 * math.pi if a < -0.5 * math.pi else a


def _arc_sort_key(arc: Arc) -> float:
    # Arcs ordered by where their middle point sits as seen from O: the joint θ that reaches it.
    mid = math.radians(0.5 * (arc.from_deg + arc.to_deg))
    return _angle_about_o_rad(arc.center_x_mm + arc.radius_mm * math.cos(mid),
                              arc.center_y_mm + arc.radius_mm * math.sin(mid))


def _handover_theta_rad(geoms: Sequence[_ArcGeom], offset_mm: float) -> list[float]:
    """Joint θ (rad) at which the sweep leaves each arc but the last for the next (CCW order).

    ``offset_mm`` = H for the exact method (O' = C + (R + H) u reaches the arc's end) and 0 for
    the paper's ray model (P on the ray at θ reaches the arc's end)."""
    out = []
    for g in geoms[:-1]:
        ox = g.cx + (g.radius + offset_mm) * math.cos(g.end_rad)
        oy = g.cy + (g.radius + offset_mm) * math.sin(g.end_rad)
        out.append(_angle_about_o_rad(ox, oy))
    return out


def _assign_arcs(theta_rad: np.ndarray[Any, Any], handover_rad: Sequence[float]) -> np.ndarray[Any, Any]:
    # Position k in CCW order: θ ≤ hand-over k stays on arc k (its P_N is arc k+1's P_0).
    return np.searchsorted(np.asarray(handover_rad, dtype=np.float64), theta_rad, side="left")


def _geoms(arcs: Sequence[Arc]) -> list[_ArcGeom]:
    if not arcs:
        raise PlanningError("no arcs to plan along")
    order = sorted(range(len(arcs)), key=lambda i: _arc_sort_key(arcs[i]))
    return [_ArcGeom(i, arcs[i].center_x_mm, arcs[i].center_y_mm, arcs[i].radius_mm, _ccw_end_rad(arcs[i]))
            for i in order]


# --------------------------------------------------------------------------- methods


def _unreachable(theta_deg: float, arc: int, radius_mm: float) -> PlanningError:
    return PlanningError(
        f"unreachable: at θ = {theta_deg:.2f}° the probe cannot meet arc {arc} "
        f"(radius {radius_mm:.2f} mm) along its normal; narrow the θ range",
        joint="theta", limit=None, theta_deg=theta_deg)


def _plan_exact(geoms: Sequence[_ArcGeom], theta_deg: np.ndarray[Any, Any], h_mm: float
                ) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    theta_rad = np.radians(theta_deg)
    which = _assign_arcs(theta_rad, _handover_theta_rad(geoms, h_mm))
    r = np.full_like(theta_rad, np.nan)
    psi = np.full_like(theta_rad, np.nan)
    arc_idx = np.empty(theta_rad.shape, dtype=np.int64)
    for k, g in enumerate(geoms):
        mask = which == k
        if not mask.any():
            continue
        rk, pk = kin.pose_on_arc(g.cx, g.cy, g.radius, theta_rad[mask], h_mm)
        r[mask], psi[mask] = rk, pk
        arc_idx[mask] = g.index
    bad = np.flatnonzero(np.isnan(r))
    if bad.size:
        i = int(bad[0])
        g = geoms[int(which[i])]
        raise _unreachable(float(theta_deg[i]), g.index, g.radius)
    return r, psi, arc_idx


def _eq14_psi(px: float, py: float, g: _ArcGeom, signed: bool) -> float:
    """Eq. 12–14: the angle (rad) between OW (O → P) and CW' (C → P)."""
    ox, oy = px - g.cx, py - g.cy
    cos_psi = (px * ox + py * oy) / (math.hypot(px, py) * math.hypot(ox, oy))
    psi = math.acos(max(-1.0, min(1.0, cos_psi)))
    if signed and (px * oy - py * ox) < 0.0:
        psi = -psi
    return psi


def _plan_paper(geoms: Sequence[_ArcGeom], theta_deg: np.ndarray[Any, Any], h_mm: float,
                options: PaperOptions
                ) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    theta_rad = np.radians(theta_deg)
    which = _assign_arcs(theta_rad, _handover_theta_rad(geoms, 0.0))
    inverse = (kin.jacobian_inverse if options.inverse is PaperInverse.CORRECTED
               else kin.jacobian_inverse_paper)
    n = theta_rad.size
    r, psi = np.empty(n), np.empty(n)
    arc_idx = np.array([geoms[int(k)].index for k in which], dtype=np.int64)
    # P_0 "calculated using simple geometric relation": the paper's own model at θ_0 — P_0 on the
    # ray (Eq. 6–11), r_0 = |OP_0|, ψ_0 by Eq. 14 — so the stepping starts self-consistent.
    g0 = geoms[int(which[0])]
    th0 = float(theta_rad[0])
    t0 = float(kin.ray_circle_distance(g0.cx, g0.cy, g0.radius, th0))
    if math.isnan(t0):
        raise _unreachable(float(theta_deg[0]), g0.index, g0.radius)
    r[0] = t0
    psi[0] = _eq14_psi(t0 * math.cos(th0), t0 * math.sin(th0), g0, options.signed_psi)
    for i in range(n - 1):
        th_i, th_next = float(theta_rad[i]), float(theta_rad[i + 1])
        g = geoms[int(which[i + 1])]  # at a hand-over P_N of arc k is P_0 of arc k+1
        t = float(kin.ray_circle_distance(g.cx, g.cy, g.radius, th_next))  # Eq. 6–11
        if math.isnan(t):
            raise _unreachable(float(theta_deg[i + 1]), g.index, g.radius)
        x_next, y_next = t * math.cos(th_next), t * math.sin(th_next)
        psi_next = _eq14_psi(x_next, y_next, g, options.signed_psi)            # Eq. 12–14
        phi_next = math.pi / 2.0 - (th_next + psi_next)                        # Eq. 15
        phi_i = math.pi / 2.0 - (th_i + psi[i])
        delta_xyphi = np.array([x_next - r[i] * math.cos(th_i),               # Eq. 16
                                y_next - r[i] * math.sin(th_i),
                                phi_next - phi_i])
        j_n = inverse(float(r[i]), th_i, float(psi[i]), h_mm)
        j_n[1, :] = 0.0                                                        # Eq. 17: J_n⁻¹
        step = j_n @ delta_xyphi
        r[i + 1] = r[i] + step[0]
        psi[i + 1] = psi[i] + step[2]
    return r, psi, arc_idx


# --------------------------------------------------------------------------- limits, API


def _first_violation(robot: Robot, name: str, values: np.ndarray[Any, Any], theta_deg: np.ndarray[Any, Any],
                     symbol: str) -> tuple[int, PlanningError] | None:
    """The first pose (sweep order) where joint ``name`` leaves its limits, with the error naming it."""
    spec = robot.joint(name)
    low = values < spec.min - 1e-9
    high = values > spec.max + 1e-9
    bad = np.flatnonzero(low | high)
    if not bad.size:
        return None
    i = int(bad[0])
    limit = spec.min if low[i] else spec.max
    side = "lower" if low[i] else "upper"
    if name == "theta":
        message = (f"θ = {theta_deg[i]:.2f}° is beyond the {side} theta limit {limit:g}°; "
                   f"the θ joint spans {spec.min:g}°…{spec.max:g}°")
    else:
        worst = float(values.min() if low[i] else values.max())
        message = (f"{symbol} would reach {values[i]:.2f} {spec.unit} at θ = {theta_deg[i]:.2f}°, beyond "
                   f"the {side} {name} limit {limit:g} {spec.unit} (worst {worst:.2f} {spec.unit}); "
                   f"narrow the θ range or change the probe offset")
    return i, PlanningError(message, joint=name, limit=limit, theta_deg=float(theta_deg[i]))


def check_limits(theta_deg: np.ndarray[Any, Any], r_mm: np.ndarray[Any, Any], psi_deg: np.ndarray[Any, Any],
                 robot: Robot) -> None:
    """Raise :class:`PlanningError` at the first pose in sweep order whose θ (deg), r (mm) or ψ (deg)
    is outside the robot's joint limits, naming the joint, the limit and the θ."""
    found = [v for v in (_first_violation(robot, "theta", theta_deg, theta_deg, "θ"),
                         _first_violation(robot, "r", r_mm, theta_deg, "r"),
                         _first_violation(robot, "psi", psi_deg, theta_deg, "ψ")) if v is not None]
    if found:
        raise min(found, key=lambda v: v[0])[1]


def plan_sweep(arcs: Sequence[Arc], theta_from_deg: float, theta_to_deg: float, dtheta_deg: float, *,
               method: PlanMethod | str = PlanMethod.EXACT, robot: Robot,
               paper_options: PaperOptions | None = None) -> Plan:
    """Plan the sweep θ = A … B (deg, both ends included, step δθ deg) along ``arcs``.

    H is ``robot.probe_offset_mm`` (use ``robot.with_probe_offset``). Arcs are taken in
    counter-clockwise order around the thigh; the sweep hands over from one to the next where the
    contact reaches the arc's end (``from_deg``/``to_deg``); the first and last arcs extend as
    circles beyond their ends. Raises :class:`PlanningError` when any pose leaves the joint limits
    or the geometry is unreachable.
    """
    try:
        method = PlanMethod(method)
    except ValueError:
        raise PlanningError(f"unknown planning method {method!r}; use exact or paper") from None
    grid_deg = theta_grid_deg(theta_from_deg, theta_to_deg, dtheta_deg)
    theta_bad = _first_violation(robot, "theta", grid_deg, grid_deg, "θ")
    if theta_bad is not None:  # before any geometry is computed
        raise theta_bad[1]
    geoms = _geoms(arcs)
    h = robot.probe_offset_mm
    theta_rad = np.radians(grid_deg)
    if method is PlanMethod.EXACT:
        r, psi, arc_idx = _plan_exact(geoms, grid_deg, h)
    else:
        r, psi, arc_idx = _plan_paper(geoms, grid_deg, h, paper_options or PaperOptions())
    psi_deg = np.degrees(psi)
    check_limits(grid_deg, r, psi_deg, robot)
    x, y, phi = kin.forward(r, theta_rad, psi, h)
    xs, ys, phis = np.asarray(x), np.asarray(y), np.degrees(np.asarray(phi))
    poses = tuple(
        PlannedPose(float(grid_deg[i]), float(r[i]), float(psi_deg[i]), int(arc_idx[i]),
                    float(xs[i]), float(ys[i]), float(phis[i]),
                    arcs[int(arc_idx[i])].center_x_mm, arcs[int(arc_idx[i])].center_y_mm)
        for i in range(grid_deg.size))
    return Plan(method, h, poses)


def interpolate(plan: Plan, theta_deg: float) -> PlannedPose:
    """The pose at joint angle ``theta_deg`` (deg) between two planned poses: r and ψ linear in θ,
    x, y, φ by forward kinematics, the arc of the pose at or before θ in sweep order. Raises
    :class:`PlanningError` outside the planned range."""
    poses = plan.poses
    key = plan._theta_key
    t = theta_deg if poses[-1].theta_deg >= poses[0].theta_deg else -theta_deg
    if not (key[0] - _GRID_TOL_DEG <= t <= key[-1] + _GRID_TOL_DEG):
        lo, hi = sorted((poses[0].theta_deg, poses[-1].theta_deg))
        limit = lo if theta_deg < lo else hi
        raise PlanningError(f"θ = {theta_deg:.3f}° is outside the planned range {lo:g}°…{hi:g}°",
                            joint="theta", limit=limit, theta_deg=theta_deg)
    j = int(np.clip(np.searchsorted(key, t, side="right") - 1, 0, len(poses) - 1))
    a = poses[j]
    if j == len(poses) - 1 or t <= key[j]:
        r, psi, on = a.r_mm, a.psi_deg, a
    else:
        b = poses[j + 1]
        w = (t - key[j]) / (key[j + 1] - key[j])
        r = a.r_mm + w * (b.r_mm - a.r_mm)
        psi = a.psi_deg + w * (b.psi_deg - a.psi_deg)
        on = a if w < 1.0 else b
    x, y, phi = kin.forward(r, math.radians(theta_deg), math.radians(psi), plan.probe_offset_mm)
    return PlannedPose(float(theta_deg), float(r), float(psi), on.arc, float(x), float(y),
                       math.degrees(float(phi)), on.center_x_mm, on.center_y_mm)


def deviation(plan: Plan, arcs: Sequence[Arc]) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """For each planned pose: the distance (mm) of its forward-kinematics contact point from its
    arc's circle, and the angle (deg) between the probe axis and the circle's normal there."""
    dist = np.empty(len(plan.poses))
    angle = np.empty(len(plan.poses))
    for i, p in enumerate(plan.poses):
        a = arcs[p.arc]
        dx, dy = p.x_mm - a.center_x_mm, p.y_mm - a.center_y_mm
        dist[i] = abs(math.hypot(dx, dy) - a.radius_mm)
        axis = math.radians(p.theta_deg + p.psi_deg)
        angle[i] = abs(math.degrees(float(kin.wrap_angle(axis - math.atan2(dy, dx)))))
    return dist, angle
