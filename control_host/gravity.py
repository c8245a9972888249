"""Gravity-compensated radial force: the force along the probe axis that the tissue exerts.

Geometry (paper Eq. 3, docs/control.md): the probe axis P→O' points at α = θ + ψ in the X-Y plane;
gravity is −Y. The probe (mass m beyond the sensor) hangs on the F/T sensor, so the sensor's
axial reading is

    reading = F_contact − m·g·sin(α) + b

where b is the sensor's offset at zero load (after its last tare). The radial force F_r of the
paper (§3.2.2: "gravity-compensated because the weight contribution … depends on θ") is

    F_r = reading − b + m·g·sin(α).

Taring the sensor in air at α₀ makes b = m·g·sin(α₀) (see :meth:`GravityModel.tared_at`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from control_host.config import ControlConfig
from control_host.rig_io import Measurements
from shared_schema.messages import JointPose

STANDARD_GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class GravityModel:
    """Probe mass beyond the sensor (kg) and the sensor's axial offset at zero load (N)."""

    probe_mass_kg: float
    bias_n: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.probe_mass_kg) and self.probe_mass_kg >= 0):
            raise ValueError(f"probe mass must be a finite mass >= 0 kg, got {self.probe_mass_kg}")
        if not math.isfinite(self.bias_n):
            raise ValueError(f"sensor bias must be finite, got {self.bias_n}")

    @property
    def weight_n(self) -> float:
        """m·g, N."""
        return self.probe_mass_kg * STANDARD_GRAVITY_M_S2

    def gravity_on_axis_n(self, axis_deg: float) -> float:
        """What the probe's weight adds to the axial reading at probe axis angle α (deg), N."""
        return -self.weight_n * math.sin(math.radians(axis_deg))

    def compensate(self, axial_reading_n: float, axis_deg: float) -> float:
        """Radial contact force (N, > 0 = pressing) from the axial reading (N) at α = θ + ψ (deg)."""
        return axial_reading_n - self.bias_n - self.gravity_on_axis_n(axis_deg)

    def tared_at(self, axis_deg: float) -> GravityModel:
        """The model after the sensor was tared in air with the probe axis at α (deg)."""
        return replace(self, bias_n=-self.gravity_on_axis_n(axis_deg))


def axial_reading_n(ft: tuple[float, ...], axis: int, sign: float) -> float:
    """The sensor component along the probe axis (N), signed so that pressing reads positive."""
    return sign * float(ft[axis])


def probe_axis_deg(theta_deg: float, psi_deg: float) -> float:
    """Direction of the probe axis P→O' in the X-Y plane, deg (α = θ + ψ)."""
    return theta_deg + psi_deg


AHRS_LEVEL_OFFSET_DEG = 90.0
"""The AHRS reads the ψ frame's tilt θ + ψ − 90°: a probe pointing straight down reads 0."""


@dataclass(frozen=True)
class Feedback:
    """What one cycle derives from its measurements (None = missing or stale).

    ``force_axial_n``: the raw axial F/T reading (N, pressing positive); ``force_comp_n``: the
    gravity-compensated radial force F_r (N); ``psi_ahrs_deg``: ψ from the AHRS, roll + 90° − θ
    (deg), with the encoders' θ at the AHRS sample's instant; ``axis_deg``: the probe-axis angle used for
    compensation (deg); ``joints_at_ahrs``: the encoders at the AHRS sample's instant (what ψ_ahrs is
    compared with: the cable offset).
    """

    force_axial_n: float | None
    force_comp_n: float | None
    psi_ahrs_deg: float | None
    axis_deg: float | None
    ft_age_s: float
    ahrs_age_s: float
    joints_at_ahrs: JointPose | None = None


@dataclass(frozen=True)
class FeedbackModel:
    """Feedback derivation bound to one rig's settings: which F/T component is the probe axis and
    its sign, the staleness limits (s) of the F/T and AHRS streams, and the gravity model.

    Build it once from the control config (:meth:`from_config`); every cycle, every check in air
    and every tare derives its feedback through it, so no call site repeats the four settings.
    """

    gravity: GravityModel
    ft_axis: int
    ft_axis_sign: float
    ft_stale_s: float
    ahrs_stale_s: float
    ahrs_roll_bias_deg: float = 0.0   # what the AHRS reads beyond the true tilt (the ahrs calibration), deg

    @staticmethod
    def from_config(config: ControlConfig, gravity: GravityModel, ahrs_roll_bias_deg: float = 0.0) -> FeedbackModel:
        """The model of ``config``'s F/T axis, sign and staleness limits with ``gravity`` and the AHRS's
        calibrated roll bias (deg, subtracted from every roll reading)."""
        return FeedbackModel(gravity, config.ft_axis, config.ft_axis_sign, config.ft_stale_s, config.ahrs_stale_s,
                             ahrs_roll_bias_deg)

    def tared_at(self, axis_deg: float) -> FeedbackModel:
        """The model after the sensor was tared in air with the probe axis at α (deg)."""
        return replace(self, gravity=self.gravity.tared_at(axis_deg))

    def derive(self, meas: Measurements) -> Feedback:
        """F_r (N) and ψ_ahrs (deg) from one cycle's measurements; stale streams give None.

        The probe-axis angle for gravity is the AHRS's (the true frame tilt, after the ψ cable, less
        its calibrated bias) when it is fresh, else the encoders' θ + ψ at the F/T sample's instant. The
        AHRS is set against the encoders at its own sample's instant (:meth:`Measurements.joints_at_age`).
        A non-finite value counts as missing (never raises, never yields NaN): the safety supervisor trips
        on the missing stream.
        """
        at_ahrs = meas.joints_at_age(meas.ahrs_age_s)
        theta_deg = at_ahrs.theta_deg if at_ahrs is not None and math.isfinite(at_ahrs.theta_deg) else None
        psi_ahrs: float | None = None
        axis: float | None = None
        roll = meas.ahrs_roll_deg
        if roll is not None and math.isfinite(roll) and meas.ahrs_age_s <= self.ahrs_stale_s:
            axis = roll - self.ahrs_roll_bias_deg + AHRS_LEVEL_OFFSET_DEG
            if theta_deg is not None:
                psi_ahrs = axis - theta_deg
        joints = meas.joints_at_age(meas.ft_age_s)
        if axis is None and joints is not None:
            encoder_axis = probe_axis_deg(joints.theta_deg, joints.psi_deg)
            axis = encoder_axis if math.isfinite(encoder_axis) else None
        axial: float | None = None
        comp: float | None = None
        if meas.ft is not None and meas.ft_age_s <= self.ft_stale_s:
            reading = axial_reading_n(meas.ft, self.ft_axis, self.ft_axis_sign)
            axial = reading if math.isfinite(reading) else None
            if axial is not None and axis is not None:
                value = self.gravity.compensate(axial, axis)
                comp = value if math.isfinite(value) else None
        return Feedback(force_axial_n=axial, force_comp_n=comp, psi_ahrs_deg=psi_ahrs, axis_deg=axis,
                        ft_age_s=meas.ft_age_s, ahrs_age_s=meas.ahrs_age_s, joints_at_ahrs=at_ahrs)
