"""A plain physics plant of the rig for unit tests of the controller logic (test code only).

Joints follow their set-points with a first-order lag; a cylinder of stiffness k pushes back
with k·indentation along its normal; the roll frame sits a fixed cable offset away from the ψ
motor, with an optional play in the cable (the roll follows once the motor has taken up the
slack); the F/T sensor feels the contact force along the probe axis plus the probe's weight plus an
offset, with seeded noise; the AHRS reads the roll frame's tilt. It implements
``control_host.rig_io.RigIO`` against a ``ManualClock``: it integrates itself up to the
clock's time whenever it is read or commanded. Faults are injected by setting attributes.

The integration tests use the real emulated rig over the real protocols; this is not that.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from control_host.clock import ManualClock
from control_host.gravity import STANDARD_GRAVITY_M_S2
from control_host.rig_io import DriveHealth, JointSpeeds, Measurements, RigIdentity
from shared_schema.errors import DeviceError, DeviceTimeoutError, DriveFaultError
from shared_schema.messages import Arc, JointPose
from shared_schema.robot import JOINT_NAMES, Robot

FT_PERIOD_S = 0.001       # Net F/T RDT at 1 kHz
AHRS_PERIOD_S = 0.01      # myAHRS+ at 100 Hz
HEARTBEAT_PERIOD_S = 0.05
MOVE_STEP_S = 0.01
MOVE_TOL = 0.05           # mm / deg


@dataclass
class PlantParams:
    """The plant's truth (mm, deg, N, kg, s)."""

    center_x_mm: float = 4.37          # the paper's phantom arc (Table 3)
    center_y_mm: float = -25.65
    radius_mm: float = 58.75
    stiffness_n_per_mm: float = 0.676
    probe_mass_kg: float = 0.15
    ft_offset_n: float = 0.3            # sensor offset before any tare
    ft_lateral_offset_n: float = -0.1   # the in-plane lateral axis's offset (never tared here)
    ft_noise_n: float = 0.004
    cable_offset_deg: float = 1.0       # true roll − ψ motor (with the play's slack in the middle)
    cable_play_deg: float = 0.0         # the cable's total play: a reversal of the motor crosses it first
    ahrs_bias_deg: float = 0.0          # AHRS roll reading − true roll
    lag_s: float = 0.02                 # joint time constant
    seed: int = 1


