"""A scan request resolved, validated and planned — once, before anything moves.

:func:`request_problems` holds the rules a request must meet whatever the rig (the CLI checks
them before it sends; every field is range-checked, so nothing a client sends can make the host
plan without bound); :func:`resolve_scan` adds the rig's (strokes, force limits) and gives the
:class:`ScanSpec` the control host runs; :func:`plan_scan` obtains the arcs and the plan of
every slice, checks each planned pose and the room for the stand-off, and gives the
:class:`PlannedScan` the sequencer runs. A slice whose arcs or plan fail rejects the whole
scan while the rig is still.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from control_host.config import ControlConfig
from control_host.indentation import indentation_problems
from control_host.plan_track import PlanLike, PlanTrack
from control_host.planner import PlanMethod
from control_host.safety import FaultCode, outside_limits
from shared_schema.errors import InputError, SarcoscanError
from shared_schema.messages import Arc, JointPose, ScanRequest, ScanSettings, StiffnessRequest, mid_thigh_z
from shared_schema.robot import Robot

MIN_DTHETA_DEG = 0.1              # the θ resolution: a finer step only multiplies the poses
MAX_DTHETA_DEG = 5.0
MAX_THETA_SPEED_DEG_S = 60.0
MAX_SLICES = 20                   # Z slices per scan
MAX_POSES = 10_000                # planned poses per scan, over all slices
MAX_ARCS = 8                      # arcs per slice (requested or given)
MAX_TEXT_CHARS = 64               # subject id, sender
MAX_ARC_MM = 1000.0               # |centre| and radius of a given arc, mm
MAX_PUSH_MM = 20.0                # stiffness push (the paper's is 10 mm)
MIN_STANDOFF_MM = 1.0             # less room than this above the first pose: reject the plan
FIT_METHODS = ("fast", "paper")

ArcSource = Callable[[float], tuple[Arc, ...]]
"""z (mm) → the fitted arcs of the thigh surface at that Z (the imaging host's arcfit, or given)."""

Planner = Callable[[tuple[Arc, ...], float, float, float], PlanLike]
"""(arcs, θ from deg, θ to deg, δθ deg) → a plan (``plan_sweep`` with method and robot bound)."""


class RequestRejected(InputError):
    """A scan request the control host will not run; ``reasons`` says why, one line each."""

    def __init__(self, reasons: list[str]) -> None:
        super().__init__("; ".join(reasons))
        self.reasons = tuple(reasons)


class PlanRejected(SarcoscanError):
    """A slice's arcs or plan failed (``code``: ARCS_UNAVAILABLE or PLAN_REJECTED)."""

    def __init__(self, code: FaultCode, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


@dataclass(frozen=True, kw_only=True)
class ScanSpec(ScanSettings):
    """A validated scan: the request's settings (the very ones the record keeps) on this rig, with
    the planning method as the planner's enum."""

    plan_method: PlanMethod


@dataclass(frozen=True)
class SlicePlan:
    """One slice, planned: its index, Z (mm), the arcs it was planned on, the plan as the loop
    follows it and the stand-off (mm) the approach starts from."""

    index: int
    z_mm: float
    arcs: tuple[Arc, ...]
    track: PlanTrack
    standoff_mm: float

    @property
    def n_poses(self) -> int:
        """Planned poses in the sweep."""
        return self.track.n_poses


@dataclass(frozen=True)
class PlannedScan:
    """A scan ready to run: the spec and one plan per slice, in order."""

    spec: ScanSpec
    slices: tuple[SlicePlan, ...]


def _short(text: str, n: int = 40) -> str:
    """``text`` for a reason line: repr, cut to ``n`` characters (a client may send megabytes)."""
    return repr(text) if len(text) <= n else repr(text[:n]) + f"… ({len(text)} characters)"


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def planned_poses(req: ScanRequest) -> int | None:
    """Poses the request would plan over all its slices (one per δθ step, both ends included); None
    when one slice alone has more steps than :data:`MAX_POSES` (not counted: a δθ of 5e-324 would
    count to infinity)."""
    if not _finite(req.theta_from_deg, req.theta_to_deg, req.dtheta_deg) or req.dtheta_deg <= 0:
        return 0
    steps = abs(req.theta_to_deg - req.theta_from_deg) / req.dtheta_deg
    if not steps < MAX_POSES:
        return None
    return len(req.z_mm) * (math.ceil(steps - 1e-9) + 1)


def _arc_problems(arcs: tuple[Arc, ...]) -> list[str]:
    reasons: list[str] = []
    if len(arcs) > MAX_ARCS:
        reasons.append(f"{len(arcs)} given arcs: at most {MAX_ARCS}")
        return reasons
    for i, a in enumerate(arcs):
        centre_ok = abs(a.center_x_mm) <= MAX_ARC_MM and abs(a.center_y_mm) <= MAX_ARC_MM
        if not (centre_ok and 0 < a.radius_mm <= MAX_ARC_MM):
            reasons.append(f"given arc {i}: centre and radius must lie within {MAX_ARC_MM:g} mm")
        if not (-360.0 <= a.from_deg <= 360.0 and -360.0 <= a.to_deg <= 360.0):
            reasons.append(f"given arc {i}: from/to must lie in [-360, 360]°")
        if not (0 <= a.first_index <= a.last_index and 0 <= a.n_points <= 1_000_000):
            reasons.append(f"given arc {i}: point indices out of range")
    return reasons


def request_problems(req: ScanRequest) -> list[str]:
    """What is wrong with ``req`` whatever the rig (empty: nothing); every field is checked."""
    reasons: list[str] = []
    if not req.z_mm:
        reasons.append("no Z slice requested")
    if len(req.z_mm) > MAX_SLICES:
        reasons.append(f"{len(req.z_mm)} Z slices: at most {MAX_SLICES} per scan")
    values = (*req.z_mm[:MAX_SLICES + 1], req.theta_from_deg, req.theta_to_deg, req.dtheta_deg, req.force_ref_n,
              req.theta_speed_deg_s)
    if not _finite(*values):
        reasons.append("scan values must be finite numbers")
    if req.theta_from_deg == req.theta_to_deg:
        reasons.append("the θ range is empty")
    if not MIN_DTHETA_DEG <= req.dtheta_deg <= MAX_DTHETA_DEG:
        reasons.append(f"δθ {req.dtheta_deg:g}° must be in [{MIN_DTHETA_DEG:g}, {MAX_DTHETA_DEG:g}]° "
                       f"(the θ resolution is {MIN_DTHETA_DEG:g}°)")
    elif len(req.z_mm) <= MAX_SLICES and ((n_poses := planned_poses(req)) is None or n_poses > MAX_POSES):
        count = f"more than {MAX_POSES}" if n_poses is None else f"{n_poses}"
        reasons.append(f"{count} poses over {len(req.z_mm)} slices: at most {MAX_POSES} per scan")
    if not 0 < req.theta_speed_deg_s <= MAX_THETA_SPEED_DEG_S:
        reasons.append(f"θ speed {req.theta_speed_deg_s:g}°/s must be in (0, {MAX_THETA_SPEED_DEG_S:g}]°/s")
    if req.plan_method not in [p.value for p in PlanMethod]:
        reasons.append(f"unknown plan method {_short(req.plan_method)}")
    if req.fit_method not in FIT_METHODS:
        reasons.append(f"unknown fit method {_short(req.fit_method)}")
    if req.arcs != "auto" and not (len(req.arcs) <= 2 and req.arcs.isdigit() and 1 <= int(req.arcs) <= MAX_ARCS):
        reasons.append(f"arcs must be a count in [1, {MAX_ARCS}] or 'auto', got {_short(req.arcs)}")
    if len(req.subject_id) > MAX_TEXT_CHARS or not req.subject_id.isprintable():
        reasons.append(f"subject id must be at most {MAX_TEXT_CHARS} printable characters, "
                       f"got {_short(req.subject_id)}")
    if len(req.sender) > MAX_TEXT_CHARS:
        reasons.append(f"sender must be at most {MAX_TEXT_CHARS} characters")
    reasons.extend(_arc_problems(req.given_arcs))
    reasons.extend(indentation_problems(req))
    return reasons


def stiffness_problems(req: StiffnessRequest) -> list[str]:
    """What is wrong with a stiffness request whatever the rig (empty: nothing)."""
    reasons: list[str] = []
    if req.z_mm is not None and not _finite(req.z_mm):
        reasons.append(f"Z {req.z_mm} mm must be a finite number")
    if not (_finite(req.push_mm) and 0 < req.push_mm <= MAX_PUSH_MM):
        reasons.append(f"push {req.push_mm:g} mm must be in (0, {MAX_PUSH_MM:g}] mm")
    if len(req.sender) > MAX_TEXT_CHARS:
        reasons.append(f"sender must be at most {MAX_TEXT_CHARS} characters")
    return reasons


def resolve_stiffness(req: StiffnessRequest, robot: Robot) -> list[str]:
    """Every reason the stiffness request cannot run on this rig (empty: it can)."""
    reasons = stiffness_problems(req)
    z, r = robot.joint("z"), robot.joint("r")
    if req.z_mm is not None and _finite(req.z_mm) and not z.contains(req.z_mm):
        reasons.append(f"Z {req.z_mm:g} mm is outside the stroke [{z.min:g}, {z.max:g}] mm")
    if _finite(req.push_mm) and req.push_mm > r.max - r.min:
        reasons.append(f"push {req.push_mm:g} mm is longer than the r stroke ({r.max - r.min:g} mm)")
    return reasons


def resolve_scan(req: ScanRequest, config: ControlConfig, robot: Robot) -> ScanSpec:
    """The spec of ``req`` on this rig; raises :class:`RequestRejected` with every reason."""
    reasons = request_problems(req)
    z, th = robot.joint("z"), robot.joint("theta")
    for zv in req.z_mm[:MAX_SLICES]:
        if _finite(zv) and not z.contains(zv):
            reasons.append(f"Z {zv:g} mm is outside the stroke [{z.min:g}, {z.max:g}] mm")
    for name, value in (("θ from", req.theta_from_deg), ("θ to", req.theta_to_deg)):
        if _finite(value) and not th.contains(value):
            reasons.append(f"{name} {value:g}° is outside the θ limits [{th.min:g}, {th.max:g}]°")
    if not config.force_contact_n < req.force_ref_n < config.force_limit_n:
        reasons.append(f"F_ref {req.force_ref_n:g} N must lie in ({config.force_contact_n:g}, "
                       f"{config.force_limit_n:g}) N (the force limit)")
    if reasons:
        raise RequestRejected(reasons)
    return ScanSpec(z_mm=req.z_mm, theta_from_deg=req.theta_from_deg, theta_to_deg=req.theta_to_deg,
                    dtheta_deg=req.dtheta_deg, force_ref_n=req.force_ref_n,
                    theta_speed_deg_s=req.theta_speed_deg_s, plan_method=PlanMethod(req.plan_method),
                    fit_method=req.fit_method, arcs=req.arcs,
                    mid_thigh_z_mm=mid_thigh_z(req.z_mm, req.mid_thigh_z_mm) if req.screening else None,
                    target=req.target, leg=req.leg, screening=req.screening)


def plan_scan(spec: ScanSpec, arc_source: ArcSource, planner: Planner, config: ControlConfig,
              robot: Robot) -> PlannedScan:
    """Arcs and a checked plan for every slice of ``spec``; raises :class:`PlanRejected` for the first
    slice that fails (its index and Z in the reason)."""
    return PlannedScan(spec, tuple(_plan_slice(i, z, spec, arc_source, planner, config, robot)
                                   for i, z in enumerate(spec.z_mm)))


def _plan_slice(i: int, z: float, spec: ScanSpec, arc_source: ArcSource, planner: Planner, config: ControlConfig,
                robot: Robot) -> SlicePlan:
    try:
        arcs = arc_source(z)
    except SarcoscanError as exc:
        raise PlanRejected(FaultCode.ARCS_UNAVAILABLE, f"slice {i} (Z {z:g} mm): no arcs: {exc}") from exc
    r_max = robot.joint("r").max
    try:
        plan = planner(arcs, spec.theta_from_deg, spec.theta_to_deg, spec.dtheta_deg)
        if len(plan.poses) > MAX_POSES:
            raise InputError(f"{len(plan.poses)} planned poses: at most {MAX_POSES} per scan")
        track = PlanTrack.from_plan(plan, robot.probe_offset_mm)
        first_r_mm = float(track.r_mm[0])
        standoff = min(config.standoff_mm, r_max - first_r_mm)
        if standoff < MIN_STANDOFF_MM:
            raise InputError(f"first pose r {first_r_mm:.1f} mm leaves no stand-off below r max {r_max:g} mm")
        for pose in plan.poses:
            problems = outside_limits(JointPose(z_mm=z, theta_deg=pose.theta_deg, r_mm=pose.r_mm,
                                                psi_deg=pose.psi_deg), robot)
            if problems:
                raise InputError("planned pose outside limits: " + "; ".join(problems))
    except SarcoscanError as exc:
        raise PlanRejected(FaultCode.PLAN_REJECTED, f"slice {i} (Z {z:g} mm): plan rejected: {exc}") from exc
    return SlicePlan(i, z, arcs, track, standoff)
