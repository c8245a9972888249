"""The force/ψ control loop against the unit-test plant, with the manual clock (deterministic)."""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import itertools
import math
import statistics
import sys
from dataclasses import dataclass, field

import pytest

from control_host import kinematics as kin
from control_host.clock import ManualClock, MonotonicClock, set_timer_slack_ns
from control_host.config import ControlConfig
from control_host.cycle import Command, ControlPhase
from control_host.gravity import Feedback, FeedbackModel, GravityModel
from control_host.loop_timer import LoopTimer
from control_host.plan_track import PlanTrack
from control_host.rig_io import JointSpeeds, Measurements, pose_with
from control_host.runner import CycleEnd, CycleReport, run_cycles
from control_host.safety import ExternalSignals, FaultCode, SafetySupervisor
from control_host.scan_controller import ScanController
from shared_schema.errors import PlanningError
from shared_schema.messages import ScanRequest
from shared_schema.robot import load_robot
from tests.unit.plant import PHANTOM_ARC, Plant, PlantParams, RefPlan, RefPose, exact_plan

ROBOT = load_robot()
REQUEST = ScanRequest(rig_id="test", sender="test", z_mm=(105.4,))  # the request defaults: F_ref, θ speed
PR_GET_TIMERSLACK = 30        # linux/prctl.h
SPEEDS = JointSpeeds(10.0, 10.0, 10.0, 10.0)
# a plant a little unlike the controller's model: heavier probe, noisier sensor, slower joints
REALISTIC = PlantParams(probe_mass_kg=0.16, ft_noise_n=0.01, lag_s=0.03, cable_offset_deg=1.0)


@dataclass
class Run:
    plant: Plant
    controller: ScanController
    end: CycleEnd
    reports: list[CycleReport]
    true_force_n: list[tuple[ControlPhase, float]] = field(default_factory=list)
    normal_true_error_deg: list[float] = field(default_factory=list)   # the plant's own, over the sweep
    controller_steps: int = 0
    steps_at_abort: int = 0


def phantom_plan(theta_from: float = 45.0, theta_to: float = 127.0, dtheta: float = 0.5) -> RefPlan:
    return exact_plan(PHANTOM_ARC.center_x_mm, PHANTOM_ARC.center_y_mm, PHANTOM_ARC.radius_mm,
                      ROBOT.probe_offset_mm, theta_from, theta_to, dtheta)


def run_scan(config: ControlConfig | None = None, params: PlantParams = REALISTIC,
             plan: RefPlan | None = None, stiffen: tuple[float, float, float] | None = None,
             stall_at_sweep_cycle: tuple[int, float] | None = None, abort_at_sweep_cycle: int | None = None) -> Run:
    """Position at the stand-off, tare, then run the controller to the end in CSP."""
    config = config or ControlConfig()
    clock = ManualClock()
    plant = Plant(clock, ROBOT, params)
    plan = plan or phantom_plan()
    ctl = ScanController(PlanTrack.from_plan(plan, ROBOT.probe_offset_mm), 105.4, config, ROBOT, REQUEST.force_ref_n,
                         REQUEST.theta_speed_deg_s, config.standoff_mm)
    start = ctl.standoff_pose()
    plant.move_to(pose_with(start, r_mm=ROBOT.joint("r").max), SPEEDS, 30.0)
    plant.move_to(start, SPEEDS, 30.0)
    plant.bias_force()
    feedback = FeedbackModel.from_config(config, GravityModel(0.15)).tared_at(plant.probe_point()[2])
    plant.enter_csp()
    if stiffen is not None:
        plant.stiffen(clock.now_s() + stiffen[0], stiffen[1], stiffen[2])
    run = Run(plant, ctl, CycleEnd(False, SafetySupervisor(config, ROBOT).verdict, None, False), [])
    signals = ExternalSignals()
    controller_step = ctl.step

    def counted_step(t_s: float, meas: Measurements, fb: Feedback) -> Command:
        run.controller_steps += 1
        return controller_step(t_s, meas, fb)

    ctl.step = counted_step  # type: ignore[method-assign]

    def on_cycle(report: CycleReport) -> None:
        run.reports.append(report)
        n_sweep = sum(r.command.phase is ControlPhase.SWEEP for r in run.reports)
        if stall_at_sweep_cycle is not None and n_sweep == stall_at_sweep_cycle[0] \
                and report.command.phase is ControlPhase.SWEEP:
            clock.advance(stall_at_sweep_cycle[1])   # the machine stalls (docs/library-notes.md §4)
        if abort_at_sweep_cycle is not None and n_sweep == abort_at_sweep_cycle:
            signals.request_abort("test")
            run.steps_at_abort = run.controller_steps
        run.true_force_n.append((report.command.phase, plant.contact_force_n()))
        if report.command.phase is ControlPhase.SWEEP:
            run.normal_true_error_deg.append(plant.normal_error_deg())

    run.end = run_cycles(plant, clock, config, ROBOT, SafetySupervisor(config, ROBOT), signals, feedback,
                         ctl, LoopTimer(config.period_s), on_cycle=on_cycle)
    return run


