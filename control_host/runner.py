"""The clock-paced cycle runner (Fig. 11): read → feedback → supervisor → controller → check → send.

The runner owns the safety retract: when the supervisor trips (or a set-point would leave the
joint limits), it stops asking the controller and steps a :class:`control_host.retract.Retractor`
from where the controller says (:meth:`control_host.cycle.CycleController.retract_from`).

It waits only on the clock; everything it calls must not block (``RigIO.read``/``command_csp``
and the per-cycle callback).

Any exception inside a cycle ends safe: one while deriving feedback, checking or asking the
controller trips ``cycle_error`` and the runner retracts open-loop (the sequencer then
quick-stops); one inside the retract itself, or while reading or sending, quick-stops at once.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

from control_host.clock import Clock
from control_host.config import ControlConfig
from control_host.cycle import Command, CycleController, Failure
from control_host.gravity import Feedback, FeedbackModel
from control_host.loop_timer import LOOP_PRIORITY_OFFSET, LoopTimer, realtime_thread
from control_host.retract import Retractor
from control_host.rig_io import Measurements, RigIO
from control_host.safety import ExternalSignals, FaultCode, SafetyAction, SafetySupervisor, Verdict
from shared_schema.messages import JointPose
from shared_schema.robot import Robot

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CycleReport:
    """Everything about one cycle, for the per-cycle state callback (ControlState)."""

    t_s: float
    cycle: int
    command: Command
    sent: JointPose | None
    measurements: Measurements
    feedback: Feedback
    verdict: Verdict
    period_s: float
    overruns: int


@dataclass(frozen=True)
class CycleEnd:
    """How a run of cycles ended."""

    completed: bool                 # the controller finished its motion with no trip
    verdict: Verdict                # the supervisor's latch (OK if completed)
    failure: Failure | None         # the controller's own give-up, if any
    quick_stopped: bool

    def stop_short(self, rig: RigIO) -> tuple[bool, FaultCode, str] | None:
        """For a calibration-like routine (quick-stopped on any trip): None when the motion completed,
        else (tripped, code, reason); a trip the runner did not quick-stop is quick-stopped here."""
        if self.completed:
            return None
        if self.verdict.tripped:
            if not self.quick_stopped:
                rig.quick_stop()
            return True, self.verdict.code or FaultCode.DEVICE_ERROR, self.verdict.reason
        failure = self.failure
        return (False, failure.code if failure else FaultCode.DEVICE_ERROR,
                failure.reason if failure else "the routine stopped")


class _Motion:
    """The controller until a trip, the safety retract from then on."""

    def __init__(self, controller: CycleController, config: ControlConfig, robot: Robot) -> None:
        self._controller = controller
        self._config = config
        self._robot = robot
        self._retract: Retractor | None = None
        self._last_step_t_s: float | None = None

    @property
    def retracting(self) -> bool:
        """True once the safety retract is in charge."""
        return self._retract is not None

    def retract(self, t_s: float, open_loop: bool) -> None:
        """Switch to the retract (once; a later trip may only make it open-loop)."""
        if self._retract is not None:
            self._retract.open_loop = self._retract.open_loop or open_loop
            return
        self._retract = Retractor(self._config, self._robot, t_s, self._controller.retract_from(), open_loop,
                                  self._last_step_t_s)

    def step(self, t_s: float, meas: Measurements, feedback: Feedback) -> Command:
        """This cycle's command from whichever is in charge."""
        self._last_step_t_s = t_s
        if self._retract is not None:
            return self._retract.step(t_s, meas, feedback)
        return self._controller.step(t_s, meas, feedback)


