"""The screening indentation: a slow push at the anterior site of the mid-thigh slice.

The screening cut-off (Hida et al. 2018) was made on the thigh muscle thickness at mid-thigh
under light contact, while the sweep holds F_ref and compresses the tissue. So after the
mid-thigh slice's sweep (``ScanSettings.mid_thigh_z_mm``) the probe goes, in air, to the
anterior site — the θ of that slice's plan where the probe axis (θ + ψ) is vertical, i.e. normal
to the skin at the top of the thigh — approaches at the approach speed until first contact
(F_r ≥ ``force_contact_n``), then pushes slowly (:data:`INDENT_SPEED_MM_S`) until F_r reaches
F_ref, the ultrasound frames recorded all the while (phase ``indentation``), and lifts off. The
imaging host fits thickness against the tagged force and extrapolates it to 0 N
(:mod:`imaging_host.screening`); the same frames' force against r give Eq. 20's stiffness.

Like every CSP phase it runs through :func:`control_host.runner.run_cycles` under the safety
supervisor: an EStop, a ScanAbort, a stale stream or the force limit trips it as it trips a
sweep, and it ends the scan the same way. A give-up of the controller itself (no contact, F_ref
not reached within :data:`MAX_INDENT_MM`) is not a trip: it lifts off by itself, the scan goes
on, and the screening says why it is indeterminate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from control_host.clock import Clock
from control_host.config import ControlConfig
from control_host.cycle import ControlPhase, RetractFrom
from control_host.in_air import Abort, InAir
from control_host.loop_timer import LoopTimer
from control_host.plan_track import PlanTrack
from control_host.radial_push import RadialPushController
from control_host.rig_io import RigIO
from control_host.runner import CycleReport, run_cycles
from control_host.safety import GO_HOME_AFTER, ExternalSignals, FaultCode, SafetySupervisor
from shared_schema.messages import JointPose, ScanPhase, ScanRequest
from shared_schema.robot import Robot

INDENT_SPEED_MM_S = 0.5
"""Push speed from first contact to F_ref (mm/s): slow, so the 30 Hz probe sees many force levels
(≈ 7 s and 200 frames for the phantom's 0.68 N/mm) and the viscous force (0.01 N per mm/s in the
simulated tissue) stays far below the force resolution."""

MAX_INDENT_MM = 15.0
"""Push beyond first contact without reaching F_ref: give up (the softest thigh of the paper's
Table 2, 0.27 N/mm, needs about 9 mm for 2.5 N)."""

VERTICAL_AXIS_DEG = 90.0
"""The probe-axis angle θ + ψ of a vertical probe (robot X-Y: +Y up)."""

SCAN_PHASE_OF_INDENT: dict[ControlPhase, ScanPhase] = {
    ControlPhase.APPROACH: ScanPhase.APPROACH, ControlPhase.PUSH: ScanPhase.INDENTATION,
    ControlPhase.LIFT_OFF: ScanPhase.LIFT_OFF, ControlPhase.DONE: ScanPhase.LIFT_OFF,
    ControlPhase.RETRACT: ScanPhase.RETRACTING,
}
"""The wire phase (ControlState, ScanStatus) of each phase of the indentation."""


def indentation_problems(req: ScanRequest) -> list[str]:
    """What is wrong with the request's mid-thigh slice (empty: nothing); part of the request check."""
    z = req.mid_thigh_z_mm
    if z is None:
        return []
    if not req.screening:
        return [f"mid-thigh Z {z:g} mm names the screening slice, but the request has no screening step"]
    if not math.isfinite(z):
        return ["the mid-thigh Z must be a finite number"]
    if z not in req.z_mm:
        return [f"mid-thigh Z {z:g} mm must be one of the slices' Z ({', '.join(f'{v:g}' for v in req.z_mm)} mm)"]
    return []


def anterior_theta_deg(track: PlanTrack) -> float | None:
    """θ (deg) of the plan where the probe axis θ + ψ is vertical (interpolated between poses), or
    None when no planned pose pair brackets it (the swept range does not reach the top of the thigh)."""
    axis = track.theta_deg + track.psi_deg - VERTICAL_AXIS_DEG
    for i in range(len(axis) - 1):
        a, b = float(axis[i]), float(axis[i + 1])
        if a == 0.0:
            return float(track.theta_deg[i])
        if (a < 0.0) != (b < 0.0):
            w = a / (a - b)
            return float(track.theta_deg[i] + w * (track.theta_deg[i + 1] - track.theta_deg[i]))
    if len(axis) and float(axis[-1]) == 0.0:
        return float(track.theta_deg[-1])
    return None