@pytest.mark.timeout(60)
def test_sweep_of_the_paper_phantom_holds_2_5_n() -> None:
    run = run_scan()
    assert run.end.completed, run.end
    forces = run.controller.stats.force_n
    assert len(forces) >= 165                               # 82° at 0.5°/cycle, plus the speed ramp
    assert run.controller.stats.n_steps == 165              # every planned pose reached
    assert abs(statistics.fmean(forces) - 2.5) <= 0.05
    assert statistics.pstdev(forces) <= 0.1
    true_sweep = [f for ph, f in run.true_force_n if ph is ControlPhase.SWEEP]
    assert max(abs(f - 2.5) for f in true_sweep) < 0.3      # the plant's own force, not just the estimate
    st = run.controller.stats
    assert st.theta_first_deg == pytest.approx(45.0, abs=0.3)
    assert st.theta_last_deg == pytest.approx(127.0, abs=0.3)


@pytest.mark.timeout(60)
def test_theta_advances_at_the_sweep_speed_and_interpolates_at_200_hz() -> None:
    run = run_scan(ControlConfig(loop_rate_hz=200.0))
    assert run.end.completed
    sweep = [r.command for r in run.reports if r.command.phase is ControlPhase.SWEEP]
    steps = [b.pose.theta_deg - a.pose.theta_deg for a, b in itertools.pairwise(sweep)]
    assert max(steps) == pytest.approx(25.0 / 200.0, abs=1e-9)        # 0.125° per 5 ms cycle
    assert min(steps) >= 0.0
    # poses between the planned 0.5° steps are interpolated, not held
    off_grid = [c for c in sweep if c.planned and abs(c.planned.theta_deg * 2 - round(c.planned.theta_deg * 2)) > 0.01]
    assert len(off_grid) > len(sweep) / 2
    forces = run.controller.stats.force_n
    assert abs(statistics.fmean(forces) - 2.5) <= 0.05 and statistics.pstdev(forces) <= 0.1


@pytest.mark.timeout(60)
def test_approach_stops_at_f_ref_without_overshoot() -> None:
    cfg = ControlConfig()
    run = run_scan(cfg)
    before_sweep = [f for ph, f in run.true_force_n if ph in (ControlPhase.APPROACH, ControlPhase.SETTLE)]
    assert before_sweep[0] == 0.0                                   # started in air, at the stand-off
    assert max(before_sweep) <= REQUEST.force_ref_n + 0.15              # no overshoot
    assert max(before_sweep) < cfg.force_limit_n
    first_sweep = next(r for r in run.reports if r.command.phase is ControlPhase.SWEEP)
    assert first_sweep.feedback.force_comp_n == pytest.approx(REQUEST.force_ref_n, abs=cfg.settle_tolerance_n)
    approach_cycles = [r for r in run.reports if r.command.phase is ControlPhase.APPROACH]
    r_steps = [a.command.pose.r_mm - b.command.pose.r_mm for a, b in itertools.pairwise(approach_cycles)]
    assert max(r_steps) <= cfg.approach_speed_mm_s * cfg.period_s + 0.02   # speed-limited approach (+ plan slope)


