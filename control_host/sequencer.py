"""The scan of Fig. 11 against a RigIO: home → per Z: move Z → position → approach → sweep → lift off → home.

Arcs and plans for every slice are obtained first, before anything moves: the camera is
fixed, so the arcs do not depend on where the arch stands (and the arch cannot hide the
thigh from it yet), and a slice whose plan fails rejects the scan while the rig is still.
Profile-position moves carry the probe in air (r retracted first, lowered to the stand-off
last); the approach, sweep and lift-off run in CSP at the loop rate with the safety
supervisor consulted every cycle (:func:`control_host.loop.run_cycles`). Between moves the
supervisor is consulted too.

Ends: complete → home. ScanAbort or imaging host lost → retract, lift off, home. Any other
trip → retract (where r still answers), then quick stop: motion stopped where it is safe.
"""

from __future__ import annotations

import enum
import logging
import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from control_host.clock import Clock
from control_host.config import ControlConfig, HomingMode
from control_host.gravity import GravityModel, derive_feedback
from control_host.loop import (
    SCAN_PHASE_OF,
    CycleReport,
    LoopStats,
    LoopTimer,
    PlanLike,
    ScanController,
    run_cycles,
)
from control_host.rig_io import JointSpeeds, RigIO, pose_with
from control_host.safety import (
    GO_HOME_AFTER,
    ExternalSignals,
    FaultCode,
    SafetyAction,
    SafetySupervisor,
    Verdict,
    outside_limits,
)
from shared_schema.errors import DeviceError, InputError, SarcoscanError
from shared_schema.messages import Arc, ControlState, JointPose, ScanPhase
from shared_schema.robot import Robot

log = logging.getLogger(__name__)

ArcSource = Callable[[float], tuple[Arc, ...]]
"""z (mm) → the fitted arcs of the thigh surface at that Z (the imaging host's arcfit)."""

Planner = Callable[[tuple[Arc, ...], float, float, float], PlanLike]
"""(arcs, θ from deg, θ to deg, δθ deg) → a plan (``plan_sweep`` with method and robot bound)."""

StatusCallback = Callable[[ScanPhase, float, int, str], None]
"""(phase, progress 0..1 over the whole scan, slice index, message) — for ScanStatus."""

MIN_STANDOFF_MM = 1.0             # less room than this above the first pose: reject the plan
RETRACTED_TOL_MM = 0.5

# progress within one slice at the start of each phase
_SLICE_PROGRESS = {ScanPhase.MOVING_Z: 0.0, ScanPhase.POSITIONING: 0.05, ScanPhase.APPROACH: 0.1,
                   ScanPhase.SWEEP: 0.1, ScanPhase.LIFT_OFF: 0.95, ScanPhase.RETRACTING: 0.95}
_SWEEP_SHARE = 0.85


class ScanStatusCode(enum.StrEnum):
    """How a scan or a slice ended."""

    COMPLETE = "complete"
    ABORTED = "aborted"
    NOT_RUN = "not_run"


@dataclass(frozen=True)
class ScanSpec:
    """One scan request: slices at ``z_mm`` in order, θ range and step (deg), F_ref (N), speed (deg/s)."""

    z_mm: tuple[float, ...]
    theta_from_deg: float = 45.0
    theta_to_deg: float = 127.0
    dtheta_deg: float = 0.5
    force_ref_n: float | None = None          # None: the config's
    theta_speed_deg_s: float | None = None    # None: the config's

    def __post_init__(self) -> None:
        if not self.z_mm:
            raise InputError("a scan needs at least one Z slice")
        values = (*self.z_mm, self.theta_from_deg, self.theta_to_deg, self.dtheta_deg)
        if not all(math.isfinite(v) for v in values):
            raise InputError("scan values must be finite")
        if not self.dtheta_deg > 0:
            raise InputError(f"δθ must be > 0 deg, got {self.dtheta_deg}")
        if self.theta_speed_deg_s is not None and not self.theta_speed_deg_s > 0:
            raise InputError(f"θ speed must be > 0 deg/s, got {self.theta_speed_deg_s}")


