"""The scan sequencer (Fig. 11) and the stiffness routine (§3.1) against the unit-test plant."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import pytest

from control_host.clock import ManualClock
from control_host.config import ControlConfig, HomingMode
from control_host.gravity import FeedbackModel, GravityModel
from control_host.host_config import ControlHostConfig
from control_host.node import ControlNode
from control_host.plan_track import PlanLike
from control_host.planner import Plan, plan_sweep
from control_host.rig_io import JointSpeeds
from control_host.safety import ExternalSignals, FaultCode, outside_limits
from control_host.scan_job import (
    PlannedScan,
    PlanRejected,
    RequestRejected,
    plan_scan,
    request_problems,
    resolve_scan,
)
from control_host.sequencer import ScanOutcome, ScanSequencer, SequencerCycle
from control_host.stiffness import run_stiffness
from shared_schema.codec import decode, encode
from shared_schema.errors import DeviceTimeoutError, FitError, PlanningError
from shared_schema.messages import Arc, ControlState, JointPose, SafetyState, ScanPhase, ScanRequest, SliceStatus
from shared_schema.robot import load_robot
from tests.unit.plant import PHANTOM_ARC, Plant, PlantMove, PlantParams, RefPlan, RefPose, exact_planner

ROBOT = load_robot()
R_MAX = ROBOT.joint("r").max


def request(z_mm: tuple[float, ...], **fields: Any) -> ScanRequest:
    """A ScanRequest as a client sends it (the request's own defaults for the rest)."""
    return ScanRequest(rig_id="rig0", sender="test", z_mm=z_mm, **fields)


def planned(req: ScanRequest, config: ControlConfig | None = None, planner: Callable[..., PlanLike] | None = None,
            arc_source: Callable[[float], tuple[Arc, ...]] | None = None) -> PlannedScan:
    """What the node does with an accepted request: resolve it, then fit and plan every slice, once."""
    cfg = config or ControlConfig()
    return plan_scan(resolve_scan(req, cfg, ROBOT), arc_source or (lambda z: (PHANTOM_ARC,)),
                     planner or exact_planner(ROBOT), cfg, ROBOT)


class Harness:
    """A plant, a sequencer and everything they report."""

    def __init__(self, config: ControlConfig | None = None, params: PlantParams | None = None,
                 on_cycle: Callable[[Harness, SequencerCycle], None] | None = None,
                 plant_cls: type[Plant] = Plant) -> None:
        self.config = config or ControlConfig()
        self.clock = ManualClock()
        self.plant = plant_cls(self.clock, ROBOT, params or PlantParams())
        self.signals = ExternalSignals()
        self.status: list[tuple[ScanPhase, float, int, str]] = []
        self.cycles: list[SequencerCycle] = []
        self._user_cycle = on_cycle

        def cycle(c: SequencerCycle) -> None:
            self.cycles.append(c)
            if self._user_cycle is not None:
                self._user_cycle(self, c)

        self.sequencer = ScanSequencer(
            self.plant, self.clock, self.config, ROBOT, FeedbackModel.from_config(self.config, GravityModel(0.15)),
            signals=self.signals, on_status=lambda *a: self.status.append(a), on_cycle=cycle)

    def run(self, req: ScanRequest, planner: Callable[..., PlanLike] | None = None) -> ScanOutcome:
        return self.sequencer.run(planned(req, self.config, planner))

    def phases(self) -> list[ScanPhase]:
        out: list[ScanPhase] = []
        for phase, *_ in self.status:
            if not out or out[-1] is not phase:
                out.append(phase)
        return out


def published_state(cycle: SequencerCycle) -> ControlState:
    """The ControlState the control host's node publishes for ``cycle`` (its own queueing code)."""
    node = ControlNode(ControlHostConfig(), ROBOT, rig_factory=lambda: pytest.fail("no rig is opened here"))
    node._queue_state("scan-1", cycle)
    return node._states.get_nowait()


@pytest.mark.timeout(60)
def test_two_slice_scan_completes_and_reports_per_slice_stats() -> None:
    h = Harness()
    outcome = h.run(request((105.4, 130.0)))
    assert outcome.status is SliceStatus.COMPLETE, outcome.reason
    assert outcome.reason == "" and outcome.fault_code is None
    assert [s.z_mm for s in outcome.slices] == [105.4, 130.0]
    for s in outcome.slices:
        assert s.status is SliceStatus.COMPLETE and s.reason == "" and s.force is not None
        assert s.arcs == (PHANTOM_ARC,)
        assert abs(s.force.mean_n - 2.5) <= 0.05 and s.force.std_n <= 0.1
        assert s.force.max_n < ControlConfig().force_limit_n
        assert s.theta_first_deg == pytest.approx(45.0, abs=0.3) and s.theta_last_deg == pytest.approx(127.0, abs=0.3)
        assert s.n_steps == 165 and s.n_cycles >= 165 and s.psi_error_max_deg is not None and s.psi_error_max_deg < 0.2
    assert outcome.force is not None and outcome.force.n == sum(s.n_cycles for s in outcome.slices)
    assert outcome.force_ref_n == 2.5
    assert outcome.loop.rate_hz == 50.0 and outcome.loop.overruns == 0
    assert outcome.loop.period_p99_ms == pytest.approx(20.0)
    assert outcome.loop.n_cycles == len(h.cycles)
    assert outcome.end_state == "home"
    assert h.plant.pos["r"] == pytest.approx(R_MAX, abs=0.1) and h.plant.pos["z"] == pytest.approx(0.0, abs=0.1)
    # Fig. 11 order (fitting and planning came before the scan was accepted): home, then per Z: move,
    # position, approach, sweep, lift off — the mid-thigh slice (the first of two) then its screening
    # indentation (tests/unit/test_indentation.py); then home
    per_slice = [ScanPhase.MOVING_Z, ScanPhase.POSITIONING, ScanPhase.APPROACH, ScanPhase.SWEEP, ScanPhase.LIFT_OFF]
    indentation = [*per_slice[:3], ScanPhase.INDENTATION, ScanPhase.LIFT_OFF]
    assert h.phases() == [ScanPhase.HOMING, *per_slice, *indentation, *per_slice, ScanPhase.HOMING,
                          ScanPhase.COMPLETE]
    progress = [p for _, p, _, _ in h.status]
    assert progress == sorted(progress) and progress[-1] == 1.0
    # every set-point and every move target inside the limits; CSP set-points at the slice's Z
    assert all(not outside_limits(p, ROBOT) for _, p in h.plant.sent + h.plant.moves)
    assert {round(p.z_mm, 1) for _, p in h.plant.sent} == {105.4, 130.0}
    # the probe only ever travels in θ/ψ with r retracted: each move changes r or keeps r at its max
    for start, (_, target) in zip(h.plant.move_starts, h.plant.moves, strict=True):
        if abs(target.theta_deg - start.theta_deg) > 0.1 or abs(target.psi_deg - start.psi_deg) > 0.1:
            assert target.r_mm == R_MAX and start.r_mm == pytest.approx(R_MAX, abs=0.1)
    assert len(h.plant.biased_at) == 4      # in air: at home, before each approach, before the indentation
    numbers = [c.report.cycle for c in h.cycles]
    assert numbers == list(range(len(numbers)))             # cycle numbers run on across slices
    assert [c.slice_index for c in h.cycles] == sorted(c.slice_index for c in h.cycles)
    states = {c.phase for c in h.cycles}
    assert states == {ScanPhase.APPROACH, ScanPhase.SWEEP, ScanPhase.INDENTATION, ScanPhase.LIFT_OFF}
    assert all(c.force_ref_n == 2.5 for c in h.cycles)
    # what the node publishes for a cycle: a wire-ready ControlState of that cycle
    c = h.cycles[300]
    msg = published_state(c)
    assert decode(encode(msg), ControlState) == msg
    assert msg.scan_id == "scan-1" and msg.cycle == 300 and msg.phase is c.phase is ScanPhase.SWEEP
    assert msg.safety is SafetyState.OK and msg.force_ref_n == 2.5 and msg.loop_period_ms == pytest.approx(20.0)
    assert msg.commanded == c.report.sent and msg.measured == c.report.measurements.joints
    assert msg.planned == c.report.command.planned and msg.force_comp_n == c.report.feedback.force_comp_n


@pytest.mark.timeout(60)
def test_abort_mid_sweep_retracts_lifts_off_and_goes_home() -> None:
    def abort_at_sweep_30(h: Harness, c: SequencerCycle) -> None:
        if sum(x.phase is ScanPhase.SWEEP for x in h.cycles) == 30:
            h.signals.request_abort("operator pressed stop")

    h = Harness(on_cycle=abort_at_sweep_30)
    outcome = h.run(request((105.4, 130.0)))
    assert outcome.status is SliceStatus.ABORTED and outcome.fault_code is FaultCode.SCAN_ABORT
    assert outcome.reason == "scan aborted: operator pressed stop"
    assert len(outcome.slices) == 1 and outcome.slices[0].status is SliceStatus.ABORTED
    assert outcome.slices[0].reason == outcome.reason
    last_theta = outcome.slices[0].theta_last_deg
    assert last_theta is not None and 45.0 < last_theta < 70.0       # stopped early in the sweep
    retract = [c for c in h.cycles if c.phase is ScanPhase.RETRACTING]
    assert retract and retract[-1].report.feedback.force_comp_n is not None
    assert retract[-1].report.feedback.force_comp_n < ControlConfig().force_contact_n
    assert published_state(retract[0]).safety is SafetyState.RETRACTING
    assert outcome.end_state == "home" and h.plant.pos["r"] == pytest.approx(R_MAX, abs=0.1)
    assert {round(p.z_mm, 1) for _, p in h.plant.sent} == {105.4}   # the second slice never started
    assert 0 < outcome.slices[0].n_steps < 165
    assert h.phases()[-3:] == [ScanPhase.RETRACTING, ScanPhase.HOMING, ScanPhase.ABORTED]


@pytest.mark.timeout(60)
def test_abort_from_another_thread_is_honoured() -> None:
    in_sweep, abort_sent = threading.Event(), threading.Event()

    def wait_for_the_operator(h: Harness, c: SequencerCycle) -> None:
        if c.phase is ScanPhase.SWEEP and not in_sweep.is_set():
            in_sweep.set()
            assert abort_sent.wait(10.0)

    h = Harness(on_cycle=wait_for_the_operator)

    def operator() -> None:
        if in_sweep.wait(30.0):
            h.signals.request_abort("from the Zenoh thread")
        abort_sent.set()

    t = threading.Thread(target=operator, daemon=True)
    t.start()
    try:
        outcome = h.run(request((105.4,)))
    finally:
        abort_sent.set()
        t.join(10.0)
    assert outcome.fault_code is FaultCode.SCAN_ABORT and outcome.reason == "scan aborted: from the Zenoh thread"
    assert outcome.end_state == "home"


@pytest.mark.parametrize("bad_slice", [0, 1])
def test_a_failing_plan_rejects_the_scan_before_anything_moves(bad_slice: int) -> None:
    good = exact_planner(ROBOT)
    calls: list[int] = []

    def planner(arcs: tuple[Arc, ...], a: float, b: float, d: float) -> RefPlan:
        calls.append(1)
        if len(calls) - 1 == bad_slice:
            raise PlanningError("psi would leave its limit at theta 130", joint="psi", limit=30.0)
        return good(arcs, a, b, d)

    with pytest.raises(PlanRejected) as rejected:
        planned(request((105.4, 130.0)), planner=planner)
    assert rejected.value.code is FaultCode.PLAN_REJECTED
    z = (105.4, 130.0)[bad_slice]
    assert rejected.value.reason == (f"slice {bad_slice} (Z {z:g} mm): plan rejected: "
                                     "psi would leave its limit at theta 130")
    assert len(calls) == bad_slice + 1                       # the first failing slice rejects the scan


def test_a_plan_with_a_pose_outside_the_limits_or_no_room_for_the_standoff_is_rejected_too() -> None:
    outside = RefPlan((RefPose(80.0, 33.0, 0.0), RefPose(81.0, 33.0, 31.0)))
    with pytest.raises(PlanRejected, match=r"slice 0 \(Z 105.4 mm\): plan rejected: planned pose outside limits: "
                                           r"psi 31.000"):
        planned(request((105.4,)), planner=lambda arcs, a, b, d: outside)
    no_room = RefPlan((RefPose(80.0, R_MAX - 0.5, 0.0), RefPose(81.0, R_MAX - 0.5, 0.0)))
    with pytest.raises(PlanRejected, match="leaves no stand-off below r max"):
        planned(request((105.4,)), planner=lambda arcs, a, b, d: no_room)
    # 3 mm of room: the stand-off shrinks to what there is
    tight = planned(request((105.4,)), planner=lambda arcs, a, b, d: RefPlan(
        (RefPose(80.0, R_MAX - 3.0, 0.0), RefPose(81.0, R_MAX - 3.0, 0.0))))
    assert tight.slices[0].standoff_mm == pytest.approx(3.0) and tight.slices[0].n_poses == 2


def test_no_arcs_and_stale_sensors_refuse_the_scan_before_anything_moves() -> None:
    def no_arcs(z: float) -> tuple[Arc, ...]:
        raise FitError("too few surface points (3)")

    with pytest.raises(PlanRejected) as rejected:
        planned(request((105.4,)), arc_source=no_arcs)
    assert rejected.value.code is FaultCode.ARCS_UNAVAILABLE
    assert rejected.value.reason == "slice 0 (Z 105.4 mm): no arcs: too few surface points (3)"
    h = Harness()
    h.plant.ahrs_stall_at_s = 0.0
    h.clock.advance(0.5)
    outcome = h.run(request((105.4,)))
    assert outcome.fault_code is FaultCode.AHRS_STALE and outcome.end_state == "not moved"
    assert outcome.slices == () and outcome.status is SliceStatus.ABORTED
    assert h.plant.moves == [] and not h.plant.quick_stopped


@pytest.mark.timeout(60)
def test_no_contact_aborts_and_goes_home() -> None:
    h = Harness(params=PlantParams(center_y_mm=PHANTOM_ARC.center_y_mm - 25.0))
    outcome = h.run(request((105.4,)))
    assert outcome.fault_code is FaultCode.NO_CONTACT and outcome.end_state == "home"
    assert outcome.reason.startswith("no contact after ") and outcome.slices[0].reason == outcome.reason
    assert h.plant.max_true_force_n == 0.0


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("mode", "valid", "homed"), [
    (HomingMode.IF_INVALID, False, 1), (HomingMode.IF_INVALID, True, 0),
    (HomingMode.ALWAYS, True, 1), (HomingMode.NEVER, False, 0)])
