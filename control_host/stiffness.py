"""The thigh-stiffness routine of §3.1 (Eq. 20): k = (F_f − F_i) / Δr.

θ = 90°, ψ = 0 (the probe vertical, Fig. 1b). From the retracted position the probe
approaches until the radial force reaches ``force_contact_n``, backs off slowly to the
zero-force position (F_r below a quarter of that), pushes ``push_mm`` further along −r
(10 mm in the paper) — stopping earlier if F_r reaches ``stiffness_limit_fraction`` of the
force limit — holds, and lifts off. Δr is the measured push; F_i, F_f are force means over
the holds at either end. The probe is brought to the start in air as for a scan slice
(:class:`control_host.in_air.InAir`); approach, push, hold and lift-off run in CSP under the safety
supervisor, and a safety trip switches the cycle runner to its retract.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass

from control_host.clock import Clock
from control_host.config import ControlConfig
from control_host.cycle import ARRIVE_TOL_MM, ControlPhase, RetractFrom
from control_host.gravity import FeedbackModel
from control_host.in_air import Abort, InAir
from control_host.loop_timer import LoopTimer
from control_host.radial_push import RadialPushController
from control_host.rig_io import RigIO
from control_host.runner import CycleReport, run_cycles
from control_host.safety import ExternalSignals, FaultCode, SafetySupervisor
from shared_schema.errors import DeviceError, InputError
from shared_schema.messages import JointPose, Stiffness
from shared_schema.robot import Robot

STIFFNESS_THETA_DEG = 90.0
STIFFNESS_PSI_DEG = 0.0
ZERO_FORCE_FRACTION = 0.25       # "zero force" = below this fraction of force_contact_n
ZERO_HOLD_S = 0.3                # average F_i over this long at the zero-force position


@dataclass(frozen=True, kw_only=True)
class StiffnessOutcome(Stiffness):
    """Result of the routine (what StiffnessResult carries), with the fault that ended a failed one
    and whether the push stopped at the force limit."""

    fault_code: FaultCode | None = None
    limited_by_force: bool = False


class StiffnessController(RadialPushController):
    """Approach → find zero force → push → hold → lift off, at fixed Z, θ = 90°, ψ = 0 (CSP)."""

    def __init__(self, z_mm: float, config: ControlConfig, robot: Robot, push_mm: float) -> None:
        super().__init__(config, robot)
        self._z = z_mm
        self._push_mm = push_mm
        self._zero_found = False
        self.r_zero_mm: float | None = None
        self._push_target = 0.0
        self._f_i: list[float] = []
        self._f_f: list[float] = []
        self._r_f: list[float] = []
        self.limited_by_force = False

    def result(self) -> tuple[float, float, float] | None:
        """(F_i N, F_f N, measured push mm) once the hold at the end of the push is complete."""
        if not (self._f_i and self._f_f and self._r_f) or self.r_zero_mm is None:
            return None
        return statistics.fmean(self._f_i), statistics.fmean(self._f_f), self.r_zero_mm - statistics.fmean(self._r_f)

    def retract_from(self) -> RetractFrom:
        """A safety retract holds θ = 90°, ψ = 0 and goes back to the stand-off above the zero-force
        position (r max before it is known)."""
        r_max = self._robot.joint("r").max
        r = self._r_cmd if self._r_cmd is not None else r_max
        goal = (self.r_zero_mm + self._cfg.standoff_mm) if self.r_zero_mm is not None else r_max
        return RetractFrom(hold=self._pose(r), r_goal_mm=goal)

    def _pose(self, r_mm: float) -> JointPose:
        return JointPose(z_mm=self._z, theta_deg=STIFFNESS_THETA_DEG, r_mm=r_mm, psi_deg=STIFFNESS_PSI_DEG)

    def _advance(self, t_s: float, dt_s: float, force_n: float, r_meas_mm: float) -> None:
        assert self._r_cmd is not None
        cfg = self._cfg
        r_min = self._robot.joint("r").min
        zero_n = ZERO_FORCE_FRACTION * cfg.force_contact_n
        if self._phase is ControlPhase.APPROACH:
            if not self._zero_found:
                # touched: now back off to zero force
                self._zero_found = self._approach(t_s, dt_s, force_n, r_meas_mm, "stiffness")
            elif force_n > zero_n:
                self._r_cmd += cfg.approach_contact_speed_mm_s * dt_s
            else:
                self._enter(ControlPhase.SETTLE, t_s)
        elif self._phase is ControlPhase.SETTLE:  # hold at zero force, average F_i and r
            self._f_i.append(force_n)
            if t_s - self._phase_t >= ZERO_HOLD_S:
                self.r_zero_mm = r_meas_mm
                self._push_target = r_meas_mm - self._push_mm
                self._enter(ControlPhase.PUSH, t_s)
        elif self._phase is ControlPhase.PUSH:
            if force_n >= cfg.stiffness_limit_fraction * cfg.force_limit_n:
                self.limited_by_force = True
                self._r_cmd = r_meas_mm  # stop where it is: the force limit came first
                self._enter(ControlPhase.HOLD, t_s)
            else:
                self._r_cmd = max(self._push_target, self._r_cmd - cfg.stiffness_push_speed_mm_s * dt_s)
                if self._r_cmd <= r_min:
                    self._fail(t_s, FaultCode.COMMAND_LIMIT, "push would leave the r stroke")
                elif self._r_cmd == self._push_target and abs(r_meas_mm - self._push_target) <= ARRIVE_TOL_MM / 5:
                    self._enter(ControlPhase.HOLD, t_s)
        elif self._phase is ControlPhase.HOLD:
            if t_s - self._phase_t >= cfg.stiffness_hold_s / 2:  # let the lag settle, then average
                self._f_f.append(force_n)
                self._r_f.append(r_meas_mm)
            if t_s - self._phase_t >= cfg.stiffness_hold_s:
                self._enter(ControlPhase.LIFT_OFF, t_s)
        elif self._phase is ControlPhase.LIFT_OFF:
            base = self.r_zero_mm if self.r_zero_mm is not None else r_meas_mm
            self._lift_off(dt_s, r_meas_mm, base + cfg.standoff_mm)


def run_stiffness(rig: RigIO, clock: Clock, config: ControlConfig, robot: Robot, feedback: FeedbackModel,
                  push_mm: float, signals: ExternalSignals | None = None, z_mm: float | None = None,
                  on_cycle: Callable[[CycleReport], None] | None = None) -> StiffnessOutcome:
    """Run the §3.1 routine at ``z_mm`` (mm; None: where Z is) pushing ``push_mm`` (mm).

    Raises InputError for a push outside the r stroke; never raises for rig trouble (the outcome
    says what happened). Prepared in air like a scan slice (:meth:`InAir.prepare`, always tared);
    any trip ends it with a quick stop.
    """
    r_spec = robot.joint("r")
    if not (math.isfinite(push_mm) and 0 < push_mm <= r_spec.max - r_spec.min):
        raise InputError(f"push must be between 0 and the r stroke, got {push_mm} mm")
    signals = signals if signals is not None else ExternalSignals()
    supervisor = SafetySupervisor(config, robot)
    in_air = InAir(rig, clock, config, robot, supervisor, signals, feedback, require_imaging=False,
                   go_home_after=frozenset())

    def fail(code: FaultCode, reason: str) -> StiffnessOutcome:
        return StiffnessOutcome(ok=False, stiffness_n_per_mm=None, force_initial_n=None, force_final_n=None,
                                push_mm=None, reason=reason, fault_code=code)

    try:
        in_air.preflight()
        in_air.home_if_needed()
        z = in_air.measured().z_mm if z_mm is None else z_mm
        if not robot.joint("z").contains(z):
            return fail(FaultCode.COMMAND_LIMIT, f"Z {z} mm outside the Z stroke")
        start = JointPose(z_mm=z, theta_deg=STIFFNESS_THETA_DEG, r_mm=r_spec.max, psi_deg=STIFFNESS_PSI_DEG)
        tared = in_air.prepare(start, tare=True)
        controller = StiffnessController(z, config, robot, push_mm)
        rig.enter_csp()
        end = run_cycles(rig, clock, config, robot, supervisor, signals, tared, controller,
                         LoopTimer(config.period_s), on_cycle=on_cycle, require_imaging=False)
    except Abort as ab:
        return fail(ab.verdict.code or FaultCode.DEVICE_ERROR, ab.verdict.reason)
    except DeviceError as exc:
        rig.quick_stop()
        return fail(FaultCode.DEVICE_ERROR, f"device error: {exc}")
    short = end.stop_short(rig)
    if short is not None:
        _, code, reason = short
        return fail(code, reason)
    result = controller.result()
    if result is None:
        return fail(FaultCode.NO_CONTACT, "the push did not complete")
    f_i, f_f, dr = result
    if dr <= 0:
        return fail(FaultCode.NO_CONTACT, f"no measurable push ({dr:.2f} mm)")
    try:
        in_air.retract_r()
    except Abort as ab:
        return fail(ab.verdict.code or FaultCode.DEVICE_ERROR, ab.verdict.reason)
    except DeviceError as exc:
        rig.quick_stop()
        return fail(FaultCode.DEVICE_ERROR, f"device error lifting off: {exc}")
    return StiffnessOutcome(ok=True, stiffness_n_per_mm=(f_f - f_i) / dr, force_initial_n=f_i, force_final_n=f_f,
                            push_mm=dr, limited_by_force=controller.limited_by_force)
