"""The robot description as data: geometry, joint limits, resolutions, gear ratios, CAN ids, camera.

Hosts, the planner and the simulated rig all read this one description (``robot.toml`` beside
this module by default), so they agree on every number. A rig may ship its own copy; the
simulator can be given a slightly different one to test a controller against a mis-calibrated
model.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

from shared_schema.config import (
    NonNegative,
    NonNegativeInt,
    OneOf,
    Positive,
    PositiveInt,
    Range,
    load_dataclass,
    parse_toml,
    read_toml,
)
from shared_schema.errors import ConfigError

JOINT_NAMES: tuple[str, ...] = ("z", "theta", "r", "psi")
"""The four joints in their nesting order (Z carries θ carries r carries ψ)."""


@dataclass(frozen=True)
class JointSpec:
    """One joint: limits and resolution in joint units (mm or deg), and its drive wiring."""

    name: str
    unit: Annotated[str, OneOf("mm", "deg")]
    min: float
    max: float
    home: float
    resolution: Positive
    node_id: Annotated[int, Range(ge=1, le=127)]      # CANopen node ids 1 … 127
    encoder_quadcounts: PositiveInt
    gear_ratio: Positive
    units_per_output_turn: Positive
    max_velocity: Positive
    max_accel: Positive
    # Whether the axis stays where it is with its power stage off (a brake or a self-locking gear).
    # An axis that does not is never disabled to stop it: gravity would move it (docs/safety.md).
    holds_without_power: bool = False
    # |commanded − measured| (joint units) beyond which the drive counts as not following
    following_error_max: Positive = 5.0

    @property
    def counts_per_unit(self) -> float:
        """Drive increments per joint unit (inc/mm or inc/deg)."""
        return self.encoder_quadcounts * self.gear_ratio / self.units_per_output_turn

    def to_counts(self, value: float) -> int:
        """Joint position (mm or deg) → drive increments, rounded to the nearest increment."""
        return round(value * self.counts_per_unit)

    def from_counts(self, counts: int) -> float:
        """Drive increments → joint position (mm or deg)."""
        return counts / self.counts_per_unit

    def contains(self, value: float, tol: float = 1e-9) -> bool:
        """True if ``value`` (joint units) lies inside [min, max] (with a tiny tolerance)."""
        return self.min - tol <= value <= self.max + tol

    def clamp(self, value: float) -> float:
        """``value`` limited to [min, max] (joint units)."""
        return min(self.max, max(self.min, value))


@dataclass(frozen=True)
class CameraSpec:
    """The fixed RGB-D camera: pose in robot coordinates and pinhole intrinsics from its FOV."""

    position_mm: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...]  # three rows
    width_px: PositiveInt
    height_px: PositiveInt
    hfov_deg: Annotated[float, Range(gt=0, lt=180)]
    vfov_deg: Annotated[float, Range(gt=0, lt=180)]
    min_range_mm: Positive
    max_range_mm: Positive
    # calibrated intrinsics (docs/calibration.md, The camera); unset = derived from the FOV
    calibrated_fx_px: Positive | None = None
    calibrated_fy_px: Positive | None = None
    calibrated_cx_px: float | None = None
    calibrated_cy_px: float | None = None

    @property
    def fx_px(self) -> float:
        """Focal length along image x, px (calibrated, else from the horizontal FOV)."""
        if self.calibrated_fx_px is not None:
            return self.calibrated_fx_px
        return (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg / 2.0))

    @property
    def fy_px(self) -> float:
        """Focal length along image y, px (calibrated, else from the vertical FOV)."""
        if self.calibrated_fy_px is not None:
            return self.calibrated_fy_px
        return (self.height_px / 2.0) / math.tan(math.radians(self.vfov_deg / 2.0))

    @property
    def cx_px(self) -> float:
        """Principal point x, px (calibrated, else the image centre)."""
        return self.calibrated_cx_px if self.calibrated_cx_px is not None else self.width_px / 2.0 - 0.5

    @property
    def cy_px(self) -> float:
        """Principal point y, px (calibrated, else the image centre)."""
        return self.calibrated_cy_px if self.calibrated_cy_px is not None else self.height_px / 2.0 - 0.5

    def robot_from_camera(self) -> list[list[float]]:
        """4×4 homogeneous transform taking camera-frame points (mm) to robot coordinates (mm)."""
        rot = self.rotation
        pos = self.position_mm
        return [
            [rot[0][0], rot[0][1], rot[0][2], pos[0]],
            [rot[1][0], rot[1][1], rot[1][2], pos[1]],
            [rot[2][0], rot[2][1], rot[2][2], pos[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]


@dataclass(frozen=True)
class CanSpec:
    """CAN bus timing shared by the master and the drives."""

    bitrate: PositiveInt
    heartbeat_producer_ms: NonNegativeInt   # 0: off (CiA 301)
    master_heartbeat_ms: NonNegativeInt
    heartbeat_consumer_ms: NonNegativeInt


@dataclass(frozen=True)
class NetFtSpec:
    """The ATI Nano17 behind a Net F/T box."""

    counts_per_force: PositiveInt
    counts_per_torque: PositiveInt
    rdt_rate_hz: PositiveInt
    force_resolution_n: Positive
    force_range_n: Positive                 # rated range of each force axis, N (a reading at it is saturated)
    torque_range_nm: Positive = 0.12        # rated range of each torque axis, N·m
    tare_tolerance_n: Positive = 1.0        # in-air load at the tare: this close to the expected one, N


@dataclass(frozen=True)
class AhrsSpec:
    """The myAHRS+ on the roll frame."""

    baudrate: PositiveInt
    rate_hz: PositiveInt
    resolution_deg: Positive
    roll_range_deg: Positive = 180.0        # |roll| beyond this is not an angle the sensor gives, deg
    max_rate_deg_s: Positive = 200.0        # a faster roll change is no motion of the rig, deg/s
    max_encoder_offset_deg: Positive = 10.0  # |roll − (θ + ψ − 90°)| beyond this: no cable or bias makes it, deg


@dataclass(frozen=True)
class TargetSpec:
    """The calibration sphere on the probe holder (docs/calibration.md, ``camera``).

    A matte sphere of ``radius_mm`` on a post of the probe clip: its centre sits ``behind_face_mm``
    from the probe face along the probe axis (towards O') and ``z_offset_mm`` along robot Z from the
    scan plane, out of the arc fit's band and clear of the skin when the probe presses.
    """

    radius_mm: Positive = 8.0
    behind_face_mm: float = 20.0
    z_offset_mm: float = -30.0

    def centre_mm(self, z_mm: float, theta_deg: float, r_mm: float, axis_deg: float,
                  probe_offset_mm: float) -> tuple[float, float, float]:
        """The sphere's centre (robot mm) for the joints ``z_mm``, ``theta_deg``, ``r_mm``, the probe
        axis angle ``axis_deg`` (θ + ψ, deg) and H ``probe_offset_mm``: O' = (r + H)·(cos θ, sin θ),
        the face P = O' − H·u(axis) (paper Eq. 3), the centre ``behind_face_mm`` back from P along u."""
        t, a = math.radians(theta_deg), math.radians(axis_deg)
        along = probe_offset_mm - self.behind_face_mm   # from O' towards the face
        x = (r_mm + probe_offset_mm) * math.cos(t) - along * math.cos(a)
        y = (r_mm + probe_offset_mm) * math.sin(t) - along * math.sin(a)
        return x, y, z_mm + self.z_offset_mm


@dataclass(frozen=True)
class Robot:
    """The whole rig description."""

    name: str
    arch_radius_mm: Positive
    probe_offset_mm: NonNegative
    probe_aperture_mm: Positive
    probe_mass_kg: NonNegative
    joints: Mapping[str, JointSpec]
    camera: CameraSpec
    can: CanSpec
    netft: NetFtSpec
    ahrs: AhrsSpec
    target: TargetSpec = TargetSpec()
    source: str = field(default="", compare=False)

    def joint(self, name: str) -> JointSpec:
        """The joint called ``name`` (one of ``JOINT_NAMES``)."""
        try:
            return self.joints[name]
        except KeyError:
            raise ConfigError(f"unknown joint {name!r}; joints are {', '.join(JOINT_NAMES)}") from None

    def with_probe_offset(self, probe_offset_mm: float) -> Robot:
        """A copy with another H (mm)."""
        if not (probe_offset_mm >= 0.0 and math.isfinite(probe_offset_mm)):
            raise ConfigError(f"probe offset must be a finite length >= 0 mm, got {probe_offset_mm}")
        return replace(self, probe_offset_mm=probe_offset_mm)


@dataclass(frozen=True)
class _RobotFile:
    """The file's layout: ``name``, ``[geometry]`` (the Robot's own numbers), ``[joints.<name>]`` and the devices."""

    geometry: Mapping[str, Any]
    joints: Mapping[str, Mapping[str, Any]]
    camera: CameraSpec
    can: CanSpec
    netft: NetFtSpec
    ahrs: AhrsSpec
    calibration_target: TargetSpec = TargetSpec()
    name: str = "rig"


def robot_from_mapping(data: Mapping[str, Any], source: str = "<mapping>") -> Robot:
    """Build a :class:`Robot` from parsed TOML data; raises ``ConfigError`` naming the file and key."""
    layout = load_dataclass(_RobotFile, data, source)
    unknown = [j for j in layout.joints if j not in JOINT_NAMES]
    missing = [j for j in JOINT_NAMES if j not in layout.joints]
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join('joints.' + j for j in unknown)} "
                          f"(the joints are {', '.join(JOINT_NAMES)})")
    if missing:
        raise ConfigError(f"{source}: missing {', '.join('joints.' + j for j in missing)}")
    if len(layout.camera.rotation) != 3:
        raise ConfigError(f"{source}: camera.rotation must have 3 rows, got {len(layout.camera.rotation)}")
    joints: dict[str, JointSpec] = {}
    for name in JOINT_NAMES:
        spec = load_dataclass(JointSpec, layout.joints[name], source, prefix=f"joints.{name}.", name=name)
        if not spec.min < spec.max:
            raise ConfigError(f"{source}: joints.{name}: min must be below max")
        if not spec.contains(spec.home):
            raise ConfigError(f"{source}: joints.{name}.home {spec.home} outside [{spec.min}, {spec.max}]")
        joints[name] = spec
    return load_dataclass(Robot, layout.geometry, source, prefix="geometry.", name=layout.name, joints=joints,
                          camera=layout.camera, can=layout.can, netft=layout.netft, ahrs=layout.ahrs,
                          target=layout.calibration_target, source=source)


def load_robot(path: str | Path | None = None) -> Robot:
    """Load a robot description (TOML); ``None`` loads the shipped ``robot.toml``."""
    if path is None:
        source = "shared_schema/robot.toml"
        text = resources.files("shared_schema").joinpath("robot.toml").read_text(encoding="utf-8")
        return robot_from_mapping(parse_toml(text, source), source)
    return robot_from_mapping(read_toml(path, "robot description"), str(path))