@dataclass
class Plant:
    """The rig model; attributes ``ft_stall_at_s`` etc. inject faults (None = healthy)."""

    clock: ManualClock
    robot: Robot
    params: PlantParams = field(default_factory=PlantParams)
    ft_stall_at_s: float | None = None
    ahrs_stall_at_s: float | None = None
    heartbeat_lost: dict[str, float] = field(default_factory=dict)   # joint -> time it went silent
    drive_faults: dict[str, int] = field(default_factory=dict)       # joint -> error code
    stiffness_scale: float = 1.0
    stiffen_from: tuple[float, float, float] | None = None            # (t0 s, ramp s, factor)

    def __post_init__(self) -> None:
        home = {j: self.robot.joint(j).home for j in JOINT_NAMES}
        self.pos = dict(home)
        self._slack_psi_deg = self.pos["psi"]   # where the roll sits inside the cable's play (motor side)
        self.target = dict(home)
        self.t_s = self.clock.now_s()
        self.csp = False
        self.enabled = True
        self.positions_valid = True
        self.quick_stopped = False
        self.tare_n = 0.0
        self.sent: list[tuple[float, JointPose]] = []        # every CSP set-point received
        self.moves: list[tuple[float, JointPose]] = []       # every profile move target
        self.move_starts: list[JointPose] = []               # where each profile move began
        self.biased_at: list[float] = []
        self._rng = np.random.default_rng(self.params.seed)
        self._frozen_ft: float | None = None
        self._frozen_roll: float | None = None
        self.max_true_force_n = 0.0
        self.homed_count = 0
        self.quick_stop_t_s: float | None = None
        self.move_generation = 0
        self.quick_stops: list[float] = []
        self.move_speeds: list[tuple[JointSpeeds, tuple[str, ...]]] = []   # each profile move's speeds, joints
        self.enable_count = 0
        self.reset_count = 0
        self.persistent_faults: set[str] = set()    # joints whose fault survives a fault reset

    def stiffen(self, t0_s: float, ramp_s: float, factor: float) -> None:
        """Ramp the tissue stiffness linearly to ``factor`` × over ``ramp_s`` from ``t0_s``."""
        self.stiffen_from = (t0_s, ramp_s, factor)

    def _scale(self) -> float:
        if self.stiffen_from is None:
            return self.stiffness_scale
        t0, ramp, factor = self.stiffen_from
        frac = min(1.0, max(0.0, (self.t_s - t0) / ramp)) if ramp > 0 else float(self.t_s >= t0)
        return self.stiffness_scale * (1.0 + (factor - 1.0) * frac)

    # ---- physics
    def _integrate(self) -> None:
        now = self.clock.now_s()
        dt = now - self.t_s
        if dt <= 0:
            return
        decay = math.exp(-dt / self.params.lag_s)
        for j in JOINT_NAMES:
            if j in self.drive_faults or self.quick_stopped:
                continue  # a faulted or quick-stopped drive holds still
            self.pos[j] = self.target[j] + (self.pos[j] - self.target[j]) * decay
        # the play operator; exact here since a first-order joint moves one way between two reads
        half = 0.5 * self.params.cable_play_deg
        self._slack_psi_deg = min(max(self._slack_psi_deg, self.pos["psi"] - half), self.pos["psi"] + half)
        self.t_s = now
        self.max_true_force_n = max(self.max_true_force_n, self.contact_force_n())

    @property
    def true_psi_deg(self) -> float:
        """Roll of the probe frame (deg): motor ψ as the cable's play lets it through, plus the cable offset."""
        return self._slack_psi_deg + self.params.cable_offset_deg

    def probe_point(self) -> tuple[float, float, float]:
        """(x, y, axis angle) of the probe face centre P (mm, mm, deg), Eq. 3."""
        h = self.robot.probe_offset_mm
        th = math.radians(self.pos["theta"])
        ax = math.radians(self.pos["theta"] + self.true_psi_deg)
        x = (self.pos["r"] + h) * math.cos(th) - h * math.cos(ax)
        y = (self.pos["r"] + h) * math.sin(th) - h * math.sin(ax)
        return x, y, math.degrees(ax)

    def indentation_mm(self) -> float:
        """How deep P is inside the cylinder (mm, 0 out of contact)."""
        x, y, _ = self.probe_point()
        d = math.hypot(x - self.params.center_x_mm, y - self.params.center_y_mm)
        return max(0.0, self.params.radius_mm - d)

    def contact_force_n(self) -> float:
        """True contact force along the probe axis (N)."""
        x, y, ax = self.probe_point()
        dx, dy = x - self.params.center_x_mm, y - self.params.center_y_mm
        d = math.hypot(dx, dy)
        ind = max(0.0, self.params.radius_mm - d)
        if ind == 0.0 or d == 0.0:
            return 0.0
        cos_err = (dx * math.cos(math.radians(ax)) + dy * math.sin(math.radians(ax))) / d
        return self.params.stiffness_n_per_mm * self._scale() * ind * max(0.0, cos_err)

    def normal_error_deg(self) -> float:
        """Angle between the probe axis and the surface normal at P, deg."""
        x, y, ax = self.probe_point()
        normal = math.degrees(math.atan2(y - self.params.center_y_mm, x - self.params.center_x_mm))
        return (ax - normal + 180.0) % 360.0 - 180.0

    def _axial_reading_n(self) -> float:
        """The sensor's untared axial load, N; like the Nano17 it saturates at its rated range."""
        _, _, ax = self.probe_point()
        weight = self.params.probe_mass_kg * STANDARD_GRAVITY_M_S2
        raw = self.contact_force_n() - weight * math.sin(math.radians(ax)) + self.params.ft_offset_n
        rated = self.robot.netft.force_range_n
        return min(rated, max(-rated, raw))

    def pose(self) -> JointPose:
        """Where the joints are now (the encoders' truth)."""
        return JointPose.from_joints(self.pos)

    # ---- RigIO
    def read(self) -> Measurements:
        """Newest measurements at the clock's time."""
        self._integrate()
        t = self.t_s
        if self.ft_stall_at_s is not None and t >= self.ft_stall_at_s:
            if self._frozen_ft is None:
                self._frozen_ft = self._axial_reading_n() - self.tare_n
            fz, ft_age = self._frozen_ft, t - self.ft_stall_at_s
        else:
            fz = self._axial_reading_n() - self.tare_n + float(self._rng.normal(0.0, self.params.ft_noise_n))
            ft_age = FT_PERIOD_S / 2
        _, _, ax = self.probe_point()
        if self.ahrs_stall_at_s is not None and t >= self.ahrs_stall_at_s:
            if self._frozen_roll is None:
                self._frozen_roll = ax - 90.0
            roll, ahrs_age = self._frozen_roll, t - self.ahrs_stall_at_s
        else:
            roll, ahrs_age = ax - 90.0 + self.params.ahrs_bias_deg, math.fmod(t, AHRS_PERIOD_S)
        drives = {}
        for j in JOINT_NAMES:
            hb_age = t - self.heartbeat_lost[j] if j in self.heartbeat_lost else math.fmod(t, HEARTBEAT_PERIOD_S)
            drives[j] = DriveHealth(joint=j, enabled=self.enabled and j not in self.drive_faults,
                                    fault_code=self.drive_faults.get(j), heartbeat_age_s=hb_age)
        joints = self.pose()
        # in air the lateral axis (sensor x, in the plane of α) feels −m·g·cos α and the centre of mass
        # H/2 along the axis gives τ_y = m·g·(H/2)·cos α (the world's sensor frame, sim_devices/world/tissue.py)
        weight_cos = self.params.probe_mass_kg * STANDARD_GRAVITY_M_S2 * math.cos(math.radians(ax))
        fx = self.params.ft_lateral_offset_n - weight_cos
        ty = weight_cos * 0.5 * self.robot.probe_offset_mm / 1000.0
        return Measurements(joints=joints, positions_valid=self.positions_valid,
                            ft=(fx, 0.0, fz, 0.0, ty, 0.0), ft_age_s=ft_age,
                            ahrs_roll_deg=roll, ahrs_age_s=ahrs_age, drives=drives)

    def _set_targets(self, pose: JointPose) -> None:
        for j in JOINT_NAMES:
            self.target[j] = pose.joint(j)

    def command_csp(self, pose: JointPose) -> JointPose:
        """Take a CSP set-point (requires enter_csp)."""
        self._integrate()
        if not self.csp or self.quick_stopped:
            raise DeviceError("plant: CSP set-point while not in CSP mode")
        self.sent.append((self.t_s, pose))
        self._set_targets(pose)
        return pose

    def enter_csp(self) -> None:
        """Switch to CSP holding the present position."""
        self._integrate()
        if self.quick_stopped:
            raise DeviceError("plant: quick-stopped")
        self.csp = True
        self.target = dict(self.pos)

    def start_move(self, pose: JointPose, speeds: JointSpeeds, joints: tuple[str, ...] = JOINT_NAMES) -> PlantMove:
        """Start a profile move of ``joints`` (the joints follow their lag as the clock advances)."""
        self._integrate()
        if self.quick_stopped or not self.enabled:
            raise DeviceError("plant: drives not enabled (quick-stopped or never enabled)")
        for j in self.drive_faults:
            raise DriveFaultError(f"plant: {j} drive in fault", code=self.drive_faults[j], joint=j)
        self.csp = False
        self.moves.append((self.t_s, pose))
        self.move_starts.append(self.pose())
        self.move_speeds.append((speeds, joints))
        for j in joints:
            self.target[j] = pose.joint(j)
        self.move_generation += 1
        return PlantMove(self, self.move_generation)

    def move_to(self, pose: JointPose, speeds: JointSpeeds, timeout_s: float) -> JointPose:
        """Blocking profile move: integrate the lag until every joint is within tolerance (advances the clock)."""
        move = self.start_move(pose, speeds)
        t_end = self.t_s + timeout_s
        while not move.done():
            if self.clock.now_s() > t_end:
                raise DeviceTimeoutError("plant: move timed out")
            self.clock.sleep_until(self.clock.now_s() + MOVE_STEP_S)
        m = self.read().joints
        assert m is not None
        return m

    def enable(self, joints: tuple[str, ...] = JOINT_NAMES) -> None:
        """Enable the drives (a faulted one refuses, as a real drive does)."""
        for j in joints:
            if j in self.drive_faults:
                raise DriveFaultError(f"plant: {j} drive in fault", code=self.drive_faults[j], joint=j)
        self.enabled = True
        self.quick_stopped = False
        self.enable_count += 1

    def reset_faults(self, joints: tuple[str, ...] = JOINT_NAMES) -> None:
        """Fault reset: faults that are not ``persistent_faults`` go away; the drives stay disabled."""
        for j in joints:
            if j not in self.persistent_faults:
                self.drive_faults.pop(j, None)
        self.reset_count += 1

    def home(self, timeout_s: float) -> None:
        """Homing: every joint to its home position."""
        home = JointPose.from_joints({name: j.home for name, j in self.robot.joints.items()})
        self.move_to(home, JointSpeeds(1.0, 1.0, 1.0, 1.0), timeout_s)
        self.positions_valid = True
        self.homed_count += 1

    def quick_stop(self) -> None:
        """Stop everything where it is."""
        self._integrate()
        if self.quick_stop_t_s is None:
            self.quick_stop_t_s = self.t_s
        self.quick_stops.append(self.t_s)
        self.target = dict(self.pos)   # a profile move in flight ends here
        self.quick_stopped = True
        self.enabled = False
        self.csp = False

    def identity(self) -> RigIdentity:
        """The plant's devices: fixed serial numbers."""
        return RigIdentity(drive_serials={j: 0x5000 + i for i, j in enumerate(JOINT_NAMES)}, netft_serial="FT00001")

    def bias_force(self) -> tuple[float, ...] | None:
        """Tare the sensor at the present (noise-free) load; returns that load (untared)."""
        self._integrate()
        self.tare_n = self._axial_reading_n()
        self.biased_at.append(self.t_s)
        return (0.0, 0.0, self.tare_n, 0.0, 0.0, 0.0)


