"""The camera and probe-offset calibrations: hand–eye, focal length and H from the sphere on the probe clip.

Routine (``sarcoscan calibrate camera`` / ``probe-offset``; docs/calibration.md). r fully retracted
(the probe in air), the probe is turned through K poses of (Z, θ, ψ); at each, held still, the
imaging host locates the calibration sphere (robot description ``[calibration_target]``) in its depth
frames — its centre c_i in the camera frame, back-projected with the factory intrinsics — while this
host averages the encoders and the AHRS. Where the sphere is in robot coordinates follows from the
kinematics (paper Eq. 3 and the clip's drawing):

    S_i(H) = (r_i + H)·u(θ_i) − (H − b)·u(α_i) + (Z_i + w)·ẑ

with α_i the probe axis from the calibrated AHRS (the roll frame's true tilt, behind the ψ cable), b
and w the clip's offsets. The camera sees c_i = D(s)·R⁻¹·(S_i(H) − t) with R, t its pose in robot
coordinates and D(s) = diag(s, s, 1): a true focal length s times the factory one scales the lateral
back-projected coordinates by s. R (3), t (3), s and H are fitted together by SciPy's
``least_squares`` (no solver of ours), starting from the drawing.

Observability. H moves the sphere by H·(u(θ) − u(α)), |u(θ) − u(α)| = 2·sin(ψ/2): the poses use
ψ = ±30° (0.52 of H). A θ encoder zero δ turns every pivot O'_i about robot Z; with α from the AHRS
the sphere term does not turn, but its lever (H − b ≈ 10 mm) makes δ a tenth of a millimetre: δ is
taken as 0 and the camera's fitted rotation about robot Z absorbs it, so the camera (and every arc it
fits) is expressed in the frame the θ encoder reads — the frame the planner commands in. The sum of
the encoders' zeros, θ_enc + ψ_enc − α, is recorded (``encoder_axis_offset_deg``, the ψ cable's mean
play included); nothing steers by it, since the ψ loop closes on the AHRS.
"""

from __future__ import annotations

import concurrent.futures
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from control_host.calibration import CalibrationRejected, watched_cycles, watched_wait
from control_host.clock import Clock
from control_host.config import ControlConfig
from control_host.gravity import AHRS_LEVEL_OFFSET_DEG
from control_host.rig_io import JointSpeeds, MoveWatch, RigIO, pose_with, watched_move
from shared_schema import messages as m
from shared_schema.config import NonNegative, NonNegativeInt, load_dataclass
from shared_schema.errors import ConfigError, DeviceTimeoutError, InputError, SarcoscanError, SchemaError
from shared_schema.robot import Robot

CAMERA_SECTION = m.CalibrationRoutine.CAMERA.value
PROBE_OFFSET_SECTION = m.CalibrationRoutine.PROBE_OFFSET.value
DEFAULT_POSES: tuple[tuple[float, float, float], ...] = tuple(
    (z, theta, psi) for z in (0.0, 180.0) for theta in (55.0, 90.0, 125.0) for psi in (-30.0, 30.0))
"""(Z mm, θ deg, ψ deg) visited with r retracted: two slices far apart in Z (the camera's tilt and the
focal length), three θ across the arch, ψ at both limits (H)."""
MIN_POSES = 10
"""Fewer located poses than this are not enough for eight unknowns with a check on the residual."""
MAX_RESIDUAL_RMS_MM = 0.6
"""A fit whose sphere centres are farther than this RMS from where the fitted camera and H put them is
not stored: the sphere moved on its post, the frames were not of a still rig, the target was mistaken.
The simulated builds fit to 0.1–0.3 mm (the camera's static depth-error field, σ ≤ 0.5 mm at 0.5 m)."""
MAX_CAMERA_SHIFT_MM = 20.0
"""A fitted camera farther than this from its drawing is not stored (a wrong description, a mistaken
target): the rig is built within 5 mm."""
MAX_CAMERA_TURN_DEG = 6.0
MAX_FOCAL_ERROR = 0.05
"""|s − 1| above this: not a factory Astra, or a fit gone astray (units are within 2 %)."""
MAX_PROBE_OFFSET_CHANGE_MM = 8.0
"""A fitted H more than this from the description's is not stored (probes sit within 3 mm)."""
TARGET_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class TargetSample:
    """One pose: the joints the encoders read (mm, deg), the probe axis from the calibrated AHRS (deg),
    and the sphere centre the camera saw (camera frame, factory intrinsics, mm)."""

    z_mm: float
    theta_deg: float
    r_mm: float
    psi_deg: float
    axis_deg: float
    centre_camera_mm: tuple[float, float, float]