@pytest.mark.timeout(60)
def test_the_probe_stays_on_the_normal_despite_a_one_degree_cable_offset() -> None:
    run = run_scan()
    errors = [abs(e) for e in run.normal_true_error_deg]
    assert statistics.fmean(errors) < 0.15
    assert run.controller.stats.psi_error_deg  # the loop's own estimate is recorded too
    assert statistics.fmean(abs(e) for e in run.controller.stats.psi_error_deg) < 0.15
    # the control experiment: without the AHRS correction the true roll is off by the cable offset, and the
    # roll about O' (H above P) moves P along the skin, whose normal turns the other way by H/R as much
    uncorrected = run_scan(ControlConfig(psi_correction_limit_deg=0.0))
    tilt = REALISTIC.cable_offset_deg * (1.0 + ROBOT.probe_offset_mm / PHANTOM_ARC.radius_mm)
    assert statistics.fmean(abs(e) for e in uncorrected.normal_true_error_deg) == pytest.approx(tilt, abs=0.1)


def _p95(values: list[float]) -> float:
    ordered = sorted(abs(v) for v in values)
    return ordered[min(len(ordered) - 1, math.ceil(0.95 * len(ordered)) - 1)]


@pytest.mark.timeout(60)
def test_the_probe_stays_on_the_normal_as_the_sweep_takes_up_the_cable_play() -> None:
    """The ψ cable has play (0.9° here, as the simulated rig's). Pressing turns ψ one way in the approach,
    the sweep turns it back, and the roll stands still while the motor crosses the slack: a step of the
    play in the AHRS − encoder offset at the sweep's start. The offset estimate catches it within a few
    cycles at the default τ (p95 of the true normal error over the sweep 0.20° at 0.05 s, measured); at the
    0.3 s it had first it took a fifth of the sweep (0.78°)."""
    played = dataclasses.replace(REALISTIC, cable_play_deg=0.9)
    run = run_scan(params=played)
    assert run.end.completed
    assert _p95(run.normal_true_error_deg) < 0.4
    slow = run_scan(ControlConfig(psi_correction_time_constant_s=0.3), params=played)
    assert _p95(slow.normal_true_error_deg) > 0.6
    # without play the estimate's speed changes nothing (the control experiment's other half)
    assert _p95(run_scan(ControlConfig(psi_correction_time_constant_s=0.3)).normal_true_error_deg) < 0.15


def test_pressed_deep_into_soft_tissue_the_probe_turns_to_stay_normal() -> None:
    """On the softest thigh of the paper's Table 2 (0.27 N/mm: about 9 mm deep at 2.5 N) the probe is
    turned as it is pressed along r so that it stays on the normal through the contact point; with ψ as
    planned it tilts off the normal as it goes deeper (the control experiment: the plan without its arcs)."""
    soft = PlantParams(stiffness_n_per_mm=0.27, cable_offset_deg=0.0)
    run = run_scan(params=soft)
    assert run.end.completed
    deep = [f for phase, f in run.true_force_n if phase is ControlPhase.SWEEP]
    assert statistics.fmean(deep) == pytest.approx(2.5, abs=0.05)
    assert max(abs(e) for e in run.normal_true_error_deg) < 0.15
    no_arcs = RefPlan(tuple(dataclasses.replace(p, center_x_mm=math.nan, center_y_mm=math.nan)
                            for p in phantom_plan().poses))
    assert statistics.fmean(abs(e) for e in run_scan(params=soft, plan=no_arcs).normal_true_error_deg) > 0.5


