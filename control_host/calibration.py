"""The gravity calibration in air: probe mass, centre of mass and the six F/T biases.

Routine (``sarcoscan calibrate gravity``): with r fully retracted (probe in air), visit K
orientations of the probe axis α (= θ + ψ, measured by the AHRS on the roll frame), average the
whole F/T wrench at each, and fit every axis j by linear least squares (NumPy ``lstsq``) as

    w_j(α, t) = b_j + d_j·t + p_j·cos α + q_j·sin α

The probe turns about one axis fixed in the sensor frame (robot Z), so the weight seen in the
sensor frame is m·g·(e₁ cos α + e₂ sin α) with e₁, e₂ orthonormal there: the force phasors
P = (p_x, p_y, p_z) and Q = (q_x, q_y, q_z) both have length m·g, whatever way the sensor is
mounted. The torque phasors are r × P and r × Q for the centre of mass r (sensor frame), a linear
least-squares problem in r. ``d_j·t`` absorbs a thermal drift that is linear over the routine's
half minute (up to 0.05 N/min: 0.025 N, 1.7 % of the weight if left in). The axial bias and the
mass go into the control loop's gravity model; the rest is recorded (the biases are relative to the
sensor's last tare, which the scan repeats before every slice anyway).

A fit is stored only if it is tight and plausible (:func:`check_gravity_calibration`).
"""

from __future__ import annotations

import concurrent.futures
import math
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from control_host.clock import Clock
from control_host.config import ControlConfig
from control_host.gravity import AHRS_LEVEL_OFFSET_DEG, STANDARD_GRAVITY_M_S2, GravityModel
from control_host.rig_io import JointSpeeds, Measurements, MoveWatch, RigIO, pose_with, watched_move
from control_host.safety import FaultCode
from shared_schema import messages as m
from shared_schema.config import NonNegative, NonNegativeInt, load_dataclass
from shared_schema.errors import DeviceTimeoutError, InputError, SarcoscanError
from shared_schema.robot import Robot

GRAVITY_SECTION = m.CalibrationRoutine.GRAVITY.value
AHRS_SECTION = m.CalibrationRoutine.AHRS.value
MIN_SIN_SPREAD = 0.3       # the orientations must span at least this much of sin(α) …
MIN_COS_SPREAD = 0.6       # … and of cos(α), so both phasors and the drift term are determined
MAX_RESIDUAL_RMS_N = 0.1
"""A fit whose RMS force residual is above this is not stored: the readings did not follow one mass
and one bias (a bias step, a touch, a moving sensor mid-routine). The simulated builds fit to a few
mN (σ 0.008 N per raw sample, averaged); a real Net F/T of the Nano17 class resolves 1/320 N."""
MASS_TOLERANCE = 0.5
"""A fitted probe mass more than this fraction away from the robot description's is not stored (a
wrong axis, a sign error, the probe not mounted): builds differ by ±20 %."""
MAX_AXIS_MISALIGNMENT_DEG = 5.0
"""The weight on the configured axial axis (``ft_axis``, ``ft_axis_sign``) must follow −m·g·sin α to
within this angle: more means the configured axis is not the probe's (a wrong ``ft_axis``, a sign
error, a sensor mounted turned)."""
MAX_PHASOR_MISMATCH = 0.05
"""|P| and |Q| are both m·g for a rigid probe turned about one axis; a relative difference above this
means the readings did not come from one rigid load."""
DEFAULT_ORIENTATIONS_DEG: tuple[tuple[float, float], ...] = (
    (90.0, 0.0), (60.0, -25.0), (120.0, 25.0), (45.0, 0.0), (135.0, 0.0), (90.0, 30.0), (90.0, -30.0), (90.0, 0.0),
)
"""(θ, ψ) pairs visited by the routine: α = 90, 35, 145, 45, 135, 120, 60, 90° — cos α and sin α
spread widely and, in this order, little correlated with time (the drift term), back at the start
at the end."""


