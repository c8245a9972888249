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
from typing import Annotated, Any

from shared_schema.config import (
    NonNegative,
    NonNegativeInt,
    OneOf,
    Positive,
    Range,
    check_fields,
    load_dataclass,
    path_field,
    read_toml,
)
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
    loop_rate_hz: Positive = 50.0               # Fig. 11: the paper's 50 Hz
    timer_slack_ns: NonNegativeInt = 1          # Linux timer slack for the loop thread (0: leave)

    # radial force loop (r = planned r − correction; correction > 0 pushes into tissue)
    force_limit_n: Positive = 6.0               # supervisor limit, well below the 12 N range
    force_contact_n: Positive = 0.2             # "in contact" / "released" threshold
    force_kp_mm_per_n: NonNegative = 0.25
    force_ki_mm_per_n_s: NonNegative = 6.0
    # the gains were tuned on this stiffness; they scale by it / the one the approach measures (0: fixed gains)
    force_gain_ref_stiffness_n_per_mm: NonNegative = 0.676
    force_correction_limit_mm: Positive = 12.0  # |correction| bound (beyond the plan)
    force_correction_rate_mm_s: Positive = 15.0  # how fast the correction may change
    ft_axis: Annotated[int, OneOf(0, 1, 2)] = 2  # sensor component along the probe axis (0=x,1=y,2=z)
    ft_axis_sign: Annotated[float, OneOf(1.0, -1.0)] = 1.0  # +1: pressing the probe onto tissue reads positive

    # ψ correction from the AHRS (the cable's play and stretch between ψ motor and roll frame). τ 0.05 s,
    # chosen on development subjects 0–9 with bench.subjects (normal p95 median 0.66° at 0.3 s, 0.47° at
    # 0.1 s, 0.37° at 0.05 s): the sweep's start reverses ψ and steps the offset by the cable's play, which
    # the estimate has to catch (docs/control.md, "ψ: AHRS correction"); the AHRS's 0.1° noise comes
    # through it as about 0.05° RMS
    psi_correction_time_constant_s: Positive = 0.05
    psi_correction_limit_deg: NonNegative = 3.0

    # approach, settle, lift-off, retract
    standoff_mm: Positive = 5.0                 # r above the planned contact pose before approach
    approach_speed_mm_s: Positive = 4.0         # until first contact
    approach_contact_speed_mm_s: Positive = 1.5  # from first contact to F_ref
    approach_max_travel_mm: Positive = 20.0     # beyond the stand-off without contact → abort
    settle_s: NonNegative = 0.4                 # hold at F_ref before the sweep starts
    settle_tolerance_n: Positive = 0.15
    settle_timeout_s: Positive = 5.0
    release_clearance_mm: NonNegative = 3.0     # retract on this far once the force reads released
    retract_speed_mm_s: Positive = 18.0         # lift-off and safety retract: faster than a patient moving 10 mm/s

    # safety supervisor (thresholds in time)
    ft_stale_s: Positive = 0.060
    ahrs_stale_s: Positive = 0.100
    heartbeat_timeout_s: Positive = 0.400       # 4 drive heartbeat periods of 100 ms (robot.toml [can])
    imaging_lost_abort: bool = True
    retract_timeout_s: Positive = 6.0           # longest safety retract before a quick stop
    # a drive's position (TPDO) older than this is lost: 12 bus cycles at 50 Hz, long enough for the
    # scheduling stalls of a loaded PC (as the 400 ms heartbeat timeout), short against the retract
    tpdo_stale_s: Positive = 0.250

    # test-only: the loop thread sleeps ``test_loop_stall_s`` at cycle ``test_loop_stall_cycle`` of
    # every run of cycles (0 = never), so a test can show the drives stop on their own
    test_loop_stall_cycle: NonNegativeInt = 0
    test_loop_stall_s: NonNegative = 0.0

    # profile-position moves
    move_z_speed_mm_s: Positive = 15.0
    move_theta_speed_deg_s: Positive = 30.0
    move_r_speed_mm_s: Positive = 15.0
    move_psi_speed_deg_s: Positive = 45.0
    move_timeout_s: Positive = 30.0
    homing: HomingMode = HomingMode.IF_INVALID
    homing_timeout_s: Positive = 60.0
    bias_before_approach: bool = True           # tare the F/T in air before each approach
    bias_settle_s: NonNegative = 0.1

    # stiffness routine (§3.1)
    stiffness_push_speed_mm_s: Positive = 1.0
    stiffness_hold_s: Positive = 0.5
    # stop the push at this fraction of force_limit_n
    stiffness_limit_fraction: Annotated[float, Range(gt=0, le=1)] = 0.9

    # per-rig calibration (probe mass, sensor bias)
    calibration_file: str | None = field(default=None, metadata=path_field())

    def __post_init__(self) -> None:
        # every field's own range is declared above (checked here for configs built
        # in code too); what ties fields together is checked here
        check_fields(self, "control config")
        # F_ref and the θ speed are the scan request's (shared_schema.messages.ScanRequest holds their
        # defaults, control_host.scan_job checks each request against the limits below)
        if not self.force_contact_n < self.force_limit_n:
            raise ConfigError("control config: need force_contact_n < force_limit_n "
                              f"(got {self.force_contact_n}, {self.force_limit_n})")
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