@dataclass(frozen=True)
class IndentationResult:
    """How the indentation went on the control side: where (Z mm, θ deg), whether it reached F_ref,
    the measured r at first contact and at the end of the push (mm), why it gave up ("" if not)."""

    z_mm: float
    theta_deg: float | None
    reached_force_ref: bool
    r_contact_mm: float | None
    r_end_mm: float | None
    reason: str = ""


class IndentationController(RadialPushController):
    """Approach → slow push (first contact → F_ref) → lift off at one planned contact pose (CSP).

    ``contact``: the planned pose at the anterior site (the plan's r puts the face on the skin);
    the approach starts ``standoff_mm`` (mm) above it.
    """

    def __init__(self, contact: JointPose, standoff_mm: float, config: ControlConfig, robot: Robot,
                 force_ref_n: float, speed_mm_s: float = INDENT_SPEED_MM_S) -> None:
        super().__init__(config, robot)
        self._contact = contact
        self._standoff = standoff_mm
        self._force_ref_n = force_ref_n
        self._speed = speed_mm_s
        self.r_end_mm: float | None = None
        self.reached_force_ref = False

    def standoff_pose(self) -> JointPose:
        """Where the approach starts: the contact pose lifted by the stand-off along r."""
        return self._pose(self._contact.r_mm + self._standoff)

    def _pose(self, r_mm: float) -> JointPose:
        c = self._contact
        return JointPose(z_mm=c.z_mm, theta_deg=c.theta_deg, r_mm=r_mm, psi_deg=c.psi_deg)

    def _planned(self) -> JointPose:
        return self._contact

    def _start_r_mm(self) -> float:
        return self.standoff_pose().r_mm

    def retract_from(self) -> RetractFrom:
        """A safety retract holds z, θ, ψ and goes back to the stand-off above the contact pose."""
        r = self._r_cmd if self._r_cmd is not None else self.standoff_pose().r_mm
        return RetractFrom(hold=self._pose(r), r_goal_mm=self.standoff_pose().r_mm, planned=self._contact)

    def _advance(self, t_s: float, dt_s: float, force_n: float, r_meas_mm: float) -> None:
        assert self._r_cmd is not None and self._r_start is not None
        cfg = self._cfg
        r_min = self._robot.joint("r").min
        if self._phase is ControlPhase.APPROACH:
            if self._approach(t_s, dt_s, force_n, r_meas_mm, "indentation"):
                self._enter(ControlPhase.PUSH, t_s)
            elif self._phase is ControlPhase.APPROACH and \
                    self._r_start - self._r_cmd > self._standoff + cfg.approach_max_travel_mm:
                self._fail(t_s, FaultCode.NO_CONTACT, f"indentation: no contact after "
                           f"{self._r_start - self._r_cmd:.1f} mm of approach (F_r {force_n:.2f} N)")
        elif self._phase is ControlPhase.PUSH:
            if force_n >= self._force_ref_n:
                self.reached_force_ref = True
                self.r_end_mm = r_meas_mm
                self._enter(ControlPhase.LIFT_OFF, t_s)
                return
            self._r_cmd = max(r_min, self._r_cmd - self._speed * dt_s)  # a set-point beyond the stroke is never sent
            pushed = (self.r_contact_mm if self.r_contact_mm is not None else r_meas_mm) - self._r_cmd
            if self._r_cmd <= r_min:
                self.r_end_mm = r_meas_mm
                self._fail(t_s, FaultCode.COMMAND_LIMIT, "indentation: the push would leave the r stroke")
            elif pushed > MAX_INDENT_MM:
                self.r_end_mm = r_meas_mm
                self._fail(t_s, FaultCode.NO_CONTACT, f"indentation: F_ref {self._force_ref_n:g} N not reached "
                           f"after {pushed:.1f} mm (F_r {force_n:.2f} N)")
        elif self._phase is ControlPhase.LIFT_OFF:
            self._lift_off(dt_s, r_meas_mm, self.standoff_pose().r_mm)