def run_cycles(rig: RigIO, clock: Clock, config: ControlConfig, robot: Robot, supervisor: SafetySupervisor,
               signals: ExternalSignals, feedback: FeedbackModel, controller: CycleController, timer: LoopTimer,
               on_cycle: Callable[[CycleReport], None] | None = None, require_imaging: bool = True,
               first_cycle: int = 0) -> CycleEnd:
    """Run ``controller`` in CSP at the loop rate until it is done, retracted or stopped.

    Every cycle: read → screen out garbage → derive F_r, ψ_ahrs → supervisor (a trip switches to
    the retract; the set-point sent the cycle before is checked for a following error) → command
    → command check (a set-point outside the limits is never sent: the retract's is sent instead)
    → send → ``on_cycle``. Cycles are numbered from ``first_cycle``.
    """
    motion = _Motion(controller, config, robot)
    realtime_thread(LOOP_PRIORITY_OFFSET)
    timer.start(clock.now_s())
    cycle = first_cycle
    commanded: JointPose | None = None
    while True:
        clock.sleep_until(timer.deadline_s)
        t = clock.now_s()
        timer.wake(t)
        _test_stall(config, cycle - first_cycle, clock)
        try:
            meas = rig.read()
        except Exception as exc:  # DeviceError or a driver bug: no measurements, nothing to retract with
            return _stop(rig, supervisor, t, FaultCode.DEVICE_ERROR, f"rig read failed: {exc}", controller)
        try:
            meas = supervisor.screen(t, meas)
            fb = feedback.derive(meas)
            verdict = supervisor.check(t, meas, fb, signals.snapshot(), require_imaging=require_imaging,
                                       commanded=commanded)
        except Exception as exc:
            log.exception("safety check failed (cycle %d)", cycle)
            fb = _NO_FEEDBACK
            verdict = supervisor.trip(t, SafetyAction.RETRACT_OPEN_LOOP, FaultCode.CYCLE_ERROR,
                                      f"control cycle failed: {type(exc).__name__}: {exc}")
        if verdict.action is SafetyAction.QUICK_STOP:
            rig.quick_stop()
            return CycleEnd(False, verdict, controller.failure, True)
        if verdict.tripped:
            motion.retract(t, verdict.action is SafetyAction.RETRACT_OPEN_LOOP)
        try:
            cmd = _step(motion, supervisor, t, meas, fb, cycle)
            if cmd is None:
                rig.quick_stop()
                return CycleEnd(False, supervisor.verdict, controller.failure, True)
            if cmd.quick_stop:
                supervisor.trip(t, SafetyAction.QUICK_STOP, FaultCode.RETRACT_TIMEOUT,
                                f"retract not finished within {config.retract_timeout_s} s")
                rig.quick_stop()
                return CycleEnd(False, supervisor.verdict, controller.failure, True)
            cmd_verdict = supervisor.check_command(t, cmd.pose, fb.force_comp_n is not None)
            if cmd_verdict.tripped:
                motion.retract(t, cmd_verdict.action is SafetyAction.RETRACT_OPEN_LOOP)
                cmd = motion.step(t, meas, fb)
                if supervisor.check_command(t, cmd.pose, fb.force_comp_n is not None).tripped:
                    supervisor.trip(t, SafetyAction.QUICK_STOP, FaultCode.COMMAND_LIMIT,
                                    "even the retract set-point is outside the joint limits")
                    rig.quick_stop()
                    return CycleEnd(False, supervisor.verdict, controller.failure, True)
        except Exception as exc:  # the retract itself failed: nothing left but stopping
            log.exception("retract failed (cycle %d)", cycle)
            return _stop(rig, supervisor, t, FaultCode.CYCLE_ERROR,
                         f"control cycle failed in the retract: {type(exc).__name__}: {exc}", controller)
        try:
            sent: JointPose | None = rig.command_csp(cmd.pose)
        except Exception as exc:
            return _stop(rig, supervisor, t, FaultCode.DEVICE_ERROR, f"set-point not sent: {exc}", controller)
        commanded = sent if sent is not None else cmd.pose
        if on_cycle is not None:
            report = CycleReport(t, cycle, cmd, sent, meas, fb, supervisor.verdict, timer.last_period_s,
                                 timer.overruns)
            try:
                on_cycle(report)
            except Exception:  # a telemetry bug must not stop a moving rig mid-motion
                log.exception("per-cycle callback failed (cycle %d); continuing", cycle)
        cycle += 1
        if cmd.done:
            latched = supervisor.verdict
            return CycleEnd(not latched.tripped and controller.failure is None, latched, controller.failure, False)
        timer.advance()


_NO_FEEDBACK = Feedback(force_axial_n=None, force_comp_n=None, psi_ahrs_deg=None, axis_deg=None,
                        ft_age_s=math.inf, ahrs_age_s=math.inf)
"""What a cycle knows when deriving its feedback failed: nothing (the retract runs open-loop)."""


def _step(motion: _Motion, supervisor: SafetySupervisor, t_s: float, meas: Measurements, fb: Feedback,
          cycle: int) -> Command | None:
    """This cycle's command. The controller failing trips ``cycle_error`` and the open-loop retract
    takes over; the retract failing gives None (quick stop)."""
    try:
        return motion.step(t_s, meas, fb)
    except Exception as exc:
        if motion.retracting:
            log.exception("retract failed (cycle %d)", cycle)
            supervisor.trip(t_s, SafetyAction.QUICK_STOP, FaultCode.CYCLE_ERROR,
                            f"control cycle failed in the retract: {type(exc).__name__}: {exc}")
            return None
        log.exception("controller failed (cycle %d); retracting", cycle)
        supervisor.trip(t_s, SafetyAction.RETRACT_OPEN_LOOP, FaultCode.CYCLE_ERROR,
                        f"control cycle failed: {type(exc).__name__}: {exc}")
        motion.retract(t_s, open_loop=True)
    try:
        return motion.step(t_s, meas, fb)
    except Exception as exc:
        log.exception("retract failed (cycle %d)", cycle)
        supervisor.trip(t_s, SafetyAction.QUICK_STOP, FaultCode.CYCLE_ERROR,
                        f"control cycle failed in the retract: {type(exc).__name__}: {exc}")
        return None


def _test_stall(config: ControlConfig, k: int, clock: Clock) -> None:
    """The test-only loop stall: the loop thread sleeps ``test_loop_stall_s`` at cycle
    ``test_loop_stall_cycle`` of this run (nothing is read, sent or fed meanwhile)."""
    if config.test_loop_stall_cycle > 0 and k == config.test_loop_stall_cycle and config.test_loop_stall_s > 0:
        log.warning("test loop stall: sleeping %.2f s at cycle %d", config.test_loop_stall_s, k)
        clock.sleep_until(clock.now_s() + config.test_loop_stall_s)


def _stop(rig: RigIO, supervisor: SafetySupervisor, t_s: float, code: FaultCode, reason: str,
          controller: CycleController) -> CycleEnd:
    verdict = supervisor.trip(t_s, SafetyAction.QUICK_STOP, code, reason)
    rig.quick_stop()
    return CycleEnd(False, verdict, controller.failure, True)
