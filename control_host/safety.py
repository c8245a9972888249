"""The one place that decides what is unsafe: the safety supervisor, checked every cycle.

Every threshold is a time or a force, never a cycle count, so the verdict does not change
with the loop rate. A trip latches until the next scan (:meth:`SafetySupervisor.arm`); a later,
more severe condition upgrades it (retract → open-loop retract → quick stop).

This supervisor is NOT a safety-rated function. A real rig needs a hardware emergency stop in
the drives' enable chain (docs/safety.md).
"""

from __future__ import annotations

import enum
import math
import threading
from dataclasses import dataclass

from control_host.config import ControlConfig
from control_host.gravity import Feedback
from control_host.rig_io import Measurements
from shared_schema.messages import JointPose, SafetyState
from shared_schema.robot import JOINT_NAMES, Robot


class SafetyAction(enum.IntEnum):
    """What the loop must do, in rising severity (a trip only ever upgrades)."""

    NONE = 0
    RETRACT = 1             # stop advancing θ; retract r until F_r < force_contact_n
    RETRACT_OPEN_LOOP = 2   # no force reading: retract r open-loop back to the stand-off
    QUICK_STOP = 3          # the drives cannot be trusted to move: CiA 402 quick stop now


class FaultCode(enum.StrEnum):
    """Stable identifiers of why a scan stopped (the ``code`` of a Fault message)."""

    FORCE_LIMIT = "force_limit"
    FT_STALE = "ft_stale"
    AHRS_STALE = "ahrs_stale"
    HEARTBEAT_LOST = "heartbeat_lost"
    DRIVE_FAULT = "drive_fault"
    DRIVE_DISABLED = "drive_disabled"
    COMMAND_LIMIT = "command_limit"
    IMAGING_LOST = "imaging_lost"
    ESTOP = "estop"
    SCAN_ABORT = "scan_abort"
    DEVICE_ERROR = "device_error"
    NO_CONTACT = "no_contact"
    SETTLE_TIMEOUT = "settle_timeout"
    RETRACT_TIMEOUT = "retract_timeout"
    PLAN_REJECTED = "plan_rejected"
    ARCS_UNAVAILABLE = "arcs_unavailable"
    NO_POSITIONS = "no_positions"


GO_HOME_AFTER: frozenset[FaultCode] = frozenset({FaultCode.SCAN_ABORT, FaultCode.IMAGING_LOST})
"""Trips after which the rig is still whole: lift off and go home (others stop where retracted)."""


@dataclass(frozen=True)
class Verdict:
    """The supervisor's decision: an action, why (code + text) and when (s, loop clock)."""

    action: SafetyAction = SafetyAction.NONE
    code: FaultCode | None = None
    reason: str = ""
    t_s: float = math.nan

    @property
    def tripped(self) -> bool:
        """True if anything is wrong."""
        return self.action is not SafetyAction.NONE

    @property
    def state(self) -> SafetyState:
        """The wire form (ControlState.safety)."""
        if self.action is SafetyAction.NONE:
            return SafetyState.OK
        if self.action is SafetyAction.QUICK_STOP:
            return SafetyState.STOPPED
        return SafetyState.RETRACTING


OK = Verdict()


@dataclass(frozen=True)
class SignalsSnapshot:
    """The external requests at one instant."""

    abort_reason: str | None
    estop_reason: str | None
    imaging_alive: bool


class ExternalSignals:
    """Thread-safe requests from outside the loop: ScanAbort, EStop, imaging-host liveliness.

    Zenoh callbacks set them from their own threads; the loop reads a snapshot every cycle.
    """

    def __init__(self, imaging_alive: bool = True) -> None:
        self._lock = threading.Lock()
        self._abort: str | None = None
        self._estop: str | None = None
        self._imaging_alive = imaging_alive

    def request_abort(self, reason: str = "operator abort") -> None:
        """Ask the running scan to lift off, go home and end as aborted."""
        with self._lock:
            if self._abort is None:
                self._abort = reason

    def estop(self, reason: str = "operator emergency stop") -> None:
        """Quick-stop the rig at the next cycle."""
        with self._lock:
            if self._estop is None:
                self._estop = reason

    def set_imaging_alive(self, alive: bool) -> None:
        """The imaging host's liveliness token appeared (True) or vanished (False)."""
        with self._lock:
            self._imaging_alive = alive

    def clear_requests(self) -> None:
        """Forget abort and EStop requests (before a new scan)."""
        with self._lock:
            self._abort = None
            self._estop = None

    def snapshot(self) -> SignalsSnapshot:
        """The requests now."""
        with self._lock:
            return SignalsSnapshot(self._abort, self._estop, self._imaging_alive)


def outside_limits(pose: JointPose, robot: Robot) -> list[str]:
    """Descriptions of each joint of ``pose`` outside the robot's limits ([] if none)."""
    out: list[str] = []
    for joint in JOINT_NAMES:
        spec = robot.joint(joint)
        value = pose.joint(joint)
        if not spec.contains(value, tol=1e-6):
            out.append(f"{joint} {value:.3f} {spec.unit} outside [{spec.min:g}, {spec.max:g}]")
    return out


