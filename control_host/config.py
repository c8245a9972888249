"""The control host's thresholds, gains and speeds: one frozen dataclass, one TOML file.

Every number the loop, the sequencer, the safety supervisor and the stiffness routine use
lives here with its unit in its name. ``load_control_config(None)`` gives the defaults (the
paper's settings where it has them); a TOML file overrides any subset, either at top level or
under a ``[control]`` table (so the host config file can hold it). Unknown keys are errors.
"""

from __future__ import annotations

import enum
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from shared_schema.errors import ConfigError


class HomingMode(enum.StrEnum):
    """When the sequencer references the drives before a scan."""

    ALWAYS = "always"
    IF_INVALID = "if_invalid"   # only when the drives do not report valid positions
    NEVER = "never"


@dataclass(frozen=True)
class ControlConfig:
    """All control settings (mm, deg, N, s; gains in the units their names say)."""

    # loop timing
    loop_rate_hz: float = 50.0                  # Fig. 11: the paper's 50 Hz
    theta_speed_deg_s: float = 25.0             # 0.5° per 50 Hz cycle, as the paper stepped
    timer_slack_ns: int = 1                     # Linux timer slack for the loop thread (0: leave)

    # radial force loop (r = planned r − correction; correction > 0 pushes into tissue)
    force_ref_n: float = 2.5                    # §3.2.2
    force_limit_n: float = 6.0                  # supervisor limit, well below the 12 N range
    force_contact_n: float = 0.2                # "in contact" / "released" threshold
    force_kp_mm_per_n: float = 0.25
    force_ki_mm_per_n_s: float = 6.0
    force_correction_limit_mm: float = 12.0     # |correction| bound (beyond the plan)
    force_correction_rate_mm_s: float = 15.0    # how fast the correction may change
    ft_axis: int = 2                            # sensor component along the probe axis (0=x,1=y,2=z)
    ft_axis_sign: float = 1.0                   # +1: pressing the probe onto tissue reads positive

    # ψ correction from the AHRS (cable compliance between ψ motor and roll frame)
    psi_correction_time_constant_s: float = 0.3
    psi_correction_limit_deg: float = 3.0

    # approach, settle, lift-off, retract
    standoff_mm: float = 5.0                    # r above the planned contact pose before approach
    approach_speed_mm_s: float = 4.0            # until first contact
    approach_contact_speed_mm_s: float = 1.5    # from first contact to F_ref
    approach_max_travel_mm: float = 20.0        # beyond the stand-off without contact → abort
    settle_s: float = 0.4                       # hold at F_ref before the sweep starts
    settle_tolerance_n: float = 0.15
    settle_timeout_s: float = 5.0
    release_clearance_mm: float = 3.0           # retract on this far once the force reads released
    retract_speed_mm_s: float = 18.0            # lift-off and safety retract: faster than a patient moving 10 mm/s

    # safety supervisor (thresholds in time)
    ft_stale_s: float = 0.060
    ahrs_stale_s: float = 0.100
    heartbeat_timeout_s: float = 0.400          # 4 drive heartbeat periods of 100 ms (robot.toml [can])
    imaging_lost_abort: bool = True
    retract_timeout_s: float = 6.0              # longest safety retract before a quick stop

    # profile-position moves
    move_z_speed_mm_s: float = 15.0
    move_theta_speed_deg_s: float = 30.0
    move_r_speed_mm_s: float = 15.0
    move_psi_speed_deg_s: float = 45.0
    move_timeout_s: float = 30.0
    homing: HomingMode = HomingMode.IF_INVALID
    homing_timeout_s: float = 60.0
    bias_before_approach: bool = True           # tare the F/T in air before each approach
    bias_settle_s: float = 0.1

    # stiffness routine (§3.1)
    stiffness_push_speed_mm_s: float = 1.0
    stiffness_hold_s: float = 0.5
    stiffness_limit_fraction: float = 0.9       # stop the push at this fraction of force_limit_n

    calibration_file: str | None = None         # per-rig calibration (probe mass, sensor bias)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"control config: {f.name} must be finite, got {value}")
        positive = ("loop_rate_hz", "theta_speed_deg_s", "force_ref_n", "force_limit_n", "force_contact_n",
                    "force_correction_limit_mm", "force_correction_rate_mm_s",
                    "psi_correction_time_constant_s", "standoff_mm", "approach_speed_mm_s",
                    "approach_contact_speed_mm_s", "approach_max_travel_mm", "settle_tolerance_n",
                    "settle_timeout_s", "retract_speed_mm_s", "ft_stale_s", "ahrs_stale_s",
                    "heartbeat_timeout_s", "retract_timeout_s", "move_z_speed_mm_s",
                    "move_theta_speed_deg_s", "move_r_speed_mm_s", "move_psi_speed_deg_s",
                    "move_timeout_s", "homing_timeout_s", "stiffness_push_speed_mm_s",
                    "stiffness_hold_s", "stiffness_limit_fraction")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"control config: {name} must be > 0, got {getattr(self, name)}")
        non_negative = ("release_clearance_mm", "force_kp_mm_per_n", "force_ki_mm_per_n_s", "psi_correction_limit_deg",
                        "settle_s",
                        "bias_settle_s", "timer_slack_ns")
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ConfigError(f"control config: {name} must be >= 0, got {getattr(self, name)}")
        if not self.force_contact_n < self.force_ref_n < self.force_limit_n:
            raise ConfigError("control config: need force_contact_n < force_ref_n < force_limit_n "
                              f"(got {self.force_contact_n}, {self.force_ref_n}, {self.force_limit_n})")
        if self.ft_axis not in (0, 1, 2):
            raise ConfigError(f"control config: ft_axis must be 0, 1 or 2 (x, y, z), got {self.ft_axis}")
        if self.ft_axis_sign not in (1.0, -1.0):
            raise ConfigError(f"control config: ft_axis_sign must be +1 or -1, got {self.ft_axis_sign}")
        if self.stiffness_limit_fraction > 1.0:
            raise ConfigError("control config: stiffness_limit_fraction must be <= 1")
        if self.approach_contact_speed_mm_s > self.approach_speed_mm_s:
            raise ConfigError("control config: approach_contact_speed_mm_s must not exceed approach_speed_mm_s")

    @property
    def period_s(self) -> float:
        """The loop period, s."""
        return 1.0 / self.loop_rate_hz

    def with_overrides(self, **changes: Any) -> ControlConfig:
        """A validated copy with some fields replaced (e.g. a scan request's F_ref)."""
        return replace(self, **changes)


