"""The mechanism: true joint positions from the drives' motor positions.

Z, θ and r are lead screws / a stiff capstan: the joint is where the motor puts it, held to the
mechanical end stops. ψ is driven through a cable (paper Fig. 4) that has play and stretches under
load, so the true roll differs from the motor's by up to about a degree — which is why the paper
closes ψ on the AHRS rather than on the encoder:

* backlash: a dead band of ``PSI_BACKLASH_DEG`` (= the paper's 0.9° ψ resolution, which we read as
  the play of the cable drive): the roll only follows once the motor has taken up the slack;
* compliance: the cable stretches by torque / ``PSI_CABLE_STIFFNESS_NM_PER_DEG`` under the probe's
  weight and the contact force acting about O', limited to ``PSI_MAX_STRETCH_DEG``.

The encoder (what the ψ drive reports) is quantised to one encoder increment of the robot
description. The paper's *control* resolutions (0.1 mm, 0.1°, 0.9°) are the drives' command
resolution and belong to the drive emulator and the controller, not to the physics.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass

from shared_schema.robot import JOINT_NAMES, Robot

PSI_BACKLASH_DEG = 0.9
"""Total play of the ψ cable drive (deg)."""

PSI_CABLE_STIFFNESS_NM_PER_DEG = 0.06
"""Torsional stiffness of the ψ cable seen at the roll axis (N·m per degree, chosen)."""

PSI_MAX_STRETCH_DEG = 0.5
"""The cable's elastic stretch saturates here (deg): the cable pretension bounds it."""

GRAVITY_M_S2 = 9.80665  # standard gravity (the control host uses the same)
MM_PER_M = 1000.0


@dataclass(frozen=True)
class JointState:
    """The true joint positions (mm, deg) and what the ψ encoder reads (deg)."""

    z_mm: float
    theta_deg: float
    r_mm: float
    psi_deg: float          # true roll, after the cable
    psi_motor_deg: float    # motor side, quantised to the encoder


class StaticMotors:
    """A settable :class:`MotorSource` (joint units) for a world without a drive emulator."""

    def __init__(self, robot: Robot, **positions: float) -> None:
        self._lock = threading.Lock()
        self._pos = {name: robot.joint(name).home for name in JOINT_NAMES}
        self.set(**positions)

    def set(self, **positions: float) -> None:
        """Set motor positions by joint name (``z``, ``theta``, ``r``, ``psi``; mm or deg)."""
        unknown = set(positions) - set(JOINT_NAMES)
        if unknown:
            raise KeyError(f"unknown joint(s) {sorted(unknown)}")
        with self._lock:
            self._pos.update({k: float(v) for k, v in positions.items()})

    def motor_positions(self) -> Mapping[str, float]:
        """Current motor-side position of each joint (mm or deg)."""
        with self._lock:
            return dict(self._pos)


class PsiCable:
    """The ψ cable drive: motor angle + torque at the roll axis → true roll angle (deg)."""

    def __init__(self, backlash_deg: float = PSI_BACKLASH_DEG,
                 stiffness_nm_per_deg: float = PSI_CABLE_STIFFNESS_NM_PER_DEG,
                 max_stretch_deg: float = PSI_MAX_STRETCH_DEG) -> None:
        self.backlash_deg = backlash_deg
        self.stiffness_nm_per_deg = stiffness_nm_per_deg
        self.max_stretch_deg = max_stretch_deg
        self._slack_end_deg: float | None = None  # where the output sits inside the play

    @property
    def max_error_deg(self) -> float:
        """Largest possible |true − motor| (deg): half the play plus the saturated stretch."""
        return 0.5 * self.backlash_deg + self.max_stretch_deg

    def update(self, motor_deg: float, torque_nm: float) -> float:
        """Advance the play by the new motor angle, add the stretch under ``torque_nm``; true roll (deg)."""
        half = 0.5 * self.backlash_deg
        if self._slack_end_deg is None:
            self._slack_end_deg = motor_deg
        # play operator: the output only moves once the motor pushes it from one side of the slack
        self._slack_end_deg = min(max(self._slack_end_deg, motor_deg - half), motor_deg + half)
        stretch = torque_nm / self.stiffness_nm_per_deg
        stretch = max(-self.max_stretch_deg, min(self.max_stretch_deg, stretch))
        return self._slack_end_deg + stretch


def gravity_torque_nm(robot: Robot, axis_deg: float) -> float:
    """Torque (N·m, +z = counter-clockwise) of the probe's weight about O'.

    The probe's centre of mass sits half-way from O' to the face (chosen), i.e. at −H/2 along
    the probe axis u = (cos a, sin a); gravity is −Y.
    """
    lever_m = 0.5 * robot.probe_offset_mm / MM_PER_M
    ux = math.cos(math.radians(axis_deg))
    # τ = (−lever·u) × (0, −m g) = lever·m·g·u_x
    return lever_m * robot.probe_mass_kg * GRAVITY_M_S2 * ux


def contact_torque_nm(robot: Robot, axis_deg: float, force_n: float, normal: tuple[float, float]) -> float:
    """Torque (N·m) about O' of the normal contact force ``force_n`` (N) acting at P along ``normal``."""
    a = math.radians(axis_deg)
    ux, uy = math.cos(a), math.sin(a)
    h_m = robot.probe_offset_mm / MM_PER_M
    # P = O' − H u; τ = (−H u) × (F n)
    return -h_m * force_n * (ux * normal[1] - uy * normal[0])


class Mechanism:
    """Z, θ, r, ψ from the motors (joint units), with end stops and the ψ cable."""

    def __init__(self, robot: Robot, cable: PsiCable | None = None) -> None:
        self.robot = robot
        self.cable = cable or PsiCable()

    def joints(self, motors: Mapping[str, float], roll_torque_nm: float) -> JointState:
        """True joint state for these motor positions and the torque now acting about O' (N·m)."""
        z = self.robot.joint("z").clamp(motors["z"])
        theta = self.robot.joint("theta").clamp(motors["theta"])
        r = self.robot.joint("r").clamp(motors["r"])
        psi_spec = self.robot.joint("psi")
        psi_motor = psi_spec.clamp(motors["psi"])
        psi_true = self.cable.update(psi_motor, roll_torque_nm)
        psi_encoder = psi_spec.from_counts(psi_spec.to_counts(psi_motor))
        return JointState(z_mm=z, theta_deg=theta, r_mm=r, psi_deg=psi_true, psi_motor_deg=psi_encoder)


def probe_pose_mm(robot: Robot, theta_deg: float, r_mm: float, psi_deg: float) -> tuple[float, float, float]:
    """Face centre P (x, y mm) and probe axis angle (deg, direction P→O') — paper Eq. 3."""
    h = robot.probe_offset_mm
    t = math.radians(theta_deg)
    a = theta_deg + psi_deg
    ar = math.radians(a)
    x = (r_mm + h) * math.cos(t) - h * math.cos(ar)
    y = (r_mm + h) * math.sin(t) - h * math.sin(ar)
    return x, y, a
