"""The safety retract: r backs off at the retract speed with the other joints held.

The cycle runner switches to it when the supervisor trips (:func:`control_host.runner.run_cycles`);
the controllers only say where it starts (:class:`control_host.cycle.RetractFrom`).
"""

from __future__ import annotations

from control_host.config import ControlConfig
from control_host.cycle import ARRIVE_TOL_MM, MAX_STEP_DT_S, Command, ControlPhase, RetractFrom, clamp
from control_host.gravity import Feedback
from control_host.rig_io import Measurements
from shared_schema.messages import JointPose
from shared_schema.robot import Robot


class Retractor:
    """Safety retract of r at the retract speed, with the other joints held.

    Closed-loop: until F_r < ``force_contact_n``, then on by ``release_clearance_mm`` more — the
    measured force of a moving probe reads low (tissue damping), so stopping right at the
    threshold can leave it resting on the skin. Open-loop (no force reading, or it is lost on the
    way): until r reaches the stand-off (``start.r_goal_mm``) as measured. After
    ``retract_timeout_s`` it asks for a quick stop. ``t_s`` is when it began and ``last_t_s`` the
    loop time of the previous step of this cycle's motion (None: none yet), s: a stall is
    integrated as at most ``MAX_STEP_DT_S`` — moving away from the skin catches up.
    """

    def __init__(self, config: ControlConfig, robot: Robot, t_s: float, start: RetractFrom, open_loop: bool,
                 last_t_s: float | None = None) -> None:
        self._config = config
        self._r_spec = robot.joint("r")
        self._t_start_s = t_s
        self._last_t_s = last_t_s
        self._start = start
        self._r_cmd = self._r_spec.clamp(start.hold.r_mm)
        self._r_goal = self._r_spec.clamp(start.r_goal_mm)
        self._r_release: float | None = None   # where the force first read released (+ clearance)
        self.open_loop = open_loop

    def step(self, t_s: float, meas: Measurements, feedback: Feedback) -> Command:
        """The retract set-point at loop time ``t_s`` (s); ``done`` when retracted, ``quick_stop`` on timeout."""
        dt_s = (self._config.period_s if self._last_t_s is None
                else clamp(t_s - self._last_t_s, 0.0, MAX_STEP_DT_S))
        self._last_t_s = t_s
        finished, timed_out = self._advance(t_s, dt_s, meas, feedback)
        pose = JointPose(z_mm=self._start.hold.z_mm, theta_deg=self._start.hold.theta_deg, r_mm=self._r_cmd,
                         psi_deg=self._start.hold.psi_deg)
        return Command(pose, self._start.planned, ControlPhase.RETRACT, progress=self._start.progress,
                       done=finished, quick_stop=timed_out)

    def _advance(self, t_s: float, dt_s: float, meas: Measurements, feedback: Feedback) -> tuple[bool, bool]:
        cfg = self._config
        if feedback.force_comp_n is None:
            self.open_loop = True
        r_measured = meas.joints.r_mm if meas.joints is not None else None
        if not self.open_loop and self._r_release is None and feedback.force_comp_n is not None \
                and feedback.force_comp_n < cfg.force_contact_n:
            self._r_release = self._r_spec.clamp(self._r_cmd + cfg.release_clearance_mm)
        if self._r_release is not None and self._r_cmd >= self._r_release and r_measured is not None \
                and r_measured >= self._r_release - ARRIVE_TOL_MM:
            return True, False
        if (self.open_loop and self._r_cmd >= self._r_goal and r_measured is not None
                and r_measured >= self._r_goal - ARRIVE_TOL_MM):
            return True, False
        if t_s - self._t_start_s > cfg.retract_timeout_s:
            return False, True
        limit = self._r_release if self._r_release is not None else self._r_spec.max
        self._r_cmd = min(limit, self._r_cmd + cfg.retract_speed_mm_s * dt_s)
        if not self.open_loop and self._r_cmd >= self._r_spec.max and r_measured is not None \
                and r_measured >= self._r_spec.max - ARRIVE_TOL_MM:
            return True, False  # fully retracted: nothing more to do
        return False, False
