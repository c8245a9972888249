"""The robot description as data: geometry, joint limits, resolutions, gear ratios, CAN ids, camera.

Hosts, the planner and the simulated rig all read this one description (``robot.toml`` beside
this module by default), so they agree on every number. A rig may ship its own copy; the
simulator can be given a slightly different one to test a controller against a mis-calibrated
model.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from shared_schema.errors import ConfigError

JOINT_NAMES: tuple[str, ...] = ("z", "theta", "r", "psi")
"""The four joints in their nesting order (Z carries θ carries r carries ψ)."""


@dataclass(frozen=True)
class JointSpec:
    """One joint: limits and resolution in joint units (mm or deg), and its drive wiring."""

    name: str
    unit: str
    min: float
    max: float
    home: float
    resolution: float
    node_id: int
    encoder_quadcounts: int
    gear_ratio: float
    units_per_output_turn: float
    max_velocity: float
    max_accel: float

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

    def quantize(self, value: float) -> float:
        """``value`` rounded to the joint's control resolution (joint units)."""
        return round(value / self.resolution) * self.resolution


@dataclass(frozen=True)
class CameraSpec:
    """The fixed RGB-D camera: pose in robot coordinates and pinhole intrinsics from its FOV."""

    position_mm: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...]
    width_px: int
    height_px: int
    hfov_deg: float
    vfov_deg: float
    min_range_mm: float
    max_range_mm: float
    # calibrated intrinsics (docs/camera-calibration.md); unset = derived from the FOV
    calibrated_fx_px: float | None = None
    calibrated_fy_px: float | None = None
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

    bitrate: int
    sync_period_ms: float
    heartbeat_producer_ms: int
    master_heartbeat_ms: int
    heartbeat_consumer_ms: int


@dataclass(frozen=True)
class NetFtSpec:
    """The ATI Nano17 behind a Net F/T box."""

    counts_per_force: int
    counts_per_torque: int
    rdt_rate_hz: int
    force_resolution_n: float
    force_range_n: float


@dataclass(frozen=True)
class AhrsSpec:
    """The myAHRS+ on the roll frame."""

    baudrate: int
    rate_hz: int
    resolution_deg: float


@dataclass(frozen=True)
class Robot:
    """The whole rig description."""

    name: str
    arch_radius_mm: float
    probe_offset_mm: float
    probe_aperture_mm: float
    probe_mass_kg: float
    joints: Mapping[str, JointSpec]
    camera: CameraSpec
    can: CanSpec
    netft: NetFtSpec
    ahrs: AhrsSpec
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


def _section(data: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    value = data.get(key)
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: missing table [{key}]")
    return value


def _build(cls: type[Any], table: Mapping[str, Any], where: str, **extra: Any) -> Any:
    fields = {n: f for n, f in cls.__dataclass_fields__.items() if n not in extra and n != "source"}
    optional = {n for n, f in fields.items() if f.default is not MISSING}
    missing = [n for n in fields if n not in table and n not in optional]
    if missing:
        raise ConfigError(f"{where}: missing {', '.join(missing)}")
    unknown = [k for k in table if k not in fields]
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}")
    kwargs = {n: table[n] for n in fields if n in table}
    for n, v in kwargs.items():
        if isinstance(v, list):
            kwargs[n] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
    return cls(**kwargs, **extra)


def robot_from_mapping(data: Mapping[str, Any], source: str = "<mapping>") -> Robot:
    """Build a :class:`Robot` from parsed TOML data; raises ``ConfigError`` naming what is wrong."""
    geometry = _section(data, "geometry", source)
    joints_table = _section(data, "joints", source)
    joints: dict[str, JointSpec] = {}
    for name in JOINT_NAMES:
        joints[name] = _build(JointSpec, _section(joints_table, name, f"{source} [joints]"),
                              f"{source} [joints.{name}]", name=name)
        spec = joints[name]
        if not spec.min < spec.max:
            raise ConfigError(f"{source} [joints.{name}]: min must be below max")
        if not spec.contains(spec.home):
            raise ConfigError(f"{source} [joints.{name}]: home {spec.home} outside [{spec.min}, {spec.max}]")
    return Robot(
        name=str(data.get("name", "rig")),
        arch_radius_mm=float(geometry["arch_radius_mm"]),
        probe_offset_mm=float(geometry["probe_offset_mm"]),
        probe_aperture_mm=float(geometry["probe_aperture_mm"]),
        probe_mass_kg=float(geometry["probe_mass_kg"]),
        joints=joints,
        camera=_build(CameraSpec, _section(data, "camera", source), f"{source} [camera]"),
        can=_build(CanSpec, _section(data, "can", source), f"{source} [can]"),
        netft=_build(NetFtSpec, _section(data, "netft", source), f"{source} [netft]"),
        ahrs=_build(AhrsSpec, _section(data, "ahrs", source), f"{source} [ahrs]"),
        source=source,
    )


def load_robot(path: str | Path | None = None) -> Robot:
    """Load a robot description (TOML); ``None`` loads the shipped ``robot.toml``."""
    if path is None:
        text = resources.files("shared_schema").joinpath("robot.toml").read_text(encoding="utf-8")
        source = "shared_schema/robot.toml"
    else:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read robot description {path}: {exc.strerror}") from None
        source = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML ({exc})") from None
    return robot_from_mapping(data, source)