def test_homing_is_configurable(mode: HomingMode, valid: bool, homed: int) -> None:
    h = Harness(config=ControlConfig(homing=mode))
    h.plant.positions_valid = valid
    outcome = h.run(request((105.4,), theta_from_deg=80.0, theta_to_deg=100.0))
    assert outcome.status is SliceStatus.COMPLETE
    assert h.plant.homed_count == homed


def test_a_request_is_resolved_and_validated_once_with_every_reason() -> None:
    cfg = ControlConfig()
    spec = resolve_scan(request((105.4,)), cfg, ROBOT)
    # the request's own defaults: the paper's sweep at 2.5 N and 25 °/s, as many arcs as the surface needs
    assert (spec.theta_from_deg, spec.theta_to_deg, spec.dtheta_deg) == (45.0, 127.0, 0.5)
    assert (spec.force_ref_n, spec.theta_speed_deg_s, spec.plan_method, spec.arcs) == (2.5, 25.0, "exact", "auto")
    with pytest.raises(RequestRejected) as rejected:
        resolve_scan(request((), dtheta_deg=0.0, force_ref_n=8.0), cfg, ROBOT)
    assert rejected.value.reasons == ("no Z slice requested", "δθ 0° must be in [0.1, 5]° (the θ resolution is 0.1°)",
                                      "F_ref 8 N must lie in (0.2, 6) N (the force limit)")
    z = ROBOT.joint("z")
    with pytest.raises(RequestRejected, match=rf"Z 250 mm is outside the stroke \[{z.min:g}, {z.max:g}\] mm"):
        resolve_scan(request((250.0,)), cfg, ROBOT)
    with pytest.raises(RequestRejected, match="θ from 10° is outside the θ limits"):
        resolve_scan(request((105.4,), theta_from_deg=10.0), cfg, ROBOT)
    # what the CLI checks before sending: the rules of any rig, not this rig's strokes or force limit
    assert request_problems(request((250.0,), force_ref_n=8.0)) == []
    assert request_problems(request((105.4,), theta_speed_deg_s=0.0, dtheta_deg=float("nan"))) == [
        "scan values must be finite numbers", "δθ nan° must be in [0.1, 5]° (the θ resolution is 0.1°)",
        "θ speed 0°/s must be in (0, 60]°/s"]