@dataclass(frozen=True)
class CameraCalibration:
    """The camera section: ``robot_from_camera`` (row-major 4×4, mm), ``focal_scale`` (true focal length /
    the factory one the frames report), the fit's RMS residual (mm) over ``n_poses``, and how far it moved
    the camera from its drawing (mm, deg) and how far it moves points of the scan volume from where the
    drawing put them (RMS, mm: :func:`workspace_error_mm`)."""

    robot_from_camera: tuple[float, ...]
    focal_scale: float
    residual_rms_mm: NonNegative = 0.0
    n_poses: NonNegativeInt = 0
    position_change_mm: NonNegative = 0.0
    rotation_change_deg: NonNegative = 0.0
    workspace_change_mm: NonNegative = 0.0

    def to_section(self) -> dict[str, Any]:
        """As the calibration file stores it."""
        return asdict(self)

    def text(self) -> str:
        """One line for the operator."""
        t = self.robot_from_camera
        return (f"camera at ({t[3]:.1f}, {t[7]:.1f}, {t[11]:.1f}) mm, {self.position_change_mm:.1f} mm and "
                f"{self.rotation_change_deg:.2f}° from its drawing ({self.workspace_change_mm:.1f} mm RMS over the "
                f"scan volume), focal length ×{self.focal_scale:.4f}; residual "
                f"{self.residual_rms_mm:.2f} mm over {self.n_poses} poses")


@dataclass(frozen=True)
class ProbeOffsetCalibration:
    """The probe-offset section: H (mm) with its standard error from the fit (mm), the encoders' θ + ψ
    against the AHRS's probe axis (deg), the fit's RMS residual (mm) over ``n_poses``."""

    probe_offset_mm: NonNegative
    probe_offset_sd_mm: NonNegative = 0.0
    encoder_axis_offset_deg: float = 0.0
    residual_rms_mm: NonNegative = 0.0
    n_poses: NonNegativeInt = 0
    samples: tuple[tuple[float, ...], ...] = field(default=(), compare=False)

    def to_section(self) -> dict[str, Any]:
        """As the calibration file stores it (the samples too, so the fit can be redone)."""
        return asdict(self)

    def text(self) -> str:
        """One line for the operator."""
        return (f"probe offset H {self.probe_offset_mm:.2f} ± {self.probe_offset_sd_mm:.2f} mm, encoders' θ + ψ "
                f"{self.encoder_axis_offset_deg:+.2f}° from the AHRS; residual {self.residual_rms_mm:.2f} mm over "
                f"{self.n_poses} poses")


@dataclass(frozen=True)
class SphereFit:
    """Both sections from one fit."""

    camera: CameraCalibration
    probe_offset: ProbeOffsetCalibration