def _coerce(name: str, expected: Any, value: Any, where: str) -> Any:
    if expected is HomingMode or name == "homing":
        try:
            return HomingMode(value)
        except ValueError:
            choices = ", ".join(m.value for m in HomingMode)
            raise ConfigError(f"{where}: homing must be one of {choices}, got {value!r}") from None
    default = getattr(ControlConfig, name, None)
    if name == "calibration_file":
        if value is None or isinstance(value, str):
            return value
        raise ConfigError(f"{where}: calibration_file must be a path string")
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {name} must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {name} must be an integer, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: {name} must be a number, got {value!r}")
    return float(value)


def control_config_from_mapping(data: Mapping[str, Any], where: str = "<mapping>") -> ControlConfig:
    """Build a :class:`ControlConfig` from parsed TOML; missing keys take the defaults."""
    known = {f.name: f.type for f in fields(ControlConfig)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{where}: unknown control setting(s) {', '.join(unknown)}")
    kwargs = {name: _coerce(name, known[name], value, where) for name, value in data.items()}
    return ControlConfig(**kwargs)


def load_control_config(path: str | Path | None = None) -> ControlConfig:
    """Load the control settings from a TOML file (``None``: the defaults).

    The settings may sit at top level or under ``[control]``; a relative ``calibration_file``
    is resolved against the file's folder.
    """
    if path is None:
        return ControlConfig()
    where = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read control config {path}: {exc.strerror}") from None
    try:
        data: Mapping[str, Any] = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None
    section = data.get("control")
    if isinstance(section, Mapping):
        data = section
    config = control_config_from_mapping(data, where)
    if config.calibration_file is not None and not Path(config.calibration_file).is_absolute():
        resolved = Path(path).resolve().parent / config.calibration_file
        config = replace(config, calibration_file=str(resolved))
    return config
