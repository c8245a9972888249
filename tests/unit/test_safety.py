"""The safety supervisor: every condition, its threshold in time, its action and the safe end state.

Faults are injected into the unit-test plant mid-sweep from the per-cycle callback; time is the
manual clock, so "detected within the threshold" is exact: the trip comes no earlier than the
threshold and no later than the threshold plus one loop period (the supervisor runs once a cycle).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest

from control_host.clock import ManualClock
from control_host.config import ControlConfig
from control_host.gravity import Feedback, FeedbackModel, GravityModel
from control_host.rig_io import DriveHealth, Measurements
from control_host.safety import (
    ExternalSignals,
    FaultCode,
    SafetyAction,
    SafetySupervisor,
    SignalsSnapshot,
    Verdict,
    outside_limits,
)
from control_host.scan_job import PlannedScan, plan_scan, resolve_scan
from control_host.sequencer import ScanOutcome, ScanSequencer, SequencerCycle
from shared_schema.messages import JointPose, SafetyState, ScanPhase, ScanRequest, SliceStatus
from shared_schema.robot import JOINT_NAMES, load_robot
from tests.unit.plant import PHANTOM_ARC, Plant, PlantParams, RefPlan, RefPose, exact_planner

ROBOT = load_robot()
CFG = ControlConfig()
EPS = 1e-9


@dataclass
class Faulted:
    outcome: ScanOutcome
    plant: Plant
    sequencer: ScanSequencer
    t_fault_s: float = math.nan
    cycles: list[SequencerCycle] = field(default_factory=list)

    @property
    def t_detect_s(self) -> float:
        return self.sequencer.supervisor.verdict.t_s

    def sent_after(self, t_s: float) -> list[JointPose]:
        return [p for t, p in self.plant.sent if t > t_s + EPS]


def _planned(req: ScanRequest, config: ControlConfig, planner: Callable[..., RefPlan]) -> PlannedScan:
    """The node's resolution and planning of ``req`` (arcs: the phantom's)."""
    return plan_scan(resolve_scan(req, config, ROBOT), lambda z: (PHANTOM_ARC,), planner, config, ROBOT)


def scan_with_fault(inject: Callable[[Plant, ExternalSignals, float], None], at_sweep_cycle: int = 40,
                    config: ControlConfig = CFG, params: PlantParams | None = None,
                    planner: Callable[..., RefPlan] | None = None) -> Faulted:
    clock = ManualClock()
    plant = Plant(clock, ROBOT, params or PlantParams())
    signals = ExternalSignals()
    holder: dict[str, float] = {}
    cycles: list[SequencerCycle] = []

    def on_cycle(c: SequencerCycle) -> None:
        cycles.append(c)
        sweeps = sum(1 for x in cycles if x.phase is ScanPhase.SWEEP)
        if "t" not in holder and sweeps == at_sweep_cycle:
            holder["t"] = c.report.t_s
            inject(plant, signals, c.report.t_s)

    seq = ScanSequencer(plant, clock, config, ROBOT, FeedbackModel.from_config(config, GravityModel(0.15)),
                        signals=signals, on_cycle=on_cycle)
    outcome = seq.run(_planned(ScanRequest(rig_id="rig0", sender="test", z_mm=(105.4,)), config,
                               planner or exact_planner(ROBOT)))
    return Faulted(outcome, plant, seq, holder.get("t", math.nan), cycles)


def assert_detected_within(f: Faulted, threshold_s: float) -> None:
    delay = f.t_detect_s - f.t_fault_s
    assert threshold_s - EPS <= delay <= threshold_s + CFG.period_s + EPS, delay


def assert_tripped(f: Faulted, code: FaultCode, action: SafetyAction, threshold_s: float | None = None) -> Verdict:
    """The supervisor's latched verdict is ``code`` with ``action`` (and, with ``threshold_s``, came that
    long after the fault, within one cycle); returns the verdict."""
    v = f.sequencer.supervisor.verdict
    assert v.code is code and v.action is action, v
    if threshold_s is not None:
        assert_detected_within(f, threshold_s)
    return v


def assert_theta_frozen_after(f: Faulted) -> None:
    after = f.sent_after(f.t_detect_s)
    assert after, "the retract sends set-points"
    assert max(p.theta_deg for p in after) - min(p.theta_deg for p in after) < 1e-9


# ----------------------------------------------------------------------------- conditions in a scan


@pytest.mark.timeout(60)
def test_stale_ft_retracts_open_loop_back_to_the_standoff() -> None:
    f = scan_with_fault(lambda p, s, t: setattr(p, "ft_stall_at_s", t))
    assert_tripped(f, FaultCode.FT_STALE, SafetyAction.RETRACT_OPEN_LOOP, CFG.ft_stale_s)
    assert_theta_frozen_after(f)
    assert f.plant.contact_force_n() == 0.0                       # off the skin although blind
    last = f.plant.sent[-1][1]
    planned_r = exact_planner(ROBOT)((PHANTOM_ARC,), 45.0, 127.0, 0.5)
    assert last.r_mm >= min(p.r_mm for p in planned_r.poses) + CFG.standoff_mm - 1.0
    assert f.outcome.status is SliceStatus.ABORTED and f.outcome.fault_code is FaultCode.FT_STALE
    assert f.outcome.end_state == "retracted, quick-stopped" and f.plant.quick_stopped


@pytest.mark.timeout(60)
def test_stale_ahrs_retracts_until_the_force_is_released() -> None:
    f = scan_with_fault(lambda p, s, t: setattr(p, "ahrs_stall_at_s", t))
    assert_tripped(f, FaultCode.AHRS_STALE, SafetyAction.RETRACT, CFG.ahrs_stale_s)
    assert_theta_frozen_after(f)
    assert f.plant.contact_force_n() < CFG.force_contact_n
    assert "AHRS" in f.outcome.reason and f.plant.quick_stopped


@pytest.mark.timeout(60)
def test_stiffening_over_half_a_second_keeps_the_true_force_below_limit_plus_half_a_newton() -> None:
    # a ramp the safety invariant is owed for (docs/safety.md): 4x stiffer over 0.5 s mid-sweep
    f = scan_with_fault(lambda p, s, t: p.stiffen(t, 0.5, 4.0))
    assert f.plant.max_true_force_n <= CFG.force_limit_n + 0.5
    # the PI follows a ramp this slow: the force stays under the limit and the scan completes
    assert f.outcome.status is SliceStatus.COMPLETE and f.outcome.fault_code is None, f.outcome.reason
    assert f.plant.max_true_force_n < CFG.force_limit_n


@pytest.mark.timeout(60)
def test_force_limit_retracts_until_the_force_is_released() -> None:
    # a sudden 10x stiffening (faster than any loop can follow): the limit trips
    f = scan_with_fault(lambda p, s, t: p.stiffen(t, 0.0, 10.0))
    v = assert_tripped(f, FaultCode.FORCE_LIMIT, SafetyAction.RETRACT)
    assert v.t_s - f.t_fault_s <= CFG.period_s + EPS                 # the next cycle sees it
    assert_theta_frozen_after(f)
    assert f.plant.contact_force_n() < CFG.force_contact_n
    force_at_trip = next(c.report.feedback.force_comp_n for c in f.cycles if c.report.verdict.tripped)
    assert force_at_trip is not None and force_at_trip > CFG.force_limit_n
    assert f.outcome.end_state == "retracted, quick-stopped"


@pytest.mark.timeout(60)
def test_lost_r_drive_heartbeat_quick_stops_and_nothing_more_is_sent() -> None:
    f = scan_with_fault(lambda p, s, t: p.heartbeat_lost.__setitem__("r", t))
    assert_tripped(f, FaultCode.HEARTBEAT_LOST, SafetyAction.QUICK_STOP, CFG.heartbeat_timeout_s)
    assert f.plant.quick_stop_t_s == pytest.approx(f.t_detect_s)
    assert f.sent_after(f.t_detect_s - EPS) == []
    assert f.outcome.end_state == "quick-stopped"


@pytest.mark.timeout(60)
def test_lost_theta_heartbeat_still_takes_the_probe_off_the_skin() -> None:
    f = scan_with_fault(lambda p, s, t: p.heartbeat_lost.__setitem__("theta", t))
    assert_tripped(f, FaultCode.HEARTBEAT_LOST, SafetyAction.RETRACT, CFG.heartbeat_timeout_s)
    assert f.plant.contact_force_n() < CFG.force_contact_n and f.plant.quick_stopped


@pytest.mark.timeout(60)
def test_drive_fault_emcy_retracts_then_stops_with_the_code_in_the_reason() -> None:
    f = scan_with_fault(lambda p, s, t: p.drive_faults.__setitem__("psi", 0x8611))
    v = f.sequencer.supervisor.verdict
    assert v.code is FaultCode.DRIVE_FAULT and "0x8611" in v.reason
    assert v.t_s - f.t_fault_s <= CFG.period_s + EPS                # seen at the next cycle
    assert f.plant.contact_force_n() < CFG.force_contact_n and f.plant.quick_stopped


@pytest.mark.timeout(60)
def test_imaging_host_lost_retracts_lifts_off_and_goes_home() -> None:
    f = scan_with_fault(lambda p, s, t: s.set_imaging_alive(False))
    assert f.outcome.fault_code is FaultCode.IMAGING_LOST
    assert f.t_detect_s - f.t_fault_s <= CFG.period_s + EPS
    assert f.outcome.end_state == "home" and not f.plant.quick_stopped
    assert f.plant.pos["r"] == pytest.approx(ROBOT.joint("r").home, abs=0.1)


@pytest.mark.timeout(60)
def test_imaging_loss_is_ignored_when_configured_so() -> None:
    cfg = ControlConfig(imaging_lost_abort=False)
    f = scan_with_fault(lambda p, s, t: s.set_imaging_alive(False), config=cfg)
    assert f.outcome.status is SliceStatus.COMPLETE


@pytest.mark.timeout(60)
def test_estop_quick_stops_at_the_next_cycle() -> None:
    f = scan_with_fault(lambda p, s, t: s.estop("test"))
    assert_tripped(f, FaultCode.ESTOP, SafetyAction.QUICK_STOP)
    assert f.plant.quick_stop_t_s is not None and f.plant.quick_stop_t_s - f.t_fault_s <= CFG.period_s + EPS
    assert f.outcome.status is SliceStatus.ABORTED and f.outcome.end_state == "quick-stopped"


@pytest.mark.timeout(60)
def test_a_command_outside_the_joint_limits_is_never_sent() -> None:
    # a plan close to the r limit over tissue far too soft: the force loop pushes r past 20 mm
    def low_plan(arcs: object, a: float, b: float, d: float) -> RefPlan:
        return RefPlan(tuple(RefPose(th, 23.0, 0.0) for th in (85.0, 90.0, 95.0)))

    params = PlantParams(center_x_mm=0.0, center_y_mm=-34.75, radius_mm=58.75)  # surface at r = 24 mm (θ 90)
    clock = ManualClock()
    plant = Plant(clock, ROBOT, params, stiffness_scale=0.05)
    seq = ScanSequencer(plant, clock, CFG, ROBOT, FeedbackModel.from_config(CFG, GravityModel(0.15)))
    outcome = seq.run(_planned(ScanRequest(rig_id="rig0", sender="test", z_mm=(105.4,), theta_from_deg=85.0,
                                           theta_to_deg=95.0, dtheta_deg=5.0), CFG, low_plan))
    assert outcome.fault_code is FaultCode.COMMAND_LIMIT
    assert plant.sent, "the approach ran in CSP"
    assert all(not outside_limits(p, ROBOT) for _, p in plant.sent)
    assert all(not outside_limits(p, ROBOT) for _, p in plant.moves)
    assert plant.contact_force_n() < CFG.force_contact_n


# ----------------------------------------------------------------------------- the supervisor alone


def _meas(ft_age_s: float = 0.001, ahrs_age_s: float = 0.005, hb_age_s: float = 0.01,
          fault: tuple[str, int] | None = None, disabled: str | None = None) -> Measurements:
    drives = {j: DriveHealth(j, j != disabled, fault[1] if fault and fault[0] == j else None, hb_age_s)
              for j in JOINT_NAMES}
    return Measurements(joints=JointPose(z_mm=100.0, theta_deg=90.0, r_mm=35.0, psi_deg=0.0),
                        positions_valid=True, ft=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0), ft_age_s=ft_age_s,
                        ahrs_roll_deg=0.0, ahrs_age_s=ahrs_age_s, drives=drives)


def _fb(force_n: float | None = 2.5) -> Feedback:
    return Feedback(force_axial_n=force_n, force_comp_n=force_n, psi_ahrs_deg=0.0, axis_deg=90.0,
                    ft_age_s=0.001, ahrs_age_s=0.005)


OK_SIGNALS = SignalsSnapshot(None, None, True)


@pytest.mark.parametrize(("meas", "fb", "code", "action"), [
    (_meas(ft_age_s=0.0601), _fb(None), FaultCode.FT_STALE, SafetyAction.RETRACT_OPEN_LOOP),
    (_meas(ft_age_s=math.inf), _fb(None), FaultCode.FT_STALE, SafetyAction.RETRACT_OPEN_LOOP),
    (_meas(ahrs_age_s=0.1001), _fb(), FaultCode.AHRS_STALE, SafetyAction.RETRACT),
    # r among them
    (_meas(hb_age_s=CFG.heartbeat_timeout_s + 1e-4), _fb(), FaultCode.HEARTBEAT_LOST, SafetyAction.QUICK_STOP),
    (_meas(fault=("z", 0x7320)), _fb(), FaultCode.DRIVE_FAULT, SafetyAction.RETRACT),
    (_meas(fault=("r", 0x2310)), _fb(), FaultCode.DRIVE_FAULT, SafetyAction.QUICK_STOP),
    (_meas(disabled="theta"), _fb(), FaultCode.DRIVE_DISABLED, SafetyAction.RETRACT),
    (_meas(), _fb(6.01), FaultCode.FORCE_LIMIT, SafetyAction.RETRACT),
])
def test_each_condition_trips_just_past_its_threshold(meas: Measurements, fb: Feedback, code: FaultCode,
                                                      action: SafetyAction) -> None:
    sup = SafetySupervisor(CFG, ROBOT)
    v = sup.check(1.0, meas, fb, OK_SIGNALS)
    assert v.action is action
    assert v.t_s == 1.0
    # the first condition recorded for the worst action carries the code we injected
    assert v.code is code


def test_just_inside_every_threshold_is_ok() -> None:
    sup = SafetySupervisor(CFG, ROBOT)
    meas = _meas(ft_age_s=0.0599, ahrs_age_s=0.0999, hb_age_s=CFG.heartbeat_timeout_s - 1e-4)
    v = sup.check(1.0, meas, _fb(5.99), OK_SIGNALS)
    assert not v.tripped and v.state is SafetyState.OK


def test_a_disabled_drive_is_fine_before_the_scan_enables_it() -> None:
    sup = SafetySupervisor(CFG, ROBOT)
    assert not sup.check(0.0, _meas(disabled="r"), _fb(), OK_SIGNALS, require_enabled=False).tripped


def test_trips_latch_and_only_upgrade() -> None:
    sup = SafetySupervisor(CFG, ROBOT)
    first = sup.check(1.0, _meas(), _fb(7.0), OK_SIGNALS)
    assert first.code is FaultCode.FORCE_LIMIT and first.state is SafetyState.RETRACTING
    assert sup.check(1.02, _meas(), _fb(1.0), OK_SIGNALS) == first            # latched
    worse = sup.check(1.04, _meas(), _fb(1.0), SignalsSnapshot(None, "operator", True))
    assert worse.action is SafetyAction.QUICK_STOP and worse.code is FaultCode.ESTOP
    assert "after: radial force" in worse.reason and worse.state is SafetyState.STOPPED
    sup.arm()
    assert not sup.verdict.tripped


def test_signals_and_command_checks() -> None:
    sup = SafetySupervisor(CFG, ROBOT)
    assert sup.check(0.0, _meas(), _fb(), SignalsSnapshot("operator abort", None, True)).code is FaultCode.SCAN_ABORT
    sup.arm()
    assert sup.check(0.0, _meas(), _fb(), SignalsSnapshot(None, None, False)).code is FaultCode.IMAGING_LOST
    sup.arm()
    assert not sup.check(0.0, _meas(), _fb(), SignalsSnapshot(None, None, False), require_imaging=False).tripped
    bad = JointPose(z_mm=100.0, theta_deg=90.0, r_mm=19.9, psi_deg=31.0)
    v = sup.check_command(0.5, bad, force_available=True)
    assert v.code is FaultCode.COMMAND_LIMIT and "r 19.900 mm" in v.reason and "psi 31.000 deg" in v.reason
    assert not sup.check_command(0.5, JointPose(z_mm=0.0, theta_deg=20.0, r_mm=60.0, psi_deg=-30.0), True).tripped


def test_external_signals_keep_the_first_reason_until_cleared() -> None:
    s = ExternalSignals()
    s.request_abort("first")
    s.request_abort("second")
    s.estop()
    snap = s.snapshot()
    assert snap.abort_reason == "first" and snap.estop_reason == "operator emergency stop"
    s.clear_requests()
    assert s.snapshot() == SignalsSnapshot(None, None, True)