@dataclass(frozen=True)
class IndentationRun:
    """The indentation's result, the :class:`Abort` that ends the scan after a trip (None: go on), and
    the number of the next control cycle."""

    result: IndentationResult
    abort: Abort | None
    next_cycle: int


@dataclass(frozen=True)
class IndentationRig:
    """What the indentation runs with: the scan's rig, clock, config, robot, supervisor, signals and
    in-air mover (the sequencer's own, so a trip latches where the sequencer sees it)."""

    rig: RigIO
    clock: Clock
    config: ControlConfig
    robot: Robot
    supervisor: SafetySupervisor
    signals: ExternalSignals
    in_air: InAir


def run_indentation(io: IndentationRig, z_mm: float, track: PlanTrack, force_ref_n: float, timer: LoopTimer,
                    first_cycle: int, on_cycle: Callable[[CycleReport, ScanPhase], None] | None = None,
                    on_status: Callable[[ScanPhase, str], None] | None = None) -> IndentationRun:
    """Run the indentation at ``z_mm`` (mm) on the anterior site of ``track`` up to ``force_ref_n`` (N).

    Raises :class:`Abort` for a trip in air (as :meth:`InAir.prepare` does); a trip in CSP is
    handled as the sequencer handles one in a sweep and returned as ``abort``. ``on_cycle`` hears
    each cycle with its wire phase; ``on_status`` each phase change with a message.
    """
    cfg, robot = io.config, io.robot

    def status(phase: ScanPhase, message: str) -> None:
        if on_status is not None:
            on_status(phase, message)

    theta = anterior_theta_deg(track)
    if theta is None:
        reason = "indentation skipped: the probe axis is never vertical within the planned θ range"
        status(ScanPhase.LIFT_OFF, reason)
        return IndentationRun(IndentationResult(z_mm, None, False, None, None, reason), None, first_cycle)
    r_plan, psi_plan = track.at(theta)
    contact = JointPose(z_mm=z_mm, theta_deg=theta, r_mm=r_plan, psi_deg=psi_plan)
    standoff = min(cfg.standoff_mm, robot.joint("r").max - r_plan)
    ctl = IndentationController(contact, standoff, cfg, robot, force_ref_n)
    messages = {ScanPhase.MOVING_Z: "indentation: to the anterior site",
                ScanPhase.POSITIONING: f"indentation: to the stand-off at θ {theta:.1f}°"}
    feedback = io.in_air.prepare(ctl.standoff_pose(), tare=cfg.bias_before_approach,
                                 on_phase=lambda phase: status(phase, messages[phase]))
    io.rig.enter_csp()
    last: list[ScanPhase] = []
    cycle = [first_cycle]

    def each(report: CycleReport) -> None:
        cycle[0] = report.cycle + 1
        phase = SCAN_PHASE_OF_INDENT.get(report.command.phase, ScanPhase.RETRACTING)
        if not last or phase is not last[-1]:
            last.append(phase)
            status(phase, "indentation: first contact to F_ref" if phase is ScanPhase.INDENTATION else "")
        if on_cycle is not None:
            on_cycle(report, phase)

    end = run_cycles(io.rig, io.clock, cfg, robot, io.supervisor, io.signals, feedback, ctl, timer,
                     on_cycle=each, first_cycle=first_cycle)
    abort: Abort | None = None
    reason = ""
    if not end.completed:
        if end.verdict.tripped:
            reason = end.verdict.reason
            if end.quick_stopped:
                abort = Abort(end.verdict, "quick-stopped")
            elif end.verdict.code in GO_HOME_AFTER:
                io.in_air.go_home(after=end.verdict)   # the moves carry on through this trip
                abort = Abort(end.verdict, "home")
            else:
                io.rig.quick_stop()
                abort = Abort(end.verdict, "retracted, quick-stopped")
        elif end.failure is not None:  # the controller gave up and lifted off: the rig is whole, go on
            reason = end.failure.reason
            status(ScanPhase.LIFT_OFF, reason)
    result = IndentationResult(z_mm, theta, ctl.reached_force_ref, ctl.r_contact_mm, ctl.r_end_mm, reason)
    return IndentationRun(result, abort, cycle[0])