@dataclass(frozen=True)
class ForceStats:
    """F_r over a sweep: mean, SD, max (N) and the number of samples."""

    mean_n: float
    std_n: float
    max_n: float
    n: int

    @staticmethod
    def of(samples: Sequence[float]) -> ForceStats | None:
        """Stats of ``samples`` (N), None if empty."""
        if not samples:
            return None
        return ForceStats(statistics.fmean(samples), statistics.pstdev(samples), max(samples), len(samples))


@dataclass(frozen=True)
class SliceResult:
    """One Z slice: what was swept and how well the loop held force and ψ."""

    index: int
    z_mm: float
    arcs: tuple[Arc, ...]
    status: ScanStatusCode
    reason: str
    n_steps: int                         # planned poses reached (the plan's length for a full sweep)
    n_cycles: int                        # control cycles spent sweeping
    theta_first_deg: float | None        # measured θ at the first and last sweep cycle
    theta_last_deg: float | None
    force: ForceStats | None
    psi_error_mean_deg: float | None     # mean |ψ_ahrs − ψ_plan(θ measured)|
    psi_error_max_deg: float | None
    force_samples_n: tuple[float, ...] = field(default=(), repr=False)
    psi_error_samples_deg: tuple[float, ...] = field(default=(), repr=False)


@dataclass(frozen=True)
class ScanOutcome:
    """The result of a scan (the control side of the scan summary)."""

    status: ScanStatusCode
    reason: str
    fault_code: FaultCode | None
    slices: tuple[SliceResult, ...]
    force_ref_n: float
    force: ForceStats | None
    psi_error_mean_deg: float | None
    psi_error_max_deg: float | None
    loop: LoopStats
    duration_s: float
    end_state: str                        # "home", "retracted, quick-stopped", "quick-stopped", "not moved"

    def summary(self) -> dict[str, Any]:
        """The control side of the scan summary (DESIGN §6 keys: force, psi_tracking_error_deg, loop, slices)."""
        force = self.force
        return {
            "status": self.status.value, "reason": self.reason,
            "fault_code": self.fault_code.value if self.fault_code is not None else None,
            "force": {"ref_n": self.force_ref_n, "mean_n": force.mean_n if force else None,
                      "std_n": force.std_n if force else None, "max_n": force.max_n if force else None},
            "psi_tracking_error_deg": {"mean": self.psi_error_mean_deg, "max": self.psi_error_max_deg},
            "loop": {"rate_hz": self.loop.rate_hz, "period_p99_ms": self.loop.period_p99_ms,
                     "overruns": self.loop.overruns},
            "slices": [{"z_mm": s.z_mm, "status": s.status.value, "reason": s.reason, "n_steps": s.n_steps,
                        "n_cycles": s.n_cycles, "theta_range_deg": ([s.theta_first_deg, s.theta_last_deg]
                                            if s.theta_first_deg is not None else None),
                        "force": ({"mean_n": s.force.mean_n, "std_n": s.force.std_n, "max_n": s.force.max_n}
                                  if s.force else None),
                        "psi_tracking_error_deg": {"mean": s.psi_error_mean_deg, "max": s.psi_error_max_deg}}
                       for s in self.slices],
            "duration_s": self.duration_s, "end_state": self.end_state,
        }


@dataclass(frozen=True)
class SequencerCycle:
    """One CSP cycle of a scan, for the per-cycle state callback (ControlState)."""

    report: CycleReport
    slice_index: int
    phase: ScanPhase
    force_ref_n: float