@pytest.mark.timeout(60)
def test_correction_is_bounded_and_rate_limited_when_the_tissue_softens() -> None:
    cfg = ControlConfig()
    # tissue suddenly 5x softer mid-sweep: the PI wants a big push, limits hold it
    run = run_scan(cfg, stiffen=(6.0, 0.0, 0.2))
    closed = [r.command for r in run.reports if r.command.phase in (ControlPhase.SETTLE, ControlPhase.SWEEP)]
    assert max(abs(c.correction_mm) for c in closed) <= cfg.force_correction_limit_mm + 1e-9
    # the PI's own step: from the correction carried to the new θ (the normal depth kept), rate-limited
    carry = run.controller._along_r_per_normal_mm
    deltas = [abs(b.correction_mm - a.correction_mm * carry(b.pose.theta_deg) / carry(a.pose.theta_deg))
              for a, b in itertools.pairwise(closed)]
    assert max(deltas) <= cfg.force_correction_rate_mm_s * cfg.period_s + 1e-9
    assert max(deltas) == pytest.approx(cfg.force_correction_rate_mm_s * cfg.period_s)  # the limit was reached
    h = ROBOT.probe_offset_mm
    for c in closed:   # r = planned r − correction, exactly; the probe aimed along the arc's normal through P
        assert c.planned is not None
        assert c.pose.r_mm == pytest.approx(c.planned.r_mm - c.correction_mm)
        aim_psi_deg = c.pose.psi_deg + c.psi_correction_deg   # what the loop aims at, before the cable offset
        x, y, phi = kin.forward(c.pose.r_mm, math.radians(c.pose.theta_deg), math.radians(aim_psi_deg), h)
        normal = math.atan2(float(y) - PHANTOM_ARC.center_y_mm, float(x) - PHANTOM_ARC.center_x_mm)
        assert abs(math.degrees(float(kin.wrap_angle(math.pi / 2 - float(phi) - normal)))) < 0.05


@pytest.mark.timeout(60)
def test_no_tissue_means_no_contact_failure_and_lift_off() -> None:
    # the "thigh" is 25 mm lower than the arcs said: the approach runs out of travel
    params = PlantParams(center_y_mm=PHANTOM_ARC.center_y_mm - 25.0)
    run = run_scan(ControlConfig(), params)
    assert not run.end.completed
    assert run.end.failure is not None and run.end.failure.code is FaultCode.NO_CONTACT
    assert run.controller.phase is ControlPhase.DONE
    assert run.plant.contact_force_n() == 0.0
    assert run.reports[-1].command.pose.r_mm >= run.controller.standoff_pose().r_mm - 1e-6


@pytest.mark.timeout(60)
def test_reverse_sweep_runs_from_127_to_45() -> None:
    run = run_scan(plan=phantom_plan(127.0, 45.0, 0.5))
    assert run.end.completed
    st = run.controller.stats
    assert st.theta_first_deg == pytest.approx(127.0, abs=0.3) and st.theta_last_deg == pytest.approx(45.0, abs=0.3)
    assert abs(statistics.fmean(st.force_n) - 2.5) <= 0.05


@pytest.mark.timeout(60)
def test_a_trip_hands_the_motion_from_the_controller_to_the_runners_retract() -> None:
    cfg = ControlConfig()
    run = run_scan(cfg, abort_at_sweep_cycle=30)
    assert not run.end.completed and not run.end.quick_stopped and run.end.failure is None
    assert run.end.verdict.code is FaultCode.SCAN_ABORT and run.end.verdict.reason == "scan aborted: test"
    # the abort is seen at the next cycle; from then on the controller is never asked again
    assert run.controller_steps == run.steps_at_abort
    after = run.reports[run.steps_at_abort:]
    assert after and all(r.command.phase is ControlPhase.RETRACT for r in after) and after[-1].command.done
    last_sweep = run.reports[run.steps_at_abort - 1].command
    assert {r.command.pose.theta_deg for r in after} == {last_sweep.pose.theta_deg}     # θ held where it was
    assert {r.command.planned for r in after} == {last_sweep.planned}
    r_cmds = [r.command.pose.r_mm for r in after]
    assert r_cmds == sorted(r_cmds) and r_cmds[0] > last_sweep.pose.r_mm                  # r only backs off
    assert max(b - a for a, b in itertools.pairwise(r_cmds)) <= cfg.retract_speed_mm_s * cfg.period_s + 1e-9
    assert run.plant.contact_force_n() < cfg.force_contact_n                            # released


