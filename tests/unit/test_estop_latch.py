"""EStop, the latch, the operator's reset and release, bounded requests — the control host's node
against the unit-test plant, with its real Zenoh session on loopback (issue 11, items 2, 3, 5)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from control_host.calibration_file import load_calibration, store_section
from control_host.clock import ManualClock
from control_host.config import ControlConfig
from control_host.gravity import FeedbackModel, GravityModel
from control_host.host_config import ControlHostConfig
from control_host.node import ControlNode
from control_host.plan_track import PlanLike
from control_host.planner import PlanMethod
from control_host.rig_io import RigIdentity
from control_host.safety import ExternalSignals, FaultCode
from control_host.scan_job import MAX_POSES, request_problems, resolve_stiffness, stiffness_problems
from control_host.sequencer import ScanSequencer
from shared_schema import messages as m
from shared_schema.codec import decode, encode
from shared_schema.robot import load_robot
from shared_schema.transport import close_session, listen_endpoints, make_config, open_session
from tests.unit.plant import PHANTOM_ARC, Plant, PlantParams, exact_planner
from tests.unit.test_sequencer import planned, request

ROBOT = load_robot()
R_MAX = ROBOT.joint("r").max
SHORT = {"theta_from_deg": 80.0, "theta_to_deg": 100.0}     # a short sweep: the tests are about the latch


class NodePlant(Plant):
    """The plant as the node's rig: drives disabled at power-up, as the hardware rig leaves them."""

    def __init__(self, clock: ManualClock, params: PlantParams | None = None) -> None:
        super().__init__(clock, ROBOT, params or PlantParams())
        self.enabled = False
        self.closed = False
        self.on_csp: Callable[[int], None] | None = None

    def command_csp(self, pose: m.JointPose) -> m.JointPose:
        sent = super().command_csp(pose)
        if self.on_csp is not None:
            self.on_csp(len(self.sent))
        return sent

    def close(self) -> None:
        self.closed = True


