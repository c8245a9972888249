"""The control loop of Fig. 11: one cycle as a step, and the clock-paced cycle runner.

Per cycle (DESIGN §5): θ advances along the plan at ``theta_speed_deg_s`` (linear
interpolation between planned poses, so any loop rate works); r = planned r − correction,
the correction a PI on (F_ref − F_r) with anti-windup, bounded and rate-limited (a positive
correction pushes into the tissue: pushing is decreasing r); ψ = planned ψ − the cable
offset seen by the AHRS (ψ_ahrs − ψ_encoder, low-pass filtered and bounded), which makes the
true roll follow the plan. Before the sweep the probe approaches from the stand-off at a
limited speed until F_r ≥ F_ref and settles; after it, it lifts off. A safety trip switches
any controller to a retract (:class:`Retractor`).

The runner (:func:`run_cycles`) waits only on the clock; everything it calls must not block
(``RigIO.read``/``command_csp`` and the per-cycle callback).
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from control_host.clock import Clock
from control_host.config import ControlConfig
from control_host.gravity import Feedback, GravityModel, derive_feedback
from control_host.rig_io import Measurements, RigIO
from control_host.safety import ExternalSignals, FaultCode, SafetyAction, SafetySupervisor, Verdict
from shared_schema.errors import DeviceError, PlanningError
from shared_schema.messages import JointPose, ScanPhase
from shared_schema.robot import Robot

log = logging.getLogger(__name__)

MAX_STEP_DT_S = 0.1               # a longer gap (a stall) is integrated as this long, s (retract)
MAX_STEP_PERIODS = 2.0            # θ, the approach and the PI advance at most this many periods per cycle
ARRIVE_TOL_MM = 0.5               # measured r this close to a retract goal counts as arrived
THETA_ARRIVE_TOL_DEG = 0.3        # measured θ this close to the sweep end ends the sweep
SWEEP_END_WAIT_S = 0.5            # … or this long after the command reached the end


# --------------------------------------------------------------------------- plans


class PlannedPose(Protocol):
    """One planned pose as the planner gives it (θ deg, r mm, ψ deg)."""

    @property
    def theta_deg(self) -> float: ...
    @property
    def r_mm(self) -> float: ...
    @property
    def psi_deg(self) -> float: ...


class PlanLike(Protocol):
    """What the loop needs of a plan: its poses in sweep order."""

    @property
    def poses(self) -> Sequence[PlannedPose]: ...


@dataclass(frozen=True)
class PlanTrack:
    """A plan as arrays, interpolated linearly in θ (deg) for r (mm) and ψ (deg)."""

    theta_deg: np.ndarray
    r_mm: np.ndarray
    psi_deg: np.ndarray

    @staticmethod
    def from_plan(plan: PlanLike) -> PlanTrack:
        """Check the poses run strictly one way in θ and keep them as arrays."""
        poses = list(plan.poses)
        if not poses:
            raise PlanningError("the plan has no poses")
        theta = np.array([p.theta_deg for p in poses], dtype=np.float64)
        r = np.array([p.r_mm for p in poses], dtype=np.float64)
        psi = np.array([p.psi_deg for p in poses], dtype=np.float64)
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(r)) and np.all(np.isfinite(psi))):
            raise PlanningError("the plan has non-finite poses")
        if len(poses) > 1:
            d = np.diff(theta)
            if not (np.all(d > 0) or np.all(d < 0)):
                raise PlanningError("the plan's θ must run strictly one way")
        return PlanTrack(theta, r, psi)

    @property
    def theta_start_deg(self) -> float:
        """θ of the first pose, deg."""
        return float(self.theta_deg[0])

    @property
    def theta_end_deg(self) -> float:
        """θ of the last pose, deg."""
        return float(self.theta_deg[-1])

    @property
    def direction(self) -> float:
        """+1 if θ increases along the sweep, −1 if it decreases."""
        return 1.0 if self.theta_end_deg >= self.theta_start_deg else -1.0

    def poses_reached(self, theta_deg: float) -> int:
        """How many planned poses lie between the start and ``theta_deg`` along the sweep (inclusive)."""
        along = (self.theta_deg - self.theta_start_deg) * self.direction
        return int(np.count_nonzero(along <= (theta_deg - self.theta_start_deg) * self.direction + 1e-9))

    def at(self, theta_deg: float) -> tuple[float, float]:
        """(r mm, ψ deg) of the plan at ``theta_deg`` (clamped to the plan's θ range)."""
        if len(self.theta_deg) == 1:
            return float(self.r_mm[0]), float(self.psi_deg[0])
        if self.direction > 0:
            xs, rs, ps = self.theta_deg, self.r_mm, self.psi_deg
        else:
            xs, rs, ps = self.theta_deg[::-1], self.r_mm[::-1], self.psi_deg[::-1]
        return float(np.interp(theta_deg, xs, rs)), float(np.interp(theta_deg, xs, ps))


# --------------------------------------------------------------------------- timing


@dataclass(frozen=True)
class LoopStats:
    """Loop timing summary (periods between wakes; overruns = woke after the next deadline)."""

    rate_hz: float
    n_cycles: int
    period_mean_ms: float
    period_p99_ms: float
    period_max_ms: float
    late_p99_ms: float
    overruns: int


class LoopTimer:
    """Absolute deadlines t0 + k·T; measures period, lateness and overruns (skipping missed slots)."""

    def __init__(self, period_s: float) -> None:
        self._period_s = period_s
        self._t0 = 0.0
        self._k = 0
        self._last_wake: float | None = None
        self._periods: list[float] = []
        self._late: list[float] = []
        self._overruns = 0
        self._cycles = 0

    @property
    def period_s(self) -> float:
        """Nominal period, s."""
        return self._period_s

    @property
    def overruns(self) -> int:
        """Cycles that woke after the following deadline."""
        return self._overruns

    @property
    def last_period_s(self) -> float:
        """The most recent measured period, s (nominal before the second cycle)."""
        return self._periods[-1] if self._periods else self._period_s

    def start(self, t_s: float) -> None:
        """Begin a run of cycles at ``t_s`` (s); statistics carry over between runs."""
        self._t0 = t_s
        self._k = 0
        self._last_wake = None

    @property
    def deadline_s(self) -> float:
        """The current cycle's deadline, s."""
        return self._t0 + self._k * self._period_s

    def wake(self, t_s: float) -> None:
        """Record a wake at ``t_s`` for the current deadline."""
        late = t_s - self.deadline_s
        self._late.append(late)
        if late > self._period_s:
            self._overruns += 1
            self._k = math.floor((t_s - self._t0) / self._period_s)  # skip missed slots
        if self._last_wake is not None:
            self._periods.append(t_s - self._last_wake)
        self._last_wake = t_s
        self._cycles += 1

    def advance(self) -> float:
        """Move to the next deadline and return it, s."""
        self._k += 1
        return self.deadline_s

    def stats(self) -> LoopStats:
        """The summary so far."""
        periods = np.array(self._periods) if self._periods else np.array([self._period_s])
        late = np.array(self._late) if self._late else np.array([0.0])
        return LoopStats(rate_hz=1.0 / self._period_s, n_cycles=self._cycles,
                         period_mean_ms=float(np.mean(periods) * 1e3),
                         period_p99_ms=float(np.percentile(periods, 99) * 1e3),
                         period_max_ms=float(np.max(periods) * 1e3),
                         late_p99_ms=float(np.percentile(late, 99) * 1e3), overruns=self._overruns)


# --------------------------------------------------------------------------- commands


class ControlPhase(enum.IntEnum):
    """Where a controller is within its motion."""

    APPROACH = 1
    SETTLE = 2
    SWEEP = 3
    PUSH = 4        # stiffness routine
    HOLD = 5        # stiffness routine
    LIFT_OFF = 6
    RETRACT = 7     # safety retract
    DONE = 8


SCAN_PHASE_OF: dict[ControlPhase, ScanPhase] = {
    ControlPhase.APPROACH: ScanPhase.APPROACH, ControlPhase.SETTLE: ScanPhase.APPROACH,
    ControlPhase.SWEEP: ScanPhase.SWEEP, ControlPhase.PUSH: ScanPhase.SWEEP,
    ControlPhase.HOLD: ScanPhase.SWEEP, ControlPhase.LIFT_OFF: ScanPhase.LIFT_OFF,
    ControlPhase.RETRACT: ScanPhase.RETRACTING, ControlPhase.DONE: ScanPhase.LIFT_OFF,
}
"""The wire phase (ScanStatus/ControlState) of each controller phase."""


@dataclass(frozen=True)
class Failure:
    """Why a controller gave up (it then lifts off by itself)."""

    code: FaultCode
    reason: str


@dataclass(frozen=True)
class Command:
    """One cycle's output: the set-point to send, and where the controller is."""

    pose: JointPose
    planned: JointPose | None
    phase: ControlPhase
    correction_mm: float = 0.0
    psi_correction_deg: float = 0.0
    progress: float = 0.0            # 0..1 within this controller's motion
    done: bool = False
    quick_stop: bool = False         # retract timed out: stop the drives


class CycleController(Protocol):
    """What :func:`run_cycles` drives."""

    @property
    def phase(self) -> ControlPhase: ...

    @property
    def failure(self) -> Failure | None: ...

    def step(self, t_s: float, meas: Measurements, feedback: Feedback) -> Command:
        """One cycle at loop time ``t_s`` (s)."""
        ...

    def begin_retract(self, t_s: float, open_loop: bool) -> None:
        """Stop advancing and retract r (closed-loop on F_r, or open-loop to the stand-off)."""
        ...


def _clamp(value: float, lo: float, hi: float) -> float:
    return min(hi, max(lo, value))


class Retractor:
    """Safety retract of r at the retract speed, with the other joints held.

    Closed-loop: until F_r < ``force_contact_n``, then on by ``release_clearance_mm`` more — the
    measured force of a moving probe reads low (tissue damping), so stopping right at the
    threshold can leave it resting on the skin. Open-loop (no force reading, or it is lost on the
    way): until r reaches ``r_goal_mm`` (the stand-off) as measured. After ``retract_timeout_s``
    it asks for a quick stop.
    """

    def __init__(self, config: ControlConfig, robot: Robot, t_s: float, hold: JointPose,
                 r_goal_mm: float, open_loop: bool) -> None:
        self._config = config
        self._r_spec = robot.joint("r")
        self._t_start_s = t_s
        self._hold = hold
        self._r_cmd = self._r_spec.clamp(hold.r_mm)
        self._r_goal = self._r_spec.clamp(r_goal_mm)
        self._r_release: float | None = None   # where the force first read released (+ clearance)
        self.open_loop = open_loop

    def step(self, t_s: float, dt_s: float, meas: Measurements, feedback: Feedback) -> tuple[JointPose, bool, bool]:
        """(set-point, finished, timed out) for this cycle."""
        cfg = self._config
        if feedback.force_comp_n is None:
            self.open_loop = True
        r_measured = meas.joints.r_mm if meas.joints is not None else None
        if not self.open_loop and self._r_release is None and feedback.force_comp_n is not None \
                and feedback.force_comp_n < cfg.force_contact_n:
            self._r_release = self._r_spec.clamp(self._r_cmd + cfg.release_clearance_mm)
        if self._r_release is not None and self._r_cmd >= self._r_release and r_measured is not None \
                and r_measured >= self._r_release - ARRIVE_TOL_MM:
            return self._pose(), True, False
        if (self.open_loop and self._r_cmd >= self._r_goal and r_measured is not None
                and r_measured >= self._r_goal - ARRIVE_TOL_MM):
            return self._pose(), True, False
        if t_s - self._t_start_s > cfg.retract_timeout_s:
            return self._pose(), False, True
        limit = self._r_release if self._r_release is not None else self._r_spec.max
        self._r_cmd = min(limit, self._r_cmd + cfg.retract_speed_mm_s * dt_s)
        if not self.open_loop and self._r_cmd >= self._r_spec.max and r_measured is not None \
                and r_measured >= self._r_spec.max - ARRIVE_TOL_MM:
            return self._pose(), True, False  # fully retracted: nothing more to do
        return self._pose(), False, False

    def _pose(self) -> JointPose:
        return JointPose(z_mm=self._hold.z_mm, theta_deg=self._hold.theta_deg, r_mm=self._r_cmd,
                         psi_deg=self._hold.psi_deg)


@dataclass
class SweepStats:
    """Samples over the sweep: F_r (N), ψ tracking error ψ_ahrs − ψ_plan(θ measured) (deg), θ (deg).

    ``n_steps``: planned poses the commanded θ has reached (all of them for a full sweep);
    ``n_cycles``: control cycles spent sweeping.
    """

    force_n: list[float] = field(default_factory=list)
    psi_error_deg: list[float] = field(default_factory=list)
    theta_first_deg: float | None = None
    theta_last_deg: float | None = None
    n_steps: int = 0
    n_cycles: int = 0


# --------------------------------------------------------------------------- the scan controller


class ScanController:
    """Approach, settle, sweep and lift off along one plan at one Z (see the module docstring)."""

    def __init__(self, plan: PlanLike, z_mm: float, config: ControlConfig, robot: Robot,
                 force_ref_n: float | None = None, theta_speed_deg_s: float | None = None,
                 standoff_mm: float | None = None) -> None:
        self._cfg = config
        self._robot = robot
        self._track = PlanTrack.from_plan(plan)
        self._z_mm = z_mm
        self._force_ref_n = config.force_ref_n if force_ref_n is None else force_ref_n
        self._speed = config.theta_speed_deg_s if theta_speed_deg_s is None else theta_speed_deg_s
        self._theta_accel = robot.joint("theta").max_accel
        self._standoff = config.standoff_mm if standoff_mm is None else standoff_mm
        self._phase = ControlPhase.APPROACH
        self._theta = self._track.theta_start_deg
        self._theta_v = 0.0
        self._corr: float | None = None
        self._corr_start = 0.0
        self._integ = 0.0
        self._psi_off = 0.0
        self._last_t: float | None = None
        self._phase_t = 0.0
        self._in_band_since: float | None = None
        self._end_reached_t: float | None = None
        self._retractor: Retractor | None = None
        self._failure: Failure | None = None
        self._last_pose: JointPose | None = None
        self.stats = SweepStats()

    # -- state
    @property
    def phase(self) -> ControlPhase:
        """The current phase."""
        return self._phase

    @property
    def failure(self) -> Failure | None:
        """Why the controller gave up (no contact, no settle), if it did."""
        return self._failure

    @property
    def force_ref_n(self) -> float:
        """F_ref, N."""
        return self._force_ref_n

    def planned_at(self, theta_deg: float) -> JointPose:
        """The planned pose at ``theta_deg`` (no corrections)."""
        r, psi = self._track.at(theta_deg)
        return JointPose(z_mm=self._z_mm, theta_deg=theta_deg, r_mm=r, psi_deg=psi)

    def first_planned(self) -> JointPose:
        """The first planned pose (where the sweep starts)."""
        return self.planned_at(self._track.theta_start_deg)

    def standoff_pose(self) -> JointPose:
        """The first planned pose lifted by the stand-off along r (where the approach starts)."""
        p = self.planned_at(self._track.theta_start_deg)
        return JointPose(z_mm=p.z_mm, theta_deg=p.theta_deg, r_mm=p.r_mm + self._standoff, psi_deg=p.psi_deg)

    def progress(self) -> float:
        """Fraction of the θ range swept, 0..1."""
        span = abs(self._track.theta_end_deg - self._track.theta_start_deg)
        return 1.0 if span == 0 else _clamp(abs(self._theta - self._track.theta_start_deg) / span, 0.0, 1.0)

    # -- control
    def begin_retract(self, t_s: float, open_loop: bool) -> None:
        """Safety retract from wherever the controller is (idempotent; may switch to open-loop)."""
        if self._retractor is not None:
            self._retractor.open_loop = self._retractor.open_loop or open_loop
            return
        hold = self._last_pose or self.standoff_pose()
        planned = self.planned_at(self._theta)
        self._retractor = Retractor(self._cfg, self._robot, t_s, hold, planned.r_mm + self._standoff, open_loop)
        self._phase = ControlPhase.RETRACT

    def _fail(self, t_s: float, code: FaultCode, reason: str) -> None:
        self._failure = Failure(code, reason)
        self._enter(ControlPhase.LIFT_OFF, t_s)

    def _enter(self, phase: ControlPhase, t_s: float) -> None:
        self._phase = phase
        self._phase_t = t_s

    def _update_psi_offset(self, dt_s: float, meas: Measurements, fb: Feedback) -> None:
        # The AHRS sees the roll frame; the encoder sees the motor. Their difference is the cable
        # offset; comparing AHRS to encoder (not to the plan) keeps servo lag out of the estimate.
        if fb.psi_ahrs_deg is None or meas.joints is None:
            return
        err = fb.psi_ahrs_deg - meas.joints.psi_deg
        gain = min(1.0, dt_s / self._cfg.psi_correction_time_constant_s)
        lim = self._cfg.psi_correction_limit_deg
        self._psi_off = _clamp(self._psi_off + gain * (err - self._psi_off), -lim, lim)

    def _force_pi(self, dt_s: float, force_n: float | None) -> None:
        assert self._corr is not None
        if force_n is None:
            return  # hold: the supervisor retracts on a stale F/T stream
        cfg = self._cfg
        err = self._force_ref_n - force_n
        u = cfg.force_kp_mm_per_n * err + self._integ + cfg.force_ki_mm_per_n_s * err * dt_s
        lim = cfg.force_correction_limit_mm
        step_max = cfg.force_correction_rate_mm_s * dt_s
        new = self._corr + _clamp(_clamp(u, -lim, lim) - self._corr, -step_max, step_max)
        if new == u:
            self._integ += cfg.force_ki_mm_per_n_s * err * dt_s
        else:
            self._integ = new - cfg.force_kp_mm_per_n * err  # back-calculation anti-windup
        self._corr = new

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
        dt = cfg.period_s if self._last_t is None else _clamp(t_s - self._last_t, 0.0, MAX_STEP_DT_S)
        first = self._last_t is None
        self._last_t = t_s
        planned = self.planned_at(self._theta)
        if self._corr is None:
            r_now = meas.joints.r_mm if meas.joints is not None else planned.r_mm + self._standoff
            self._corr = self._corr_start = planned.r_mm - r_now
            self._phase_t = t_s
        if first:
            self._phase_t = t_s
        self._update_psi_offset(dt, meas, feedback)
        force = feedback.force_comp_n

        if self._retractor is not None:  # moving away from the skin: catch up after a stall
            pose, finished, timed_out = self._retractor.step(t_s, dt, meas, feedback)
            if finished:
                self._phase = ControlPhase.DONE
            self._last_pose = pose
            return Command(pose, planned, ControlPhase.RETRACT, self._corr, self._psi_off, self.progress(),
                           done=finished, quick_stop=timed_out)
        # toward the skin or along it: after a stall, do not jump (a CSP step is a jerk to the drive)
        dt = min(dt, MAX_STEP_PERIODS * cfg.period_s)

        if self._phase is ControlPhase.APPROACH:
            self._approach(t_s, dt, force)
        elif self._phase is ControlPhase.SETTLE:
            self._force_pi(dt, force)
            self._settle(t_s, force)
        elif self._phase is ControlPhase.SWEEP:
            self._advance_theta(dt)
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
        pose = JointPose(z_mm=self._z_mm, theta_deg=self._theta, r_mm=planned.r_mm - self._corr,
                         psi_deg=planned.psi_deg - self._psi_off)
        self._last_pose = pose
        return Command(pose, planned, self._phase, self._corr, self._psi_off, self.progress(),
                       done=self._phase is ControlPhase.DONE)

    def _approach(self, t_s: float, dt_s: float, force: float | None) -> None:
        assert self._corr is not None
        cfg = self._cfg
        if force is None:
            return
        if force >= self._force_ref_n:
            # bumpless hand-over to the PI: the integrator takes the correction reached
            self._integ = self._corr - cfg.force_kp_mm_per_n * (self._force_ref_n - force)
            self._enter(ControlPhase.SETTLE, t_s)
            self._in_band_since = None
            return
        speed = cfg.approach_speed_mm_s if force < cfg.force_contact_n else cfg.approach_contact_speed_mm_s
        self._corr += speed * dt_s
        travelled = self._corr - self._corr_start
        if travelled > self._standoff + cfg.approach_max_travel_mm or self._corr > cfg.force_correction_limit_mm:
            self._fail(t_s, FaultCode.NO_CONTACT,
                       f"no contact after {travelled:.1f} mm of approach (F_r {force:.2f} N): "
                       "is the thigh where the arcs say?")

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
            if fb.psi_ahrs_deg is not None:
                _, psi_plan = self._track.at(meas.joints.theta_deg)
                st.psi_error_deg.append(fb.psi_ahrs_deg - psi_plan)

    def _check_sweep_end(self, t_s: float, meas: Measurements) -> None:
        if self._theta != self._track.theta_end_deg:
            return
        if self._end_reached_t is None:
            self._end_reached_t = t_s
        arrived = meas.joints is not None and abs(meas.joints.theta_deg - self._theta) <= THETA_ARRIVE_TOL_DEG
        if arrived or t_s - self._end_reached_t >= SWEEP_END_WAIT_S:
            self._enter(ControlPhase.LIFT_OFF, t_s)


# --------------------------------------------------------------------------- the runner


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


def run_cycles(rig: RigIO, clock: Clock, config: ControlConfig, supervisor: SafetySupervisor,
               signals: ExternalSignals, gravity: GravityModel, controller: CycleController,
               timer: LoopTimer, on_cycle: Callable[[CycleReport], None] | None = None,
               require_imaging: bool = True, first_cycle: int = 0) -> CycleEnd:
    """Run ``controller`` in CSP at the loop rate until it is done, retracted or stopped.

    Every cycle: read → derive F_r, ψ_ahrs → supervisor → controller step → command check
    (a set-point outside the limits is never sent) → send. Waits only on ``clock``.
    """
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
        fb = derive_feedback(meas, gravity, config.ft_axis, config.ft_axis_sign, config.ft_stale_s,
                             config.ahrs_stale_s)
        verdict = supervisor.check(t, meas, fb, signals.snapshot(), require_imaging=require_imaging)
        if verdict.action is SafetyAction.QUICK_STOP:
            rig.quick_stop()
            return CycleEnd(False, verdict, controller.failure, True)
        if verdict.tripped:
            controller.begin_retract(t, verdict.action is SafetyAction.RETRACT_OPEN_LOOP)
        cmd = controller.step(t, meas, fb)
        if cmd.quick_stop:
            supervisor.trip(t, SafetyAction.QUICK_STOP, FaultCode.RETRACT_TIMEOUT,
                            f"retract not finished within {config.retract_timeout_s} s")
            rig.quick_stop()
            return CycleEnd(False, supervisor.verdict, controller.failure, True)
        cmd_verdict = supervisor.check_command(t, cmd.pose, fb.force_comp_n is not None)
        if cmd_verdict.tripped:
            controller.begin_retract(t, cmd_verdict.action is SafetyAction.RETRACT_OPEN_LOOP)
            cmd = controller.step(t, meas, fb)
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