def control_state(cycle: SequencerCycle, rig_id: str, sender: str, scan_id: str, seq: int,
                  stamp_ns: int) -> ControlState:
    """The ControlState message of one cycle (the node publishes it; ``stamp_ns`` epoch ns)."""
    r = cycle.report
    measured = r.measurements.joints if r.measurements.joints is not None else r.command.pose
    return ControlState(
        rig_id=rig_id, sender=sender, seq=seq, stamp_ns=stamp_ns, scan_id=scan_id, cycle=r.cycle,
        phase=cycle.phase, commanded=r.sent if r.sent is not None else r.command.pose, measured=measured,
        planned=r.command.planned, psi_ahrs_deg=r.feedback.psi_ahrs_deg, force_raw_n=r.feedback.force_axial_n,
        force_comp_n=r.feedback.force_comp_n, force_ref_n=cycle.force_ref_n, loop_period_ms=r.period_s * 1e3,
        overruns=r.overruns, safety=r.verdict.state, safety_reason=r.verdict.reason)


class _Abort(Exception):
    """Internal: end the scan now with this verdict (the rig has been handled)."""

    def __init__(self, verdict: Verdict, end_state: str) -> None:
        super().__init__(verdict.reason)
        self.verdict = verdict
        self.end_state = end_state


@dataclass
class _SlicePlan:
    index: int
    z_mm: float
    arcs: tuple[Arc, ...]
    controller: ScanController