class Host:
    """A started ControlNode on a NodePlant, its planner the plant's exact one (arcs given)."""

    def __init__(self, plant: NodePlant | None = None, config: ControlHostConfig | None = None,
                 before_plan: Callable[[], None] | None = None) -> None:
        self.clock = ManualClock()
        self.plant = plant or NodePlant(self.clock)
        self.plant.clock = self.clock
        self.node = ControlNode(config or ControlHostConfig(allow_given_arcs=True), ROBOT, lambda: self.plant,
                                clock=self.clock)
        good = exact_planner(ROBOT)

        def planner(method: PlanMethod) -> Callable[..., PlanLike]:
            def plan(arcs: tuple[m.Arc, ...], a: float, b: float, d: float) -> PlanLike:
                if before_plan is not None:
                    before_plan()
                return good(arcs, a, b, d)
            return plan

        self.node._planner = planner  # type: ignore[method-assign]
        self.statuses: list[tuple[m.ScanPhase, str]] = []
        publish = self.node._status

        def status(job: Any, phase: m.ScanPhase, progress: float, i: int, message: str,
                   control: m.ControlSummary | None = None) -> None:
            self.statuses.append((phase, message))
            publish(job, phase, progress, i, message, control)

        self.node._status = status  # type: ignore[method-assign]
        self.node.start()
        self.node.signals.set_imaging_alive(True)   # as if the imaging host's token were there

    def scan(self, **fields: Any) -> m.ScanReply:
        return self.node._on_scan(request((105.4,), given_arcs=(PHANTOM_ARC,), **{**SHORT, **fields}))

    def wait_idle(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.node._job is not None or self.node._busy.locked():
            assert time.monotonic() < deadline, "the scan did not end"
            time.sleep(0.01)

    def final(self) -> tuple[m.ScanPhase, str]:
        """The last scan's final status (phase, message)."""
        return self.statuses[-1]

    def stop(self) -> None:
        self.node.stop()


@pytest.fixture
def host() -> Iterator[Host]:
    h = Host()
    try:
        yield h
    finally:
        h.stop()


def _client(node: ControlNode) -> zenoh.Session:
    assert node._session is not None
    return open_session(make_config(connect=listen_endpoints(node._session)))


def _put_until(session: zenoh.Session, key: str, payload: bytes, done: Callable[[], bool], what: str) -> None:
    """Put ``payload`` until ``done()`` (a fresh session needs a moment before its puts are routed)."""
    deadline = time.monotonic() + 20.0
    while not done():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        session.put(key, payload)
        time.sleep(0.05)


@pytest.mark.timeout(60)
def test_drives_stay_disabled_at_start_and_the_first_motion_enables_them(host: Host) -> None:
    assert host.node.interlock.reason is None
    assert host.plant.enable_count == 0 and not host.plant.enabled
    reply = host.scan()
    assert reply.accepted, reply.reasons
    host.wait_idle()
    assert host.final() == (m.ScanPhase.COMPLETE, "")
    assert host.plant.enable_count == 1 and host.plant.reset_count == 0


@pytest.mark.timeout(60)
def test_an_estop_while_the_scan_is_planned_latches_and_nothing_moves() -> None:
    """Finding: ``clear_requests()`` after the arc fit erased an EStop that came while planning."""
    estop_in: list[Host] = []

    def estop_during_planning() -> None:
        h = estop_in[0]
        client = _client(h.node)
        try:
            _put_until(client, h.node.keys.estop, encode(m.EStop(rig_id="rig0", sender="test", reason="planning")),
                       lambda: h.node.interlock.reason is not None, "the EStop to latch")
        finally:
            close_session(client)

    h = Host(before_plan=estop_during_planning)
    estop_in.append(h)
    try:
        reply = h.scan()
        assert not reply.accepted and reply.refused_by_state
        assert reply.reasons == ("latched: EStop from test: planning — sarcoscan estop --reset to clear it",)
        assert h.plant.moves == [] and h.plant.sent == [] and h.plant.enable_count == 0
        # still latched: the next request is refused as well, by state, with the same reason
        again = h.scan()
        assert again.refused_by_state and again.reasons == reply.reasons
        assert h.plant.moves == []
    finally:
        h.stop()


@pytest.mark.timeout(60)
def test_anything_on_the_estop_key_stops_latches_and_is_confirmed(host: Host) -> None:
    """Finding: a malformed EStop was silently dropped, and nothing confirmed an EStop."""
    acks: list[m.EStopAck] = []
    client = _client(host.node)
    try:
        sub = client.declare_subscriber(host.node.keys.estop_ack,
                                        lambda s: acks.append(decode(s.payload.to_bytes(), m.EStopAck)))
        host.plant.enabled = True      # powered, as after a motion
        _put_until(client, host.node.keys.estop, b"\x93not an EStop at all", lambda: bool(acks), "an EStopAck")
        sub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        close_session(client)
    assert host.plant.quick_stopped and not host.plant.enabled
    assert acks[0].request_id == "" and acks[0].stopped and acks[0].text == "quick stop confirmed: no drive enabled"
    assert host.node.interlock.code == "estop"
    assert host.node.decode_errors.count >= 1
    reply = host.scan()
    assert reply.refused_by_state and "latched: EStop from ?: emergency stop (undecodable EStop payload)" \
        in reply.reasons[0]
    assert host.plant.moves == []


@pytest.mark.timeout(60)
def test_a_scan_start_never_resets_a_fault_and_only_the_operator_reset_clears_the_latch() -> None:
    """Finding: every scan start called ``rig.recover()`` (fault reset, re-enable), so no latch held;
    a start that finds a drive faulted (a crash) now latches until the operator's reset."""
    clock = ManualClock()
    plant = NodePlant(clock)
    plant.drive_faults["z"] = 0x8120        # the drives quick-stopped into FAULT when the last master died
    plant.persistent_faults.add("z")
    h = Host(plant)
    try:
        assert h.node.interlock.code == "crash"
        assert "the z drive is in fault (0x8120)" in (h.node.interlock.reason or "")
        reply = h.scan()
        assert reply.refused_by_state and reply.reasons[0].startswith("latched: at start-up the z drive is in fault")
        assert plant.reset_count == 0 and plant.enable_count == 0 and plant.moves == []
        refused = h.node._on_reset(m.ResetRequest(rig_id="rig0", sender="test"))
        assert not refused.ok
        assert refused.text == "reset refused: the z drive fault 0x8120 persists after a fault reset"
        assert h.node.interlock.code == "crash"
        plant.persistent_faults.clear()       # the cause is gone (the operator fixed the drive)
        ok = h.node._on_reset(m.ResetRequest(rig_id="rig0", sender="test"))
        assert ok.ok and ok.text.startswith("reset: cleared (at start-up the z drive is in fault")
        assert h.node.interlock.reason is None and plant.enable_count == 0   # the reset enables nothing
        assert h.scan().accepted
        h.wait_idle()
        assert h.final() == (m.ScanPhase.COMPLETE, "")
        assert plant.enable_count == 1
    finally:
        h.stop()


@pytest.mark.timeout(90)
def test_after_an_estop_in_contact_release_frees_the_patient_then_the_reset_clears_the_latch(host: Host) -> None:
    swept: list[int] = []

    def estop_mid_sweep(n_sent: int) -> None:
        if n_sent == 100 and not swept:    # in the sweep (approach and settle take ≈ 85 cycles)
            swept.append(n_sent)
            host.node.signals.estop("test")   # what the EStop callback sets (the loop acts next cycle)
            host.node.interlock.latch("estop", "EStop from test: test")

    host.plant.on_csp = estop_mid_sweep
    assert host.scan().accepted
    host.wait_idle()
    assert host.final() == (m.ScanPhase.ABORTED, "EStop: test")
    assert host.plant.quick_stopped and host.plant.contact_force_n() > ControlConfig().force_contact_n  # pressing
    refused = host.node._on_reset(m.ResetRequest(rig_id="rig0", sender="test"))
    assert not refused.ok and "the probe is not retracted" in refused.text and "sarcoscan release" in refused.text
    assert host.scan().refused_by_state
    f0 = host.plant.contact_force_n()
    r0 = host.plant.pos["r"]
    released = host.node._on_release(m.ReleaseRequest(rig_id="rig0", sender="test", speed_mm_s=2.0))
    assert released.ok, released.text
    assert host.plant.pos["r"] == pytest.approx(R_MAX, abs=0.1) and host.plant.contact_force_n() == 0.0
    assert host.plant.max_true_force_n <= max(f0, ControlConfig().force_limit_n)
    # r alone, at the 2 mm/s asked for (the plant follows with its lag: the real drives' speed is
    # judged by the truth log in tests/integration/shared_rig/test_estop_latch.py)
    speeds, joints = host.plant.move_speeds[-1]
    assert joints == ("r",) and speeds.r_mm_s == 2.0 and host.plant.pos["r"] > r0
    assert host.node.interlock.code == "estop"          # release does not reset
    ok = host.node._on_reset(m.ResetRequest(rig_id="rig0", sender="test"))
    assert ok.ok, ok.text
    assert host.scan().accepted
    host.wait_idle()
    assert host.final() == (m.ScanPhase.COMPLETE, "")


@pytest.mark.timeout(60)
def test_scan_abort_stops_the_stiffness_routine(host: Host) -> None:
    """Finding: ScanAbort could not stop the stiffness routine (the node answered "no scan is running")."""
    answers: list[m.Ack] = []

    def abort_in_the_push(n_sent: int) -> None:
        if n_sent == 200:
            answers.append(host.node._on_abort(m.ScanAbort(rig_id="rig0", sender="test", reason="stop it")))

    host.plant.on_csp = abort_in_the_push
    result = host.node._on_stiffness(m.StiffnessRequest(rig_id="rig0", sender="test", z_mm=105.4))
    assert answers and answers[0].ok and answers[0].text == "aborting the stiffness routine"
    assert not result.ok and result.reason == "scan aborted: stop it"
    assert host.plant.contact_force_n() < ControlConfig().force_contact_n     # retracted before the stop
    assert host.node.interlock.reason is None        # an operator's abort leaves the rig whole


@pytest.mark.timeout(60)
def test_estop_during_a_profile_move_acts_at_the_next_cycle() -> None:
    """Finding: during a profile-position move (Z move, positioning, going home) the EStop was acted on
    only between moves, up to ``move_timeout_s`` later."""
    cfg = ControlConfig()
    clock = ManualClock()
    plant = Plant(clock, ROBOT)
    signals = ExternalSignals()
    fired: list[float] = []
    original = plant.read

    def read_and_estop() -> Any:
        meas = original()
        if not fired and plant.moves and plant.moves[-1][1].z_mm > 100.0 and plant.pos["z"] > 20.0:
            fired.append(clock.now_s())
            signals.estop("mid Z move")
        return meas

    plant.read = read_and_estop  # type: ignore[method-assign]
    seq = ScanSequencer(plant, clock, cfg, ROBOT, FeedbackModel.from_config(cfg, GravityModel(0.15)), signals=signals)
    outcome = seq.run(planned(request((105.4,), **SHORT)))
    assert outcome.fault_code is FaultCode.ESTOP and outcome.end_state == "quick-stopped"
    assert fired and plant.quick_stop_t_s is not None
    assert plant.quick_stop_t_s - fired[0] <= cfg.period_s + 1e-9       # the next cycle, not the move's end
    assert plant.pos["z"] < 100.0 and plant.sent == []     # stopped short of Z 105.4, never in CSP


@pytest.mark.timeout(60)
def test_contact_while_moving_in_air_quick_stops() -> None:
    """Finding: the move to the stand-off had no force supervision. Here the thigh is 8 mm larger than
    the arcs the scan was planned on, so lowering to the 5 mm stand-off runs into it."""
    cfg = ControlConfig()
    clock = ManualClock()
    plant = Plant(clock, ROBOT, PlantParams(radius_mm=PHANTOM_ARC.radius_mm + 8.0))
    seq = ScanSequencer(plant, clock, cfg, ROBOT, FeedbackModel.from_config(cfg, GravityModel(0.15)))
    outcome = seq.run(planned(request((105.4,), **SHORT)))
    assert outcome.fault_code is FaultCode.FORCE_LIMIT and outcome.end_state == "quick-stopped"
    assert outcome.reason.startswith("contact while moving in air: radial force")
    assert plant.sent == []                         # never reached the approach
    assert 0.0 < plant.max_true_force_n < 1.5       # stopped within a cycle of touching


def test_requests_are_bounded_in_every_field() -> None:
    """Finding: δθ was only checked as 0 < δθ ≤ 5 and any number of slices was accepted."""
    assert request_problems(request((105.4,), dtheta_deg=1e-9)) == [
        "δθ 1e-09° must be in [0.1, 5]° (the θ resolution is 0.1°)"]
    assert request_problems(request((105.4,), dtheta_deg=0.1)) == []
    assert request_problems(request(tuple(100.0 + i for i in range(21)))) == ["21 Z slices: at most 20 per scan"]
    many = request(tuple(100.0 + i for i in range(20)), theta_from_deg=30.0, theta_to_deg=150.0, dtheta_deg=0.2)
    assert request_problems(many) == [f"12020 poses over 20 slices: at most {MAX_POSES} per scan"]
    # found by the fuzzer: θ limits whose difference overflows to inf raised OverflowError in the check
    wide = request_problems(request((105.4,), theta_from_deg=-1e308, theta_to_deg=1e308))
    assert f"more than {MAX_POSES} poses over 1 slices: at most {MAX_POSES} per scan" in wide
    assert request_problems(request((105.4,), arcs="9" * 5000)) == [
        f"arcs must be a count in [1, 8] or 'auto', got {'9' * 40!r}… (5000 characters)"]
    assert request_problems(request((105.4,), subject_id="x" * 65))[0].startswith("subject id must be at most 64")
    big = m.Arc(center_x_mm=1e6, center_y_mm=0.0, radius_mm=5.0, n_points=3, first_index=0, last_index=2,
                from_deg=0.0, to_deg=90.0)
    assert request_problems(request((105.4,), given_arcs=(big,))) == [
        "given arc 0: centre and radius must lie within 1000 mm"]
    assert stiffness_problems(m.StiffnessRequest(rig_id="rig0", sender="t", push_mm=float("nan"))) == [
        "push nan mm must be in (0, 20] mm"]
    assert resolve_stiffness(m.StiffnessRequest(rig_id="rig0", sender="t", z_mm=500.0), ROBOT) == [
        f"Z 500 mm is outside the stroke [{ROBOT.joint('z').min:g}, {ROBOT.joint('z').max:g}] mm"]


@pytest.mark.timeout(60)
def test_the_host_rejects_out_of_range_requests_with_the_reason_and_nothing_moves() -> None:
    """Finding: ``given_arcs`` bypassed the camera for any client; now only where the config allows it."""
    h = Host(config=ControlHostConfig())      # the default: given arcs not allowed
    try:
        reply = h.scan()
        assert not reply.accepted and not reply.refused_by_state
        assert reply.reasons == ("given_arcs is not allowed by this control host's configuration (allow_given_arcs): "
                                 "the arcs come from the imaging host",)
        tiny = h.scan(dtheta_deg=0.01)
        assert not tiny.accepted and not tiny.refused_by_state and tiny.reasons[0].startswith("δθ 0.01°")
        with pytest.raises(Exception, match="push 50 mm must be in"):
            h.node._on_stiffness(m.StiffnessRequest(rig_id="rig0", sender="t", push_mm=50.0))
        assert h.plant.moves == [] and h.plant.enable_count == 0
    finally:
        h.stop()


@pytest.mark.timeout(60)
def test_a_busy_host_refuses_by_state(host: Host) -> None:
    host.node._busy.acquire()
    try:
        reply = host.scan()
        assert not reply.accepted and reply.refused_by_state
        assert reply.reasons == ("a scan, the stiffness routine or a release is already running",)
        res = host.node._on_stiffness(m.StiffnessRequest(rig_id="rig0", sender="t", z_mm=105.4))
        assert not res.ok and res.reason == "refused: a scan, the stiffness routine or a release is already running"
    finally:
        host.node._busy.release()


@pytest.mark.parametrize("speed", [0.0, 5.5, float("inf")])
def test_a_release_speed_out_of_range_is_rejected(host: Host, speed: float) -> None:
    with pytest.raises(Exception, match="release speed"):
        host.node._on_release(m.ReleaseRequest(rig_id="rig0", sender="t", speed_mm_s=speed))
    assert host.plant.moves == []



@pytest.mark.timeout(60)
def test_a_calibration_is_refused_while_latched_and_runs_after_the_reset(tmp_path: Path) -> None:
    cal_file = tmp_path / "calibration.json"
    h = Host(config=ControlHostConfig(control=ControlConfig(calibration_file=str(cal_file))))
    try:
        h.node.interlock.latch("estop", "EStop from test: before calibrating")
        refused = h.node._on_calibrate(m.CalibrateRequest(rig_id="rig0", sender="test"))
        assert not refused.ok and refused.text == ("refused: latched: EStop from test: before calibrating — "
                                                   "sarcoscan estop --reset to clear it")
        assert h.plant.moves == [] and h.plant.enable_count == 0 and not cal_file.exists()
        assert h.node._on_reset(m.ResetRequest(rig_id="rig0", sender="test")).ok
        done = h.node._on_calibrate(m.CalibrateRequest(rig_id="rig0", sender="test"))
        assert done.ok, done.text
        assert done.text.startswith("gravity: probe mass 0.1") and cal_file.exists()     # the plant: 0.15 kg
        stored = load_calibration(cal_file, h.plant.identity(), "rig0")
        assert stored is not None and h.node.calibration is not None and h.node.calibration.ref == stored.ref
        section = stored.section("gravity")
        assert section is not None and section["probe_mass_kg"] == pytest.approx(0.15, rel=0.02)
        assert h.node.gravity.probe_mass_kg == section["probe_mass_kg"]   # in use at once, no restart
        assert h.plant.enable_count == 1 and len(h.plant.moves) >= 6
    finally:
        h.stop()


def _calibrating_host(cal_file: Path, plant: NodePlant) -> Host:
    """A control host on ``plant`` that stores its calibrations in ``cal_file``."""
    return Host(plant=plant, config=ControlHostConfig(allow_given_arcs=True,
                                                      control=ControlConfig(calibration_file=str(cal_file))))


@pytest.mark.timeout(60)
def test_another_rigs_calibration_file_is_never_used_and_a_calibration_here_replaces_it(tmp_path: Path) -> None:
    cal_file = tmp_path / "calibration.json"
    plant = NodePlant(ManualClock())
    theirs = RigIdentity(drive_serials={**plant.identity().drive_serials, "psi": 0x7777}, netft_serial="FT55555")
    store_section(cal_file, theirs, "rig0", "gravity", {"probe_mass_kg": 0.3, "bias_n": 1.0})
    h = _calibrating_host(cal_file, plant)
    try:
        assert h.node.gravity.probe_mass_kg == ROBOT.probe_mass_kg      # not the foreign file's 0.3 kg
        reply = h.scan()
        assert not reply.accepted and reply.refused_by_state
        assert "calibration refused" in reply.reasons[0] and "psi drive serial" in reply.reasons[0], reply
        res = h.node._on_stiffness(m.StiffnessRequest(rig_id="rig0", sender="t", z_mm=105.4))
        assert not res.ok and "calibration refused" in res.reason
        assert h.plant.moves == []
        done = h.node._on_calibrate(m.CalibrateRequest(rig_id="rig0", sender="test"))
        assert done.ok, done.text
        assert len(list(tmp_path.glob("calibration.refused-*.json"))) == 1    # the foreign file is kept aside
        reply = h.scan()
        assert reply.accepted, reply
        h.wait_idle()
        assert h.final()[0] is m.ScanPhase.COMPLETE
    finally:
        h.stop()


@pytest.mark.timeout(60)
def test_the_ahrs_calibration_finds_the_bias_and_the_feedback_takes_it_out(tmp_path: Path) -> None:
    cal_file = tmp_path / "calibration.json"
    h = _calibrating_host(cal_file, NodePlant(ManualClock(), params=PlantParams(ahrs_bias_deg=0.7)))
    try:
        before = h.node._feedback().derive(h.plant.read())
        assert before.axis_deg == pytest.approx(h.plant.probe_point()[2] + 0.7, abs=1e-6)   # biased
        done = h.node._on_calibrate(m.CalibrateRequest(rig_id="rig0", sender="test", routine=m.CalibrationRoutine.AHRS))
        assert done.ok and done.text.startswith("ahrs: AHRS roll bias +0."), done.text
        stored = load_calibration(cal_file, h.plant.identity(), "rig0")
        assert stored is not None and set(stored.sections) == {"ahrs"}
        assert stored.sections["ahrs"]["roll_bias_deg"] == pytest.approx(0.7, abs=0.03)
        after = h.node._feedback().derive(h.plant.read())
        assert after.axis_deg == pytest.approx(h.plant.probe_point()[2], abs=0.02)   # the true axis now
        gravity = h.node._on_calibrate(m.CalibrateRequest(rig_id="rig0", sender="test"))
        assert gravity.ok, gravity.text
        both = load_calibration(cal_file, h.plant.identity(), "rig0")
        assert both is not None and set(both.sections) == {"ahrs", "gravity"}    # a routine keeps the others
        assert h.node.ahrs_roll_bias_deg == pytest.approx(0.7, abs=0.02)
    finally:
        h.stop()


@pytest.mark.timeout(60)
def test_calibrate_all_writes_nothing_when_one_routine_cannot_run(tmp_path: Path) -> None:
    # no imaging host to locate the sphere: gravity and ahrs pass, camera cannot run, so nothing is written
    cal_file = tmp_path / "calibration.json"
    h = _calibrating_host(cal_file, NodePlant(ManualClock(), params=PlantParams(ahrs_bias_deg=0.7)))
    try:
        h.node.signals.set_imaging_alive(False)   # its liveliness token gone
        done = h.node._on_calibrate(m.CalibrateRequest(rig_id="rig0", sender="test", routine=m.CalibrationRoutine.ALL))
        assert not done.ok and "imaging host is not running" in done.text, done.text
        assert not cal_file.exists()
        assert h.node.interlock.reason is None          # refused, not a fault: the rig is whole, r retracted
        assert h.plant.read().joints is not None and h.plant.read().joints.r_mm == pytest.approx(60.0, abs=0.5)
        alone = h.node._on_calibrate(m.CalibrateRequest(rig_id="rig0", sender="test",
                                                        routine=m.CalibrationRoutine.PROBE_OFFSET))
        assert not alone.ok and "imaging host is not running" in alone.text and not cal_file.exists()
    finally:
        h.stop()