@dataclass
class PlantMove:
    """A profile move of the plant in flight (``RigIO.start_move``)."""

    plant: Plant
    generation: int

    def done(self) -> bool:
        """Every joint within tolerance of the target (a quick stop or a newer move ends it: raises)."""
        p = self.plant
        p._integrate()
        if p.quick_stopped:
            raise DeviceError("plant: quick-stopped during the move")
        if p.move_generation != self.generation:
            raise DeviceError("plant: superseded by a newer move")
        return all(abs(p.pos[j] - p.target[j]) <= MOVE_TOL for j in JOINT_NAMES)


# ---------------------------------------------------------------------------- a reference plan


@dataclass(frozen=True)
class RefPose:
    """A planned pose (θ, r, ψ) and the centre of the circle it follows (NaN: none)."""

    theta_deg: float
    r_mm: float
    psi_deg: float
    center_x_mm: float = math.nan
    center_y_mm: float = math.nan


@dataclass(frozen=True)
class RefPlan:
    """Poses in sweep order."""

    poses: tuple[RefPose, ...]


def exact_plan(center_x_mm: float, center_y_mm: float, radius_mm: float, probe_offset_mm: float,
               theta_from_deg: float, theta_to_deg: float, dtheta_deg: float) -> RefPlan:
    """Closed-form poses putting P on the circle with the probe axis along its normal.

    O' = C + (R + H)·u must lie on the ray at θ: |t·e − C| = R + H, t = r + H (outer root).
    """
    n = round(abs(theta_to_deg - theta_from_deg) / dtheta_deg)
    thetas = np.linspace(theta_from_deg, theta_to_deg, n + 1)
    poses = []
    for th in thetas:
        e = np.array([math.cos(math.radians(th)), math.sin(math.radians(th))])
        c = np.array([center_x_mm, center_y_mm])
        ec = float(e @ c)
        t = ec + math.sqrt(ec * ec - float(c @ c) + (radius_mm + probe_offset_mm) ** 2)
        u = (t * e - c) / (radius_mm + probe_offset_mm)
        axis = math.degrees(math.atan2(u[1], u[0]))
        poses.append(RefPose(theta_deg=float(th), r_mm=t - probe_offset_mm, psi_deg=axis - float(th),
                             center_x_mm=center_x_mm, center_y_mm=center_y_mm))
    return RefPlan(tuple(poses))


PHANTOM_ARC = Arc(center_x_mm=4.37, center_y_mm=-25.65, radius_mm=58.75, n_points=29, first_index=0,
                  last_index=28, from_deg=0.0, to_deg=180.0)
"""The paper's camera-fitted phantom arc (Table 3)."""


def exact_planner(robot: Robot) -> Callable[[tuple[Arc, ...], float, float, float], RefPlan]:
    """A planner (arcs, θ from, θ to, δθ) → plan for one-arc scans, with ``robot``'s H."""
    def plan(arcs: tuple[Arc, ...], theta_from_deg: float, theta_to_deg: float, dtheta_deg: float) -> RefPlan:
        arc = arcs[0]
        return exact_plan(arc.center_x_mm, arc.center_y_mm, arc.radius_mm, robot.probe_offset_mm,
                          theta_from_deg, theta_to_deg, dtheta_deg)
    return plan