class SafetySupervisor:
    """Checks measurements, requests and every outgoing command; latches the worst verdict."""

    def __init__(self, config: ControlConfig, robot: Robot) -> None:
        self._config = config
        self._robot = robot
        self._verdict = OK

    @property
    def verdict(self) -> Verdict:
        """The latched verdict (OK until something trips)."""
        return self._verdict

    def arm(self) -> None:
        """Clear the latch (start of a scan or routine)."""
        self._verdict = OK

    def _trip(self, candidate: Verdict) -> Verdict:
        if candidate.action > self._verdict.action:
            if self._verdict.tripped:
                candidate = Verdict(candidate.action, candidate.code,
                                    f"{candidate.reason} (after: {self._verdict.reason})", candidate.t_s)
            self._verdict = candidate
        return self._verdict

    def check(self, t_s: float, meas: Measurements, feedback: Feedback, signals: SignalsSnapshot,
              require_enabled: bool = True, require_imaging: bool = True) -> Verdict:
        """Evaluate one cycle (``t_s`` on the loop clock, s); returns the latched verdict."""
        for candidate in self._conditions(t_s, meas, feedback, signals, require_enabled, require_imaging):
            self._trip(candidate)
        return self._verdict

    def _conditions(self, t_s: float, meas: Measurements, fb: Feedback, signals: SignalsSnapshot,
                    require_enabled: bool, require_imaging: bool) -> list[Verdict]:
        cfg = self._config
        found: list[Verdict] = []
        ft_ok = meas.ft is not None and meas.ft_age_s <= cfg.ft_stale_s and fb.force_comp_n is not None
        retract = SafetyAction.RETRACT if ft_ok else SafetyAction.RETRACT_OPEN_LOOP
        if signals.estop_reason is not None:
            found.append(Verdict(SafetyAction.QUICK_STOP, FaultCode.ESTOP, f"EStop: {signals.estop_reason}", t_s))
        for joint in JOINT_NAMES:
            found.extend(self._drive_condition(t_s, meas, joint, retract, require_enabled))
        if not ft_ok:
            age = "never received" if not math.isfinite(meas.ft_age_s) else f"{meas.ft_age_s * 1e3:.0f} ms old"
            found.append(Verdict(SafetyAction.RETRACT_OPEN_LOOP, FaultCode.FT_STALE,
                                 f"F/T data stale ({age}, limit {cfg.ft_stale_s * 1e3:.0f} ms)", t_s))
        elif fb.force_comp_n is not None and fb.force_comp_n > cfg.force_limit_n:
            found.append(Verdict(SafetyAction.RETRACT, FaultCode.FORCE_LIMIT,
                                 f"radial force {fb.force_comp_n:.2f} N above the limit {cfg.force_limit_n:.2f} N",
                                 t_s))
        if meas.ahrs_roll_deg is None or meas.ahrs_age_s > cfg.ahrs_stale_s:
            age = "never received" if not math.isfinite(meas.ahrs_age_s) else f"{meas.ahrs_age_s * 1e3:.0f} ms old"
            found.append(Verdict(retract, FaultCode.AHRS_STALE,
                                 f"AHRS data stale ({age}, limit {cfg.ahrs_stale_s * 1e3:.0f} ms)", t_s))
        if require_imaging and cfg.imaging_lost_abort and not signals.imaging_alive:
            found.append(Verdict(retract, FaultCode.IMAGING_LOST, "imaging host lost (liveliness token gone)", t_s))
        if signals.abort_reason is not None:
            found.append(Verdict(retract, FaultCode.SCAN_ABORT, f"scan aborted: {signals.abort_reason}", t_s))
        return found

    def _drive_condition(self, t_s: float, meas: Measurements, joint: str, retract: SafetyAction,
                         require_enabled: bool) -> list[Verdict]:
        # A dead r drive cannot retract: quick stop. Any other drive may fail while r still
        # answers, and then taking the probe off the skin first is the safer end state.
        action = SafetyAction.QUICK_STOP if joint == "r" else retract
        health = meas.drive(joint)
        if health is None:
            return [Verdict(action, FaultCode.HEARTBEAT_LOST, f"{joint} drive not reported", t_s)]
        if health.fault_code is not None:
            return [Verdict(action, FaultCode.DRIVE_FAULT,
                            f"{joint} drive fault 0x{health.fault_code:04X}", t_s)]
        if not health.heartbeat_age_s <= self._config.heartbeat_timeout_s:
            age = ("never heard" if not math.isfinite(health.heartbeat_age_s)
                   else f"{health.heartbeat_age_s * 1e3:.0f} ms")
            return [Verdict(action, FaultCode.HEARTBEAT_LOST,
                            f"{joint} drive heartbeat lost ({age}, limit "
                            f"{self._config.heartbeat_timeout_s * 1e3:.0f} ms)", t_s)]
        if require_enabled and not health.enabled:
            return [Verdict(action, FaultCode.DRIVE_DISABLED, f"{joint} drive left OPERATION ENABLED", t_s)]
        return []

    def check_command(self, t_s: float, pose: JointPose, force_available: bool) -> Verdict:
        """Check an outgoing set-point against the joint limits; a bad one trips (and is not sent).

        Returns OK for a good command (whatever the latch says), else the latched verdict.
        """
        problems = outside_limits(pose, self._robot)
        if not problems:
            return OK
        action = SafetyAction.RETRACT if force_available else SafetyAction.RETRACT_OPEN_LOOP
        return self._trip(Verdict(action, FaultCode.COMMAND_LIMIT,
                                  "command outside joint limits, not sent: " + "; ".join(problems), t_s))

    def trip(self, t_s: float, action: SafetyAction, code: FaultCode, reason: str) -> Verdict:
        """Trip from outside the checks (a device error, a retract timeout); returns the latch."""
        return self._trip(Verdict(action, code, reason, t_s))