class ScanSequencer:
    """Runs scans on one rig. ``signals`` carries ScanAbort/EStop/imaging liveliness from other threads.

    Callbacks run on the loop thread and must not block (queue and return).
    """

    def __init__(self, rig: RigIO, clock: Clock, config: ControlConfig, robot: Robot, gravity: GravityModel,
                 arc_source: ArcSource, planner: Planner, signals: ExternalSignals | None = None,
                 on_status: StatusCallback | None = None,
                 on_cycle: Callable[[SequencerCycle], None] | None = None) -> None:
        self._rig = rig
        self._clock = clock
        self._cfg = config
        self._robot = robot
        self._gravity = gravity
        self._arc_source = arc_source
        self._planner = planner
        self.signals = signals if signals is not None else ExternalSignals()
        self._on_status = on_status
        self._on_cycle = on_cycle
        self.supervisor = SafetySupervisor(config, robot)
        self._speeds = JointSpeeds(config.move_z_speed_mm_s, config.move_theta_speed_deg_s,
                                   config.move_r_speed_mm_s, config.move_psi_speed_deg_s)
        self._n_slices = 1
        self._cycle = 0
        self._progress = 0.0

    # ------------------------------------------------------------------ helpers
    def _status(self, phase: ScanPhase, slice_index: int, within: float, message: str = "",
                progress: float | None = None) -> None:
        if progress is None:
            progress = min(1.0, max(0.0, (slice_index + within) / self._n_slices))
        self._progress = progress
        if self._on_status is None:
            return
        try:
            self._on_status(phase, progress, slice_index, message)
        except Exception:  # telemetry must never stop a scan half-way
            log.exception("status callback failed")

    def _check_in_air(self) -> None:
        """Consult the supervisor between profile moves (probe in air); raise _Abort on a trip."""
        t = self._clock.now_s()
        meas = self._rig.read()
        fb = derive_feedback(meas, self._gravity, self._cfg.ft_axis, self._cfg.ft_axis_sign,
                             self._cfg.ft_stale_s, self._cfg.ahrs_stale_s)
        verdict = self.supervisor.check(t, meas, fb, self.signals.snapshot(), require_enabled=False)
        if verdict.tripped:
            self._end_in_air(verdict)

    def _end_in_air(self, verdict: Verdict) -> None:
        if verdict.action is SafetyAction.QUICK_STOP or verdict.code not in GO_HOME_AFTER:
            self._rig.quick_stop()
            raise _Abort(verdict, "quick-stopped")
        self._go_home()
        raise _Abort(verdict, "home")

    def _measured(self) -> JointPose:
        joints = self._rig.read().joints
        if joints is None:
            raise _Abort(Verdict(SafetyAction.QUICK_STOP, FaultCode.NO_POSITIONS, "no joint positions from the drives",
                                 self._clock.now_s()), "not moved")
        return joints

    def _move(self, pose: JointPose) -> JointPose:
        problems = outside_limits(pose, self._robot)
        if problems:  # never send; the sequencer's own targets are checked like the loop's
            verdict = self.supervisor.trip(self._clock.now_s(), SafetyAction.QUICK_STOP, FaultCode.COMMAND_LIMIT,
                                           "move target outside limits: " + "; ".join(problems))
            self._rig.quick_stop()
            raise _Abort(verdict, "quick-stopped")
        return self._rig.move_to(pose, self._speeds, self._cfg.move_timeout_s)

    def _retract_r(self) -> JointPose:
        m = self._measured()
        r_max = self._robot.joint("r").max
        if m.r_mm < r_max - RETRACTED_TOL_MM:
            m = self._move(pose_with(m, r_mm=r_max))
        return m

    def _go_home(self) -> None:
        self._status(ScanPhase.HOMING, self._n_slices - 1, 1.0, "going home", progress=self._progress)
        self._retract_r()
        home = JointPose(z_mm=self._robot.joint("z").home, theta_deg=self._robot.joint("theta").home,
                         r_mm=self._robot.joint("r").home, psi_deg=self._robot.joint("psi").home)
        self._move(home)

    # ------------------------------------------------------------------ planning
    def _plan_slices(self, spec: ScanSpec) -> list[_SlicePlan]:
        plans: list[_SlicePlan] = []
        r_max = self._robot.joint("r").max
        for i, z in enumerate(spec.z_mm):
            if not self._robot.joint("z").contains(z):
                spec_z = self._robot.joint("z")
                raise _Abort(Verdict(SafetyAction.NONE, FaultCode.PLAN_REJECTED,
                                     f"slice {i}: Z {z} mm outside [{spec_z.min:g}, {spec_z.max:g}] mm",
                                     self._clock.now_s()), "not moved")
            self._status(ScanPhase.FITTING, i, 0.0, f"fitting arcs at Z {z:g} mm", progress=0.0)
            try:
                arcs = self._arc_source(z)
            except SarcoscanError as exc:
                raise _Abort(Verdict(SafetyAction.NONE, FaultCode.ARCS_UNAVAILABLE,
                                     f"slice {i} (Z {z:g} mm): no arcs: {exc}", self._clock.now_s()),
                             "not moved") from None
            self._status(ScanPhase.PLANNING, i, 0.0, f"planning Z {z:g} mm", progress=0.0)
            try:
                plan = self._planner(arcs, spec.theta_from_deg, spec.theta_to_deg, spec.dtheta_deg)
                probe = ScanController(plan, z, self._cfg, self._robot, spec.force_ref_n, spec.theta_speed_deg_s)
                first = probe.first_planned()
                standoff = min(self._cfg.standoff_mm, r_max - first.r_mm)
                if standoff < MIN_STANDOFF_MM:
                    raise InputError(f"first pose r {first.r_mm:.1f} mm leaves no stand-off below r max {r_max:g} mm")
                controller = ScanController(plan, z, self._cfg, self._robot, spec.force_ref_n,
                                            spec.theta_speed_deg_s, standoff_mm=standoff)
                for pose in plan.poses:
                    problems = outside_limits(JointPose(z_mm=z, theta_deg=pose.theta_deg, r_mm=pose.r_mm,
                                                        psi_deg=pose.psi_deg), self._robot)
                    if problems:
                        raise InputError("planned pose outside limits: " + "; ".join(problems))
            except SarcoscanError as exc:
                raise _Abort(Verdict(SafetyAction.NONE, FaultCode.PLAN_REJECTED,
                                     f"slice {i} (Z {z:g} mm): plan rejected: {exc}", self._clock.now_s()),
                             "not moved") from None
            plans.append(_SlicePlan(i, z, arcs, controller))
        return plans

    # ------------------------------------------------------------------ run
    def run(self, spec: ScanSpec) -> ScanOutcome:
        """Run the whole scan; never raises for rig trouble (the outcome says what happened).

        Call ``signals.clear_requests()`` before a new scan if an old abort may be pending.
        """
        t_start = self._clock.now_s()
        self.supervisor.arm()
        self._n_slices = len(spec.z_mm)
        force_ref = self._cfg.force_ref_n if spec.force_ref_n is None else spec.force_ref_n
        if not self._cfg.force_contact_n < force_ref < self._cfg.force_limit_n:
            raise InputError(f"F_ref {force_ref} N must lie between {self._cfg.force_contact_n} N and the "
                             f"force limit {self._cfg.force_limit_n} N")
        timer = LoopTimer(self._cfg.period_s)
        results: list[SliceResult] = []
        status, reason, code, end_state = ScanStatusCode.COMPLETE, "", None, "home"
        try:
            self._check_in_air_preflight()
            plans = self._plan_slices(spec)
            self._home_if_needed()
            for sp in plans:
                result, end = self._run_slice(sp, timer, force_ref)
                results.append(result)
                if end is not None:
                    raise end
            self._go_home()
        except _Abort as ab:
            status, reason, code, end_state = ScanStatusCode.ABORTED, ab.verdict.reason, ab.verdict.code, ab.end_state
        except DeviceError as exc:
            self._rig.quick_stop()
            status, reason, code, end_state = (ScanStatusCode.ABORTED, f"device error: {exc}",
                                               FaultCode.DEVICE_ERROR, "quick-stopped")
        if status is ScanStatusCode.COMPLETE:
            self._status(ScanPhase.COMPLETE, self._n_slices - 1, 1.0, "scan complete", progress=1.0)
        else:  # progress stays where the scan stopped
            self._status(ScanPhase.ABORTED, self._n_slices - 1, 1.0, reason, progress=self._progress)
        return self._outcome(status, reason, code, results, force_ref, timer, t_start, end_state)

    def _check_in_air_preflight(self) -> None:
        t = self._clock.now_s()
        meas = self._rig.read()
        fb = derive_feedback(meas, self._gravity, self._cfg.ft_axis, self._cfg.ft_axis_sign,
                             self._cfg.ft_stale_s, self._cfg.ahrs_stale_s)
        verdict = self.supervisor.check(t, meas, fb, self.signals.snapshot(), require_enabled=False)
        if verdict.tripped:  # before anything moves: refuse; only an EStop stops the drives
            if verdict.action is SafetyAction.QUICK_STOP:
                self._rig.quick_stop()
            raise _Abort(verdict, "not moved")
        if meas.joints is None:
            raise _Abort(Verdict(SafetyAction.NONE, FaultCode.NO_POSITIONS, "no joint positions from the drives", t),
                         "not moved")

    def _home_if_needed(self) -> None:
        mode = self._cfg.homing
        valid = self._rig.read().positions_valid
        self._status(ScanPhase.HOMING, 0, 0.0, "homing")
        if mode is HomingMode.ALWAYS or (mode is HomingMode.IF_INVALID and not valid):
            self._rig.home(self._cfg.homing_timeout_s)
        self._retract_r()
        self._check_in_air()

    def _run_slice(self, sp: _SlicePlan, timer: LoopTimer, force_ref: float) -> tuple[SliceResult, _Abort | None]:
        i, ctl = sp.index, sp.controller
        self._status(ScanPhase.MOVING_Z, i, _SLICE_PROGRESS[ScanPhase.MOVING_Z], f"moving to Z {sp.z_mm:g} mm")
        m = self._retract_r()
        self._move(pose_with(m, z_mm=sp.z_mm))
        self._check_in_air()
        self._status(ScanPhase.POSITIONING, i, _SLICE_PROGRESS[ScanPhase.POSITIONING], "to the stand-off")
        standoff = ctl.standoff_pose()
        self._move(pose_with(standoff, r_mm=self._robot.joint("r").max))  # θ and ψ first, in air
        self._move(standoff)
        gravity = self._gravity
        if self._cfg.bias_before_approach:
            self._rig.bias_force()
            self._clock.sleep_until(self._clock.now_s() + self._cfg.bias_settle_s)
            meas = self._rig.read()
            fb = derive_feedback(meas, gravity, self._cfg.ft_axis, self._cfg.ft_axis_sign,
                                 self._cfg.ft_stale_s, self._cfg.ahrs_stale_s)
            if fb.axis_deg is not None:
                gravity = gravity.tared_at(fb.axis_deg)
        self._check_in_air()
        self._rig.enter_csp()
        last_phase: list[ScanPhase] = []

        def on_cycle(report: CycleReport) -> None:
            self._cycle = report.cycle + 1
            phase = SCAN_PHASE_OF[report.command.phase]
            if not last_phase or phase is not last_phase[-1]:
                last_phase.append(phase)
                self._status(phase, i, _SLICE_PROGRESS.get(phase, 0.0), "")
            elif phase is ScanPhase.SWEEP and report.cycle % 10 == 0:
                self._status(phase, i, _SLICE_PROGRESS[ScanPhase.SWEEP] + _SWEEP_SHARE * report.command.progress, "")
            if self._on_cycle is not None:
                self._on_cycle(SequencerCycle(report, i, phase, force_ref))

        end = run_cycles(self._rig, self._clock, self._cfg, self.supervisor, self.signals, gravity, ctl, timer,
                         on_cycle=on_cycle, first_cycle=self._cycle)
        st = ctl.stats
        abs_psi = [abs(e) for e in st.psi_error_deg]
        status, reason, abort = ScanStatusCode.COMPLETE, "", None
        if not end.completed:
            status = ScanStatusCode.ABORTED
            if end.verdict.tripped:
                reason = end.verdict.reason
                if end.quick_stopped:
                    abort = _Abort(end.verdict, "quick-stopped")
                elif end.verdict.code in GO_HOME_AFTER:
                    self._go_home()
                    abort = _Abort(end.verdict, "home")
                else:
                    self._rig.quick_stop()
                    abort = _Abort(end.verdict, "retracted, quick-stopped")
            elif end.failure is not None:  # no contact / no settle: lifted off already, rig is whole
                reason = end.failure.reason
                self._go_home()
                abort = _Abort(Verdict(SafetyAction.NONE, end.failure.code, reason, self._clock.now_s()), "home")
        result = SliceResult(
            index=i, z_mm=sp.z_mm, arcs=sp.arcs, status=status, reason=reason, n_steps=st.n_steps,
            n_cycles=st.n_cycles,
            theta_first_deg=st.theta_first_deg, theta_last_deg=st.theta_last_deg, force=ForceStats.of(st.force_n),
            psi_error_mean_deg=statistics.fmean(abs_psi) if abs_psi else None,
            psi_error_max_deg=max(abs_psi) if abs_psi else None,
            force_samples_n=tuple(st.force_n), psi_error_samples_deg=tuple(st.psi_error_deg))
        return result, abort

    def _outcome(self, status: ScanStatusCode, reason: str, code: FaultCode | None, results: list[SliceResult],
                 force_ref: float, timer: LoopTimer, t_start: float, end_state: str) -> ScanOutcome:
        forces = [f for r in results for f in r.force_samples_n]
        psi = [abs(e) for r in results for e in r.psi_error_samples_deg]
        return ScanOutcome(status=status, reason=reason, fault_code=code, slices=tuple(results),
                           force_ref_n=force_ref, force=ForceStats.of(forces),
                           psi_error_mean_deg=statistics.fmean(psi) if psi else None,
                           psi_error_max_deg=max(psi) if psi else None, loop=timer.stats(),
                           duration_s=self._clock.now_s() - t_start, end_state=end_state)
