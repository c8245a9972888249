"""The clock-paced cycle runner (Fig. 11): read → feedback → supervisor → controller → check → send.

The runner owns the safety retract: when the supervisor trips (or a set-point would leave the
joint limits), it stops asking the controller and steps a :class:`control_host.retract.Retractor`
from where the controller says (:meth:`control_host.cycle.CycleController.retract_from`).

It waits only on the clock; everything it calls must not block (``RigIO.read``/``command_csp``
and the per-cycle callback).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from control_host.clock import Clock
from control_host.config import ControlConfig
from control_host.cycle import Command, CycleController, Failure
from control_host.gravity import Feedback, FeedbackModel
from control_host.loop_timer import LoopTimer
from control_host.retract import Retractor
from control_host.rig_io import Measurements, RigIO
from control_host.safety import ExternalSignals, FaultCode, SafetyAction, SafetySupervisor, Verdict
from shared_schema.errors import DeviceError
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


class _Motion:
    """The controller until a trip, the safety retract from then on."""

    def __init__(self, controller: CycleController, config: ControlConfig, robot: Robot) -> None:
        self._controller = controller
        self._config = config
        self._robot = robot
        self._retract: Retractor | None = None
        self._last_step_t_s: float | None = None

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

    Every cycle: read → derive F_r, ψ_ahrs → supervisor (a trip switches to the retract) →
    command → command check (a set-point outside the limits is never sent: the retract's is
    sent instead) → send → ``on_cycle``. Cycles are numbered from ``first_cycle``.
    """
    motion = _Motion(controller, config, robot)
    timer.start(clock.now_s())
    cycle = first_cycle
    while True:
        clock.sleep_until(timer.deadline_s)
        t = clock.now_s()
        timer.wake(t)
        try:
            meas = rig.read()
        except DeviceError as exc:
            return _stop(rig, supervisor, t, FaultCode.DEVICE_ERROR, f"rig read failed: {exc}", controller)
        fb = feedback.derive(meas)
        verdict = supervisor.check(t, meas, fb, signals.snapshot(), require_imaging=require_imaging)
        if verdict.action is SafetyAction.QUICK_STOP:
            rig.quick_stop()
            return CycleEnd(False, verdict, controller.failure, True)
        if verdict.tripped:
            motion.retract(t, verdict.action is SafetyAction.RETRACT_OPEN_LOOP)
        cmd = motion.step(t, meas, fb)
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
        try:
            sent: JointPose | None = rig.command_csp(cmd.pose)
        except DeviceError as exc:
            return _stop(rig, supervisor, t, FaultCode.DEVICE_ERROR, f"set-point not sent: {exc}", controller)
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


def _stop(rig: RigIO, supervisor: SafetySupervisor, t_s: float, code: FaultCode, reason: str,
          controller: CycleController) -> CycleEnd:
    verdict = supervisor.trip(t_s, SafetyAction.QUICK_STOP, code, reason)
    rig.quick_stop()
    return CycleEnd(False, verdict, controller.failure, True)