@pytest.mark.timeout(60)
def test_scan_at_a_requested_force_and_speed() -> None:
    h = Harness()
    outcome = h.run(request((105.4,), theta_from_deg=60.0, theta_to_deg=110.0, dtheta_deg=1.0,
                            force_ref_n=3.5, theta_speed_deg_s=10.0))
    assert outcome.status is SliceStatus.COMPLETE and outcome.force is not None
    assert abs(outcome.force.mean_n - 3.5) <= 0.05 and outcome.force_ref_n == 3.5
    assert outcome.slices[0].n_cycles >= 50.0 / 10.0 * 50   # 5 s of sweep at 50 Hz
    assert outcome.slices[0].n_steps == 51


# ----------------------------------------------------------------------------- stiffness (§3.1, Eq. 20)


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("k_n_per_mm", "limited"), [(0.676, True), (0.3, False)])
def test_stiffness_within_ten_percent_of_the_plant(k_n_per_mm: float, limited: bool) -> None:
    clock = ManualClock()
    plant = Plant(clock, ROBOT, PlantParams(stiffness_n_per_mm=k_n_per_mm, ft_noise_n=0.01))
    cfg = ControlConfig()
    out = run_stiffness(plant, clock, cfg, ROBOT, FeedbackModel.from_config(cfg, GravityModel(0.15)), 10.0,
                        z_mm=105.4)
    assert out.ok, out.reason
    assert out.stiffness_n_per_mm is not None and out.push_mm is not None and out.force_final_n is not None
    assert abs(out.stiffness_n_per_mm - k_n_per_mm) <= 0.1 * k_n_per_mm
    assert out.limited_by_force is limited
    if limited:   # 10 mm of 0.676 N/mm would be 6.8 N: the push stops at 90 % of the 6 N limit
        assert out.push_mm < 10.0 and out.force_final_n <= cfg.force_limit_n
    else:
        assert out.push_mm == pytest.approx(10.0, abs=0.1)
    assert out.force_initial_n is not None and abs(out.force_initial_n) < cfg.force_contact_n
    assert plant.max_true_force_n < cfg.force_limit_n
    assert plant.pos["r"] == pytest.approx(R_MAX, abs=0.1)        # lifted off at the end
    thetas = {round(p.theta_deg, 6) for _, p in plant.sent}
    assert thetas == {90.0} and {p.psi_deg for _, p in plant.sent} == {0.0}


