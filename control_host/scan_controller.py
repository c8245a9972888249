"""The scan controller of Fig. 11: approach, settle, sweep and lift off along one plan at one Z.

Per cycle (docs/control.md): θ advances along the plan at the sweep speed (linear interpolation
between planned poses, so any loop rate works); r = planned r − correction, the correction a PI on
(F_ref − F_r) with anti-windup, bounded and rate-limited (a positive correction pushes into the
tissue: pushing is decreasing r); ψ = the planned ψ turned, as the correction presses, to keep the
probe along the arc's normal through the contact point (:meth:`PlanTrack.pressed`), less the cable
offset seen by the AHRS (ψ_ahrs − ψ_encoder, low-pass filtered and bounded), which makes the true
roll follow it. Before the
sweep the probe approaches from the stand-off at a limited speed until F_r ≥ F_ref and settles;
after it, it lifts off. A safety trip is the runner's business: it retracts from
:meth:`ScanController.retract_from`.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field

from control_host.config import ControlConfig
from control_host.cycle import (
    ARRIVE_TOL_MM,
    MAX_STEP_DT_S,
    MAX_STEP_PERIODS,
    Command,
    ControlPhase,
    PhasedController,
    RetractFrom,
    clamp,
)
from control_host.gravity import Feedback
from control_host.plan_track import PlanTrack
from control_host.rig_io import Measurements
from control_host.safety import FaultCode
from shared_schema.messages import JointPose
from shared_schema.robot import Robot

THETA_ARRIVE_TOL_DEG = 0.3        # measured θ this close to the sweep end ends the sweep
SWEEP_END_WAIT_S = 0.5            # … or this long after the command reached the end
GAIN_SCALE_LIMITS = (1.0, 3.0)
"""The PI gains are scaled within these factors by the stiffness the approach measured (Eq. 20) against the
one they were tuned on: raised on softer tissue (2.5× at 0.27 N/mm, the softest of the paper's Table 2),
never lowered. Lowered on stiff tissue they would follow a changing surface worse: on the unit-test plant
at 0.9 N/mm, 0.77× gains gave a force SD of 0.031 N against 0.025 N with the tuned ones."""
MAX_OBLIQUE_DEG = 60.0
"""The depth carried along the sweep (:meth:`ScanController._carry_depth`) takes the probe's angle to the ray as
at most this: a plan never tilts the probe so far (ψ's stroke is ±30°), a bad one must not blow the factor up."""
MIN_STIFFNESS_SAMPLES = 10        # approach cycles in contact the stiffness is fitted on, at least
MIN_STIFFNESS_SPAN_MM = 1.0       # … over at least this much of the push


@dataclass
class SweepStats:
    """Samples over the sweep: F_r (N), ψ tracking error ψ_ahrs − ψ aimed at (θ measured) (deg), θ (deg).

    ``n_steps``: planned poses the commanded θ has reached (all of them for a full sweep);
    ``n_cycles``: control cycles spent sweeping.
    """

    force_n: list[float] = field(default_factory=list)
    psi_error_deg: list[float] = field(default_factory=list)
    theta_first_deg: float | None = None
    theta_last_deg: float | None = None
    n_steps: int = 0
    n_cycles: int = 0


class ScanController(PhasedController):
    """Approach, settle, sweep and lift off along ``track`` at ``z_mm`` (mm), holding ``force_ref_n``
    (N), sweeping at ``theta_speed_deg_s`` (deg/s), starting ``standoff_mm`` (mm) above the first pose."""

    def __init__(self, track: PlanTrack, z_mm: float, config: ControlConfig, robot: Robot, force_ref_n: float,
                 theta_speed_deg_s: float, standoff_mm: float) -> None:
        super().__init__()
        self._cfg = config
        self._robot = robot
        self._track = track
        self._z_mm = z_mm
        self._force_ref_n = force_ref_n
        self._speed = theta_speed_deg_s
        self._theta_accel = robot.joint("theta").max_accel
        self._standoff = standoff_mm
        self._theta = self._track.theta_start_deg
        self._theta_v = 0.0
        self._corr: float | None = None
        self._corr_start = 0.0
        self._integ = 0.0
        self._psi_off = 0.0
        self._gain_scale = 1.0
        self._pressed: list[tuple[float, float]] = []   # (correction mm, F_r N) in the approach, in contact
        self.stiffness_n_per_mm: float | None = None
        """The stiffness the approach measured (Eq. 20 on the push from first contact to F_ref), N/mm."""
        self._last_t: float | None = None
        self._in_band_since: float | None = None
        self._end_reached_t: float | None = None
        self._last_pose: JointPose | None = None
        self.stats = SweepStats()

    # -- state
    @property
    def force_ref_n(self) -> float:
        """F_ref, N."""
        return self._force_ref_n

    def planned_at(self, theta_deg: float) -> JointPose:
        """The planned pose at ``theta_deg`` (deg; no corrections)."""
        r, psi = self._track.at(theta_deg)
        return JointPose(z_mm=self._z_mm, theta_deg=theta_deg, r_mm=r, psi_deg=psi)

    def standoff_pose(self) -> JointPose:
        """The first planned pose lifted by the stand-off along r (where the approach starts)."""
        p = self.planned_at(self._track.theta_start_deg)
        return JointPose(z_mm=p.z_mm, theta_deg=p.theta_deg, r_mm=p.r_mm + self._standoff, psi_deg=p.psi_deg)

    def progress(self) -> float:
        """Fraction of the θ range swept, 0..1."""
        span = abs(self._track.theta_end_deg - self._track.theta_start_deg)
        return 1.0 if span == 0 else clamp(abs(self._theta - self._track.theta_start_deg) / span, 0.0, 1.0)

    def retract_from(self) -> RetractFrom:
        """A safety retract holds θ where the sweep is and goes back to the stand-off above its plan."""
        planned = self.planned_at(self._theta)
        return RetractFrom(hold=self._last_pose or self.standoff_pose(), r_goal_mm=planned.r_mm + self._standoff,
                           planned=planned, progress=self.progress())

    # -- control
    def _update_psi_offset(self, dt_s: float, meas: Measurements, fb: Feedback) -> None:
        # The AHRS sees the roll frame; the encoder sees the motor. Their difference is the cable
        # offset; comparing AHRS to encoder (not to the plan) keeps servo lag out of the estimate.
        # Both at the AHRS sample's instant: the encoders' positions are about a cycle older than it.
        if fb.psi_ahrs_deg is None or fb.joints_at_ahrs is None:
            return
        err = fb.psi_ahrs_deg - fb.joints_at_ahrs.psi_deg
        gain = min(1.0, dt_s / self._cfg.psi_correction_time_constant_s)
        lim = self._cfg.psi_correction_limit_deg
        self._psi_off = clamp(self._psi_off + gain * (err - self._psi_off), -lim, lim)

    def _force_pi(self, dt_s: float, force_n: float | None) -> None:
        assert self._corr is not None
        if force_n is None:
            return  # hold: the supervisor retracts on a stale F/T stream
        cfg = self._cfg
        err = self._force_ref_n - force_n
        kp, ki = self._gains()
        u = kp * err + self._integ + ki * err * dt_s
        lim = cfg.force_correction_limit_mm
        step_max = cfg.force_correction_rate_mm_s * dt_s
        new = self._corr + clamp(clamp(u, -lim, lim) - self._corr, -step_max, step_max)
        if new == u:
            self._integ += ki * err * dt_s
        else:
            self._integ = new - kp * err  # back-calculation anti-windup
        self._corr = new

    def _along_r_per_normal_mm(self, theta_deg: float) -> float:
        """How far along r (mm) the probe goes to press the skin 1 mm along its normal at ``theta_deg``: 1/cos ψ,
        ψ the plan's angle between the probe axis (along the arc's normal) and the ray at θ."""
        _, psi = self._track.at(theta_deg)
        return 1.0 / math.cos(math.radians(min(abs(psi), MAX_OBLIQUE_DEG)))

    def _carry_depth(self, theta_before_deg: float) -> None:
        """Feed-forward of the sweep's geometry: the correction (and the PI's integral with it) is rescaled
        as θ moves so that the depth along the normal, which the force depends on, stays what it was.

        The force loop presses along r, and the skin's normal turns against the ray by the plan's ψ (up to
        ±30° across a thigh): the same normal depth takes 1/cos ψ as much along r, 13 % more at 28° than at
        the top. Left to the PI, that change is a ramp it follows a step behind, by the ramp's rate over
        Ki: on a soft, fat-rich thigh (subject 1000, 0.33 N/mm, 7.7–8.6 mm pressed) the force ran from
        2.55 N to 2.46 N over the sweep (docs/control.md). The PI's own step each cycle is rate-limited from
        the carried correction; the carried one stays within ±``force_correction_limit_mm``."""
        assert self._corr is not None
        ratio = self._along_r_per_normal_mm(self._theta) / self._along_r_per_normal_mm(theta_before_deg)
        lim = self._cfg.force_correction_limit_mm
        self._corr = clamp(self._corr * ratio, -lim, lim)
        self._integ *= ratio

    def _advance_theta(self, dt_s: float) -> None:
        remaining = abs(self._track.theta_end_deg - self._theta)
        v_brake = math.sqrt(2.0 * self._theta_accel * remaining)
        self._theta_v = min(self._speed, self._theta_v + self._theta_accel * dt_s, v_brake)
        step = min(remaining, self._theta_v * dt_s)
        self._theta += self._track.direction * step
        if remaining - step <= 1e-9:
            self._theta = self._track.theta_end_deg

    def step(self, t_s: float, meas: Measurements, feedback: Feedback) -> Command:
        """One control cycle at loop time ``t_s`` (s) → the set-point to send."""
        cfg = self._cfg
        dt = cfg.period_s if self._last_t is None else clamp(t_s - self._last_t, 0.0, MAX_STEP_DT_S)
        first = self._last_t is None
        self._last_t = t_s
        planned = self.planned_at(self._theta)
        if self._corr is None:
            r_now = meas.joints.r_mm if meas.joints is not None else planned.r_mm + self._standoff
            self._corr = self._corr_start = planned.r_mm - r_now
        if first:
            self._phase_t = t_s
        self._update_psi_offset(dt, meas, feedback)
        force = feedback.force_comp_n
        # toward the skin or along it: after a stall, do not jump (a CSP step is a jerk to the drive)
        dt = min(dt, MAX_STEP_PERIODS * cfg.period_s)

        if self._phase is ControlPhase.APPROACH:
            self._approach(t_s, dt, force)
        elif self._phase is ControlPhase.SETTLE:
            self._force_pi(dt, force)
            self._settle(t_s, force)
        elif self._phase is ControlPhase.SWEEP:
            theta_before = self._theta
            self._advance_theta(dt)
            self._carry_depth(theta_before)
            planned = self.planned_at(self._theta)
            self._force_pi(dt, force)
            self._record(meas, feedback)
            self._check_sweep_end(t_s, meas)
        elif self._phase is ControlPhase.LIFT_OFF:
            self._corr -= cfg.retract_speed_mm_s * dt
            r_goal = min(self._robot.joint("r").max, planned.r_mm + self._standoff)
            if planned.r_mm - self._corr >= r_goal:
                self._corr = planned.r_mm - r_goal
                if meas.joints is not None and meas.joints.r_mm >= r_goal - ARRIVE_TOL_MM:
                    self._phase = ControlPhase.DONE
        r_cmd, psi_aim = self._track.pressed(self._theta, self._corr)
        # the turn while pressed and the cable offset never take ψ past its stroke: at the stroke's end the
        # probe stays that much off the normal (the plan itself is checked inside the limits)
        psi_cmd = self._robot.joint("psi").clamp(psi_aim - self._psi_off)
        pose = JointPose(z_mm=self._z_mm, theta_deg=self._theta, r_mm=r_cmd, psi_deg=psi_cmd)
        self._last_pose = pose
        return Command(pose, planned, self._phase, self._corr, self._psi_off, self.progress(),
                       done=self._phase is ControlPhase.DONE)

    def _approach(self, t_s: float, dt_s: float, force: float | None) -> None:
        assert self._corr is not None
        cfg = self._cfg
        if force is None:
            return
        if force >= self._force_ref_n:
            self._schedule_gains()
            # bumpless hand-over to the PI: the integrator takes the correction reached
            self._integ = self._corr - self._gains()[0] * (self._force_ref_n - force)
            self._enter(ControlPhase.SETTLE, t_s)
            self._in_band_since = None
            return
        if force >= cfg.force_contact_n:
            self._pressed.append((self._corr, force))
        speed = cfg.approach_speed_mm_s if force < cfg.force_contact_n else cfg.approach_contact_speed_mm_s
        self._corr += speed * dt_s
        travelled = self._corr - self._corr_start
        if travelled > self._standoff + cfg.approach_max_travel_mm or self._corr > cfg.force_correction_limit_mm:
            self._fail(t_s, FaultCode.NO_CONTACT,
                       f"no contact after {travelled:.1f} mm of approach (F_r {force:.2f} N): "
                       "is the thigh where the arcs say?")

    def _schedule_gains(self) -> None:
        """Scale the PI gains by the stiffness the approach measured (Eq. 20: the slope of F_r against the
        push from first contact to F_ref, by least squares), so the loop's gain in N per N is the one the
        gains were tuned for (``force_gain_ref_stiffness_n_per_mm``; 0: fixed gains). Too few points or
        too short a push keep the gains as they are."""
        ref = self._cfg.force_gain_ref_stiffness_n_per_mm
        if ref <= 0.0 or len(self._pressed) < MIN_STIFFNESS_SAMPLES:
            return
        corr = [c for c, _ in self._pressed]
        if max(corr) - min(corr) < MIN_STIFFNESS_SPAN_MM:
            return
        k = statistics.linear_regression(corr, [f for _, f in self._pressed]).slope
        if not (math.isfinite(k) and k > 0.0):
            return
        self.stiffness_n_per_mm = k
        self._gain_scale = clamp(ref / k, *GAIN_SCALE_LIMITS)

    def _gains(self) -> tuple[float, float]:
        """(Kp mm/N, Ki mm/(N·s)) as the loop runs them: the config's, scaled by the measured stiffness."""
        return (self._cfg.force_kp_mm_per_n * self._gain_scale, self._cfg.force_ki_mm_per_n_s * self._gain_scale)

    @property
    def gain_scale(self) -> float:
        """The factor the PI gains run with (1 until the approach measured the stiffness)."""
        return self._gain_scale

    def _settle(self, t_s: float, force: float | None) -> None:
        cfg = self._cfg
        if force is not None and abs(force - self._force_ref_n) <= cfg.settle_tolerance_n:
            if self._in_band_since is None:
                self._in_band_since = t_s
            if t_s - self._in_band_since >= cfg.settle_s:
                self._enter(ControlPhase.SWEEP, t_s)
                return
        else:
            self._in_band_since = None
        if t_s - self._phase_t > cfg.settle_timeout_s:
            self._fail(t_s, FaultCode.SETTLE_TIMEOUT,
                       f"force did not settle within {cfg.settle_tolerance_n} N of F_ref in {cfg.settle_timeout_s} s")

    def _record(self, meas: Measurements, fb: Feedback) -> None:
        st = self.stats
        st.n_cycles += 1
        st.n_steps = self._track.poses_reached(self._theta)
        if fb.force_comp_n is not None:
            st.force_n.append(fb.force_comp_n)
        if meas.joints is not None:
            if st.theta_first_deg is None:
                st.theta_first_deg = meas.joints.theta_deg
            st.theta_last_deg = meas.joints.theta_deg
            if fb.psi_ahrs_deg is not None and fb.joints_at_ahrs is not None and self._corr is not None:
                # against the ψ the loop aims at there (θ at the AHRS sample): the plan's, turned for the depth pressed
                _, psi_aim = self._track.pressed(fb.joints_at_ahrs.theta_deg, self._corr)
                st.psi_error_deg.append(fb.psi_ahrs_deg - psi_aim)

    def _check_sweep_end(self, t_s: float, meas: Measurements) -> None:
        if self._theta != self._track.theta_end_deg:
            return
        if self._end_reached_t is None:
            self._end_reached_t = t_s
        arrived = meas.joints is not None and abs(meas.joints.theta_deg - self._theta) <= THETA_ARRIVE_TOL_DEG
        if arrived or t_s - self._end_reached_t >= SWEEP_END_WAIT_S:
            self._enter(ControlPhase.LIFT_OFF, t_s)