def test_plan_track_interpolates_and_rejects_bad_plans() -> None:
    plan = RefPlan((RefPose(40.0, 30.0, 10.0), RefPose(41.0, 32.0, 8.0)))
    track = PlanTrack.from_plan(plan, ROBOT.probe_offset_mm)
    assert track.at(40.25) == pytest.approx((30.5, 9.5))
    assert track.at(39.0) == pytest.approx((30.0, 10.0))     # clamped to the plan
    down = PlanTrack.from_plan(RefPlan(tuple(reversed(plan.poses))), ROBOT.probe_offset_mm)
    assert down.direction == -1.0 and down.at(40.75) == pytest.approx((31.5, 8.5))
    with pytest.raises(PlanningError, match="strictly one way"):
        PlanTrack.from_plan(RefPlan((RefPose(40.0, 30.0, 0.0), RefPose(41.0, 30.0, 0.0), RefPose(40.5, 30.0, 0.0))),
                            30.0)
    with pytest.raises(PlanningError, match="no poses"):
        PlanTrack.from_plan(RefPlan(()), 30.0)


def test_loop_timer_counts_overruns_and_skips_missed_slots() -> None:
    timer = LoopTimer(0.02)
    timer.start(10.0)
    for wake in (10.0, 10.02, 10.071):           # the third wake is 51 ms late: > one period
        assert timer.deadline_s <= wake
        timer.wake(wake)
        timer.advance()
    assert timer.overruns == 1
    assert timer.deadline_s == pytest.approx(10.08)  # the missed 10.06 slot is skipped, not caught up
    stats = timer.stats()
    assert stats.n_cycles == 3 and stats.period_max_ms == pytest.approx(51.0)
    assert stats.rate_hz == 50.0


@pytest.mark.timeout(60)
def test_a_stall_does_not_make_theta_jump_and_counts_as_overrun() -> None:
    cfg = ControlConfig()
    run = run_scan(cfg, stall_at_sweep_cycle=(50, 0.2))     # 200 ms without a cycle mid-sweep
    assert run.end.completed
    sweep = [r for r in run.reports if r.command.phase is ControlPhase.SWEEP]
    steps = [b.command.pose.theta_deg - a.command.pose.theta_deg for a, b in itertools.pairwise(sweep)]
    assert max(steps) <= 2 * REQUEST.theta_speed_deg_s * cfg.period_s + 1e-9   # at most two cycles' worth
    assert max(r.period_s for r in run.reports) == pytest.approx(0.2, abs=1e-6)
    assert run.reports[-1].overruns == 1
    forces = run.controller.stats.force_n
    assert statistics.pstdev(forces) <= 0.1


def test_clocks() -> None:
    manual = ManualClock(5.0)
    manual.sleep_until(4.0)
    assert manual.now_s() == 5.0                   # never backwards
    manual.sleep_until(5.5)
    manual.advance(0.25)
    assert manual.now_s() == 5.75
    with pytest.raises(ValueError):
        manual.advance(-1.0)
    real = MonotonicClock(spin_s=0.0005)
    deadline = real.now_s() + 0.01
    real.sleep_until(deadline)
    assert real.now_s() >= deadline                 # absolute deadline, never early


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timer slack is a Linux prctl")
def test_timer_slack_is_set_on_this_thread() -> None:
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    before = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    try:
        assert set_timer_slack_ns(1) is True
        assert libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == 1           # the kernel's own reading
        assert set_timer_slack_ns(0) is False                             # 0 is refused, the slack stays
        assert libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == 1
    finally:
        assert set_timer_slack_ns(before) is True