def workspace_error_mm(fitted: npt.NDArray[np.float64], reference: npt.NDArray[np.float64]) -> float:
    """RMS distance (mm) between where two camera-to-robot transforms put the same camera-frame points:
    those the reference transform puts on a grid over the scan volume (X ±60, Y 0–90, Z 0–190 mm), where
    the thigh is — the error an arc fitted through ``fitted`` inherits."""
    g = np.stack(np.meshgrid(np.linspace(-60, 60, 5), np.linspace(0, 90, 4), np.linspace(0, 190, 6)), -1)
    pts = np.c_[g.reshape(-1, 3), np.ones(g.size // 3)]
    moved = pts @ (fitted @ np.linalg.inv(reference)).T
    return float(np.sqrt(np.mean(np.sum((moved[:, :3] - pts[:, :3]) ** 2, axis=1))))


def _sphere_robot_mm(robot: Robot, s: TargetSample, h_mm: float) -> npt.NDArray[np.float64]:
    return np.array(robot.target.centre_mm(s.z_mm, s.theta_deg, s.r_mm, s.axis_deg, h_mm), dtype=np.float64)


def fit_camera_and_probe_offset(samples: Sequence[TargetSample], robot: Robot) -> SphereFit:
    """Least-squares camera pose, focal scale and H from located spheres (module docstring)."""
    if len(samples) < MIN_POSES:
        raise InputError(f"the camera calibration needs the target at {MIN_POSES} poses at least, "
                         f"located at {len(samples)}")
    c_obs = np.array([s.centre_camera_mm for s in samples], dtype=np.float64)
    if not np.all(np.isfinite(c_obs)):
        raise InputError("the located target centres must be finite")
    nominal = np.array(robot.camera.robot_from_camera(), dtype=np.float64)
    r0 = Rotation.from_matrix(nominal[:3, :3])
    t0 = nominal[:3, 3]
    h0 = robot.probe_offset_mm

    def unpack(x: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float, float]:
        rot = (Rotation.from_rotvec(x[0:3]) * r0).as_matrix()
        return rot, t0 + x[3:6], math.exp(x[6]), h0 + x[7]

    def residual(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        rot, t, scale, h = unpack(x)
        world = np.array([_sphere_robot_mm(robot, s, h) for s in samples])
        cam = (world - t) @ rot            # R⁻¹·(S − t) for each row
        cam[:, :2] *= scale
        return np.asarray((cam - c_obs).ravel(), dtype=np.float64)

    sol = least_squares(residual, np.zeros(8), x_scale=np.array([0.01] * 3 + [1.0] * 3 + [0.01, 1.0]))
    rot, t, scale, h = unpack(sol.x)
    res = sol.fun.reshape(-1, 3)
    rms = float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))
    # standard error of H from the Jacobian (σ² from the residuals, dof = 3K − 8)
    dof = max(1, res.size - len(sol.x))
    sigma2 = float(np.sum(res ** 2)) / dof
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * sigma2
        h_sd = float(math.sqrt(max(0.0, cov[7, 7])))
    except np.linalg.LinAlgError:
        h_sd = math.inf
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rot, t
    turn_deg = float(np.degrees((Rotation.from_matrix(rot) * r0.inv()).magnitude()))
    axis_offsets = [s.theta_deg + s.psi_deg - s.axis_deg for s in samples]
    camera = CameraCalibration(robot_from_camera=tuple(float(v) for v in transform.ravel()), focal_scale=scale,
                               residual_rms_mm=rms, n_poses=len(samples),
                               position_change_mm=float(np.linalg.norm(t - t0)), rotation_change_deg=turn_deg,
                               workspace_change_mm=workspace_error_mm(transform, nominal))
    probe = ProbeOffsetCalibration(probe_offset_mm=h, probe_offset_sd_mm=h_sd,
                                   encoder_axis_offset_deg=float(np.mean(axis_offsets)), residual_rms_mm=rms,
                                   n_poses=len(samples),
                                   samples=tuple((s.z_mm, s.theta_deg, s.r_mm, s.psi_deg, s.axis_deg,
                                                  *s.centre_camera_mm) for s in samples))
    return SphereFit(camera=camera, probe_offset=probe)


def check_sphere_fit(fit: SphereFit, robot: Robot) -> None:
    """CalibrationRejected unless the fit is tight and plausible (the bounds above; a NaN fails)."""
    cam, probe = fit.camera, fit.probe_offset
    if not cam.residual_rms_mm <= MAX_RESIDUAL_RMS_MM:
        raise CalibrationRejected(f"the target's centres do not fit one camera and H (RMS residual "
                                  f"{cam.residual_rms_mm:.2f} mm > {MAX_RESIDUAL_RMS_MM} mm): did the rig or the "
                                  "target move? Nothing stored")
    if not (cam.position_change_mm <= MAX_CAMERA_SHIFT_MM and cam.rotation_change_deg <= MAX_CAMERA_TURN_DEG):
        raise CalibrationRejected(f"the fitted camera is {cam.position_change_mm:.1f} mm and "
                                  f"{cam.rotation_change_deg:.1f}° from its drawing (bounds "
                                  f"{MAX_CAMERA_SHIFT_MM:g} mm, {MAX_CAMERA_TURN_DEG:g}°): check the "
                                  "robot description's [camera]; nothing stored")
    if not abs(cam.focal_scale - 1.0) <= MAX_FOCAL_ERROR:
        raise CalibrationRejected(f"the fitted focal length is ×{cam.focal_scale:.3f} the factory one (bound "
                                  f"±{MAX_FOCAL_ERROR:.0%}): nothing stored")
    if not abs(probe.probe_offset_mm - robot.probe_offset_mm) <= MAX_PROBE_OFFSET_CHANGE_MM:
        raise CalibrationRejected(f"the fitted probe offset H {probe.probe_offset_mm:.1f} mm is more than "
                                  f"{MAX_PROBE_OFFSET_CHANGE_MM:g} mm from the description's "
                                  f"{robot.probe_offset_mm:g} mm: nothing stored")


Locator = Callable[[tuple[float, float, float]], m.TargetFix]
"""Asks the imaging host where the sphere is, given where it is expected (robot mm)."""


def run_target_poses(rig: RigIO, clock: Clock, config: ControlConfig, robot: Robot, locate: Locator,
                     ahrs_roll_bias_deg: float, poses: Sequence[tuple[float, float, float]] = DEFAULT_POSES,
                     settle_s: float = 0.4, watch: MoveWatch | None = None) -> list[TargetSample]:
    """Visit the (Z, θ, ψ) poses in air with r retracted and locate the sphere at each (module docstring).

    The rig is read every loop cycle throughout — while the imaging host looks, too (``locate`` runs in
    a worker thread) — and ``watch`` sees every cycle. Leaves r retracted."""
    speeds = JointSpeeds(config.move_z_speed_mm_s, config.move_theta_speed_deg_s,
                         config.move_r_speed_mm_s, config.move_psi_speed_deg_s)
    meas = rig.read()
    if meas.joints is None:
        raise DeviceTimeoutError("no joint positions: cannot calibrate")
    pose = watched_move(rig, clock, config.period_s, pose_with(meas.joints, r_mm=robot.joint("r").max), speeds,
                        config.move_timeout_s, watch)
    samples: list[TargetSample] = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="target") as pool:
        for z_mm, theta_deg, psi_deg in poses:
            target = pose_with(pose, z_mm=robot.joint("z").clamp(z_mm), theta_deg=robot.joint("theta").clamp(theta_deg),
                               psi_deg=robot.joint("psi").clamp(psi_deg))
            pose = watched_move(rig, clock, config.period_s, target, speeds, config.move_timeout_s, watch)
            # where the drawing expects the sphere: from the settled pose's last reading (watched like every cycle)
            settled = [meas.joints for meas in watched_cycles(rig, clock, config, settle_s, watch)]
            joints = settled[-1] if settled and settled[-1] is not None else pose
            expected = robot.target.centre_mm(joints.z_mm, joints.theta_deg, joints.r_mm,
                                              joints.theta_deg + joints.psi_deg, robot.probe_offset_mm)
            future = pool.submit(locate, expected)
            rolls: list[float] = []
            read: list[tuple[float, float, float, float]] = []
            for cycle in watched_wait(future, rig, clock, config, watch, TARGET_TIMEOUT_S):
                if cycle.ahrs_roll_deg is None or cycle.ahrs_age_s > config.ahrs_stale_s:
                    raise DeviceTimeoutError(f"AHRS data stale ({cycle.ahrs_age_s * 1e3:.0f} ms) during "
                                             "calibration")
                rolls.append(cycle.ahrs_roll_deg)
                if cycle.joints is not None:
                    j = cycle.joints
                    read.append((j.z_mm, j.theta_deg, j.r_mm, j.psi_deg))
            try:
                fix = future.result()
            except SarcoscanError as exc:   # not found, the imaging host's error or its silence: the rig is whole
                raise CalibrationRejected(f"the target was not found at Z {z_mm:g} mm, θ {theta_deg:g}°, ψ "
                                          f"{psi_deg:g}°: {exc}") from exc
            if not rolls or not read:
                raise DeviceTimeoutError("no AHRS or joint data while the target was located")
            z, th, r, ps = (float(v) for v in np.mean(np.array(read), axis=0))
            axis_deg = float(np.mean(rolls)) - ahrs_roll_bias_deg + AHRS_LEVEL_OFFSET_DEG
            samples.append(TargetSample(z, th, r, ps, axis_deg, (fix.x_mm, fix.y_mm, fix.z_mm)))
    return samples


def camera_from_section(section: Any, where: str) -> CameraCalibration | None:
    """The camera calibration of a calibration file's camera section, else (None) none."""
    if section is None:
        return None
    cal = load_dataclass(CameraCalibration, dict(section), f"{where}: bad camera section", prefix=f"{CAMERA_SECTION}.")
    try:
        m.check_camera_calibration(cal, cal.robot_from_camera, cal.focal_scale)
    except SchemaError as exc:
        raise ConfigError(f"{where}: bad camera section: {exc}") from exc
    return cal


def probe_offset_from_section(section: Any, where: str) -> float | None:
    """H (mm) of a calibration file's probe-offset section, else (None) none."""
    if section is None:
        return None
    return load_dataclass(ProbeOffsetCalibration, dict(section), f"{where}: bad probe-offset section",
                          prefix=f"{PROBE_OFFSET_SECTION}.").probe_offset_mm
