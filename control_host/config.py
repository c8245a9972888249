"""The control host's thresholds, gains and speeds: one frozen dataclass, one TOML file.

Every number the loop, the sequencer, the safety supervisor and the stiffness routine use
lives here with its unit in its name. ``load_control_config(None)`` gives the defaults (the
paper's settings where it has them); a TOML file overrides any subset, either at top level or
under a ``[control]`` table (so the host config file can hold it). Unknown keys are errors.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from shared_schema.config import check_fields, limits, load_dataclass, one_of, path_field, read_toml
from shared_schema.errors import ConfigError

_POSITIVE = limits(gt=0)
_NON_NEGATIVE = limits(ge=0)


class HomingMode(enum.StrEnum):
    """When the sequencer references the drives before a scan."""

    ALWAYS = "always"
    IF_INVALID = "if_invalid"   # only when the drives do not report valid positions
    NEVER = "never"


@dataclass(frozen=True)
class ControlConfig:
    """All control settings (mm, deg, N, s; gains in the units their names say)."""

    # loop timing
    loop_rate_hz: float = field(default=50.0, metadata=_POSITIVE)  # Fig. 11: the paper's 50 Hz
    theta_speed_deg_s: float = field(default=25.0, metadata=_POSITIVE)  # 0.5° per 50 Hz cycle, as the paper stepped
    timer_slack_ns: int = field(default=1, metadata=_NON_NEGATIVE)  # Linux timer slack for the loop thread (0: leave)

    # radial force loop (r = planned r − correction; correction > 0 pushes into tissue)
    force_ref_n: float = field(default=2.5, metadata=_POSITIVE)  # §3.2.2
    force_limit_n: float = field(default=6.0, metadata=_POSITIVE)  # supervisor limit, well below the 12 N range
    force_contact_n: float = field(default=0.2, metadata=_POSITIVE)  # "in contact" / "released" threshold
    force_kp_mm_per_n: float = field(default=0.25, metadata=_NON_NEGATIVE)
    force_ki_mm_per_n_s: float = field(default=6.0, metadata=_NON_NEGATIVE)
    force_correction_limit_mm: float = field(default=12.0, metadata=_POSITIVE)  # |correction| bound (beyond the plan)
    force_correction_rate_mm_s: float = field(default=15.0, metadata=_POSITIVE)  # how fast the correction may change
    ft_axis: int = field(default=2, metadata=one_of(0, 1, 2))  # sensor component along the probe axis (0=x,1=y,2=z)
    # +1: pressing the probe onto tissue reads positive
    ft_axis_sign: float = field(default=1.0, metadata=one_of(1.0, -1.0))

    # ψ correction from the AHRS (cable compliance between ψ motor and roll frame)
    psi_correction_time_constant_s: float = field(default=0.3, metadata=_POSITIVE)
    psi_correction_limit_deg: float = field(default=3.0, metadata=_NON_NEGATIVE)

    # approach, settle, lift-off, retract
    standoff_mm: float = field(default=5.0, metadata=_POSITIVE)  # r above the planned contact pose before approach
    approach_speed_mm_s: float = field(default=4.0, metadata=_POSITIVE)  # until first contact
    approach_contact_speed_mm_s: float = field(default=1.5, metadata=_POSITIVE)  # from first contact to F_ref
    # beyond the stand-off without contact → abort
    approach_max_travel_mm: float = field(default=20.0, metadata=_POSITIVE)
    settle_s: float = field(default=0.4, metadata=_NON_NEGATIVE)  # hold at F_ref before the sweep starts
    settle_tolerance_n: float = field(default=0.15, metadata=_POSITIVE)
    settle_timeout_s: float = field(default=5.0, metadata=_POSITIVE)
    # retract on this far once the force reads released
    release_clearance_mm: float = field(default=3.0, metadata=_NON_NEGATIVE)
    # lift-off and safety retract: faster than a patient moving 10 mm/s
    retract_speed_mm_s: float = field(default=18.0, metadata=_POSITIVE)

    # safety supervisor (thresholds in time)
    ft_stale_s: float = field(default=0.060, metadata=_POSITIVE)
    ahrs_stale_s: float = field(default=0.100, metadata=_POSITIVE)
    # 4 drive heartbeat periods of 100 ms (robot.toml [can])
    heartbeat_timeout_s: float = field(default=0.400, metadata=_POSITIVE)
    imaging_lost_abort: bool = True
    retract_timeout_s: float = field(default=6.0, metadata=_POSITIVE)  # longest safety retract before a quick stop

    # profile-position moves
    move_z_speed_mm_s: float = field(default=15.0, metadata=_POSITIVE)
    move_theta_speed_deg_s: float = field(default=30.0, metadata=_POSITIVE)
    move_r_speed_mm_s: float = field(default=15.0, metadata=_POSITIVE)
    move_psi_speed_deg_s: float = field(default=45.0, metadata=_POSITIVE)
    move_timeout_s: float = field(default=30.0, metadata=_POSITIVE)
    homing: HomingMode = HomingMode.IF_INVALID
    homing_timeout_s: float = field(default=60.0, metadata=_POSITIVE)
    bias_before_approach: bool = True           # tare the F/T in air before each approach
    bias_settle_s: float = field(default=0.1, metadata=_NON_NEGATIVE)

    # stiffness routine (§3.1)
    stiffness_push_speed_mm_s: float = field(default=1.0, metadata=_POSITIVE)
    stiffness_hold_s: float = field(default=0.5, metadata=_POSITIVE)
    # stop the push at this fraction of force_limit_n
    stiffness_limit_fraction: float = field(default=0.9, metadata=limits(gt=0, le=1))

    # per-rig calibration (probe mass, sensor bias)
    calibration_file: str | None = field(default=None, metadata=path_field())

    def __post_init__(self) -> None:
        # every field's own range is declared above (checked here for configs built in code too,
        # e.g. a scan request's F_ref); what ties fields together is checked here
        check_fields(self, "control config")
        if not self.force_contact_n < self.force_ref_n < self.force_limit_n:
            raise ConfigError("control config: need force_contact_n < force_ref_n < force_limit_n "
                              f"(got {self.force_contact_n}, {self.force_ref_n}, {self.force_limit_n})")
        if self.approach_contact_speed_mm_s > self.approach_speed_mm_s:
            raise ConfigError("control config: approach_contact_speed_mm_s must not exceed approach_speed_mm_s")

    @property
    def period_s(self) -> float:
        """The loop period, s."""
        return 1.0 / self.loop_rate_hz

    def with_overrides(self, **changes: Any) -> ControlConfig:
        """A validated copy with some fields replaced (e.g. a scan request's F_ref)."""
        return replace(self, **changes)


def control_config_from_mapping(data: Mapping[str, Any], where: str = "<mapping>", *, prefix: str = "",
                                base_dir: Path | None = None) -> ControlConfig:
    """Build a :class:`ControlConfig` from parsed TOML; missing keys take the defaults.

    ``prefix`` is where the table sits in the file (``"control."``); a relative
    ``calibration_file`` is resolved against ``base_dir`` (the file's folder) when given.
    """
    return load_dataclass(ControlConfig, data, where, prefix=prefix, base_dir=base_dir,
                          unknown_noun="control setting(s)")


def load_control_config(path: str | Path | None = None) -> ControlConfig:
    """Load the control settings from a TOML file (``None``: the defaults).

    The settings may sit at top level or under ``[control]``; a relative ``calibration_file``
    is resolved against the file's folder.
    """
    if path is None:
        return ControlConfig()
    data: Mapping[str, Any] = read_toml(path, "control config")
    section = data.get("control")
    prefix = ""
    if isinstance(section, Mapping):
        data, prefix = section, "control."
    return control_config_from_mapping(data, str(path), prefix=prefix, base_dir=Path(path).resolve().parent)