@dataclass(frozen=True)
class GravityCalibration:
    """The gravity section of the calibration file.

    ``probe_mass_kg`` the mass beyond the sensor; ``bias_n`` the axial bias (N, pressing positive)
    the control loop's model uses; ``force_bias_n``/``torque_bias_nm`` all six (sensor frame, N and
    N·m, relative to the last tare); ``com_mm`` the centre of mass in the sensor frame (mm);
    residuals: RMS over the orientations of the force (N) and torque (N·m) fit; ``drift_n_per_min``
    the largest fitted force drift; ``axis_misalignment_deg`` how far the weight on the configured
    axial axis is from −m·g·sin α. A section written by hand needs only the mass and the bias.
    """

    probe_mass_kg: NonNegative
    bias_n: float
    residual_rms_n: NonNegative = 0.0
    n_orientations: NonNegativeInt = 0
    force_bias_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_bias_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    com_mm: tuple[float, float, float] | None = None
    torque_residual_rms_nm: NonNegative = 0.0
    drift_n_per_min: float = 0.0
    axis_misalignment_deg: float = 0.0
    phasor_mismatch: NonNegative = 0.0
    samples: tuple[tuple[float, ...], ...] = field(default=(), compare=False)

    def model(self) -> GravityModel:
        """The gravity model this calibration describes."""
        return GravityModel(probe_mass_kg=self.probe_mass_kg, bias_n=self.bias_n)

    def to_section(self) -> dict[str, Any]:
        """As the calibration file stores it (the raw samples too, so the fit can be redone)."""
        return asdict(self)

    def text(self) -> str:
        """One line for the operator: the estimates and the residuals."""
        com = ", ".join(f"{v:.1f}" for v in self.com_mm) if self.com_mm is not None else "—"
        return (f"probe mass {self.probe_mass_kg:.4f} kg, centre of mass ({com}) mm, axial bias {self.bias_n:.3f} N; "
                f"residuals {self.residual_rms_n * 1e3:.1f} mN, {self.torque_residual_rms_nm * 1e3:.2f} N·mm over "
                f"{self.n_orientations} orientations; drift {self.drift_n_per_min:.3f} N/min, axis "
                f"{self.axis_misalignment_deg:.1f}° off")


@dataclass(frozen=True)
class WrenchSample:
    """One orientation's mean wrench: α (deg), the time from the routine's start (s), (fx, fy, fz N,
    tx, ty, tz N·m)."""

    alpha_deg: float
    t_s: float
    wrench: tuple[float, float, float, float, float, float]