@pytest.mark.timeout(60)
def test_psi_never_leaves_its_stroke_when_the_plan_runs_along_its_end() -> None:
    """A plan 0.5° inside the ψ stroke, a cable offset that asks 2° more of the motor, and soft tissue that
    turns the probe further as it is pressed: every set-point stays within ψ's limits (clamped there, the
    probe that much off the normal) and the sweep completes; nothing trips."""
    psi_max = ROBOT.joint("psi").max
    near_end = RefPlan(tuple(dataclasses.replace(p, psi_deg=psi_max - 0.5) for p in phantom_plan().poses))
    run = run_scan(params=PlantParams(stiffness_n_per_mm=0.3, cable_offset_deg=-2.0), plan=near_end)
    assert run.end.completed, run.end.verdict.reason
    sent = [r.command.pose.psi_deg for r in run.reports]
    assert max(sent) <= psi_max and min(sent) >= ROBOT.joint("psi").min
    assert max(sent) == pytest.approx(psi_max)   # the clamp was needed


@pytest.mark.timeout(60)
def test_the_depth_along_the_normal_is_carried_along_the_sweep() -> None:
    """The skin's normal turns against the ray by the plan's ψ (−8.5° to +15° on the phantom plan), so the
    same depth along the normal takes 1/cos ψ as much along r: the correction is carried by that factor as
    θ moves, and the PI is left no ramp to follow. Measured on the plant at 0.3 N/mm, on the plan's own
    surface: sweep force SD 0.0036 N, 0.0076 N without the carry."""
    run = run_scan(params=dataclasses.replace(REALISTIC, stiffness_n_per_mm=0.3, cable_offset_deg=0.0))
    assert run.end.completed
    force = [f for phase, f in run.true_force_n if phase is ControlPhase.SWEEP]
    assert statistics.pstdev(force) < 0.0055
    ctl = run.controller
    top, side = ctl._along_r_per_normal_mm(90.0), ctl._along_r_per_normal_mm(ctl._track.theta_start_deg)
    assert side / top == pytest.approx(math.cos(math.radians(ctl.planned_at(90.0).psi_deg))
                                       / math.cos(math.radians(ctl.planned_at(ctl._track.theta_start_deg).psi_deg)))


def test_the_gains_are_raised_by_the_stiffness_the_approach_measures() -> None:
    """Eq. 20 on the approach's push: the plant's stiffness within 10 %; on soft tissue (0.3 N/mm) the gains
    rise by the tuned stiffness over it and the force follows a surface that is not the plan's (a 1.5 mm
    offset circle) closer than with the fixed gains; on stiff tissue they stay as tuned."""
    def surface(k: float) -> PlantParams:
        return PlantParams(stiffness_n_per_mm=k, cable_offset_deg=0.0, center_y_mm=PHANTOM_ARC.center_y_mm + 1.5,
                           radius_mm=PHANTOM_ARC.radius_mm - 1.0)

    def sweep_sd(run: Run) -> float:
        return statistics.pstdev(f for phase, f in run.true_force_n if phase is ControlPhase.SWEEP)

    scheduled = run_scan(params=surface(0.3))
    fixed = run_scan(ControlConfig(force_gain_ref_stiffness_n_per_mm=0.0), params=surface(0.3))
    assert scheduled.end.completed and fixed.end.completed
    assert scheduled.controller.stiffness_n_per_mm == pytest.approx(0.3, rel=0.1)
    tuned = ControlConfig().force_gain_ref_stiffness_n_per_mm
    assert scheduled.controller.gain_scale == pytest.approx(tuned / scheduled.controller.stiffness_n_per_mm)
    assert fixed.controller.gain_scale == 1.0 and fixed.controller.stiffness_n_per_mm is None
    assert sweep_sd(scheduled) < 0.75 * sweep_sd(fixed)   # measured 0.014 against 0.024 N
    stiff = run_scan(params=surface(0.9))
    assert stiff.controller.stiffness_n_per_mm == pytest.approx(0.9, rel=0.1) and stiff.controller.gain_scale == 1.0