@pytest.mark.timeout(60)
def test_stiffness_routine_aborts_safely_on_a_stale_ft_stream() -> None:
    clock = ManualClock()
    plant = Plant(clock, ROBOT)
    cfg = ControlConfig()
    sent_count: list[int] = []

    def on_cycle(report: object) -> None:
        sent_count.append(1)
        if len(sent_count) == 200:
            plant.ft_stall_at_s = clock.now_s()

    out = run_stiffness(plant, clock, cfg, ROBOT, FeedbackModel.from_config(cfg, GravityModel(0.15)), 10.0,
                        z_mm=105.4, on_cycle=on_cycle)
    assert not out.ok and out.fault_code is FaultCode.FT_STALE
    assert plant.contact_force_n() == 0.0 and plant.quick_stopped


@pytest.mark.timeout(60)
@pytest.mark.parametrize("method", ["exact", "paper"])
def test_the_real_planner_drives_the_sequencer(method: str) -> None:
    def planner(arcs: tuple[Arc, ...], a: float, b: float, d: float) -> Plan:
        return plan_sweep(arcs, a, b, d, method=method, robot=ROBOT)

    reference = exact_planner(ROBOT)((PHANTOM_ARC,), 45.0, 127.0, 0.5)
    real = plan_sweep((PHANTOM_ARC,), 45.0, 127.0, 0.5, method="exact", robot=ROBOT)
    # the plant's geometry and the planner's agree (the plant is a fair judge of normality)
    assert max(abs(p.r_mm - q.r_mm) for p, q in zip(reference.poses, real.poses, strict=True)) < 1e-6
    h = Harness()
    outcome = h.run(request((105.4,)), planner=planner)
    assert outcome.status is SliceStatus.COMPLETE, outcome.reason
    assert outcome.force is not None and abs(outcome.force.mean_n - 2.5) <= 0.05 and outcome.force.std_n <= 0.1


class FlakyPlant(Plant):
    """A plant whose third profile move times out."""

    def start_move(self, pose: JointPose, speeds: JointSpeeds) -> PlantMove:
        if len(self.moves) == 2:
            raise DeviceTimeoutError("theta move did not finish in 30 s")
        return super().start_move(pose, speeds)


@pytest.mark.timeout(60)
def test_a_device_error_during_a_move_quick_stops_and_aborts() -> None:
    h = Harness(plant_cls=FlakyPlant)
    outcome = h.run(request((105.4,)))
    assert outcome.fault_code is FaultCode.DEVICE_ERROR and "did not finish" in outcome.reason
    assert outcome.end_state == "quick-stopped" and h.plant.quick_stopped
    assert h.plant.sent == []


@pytest.mark.timeout(60)
def test_a_failing_telemetry_callback_does_not_stop_the_scan() -> None:
    def broken(h: Harness, c: SequencerCycle) -> None:
        raise RuntimeError("viewer bug")

    h = Harness(on_cycle=broken)
    outcome = h.run(request((105.4,), theta_from_deg=80.0, theta_to_deg=100.0))
    assert outcome.status is SliceStatus.COMPLETE
    assert len(h.cycles) > 100