def _skew(v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """[v]× such that [v]× @ u = v × u."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fit_gravity(samples: Sequence[WrenchSample], ft_axis: int = 2, ft_axis_sign: float = 1.0,
                tared_wrench: Sequence[float] = (0.0,) * 6) -> GravityCalibration:
    """Least-squares mass (kg), centre of mass (mm), six biases and drifts from wrenches taken in air
    (see the module docstring); ``ft_axis``/``ft_axis_sign`` name the probe's axis in the sensor frame;
    ``tared_wrench`` the load the sensor's tare took away before the samples (N, N·m), added back so
    that the biases are the sensor's own."""
    if len(samples) < 5:
        raise InputError(f"gravity calibration needs at least 5 orientations, got {len(samples)}")
    alpha = np.radians(np.array([s.alpha_deg for s in samples], dtype=np.float64))
    t_min = np.array([s.t_s for s in samples], dtype=np.float64) / 60.0
    w = np.array([s.wrench for s in samples], dtype=np.float64)
    finite = np.all(np.isfinite(alpha)) and np.all(np.isfinite(t_min)) and np.all(np.isfinite(w))
    if w.shape[1:] != (6,) or not finite:
        raise InputError("gravity calibration samples must be finite six-axis wrenches")
    cos_a, sin_a = np.cos(alpha), np.sin(alpha)
    if float(np.ptp(sin_a)) < MIN_SIN_SPREAD or float(np.ptp(cos_a)) < MIN_COS_SPREAD:
        raise InputError(f"gravity calibration orientations too alike: sin α spans {np.ptp(sin_a):.2f} (need ≥ "
                         f"{MIN_SIN_SPREAD}), cos α {np.ptp(cos_a):.2f} (need ≥ {MIN_COS_SPREAD})")
    design = np.column_stack([np.ones_like(alpha), t_min, cos_a, sin_a])
    coef, *_ = np.linalg.lstsq(design, w, rcond=None)          # (4, 6): b, d, p, q per axis
    residual = w - design @ coef
    bias_tared, drift, p, q = coef
    bias = bias_tared + np.asarray(tared_wrench, dtype=np.float64)
    pf, qf, pt, qt = p[:3], q[:3], p[3:], q[3:]
    weight_n = 0.5 * (float(np.linalg.norm(pf)) + float(np.linalg.norm(qf)))
    mismatch = abs(float(np.linalg.norm(pf)) - float(np.linalg.norm(qf))) / weight_n if weight_n > 0 else math.inf
    # torque phasors = r × P and r × Q: −[P]× r = r × P
    com_m, *_ = np.linalg.lstsq(np.vstack([-_skew(pf), -_skew(qf)]), np.concatenate([pt, qt]), rcond=None)
    # the weight on the probe axis should be −m·g·sin α (gravity.py): its phasor (p, q) = (0, −m·g)
    p_ax, q_ax = ft_axis_sign * pf[ft_axis], ft_axis_sign * qf[ft_axis]
    return GravityCalibration(
        probe_mass_kg=weight_n / STANDARD_GRAVITY_M_S2, bias_n=float(ft_axis_sign * bias[ft_axis]),
        residual_rms_n=float(np.sqrt(np.mean(residual[:, :3] ** 2))), n_orientations=len(samples),
        force_bias_n=(float(bias[0]), float(bias[1]), float(bias[2])),
        torque_bias_nm=(float(bias[3]), float(bias[4]), float(bias[5])),
        com_mm=(float(com_m[0] * 1e3), float(com_m[1] * 1e3), float(com_m[2] * 1e3)),
        torque_residual_rms_nm=float(np.sqrt(np.mean(residual[:, 3:] ** 2))),
        drift_n_per_min=float(np.max(np.abs(drift[:3]))),
        axis_misalignment_deg=float(math.degrees(math.atan2(p_ax, -q_ax))), phasor_mismatch=mismatch,
        samples=tuple((s.alpha_deg, s.t_s, *s.wrench) for s in samples))


def watched_cycles(rig: RigIO, clock: Clock, config: ControlConfig, duration_s: float,
                    watch: MoveWatch | None) -> Iterator[Measurements]:
    """Read the rig every loop cycle for ``duration_s`` s, ``watch`` seeing each cycle's measurements first
    (an EStop acts at once), and yield them. Each read also feeds the drives' master-heartbeat watchdog: a
    plain sleep of more than a few cycles after a scan has armed it lets the drives fault on 0x8130."""
    t_end = clock.now_s() + duration_s
    t_next = clock.now_s()
    while clock.now_s() < t_end:
        meas = rig.read()
        if watch is not None:
            watch(meas)
        yield meas
        t_next += config.period_s
        clock.sleep_until(t_next)


def watched_wait(future: concurrent.futures.Future[Any], rig: RigIO, clock: Clock, config: ControlConfig,
                 watch: MoveWatch | None, answer_timeout_s: float) -> Iterator[Measurements]:
    """Read (and watch) the rig every loop cycle until ``future`` — a query to the imaging host that
    times out by itself after ``answer_timeout_s`` s — is done, and yield each cycle's readings.
    CalibrationRejected if it is not done 2 s after that: by real time, as the query's own timeout is
    (the rig's clock may be a test's manual one, which the cycles advance at once)."""
    deadline = time.monotonic() + answer_timeout_s + 2.0
    while not future.done():
        if time.monotonic() > deadline:
            raise CalibrationRejected(f"the imaging host did not answer within {answer_timeout_s:g} s")
        yield from watched_cycles(rig, clock, config, config.period_s, watch)


def _settle(rig: RigIO, clock: Clock, config: ControlConfig, duration_s: float, watch: MoveWatch | None) -> None:
    """Let the probe settle for ``duration_s`` s, the rig read and watched every cycle meanwhile."""
    for _ in watched_cycles(rig, clock, config, duration_s, watch):
        pass


def _average_in_air(rig: RigIO, clock: Clock, config: ControlConfig, duration_s: float,
                    watch: MoveWatch | None = None) -> tuple[float, tuple[float, float, float, float, float, float]]:
    """Mean probe-axis angle α from the AHRS (deg) and mean F/T wrench (N, N·m) over ``duration_s``
    seconds of loop cycles (``watch`` sees each).

    α comes from the AHRS, not the encoders: the sensor and the AHRS sit on the roll frame, behind the
    ψ cable, whose play and stretch put the true roll up to about a degree off the motor's (the reason
    the scan's ψ loop uses the AHRS too). An AHRS bias only shifts every α alike, which leaves the
    mass and the centre of mass unchanged (module docstring)."""
    values: list[tuple[float, ...]] = []
    rolls: list[float] = []
    for meas in watched_cycles(rig, clock, config, duration_s, watch):
        if meas.ft is None or meas.ft_age_s > config.ft_stale_s:
            raise DeviceTimeoutError(f"F/T data stale ({meas.ft_age_s * 1e3:.0f} ms) during calibration")
        if meas.ahrs_roll_deg is None or meas.ahrs_age_s > config.ahrs_stale_s:
            raise DeviceTimeoutError(f"AHRS data stale ({meas.ahrs_age_s * 1e3:.0f} ms) during calibration")
        values.append(tuple(meas.ft))
        rolls.append(meas.ahrs_roll_deg)
    if not values:
        raise DeviceTimeoutError("no F/T data during calibration")
    mean = np.mean(np.array(values, dtype=np.float64), axis=0)
    alpha_deg = float(np.mean(rolls)) + AHRS_LEVEL_OFFSET_DEG
    return alpha_deg, (float(mean[0]), float(mean[1]), float(mean[2]), float(mean[3]), float(mean[4]), float(mean[5]))


def run_gravity_calibration(rig: RigIO, clock: Clock, config: ControlConfig, robot: Robot,
                            orientations_deg: Sequence[tuple[float, float]] = DEFAULT_ORIENTATIONS_DEG,
                            settle_s: float = 0.5, average_s: float = 0.5,
                            watch: MoveWatch | None = None) -> GravityCalibration:
    """Visit (θ, ψ) orientations in air with r retracted and fit mass, centre of mass and biases.

    Every move is polled each loop cycle and ``watch`` sees every cycle's measurements (the
    control host passes one that acts on EStop, ScanAbort and the drives; it raises to stop).
    The sensor is not tared during the routine (a tare would be a bias step). Leaves r retracted.
    """
    speeds = JointSpeeds(config.move_z_speed_mm_s, config.move_theta_speed_deg_s,
                         config.move_r_speed_mm_s, config.move_psi_speed_deg_s)
    meas = rig.read()
    if meas.joints is None:
        raise DeviceTimeoutError("no joint positions: cannot calibrate")
    r_air = robot.joint("r").max
    pose = watched_move(rig, clock, config.period_s, pose_with(meas.joints, r_mm=r_air), speeds,
                        config.move_timeout_s, watch)
    # tare once before the first sample, keeping what was tared away: the fit is relative to this tare,
    # the biases stored are the sensor's own (untared) ones, which the scan's tare check compares with
    _settle(rig, clock, config, settle_s, watch)
    tared = rig.bias_force()
    if tared is None or len(tared) != 6 or not all(math.isfinite(v) for v in tared):
        raise DeviceTimeoutError(f"the F/T sensor did not say what it tared ({tared}): cannot calibrate its biases")
    _settle(rig, clock, config, config.bias_settle_s, watch)
    t0_s = clock.now_s()
    samples: list[WrenchSample] = []
    for theta_deg, psi_deg in orientations_deg:
        target = pose_with(pose, theta_deg=robot.joint("theta").clamp(theta_deg),
                           psi_deg=robot.joint("psi").clamp(psi_deg))
        pose = watched_move(rig, clock, config.period_s, target, speeds, config.move_timeout_s, watch)
        _settle(rig, clock, config, settle_s, watch)
        t_mid_s = clock.now_s() + 0.5 * average_s - t0_s
        alpha_deg, wrench = _average_in_air(rig, clock, config, average_s, watch)
        samples.append(WrenchSample(alpha_deg, t_mid_s, wrench))
    return fit_gravity(samples, config.ft_axis, config.ft_axis_sign, tared_wrench=tuple(tared))


class CalibrationRejected(InputError):
    """A finished routine whose fit is not plausible enough to store (the reason says why)."""


class CalibrationStopped(SarcoscanError):
    """The supervisor stopped a routine (``code``, ``reason``): the rig has been quick-stopped."""

    def __init__(self, code: FaultCode, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


def check_gravity_calibration(calibration: GravityCalibration, robot: Robot) -> None:
    """CalibrationRejected unless the fit is tight, its mass near the robot description's and the weight
    on the configured axis where it belongs (the bounds above); written so that a NaN fails."""
    if not calibration.residual_rms_n <= MAX_RESIDUAL_RMS_N:
        raise CalibrationRejected(f"the readings do not fit one mass and bias (RMS residual "
                                  f"{calibration.residual_rms_n:.3f} N > {MAX_RESIDUAL_RMS_N} N): did the "
                                  "sensor jump or the probe touch something? Nothing stored")
    nominal = robot.probe_mass_kg
    if not abs(calibration.probe_mass_kg - nominal) <= MASS_TOLERANCE * nominal:
        raise CalibrationRejected(f"fitted probe mass {calibration.probe_mass_kg:.4f} kg is not within "
                                  f"{MASS_TOLERANCE:.0%} of the description's {nominal:g} kg: nothing stored")
    if not calibration.phasor_mismatch <= MAX_PHASOR_MISMATCH:
        raise CalibrationRejected(f"the weight's two components differ by {calibration.phasor_mismatch:.0%} "
                                  f"(> {MAX_PHASOR_MISMATCH:.0%}): not one rigid load turned about one axis; "
                                  "nothing stored")
    if not abs(calibration.axis_misalignment_deg) <= MAX_AXIS_MISALIGNMENT_DEG:
        raise CalibrationRejected(
            f"the weight on the configured probe axis is {calibration.axis_misalignment_deg:.1f}° off −m·g·sin α "
            f"(> {MAX_AXIS_MISALIGNMENT_DEG}°): check ft_axis and ft_axis_sign; nothing stored")


def gravity_from_section(section: Mapping[str, Any] | None, robot: Robot, where: str) -> GravityModel:
    """The gravity model of a calibration file's gravity section, else (None) the robot description's mass."""
    if section is None:
        return GravityModel(probe_mass_kg=robot.probe_mass_kg, bias_n=0.0)
    return load_dataclass(GravityCalibration, dict(section), f"{where}: bad gravity section",
                          prefix=f"{GRAVITY_SECTION}.").model()


# --------------------------------------------------------------------------- the AHRS roll bias

MAX_AHRS_BIAS_DEG = 3.0
"""An AHRS roll bias beyond this is not stored: the myAHRS+ is a few tenths of a degree off at most
when level-mounted; more means it is mounted turned, or the F/T sensor is (docs/calibration.md)."""
MAX_AHRS_RESIDUAL_DEG = 0.3
"""The readings' angular scatter about one bias above this: the AHRS and the sensor disagree pose to
pose (a loose mount, a lagging filter), and one bias does not describe it."""


@dataclass(frozen=True)
class AhrsCalibration:
    """The ahrs section: the AHRS's roll bias (deg: reading − true tilt of the probe axis), the
    fit's angular residual (deg) and how many orientations it rests on."""

    roll_bias_deg: float
    residual_deg: NonNegative = 0.0
    n_orientations: NonNegativeInt = 0

    def to_section(self) -> dict[str, Any]:
        """As the calibration file stores it."""
        return asdict(self)

    def text(self) -> str:
        """One line for the operator."""
        return (f"AHRS roll bias {self.roll_bias_deg:+.2f}° (residual {self.residual_deg:.3f}° over "
                f"{self.n_orientations} orientations)")


def ahrs_from_gravity_fit(cal: GravityCalibration) -> AhrsCalibration:
    """The AHRS roll bias from a gravity fit whose α came from the AHRS (:func:`run_gravity_calibration`).

    The weight on the probe axis is −m·g·sin α_true. With α = α_true + β read from an AHRS biased by
    β, the fitted phasor is (m·g·sin β, −m·g·cos β), so the fit's ``axis_misalignment_deg`` is β
    itself: the probe axis's true direction comes from gravity as the F/T sensor sees it, which the
    encoders' zeros do not touch — so the bias is observable on its own, whatever the encoders read
    (docs/calibration.md). The residual is the force residual as an angle of the weight."""
    weight_n = cal.probe_mass_kg * STANDARD_GRAVITY_M_S2
    residual_deg = math.degrees(cal.residual_rms_n / weight_n) if weight_n > 0 else math.inf
    return AhrsCalibration(roll_bias_deg=cal.axis_misalignment_deg, residual_deg=residual_deg,
                           n_orientations=cal.n_orientations)


def check_ahrs_calibration(cal: AhrsCalibration) -> None:
    """CalibrationRejected unless the bias and its residual are within their bounds (NaN fails)."""
    if not abs(cal.roll_bias_deg) <= MAX_AHRS_BIAS_DEG:
        raise CalibrationRejected(f"AHRS roll bias {cal.roll_bias_deg:+.2f}° is beyond ±{MAX_AHRS_BIAS_DEG}°: is the "
                                  "AHRS (or the F/T sensor) mounted turned? Nothing stored")
    if not cal.residual_deg <= MAX_AHRS_RESIDUAL_DEG:
        raise CalibrationRejected(f"the AHRS and the weight's direction disagree by {cal.residual_deg:.2f}° RMS pose "
                                  f"to pose (> {MAX_AHRS_RESIDUAL_DEG}°): one bias does not describe it; "
                                  "nothing stored")


def ahrs_bias_from_section(section: Mapping[str, Any] | None, where: str) -> float:
    """The AHRS roll bias (deg) of a calibration file's ahrs section; 0 when there is none."""
    if section is None:
        return 0.0
    return load_dataclass(AhrsCalibration, dict(section), f"{where}: bad ahrs section",
                          prefix=f"{AHRS_SECTION}.").roll_bias_deg
