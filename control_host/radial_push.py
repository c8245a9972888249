"""What the controllers that move only r at one pose share: the stiffness routine, the screening
indentation and the temporal calibration's push.

Each holds Z, θ and ψ and moves r alone in CSP: it approaches until the first contact, does its own
push, and lifts off to a stand-off. :class:`RadialPushController` is their common cycle: the time step,
r taken from the first reading, the step skipped while F_r or r is unknown, and the approach and
lift-off moves. Each subclass says its pose, its phases and where it lifts off to.
"""

from __future__ import annotations

from control_host.config import ControlConfig
from control_host.cycle import ARRIVE_TOL_MM, MAX_STEP_DT_S, Command, ControlPhase, PhasedController, clamp
from control_host.gravity import Feedback
from control_host.rig_io import Measurements
from control_host.safety import FaultCode
from shared_schema.messages import JointPose
from shared_schema.robot import Robot


class RadialPushController(PhasedController):
    """A controller moving r alone at one pose (CSP), ``config``'s speeds and ``robot``'s r stroke."""

    def __init__(self, config: ControlConfig, robot: Robot) -> None:
        super().__init__()
        self._cfg = config
        self._robot = robot
        self._r_cmd: float | None = None
        self._r_start: float | None = None   # the first command's r (mm): where the routine's motion began
        self._last_t: float | None = None
        self.r_contact_mm: float | None = None
        """Measured r (mm) at the first contact (F_r ≥ ``force_contact_n``), once the approach met it."""

    # -- what a subclass says
    def _pose(self, r_mm: float) -> JointPose:
        """The set-point with r at ``r_mm`` (mm)."""
        raise NotImplementedError

    def _planned(self) -> JointPose | None:
        """The planned pose each command reports (None: the routine has no plan)."""
        return None

    def _start_r_mm(self) -> float:
        """r (mm) taken for the first command when the first reading has no joints."""
        return self._robot.joint("r").max

    def _advance(self, t_s: float, dt_s: float, force_n: float, r_meas_mm: float) -> None:
        """One cycle of the routine's phases (F_r and r known)."""
        raise NotImplementedError

    # -- the cycle
    def step(self, t_s: float, meas: Measurements, feedback: Feedback) -> Command:
        """One cycle at loop time ``t_s`` (s) → the set-point to send."""
        dt = self._cfg.period_s if self._last_t is None else clamp(t_s - self._last_t, 0.0, MAX_STEP_DT_S)
        self._last_t = t_s
        r_meas = meas.joints.r_mm if meas.joints is not None else None
        if self._r_cmd is None:
            self._r_cmd = self._r_start = r_meas if r_meas is not None else self._start_r_mm()
            self._phase_t = t_s
        f = feedback.force_comp_n
        if f is not None and r_meas is not None:
            self._advance(t_s, dt, f, r_meas)
        return Command(self._pose(self._r_cmd), self._planned(), self._phase, done=self._phase is ControlPhase.DONE)

    # -- the moves they share
    def _approach(self, t_s: float, dt_s: float, force_n: float, r_meas_mm: float, what: str) -> bool:
        """Down r at the approach speed until the first contact: True when F_r ≥ ``force_contact_n``
        (``r_contact_mm`` then set); gives up (NO_CONTACT, naming ``what``) at the end of the r stroke."""
        assert self._r_cmd is not None
        if force_n >= self._cfg.force_contact_n:
            self.r_contact_mm = r_meas_mm
            return True
        r_min = self._robot.joint("r").min
        self._r_cmd = max(r_min, self._r_cmd - self._cfg.approach_speed_mm_s * dt_s)
        if self._r_cmd <= r_min:
            self._fail(t_s, FaultCode.NO_CONTACT, f"{what}: no contact over the whole r stroke")
        return False

    def _lift_off(self, dt_s: float, r_meas_mm: float, goal_mm: float) -> None:
        """Up r at the retract speed to ``goal_mm`` (mm, at most r max); DONE once r measured is there."""
        assert self._r_cmd is not None
        goal = min(self._robot.joint("r").max, goal_mm)
        self._r_cmd = min(goal, self._r_cmd + self._cfg.retract_speed_mm_s * dt_s)
        if self._r_cmd >= goal and r_meas_mm >= goal - ARRIVE_TOL_MM:
            self._phase = ControlPhase.DONE
