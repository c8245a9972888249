"""Contract: the production EPOS4 driver against the emulated drives over socketcand."""

from __future__ import annotations

import itertools
import json
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import can
import pytest

from control_host.config import ControlConfig
from control_host.drivers.cia402 import emcy_text
from control_host.drivers.epos4 import Epos4Bus
from shared_schema.devices.cia402 import SYNC_COB_ID, DriveState, EmcyCode, OpMode, rpdo_cob_id
from shared_schema.endpoints import CanEndpoint
from shared_schema.errors import DeviceError, DeviceTimeoutError, DriveFaultError, SafetyLimitError
from shared_schema.robot import JOINT_NAMES, Robot, load_robot
from sim_devices.emulators.epos4 import DriveBusEmulator, State
from sim_devices.emulators.socketcand import BusHub, SocketcandServer

HEARTBEAT_TIMEOUT_S = 1.0  # generous: the test machine is shared and loaded
CYCLE_S = ControlConfig().period_s  # the bus cycle the control host runs: its loop period


@pytest.fixture(scope="module")
def robot() -> Robot:
    shipped = load_robot()
    # The drives' watchdog on the master's heartbeat, made generous for a loaded test machine.
    return replace(shipped, can=replace(shipped.can, heartbeat_consumer_ms=500))


@pytest.fixture
def bus(emulator: DriveBusEmulator, robot: Robot) -> Iterator[Epos4Bus]:
    drives = Epos4Bus.from_endpoint(robot, emulator.endpoint(), CYCLE_S, heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S)
    try:
        drives.connect()
        drives.enable_all()
        yield drives
    finally:
        drives.shutdown()


@pytest.fixture
def wire(emulator: DriveBusEmulator) -> Iterator[list[can.Message]]:
    """Every frame on the emulator's bus, as a bare python-can client sees it, while the test runs."""
    bus = can.Bus(interface="socketcand", host=emulator.host, port=emulator.port, channel=emulator.channel)
    frames: list[can.Message] = []
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            msg = bus.recv(timeout=0.05)
            if msg is not None:
                frames.append(msg)

    listener = threading.Thread(target=listen, name="test-wire", daemon=True)
    listener.start()
    try:
        yield frames
    finally:
        stop.set()
        listener.join(2.0)
        bus.shutdown()


def _data(frames: list[can.Message], can_id: int) -> list[bytes]:
    return [bytes(m.data) for m in frames if m.arbitration_id == can_id]


def _wait(predicate: Callable[[], bool], timeout_s: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


@pytest.mark.timeout(60)
def test_all_four_enabled_at_home(bus: Epos4Bus, emulator: DriveBusEmulator, robot: Robot) -> None:
    assert {j: bus.axis(j).state for j in JOINT_NAMES} == dict.fromkeys(JOINT_NAMES, DriveState.OPERATION_ENABLED)
    assert all(d.state == State.OPERATION_ENABLED for d in emulator.drives.values())
    for joint, value in bus.positions().items():
        assert value == pytest.approx(robot.joint(joint).home, abs=robot.joint(joint).resolution)
    assert bus.faults() == []
    # the driver asked every drive to watch the master's heartbeat
    assert all(d.heartbeat.producer == 0x7F for d in emulator.drives.values())
    # and gave them its cycle, the loop's period, as SYNC period (0x1006, µs) and CSP interpolation period
    # (0x60C2): the emulated drives boot with the dictionary's 0 and 1 ms
    assert all(d.node.get_data(0x60C2, 1)[0] * 10.0 ** int.from_bytes(d.node.get_data(0x60C2, 2), "little",
                                                                       signed=True) == pytest.approx(CYCLE_S)
               for d in emulator.drives.values())
    assert all(int.from_bytes(d.node.get_data(0x1006, 0), "little") == round(CYCLE_S * 1e6)
               for d in emulator.drives.values())


@pytest.mark.timeout(90)
def test_ppm_moves_land_within_one_resolution_step(bus: Epos4Bus, emulator: DriveBusEmulator,
                                                   robot: Robot) -> None:
    targets = {"z": 42.37, "theta": 61.23, "r": 33.3, "psi": -17.1}
    for joint, target in targets.items():
        spec = robot.joint(joint)
        sent = bus.axis(joint).move_to(target, velocity=spec.max_velocity)
        assert sent == pytest.approx(target, abs=1.0 / spec.counts_per_unit)
        assert bus.axis(joint).mode == OpMode.PROFILE_POSITION
        assert abs(bus.positions()[joint] - target) <= spec.resolution
        assert abs(emulator.motor_positions()[joint] - target) <= spec.resolution


@pytest.mark.timeout(60)
def test_a_profile_move_the_drive_reports_reached_without_moving_is_an_error(bus: Epos4Bus,
                                                                            emulator: DriveBusEmulator) -> None:
    """``drive_ignore``: the drive acknowledges the set-point and raises "target reached" on time, its
    encoder stays put. Found by the fault matrix: going home after the indentation "arrived" with θ
    10° away and the scan ended complete. The move now compares the encoder with the target."""
    start = bus.positions()["theta"]
    emulator.ignore_motion("theta", True)
    try:
        with pytest.raises(DeviceError, match=r"theta drive reports the target .* reached, but measures"):
            bus.axis("theta").move_to(start + 10.0)
    finally:
        emulator.ignore_motion("theta", False)
    assert bus.axis("theta").move_to(start + 10.0) == pytest.approx(start + 10.0, abs=0.01)


@pytest.mark.timeout(60)
def test_commands_are_clamped_and_validated(bus: Epos4Bus, robot: Robot) -> None:
    spec = robot.joint("psi")
    assert bus.axis("psi").move_to(spec.max + 50.0) == pytest.approx(spec.max, abs=1.0 / spec.counts_per_unit)
    assert bus.positions()["psi"] == pytest.approx(spec.max, abs=spec.resolution)
    with pytest.raises(SafetyLimitError):
        bus.axis("psi").move_to(math.nan)
    with pytest.raises(SafetyLimitError):
        bus.axis("psi").move_to(0.0, velocity=-1.0)
    with pytest.raises(DeviceError, match="CSP"):
        bus.axis("psi").set_target(0.0)


@pytest.mark.timeout(60)
def test_csp_tracks_a_ramp(bus: Epos4Bus, robot: Robot) -> None:
    spec = robot.joint("theta")
    for joint in JOINT_NAMES:
        bus.axis(joint).enter_csp()
        assert bus.axis(joint).mode == OpMode.CYCLIC_SYNC_POSITION
    speed_deg_s = 25.0  # the paper's sweep speed
    start = spec.home
    errors = []
    t0 = time.monotonic()
    duration_s = 10.0 / speed_deg_s + 0.1
    while (now := time.monotonic() - t0) < duration_s:
        sent = bus.set_targets({"theta": min(start + 10.0, start + speed_deg_s * now),
                                "z": robot.joint("z").home})["theta"]
        errors.append(abs(bus.positions()["theta"] - sent))
        time.sleep(0.01)
    _wait(lambda: abs(bus.positions()["theta"] - (start + 10.0)) <= spec.resolution, what="CSP to settle")
    # lag is about one or two SYNC periods at 25 °/s → ≈ 0.25–0.5°; allow for a loaded machine
    assert sorted(errors)[len(errors) // 2] < 1.5
    assert bus.set_targets({"theta": spec.max + 30.0})["theta"] == pytest.approx(spec.max, abs=0.01)


@pytest.mark.timeout(60)
def test_one_set_point_a_sync_keeps_the_joint_moving_all_the_cycle(bus: Epos4Bus, emulator: DriveBusEmulator,
                                                                  robot: Robot, wire: list[can.Message]) -> None:
    """Each cycle's set-points go out with the SYNC that latches them, and the drives interpolate over the
    cycle: a joint ramped at the sweep's 25 °/s moves all the time. With a SYNC at half the loop's period the
    same ramp moved in bursts, stopped half of each cycle (docs/control.md)."""
    spec = robot.joint("theta")
    theta = bus.axis("theta")
    theta.enter_csp()
    start, speed_deg_s = theta.position(), 25.0
    samples: list[tuple[float, float]] = []
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            samples.append((time.monotonic(), emulator.motor_positions()["theta"]))
            time.sleep(0.004)

    sampler = threading.Thread(target=sample, name="test-theta-sampler", daemon=True)
    _wait(lambda: len(wire) > 0, what="the wire's listener to hear the bus")
    loop_before, free_before = bus.sync.sent_by_loop, bus.sync.sent_free
    first_frame = len(wire)
    sampler.start()
    t0 = next_s = time.monotonic()
    cycles = 0
    rates: list[float] = []
    try:
        while (now := time.monotonic() - t0) < 1.2:
            bus.set_targets({"theta": min(spec.max, start + speed_deg_s * now)})
            cycles += 1
            if now > 0.2:
                rates.append(bus.velocities()["theta"])
            next_s += CYCLE_S
            time.sleep(max(0.0, next_s - time.monotonic()))
    finally:
        stop.set()
        sampler.join(2.0)
    assert bus.sync.sent_by_loop - loop_before == cycles
    # the speed between the last two TPDOs (what moves the encoders on to another stream's instant)
    assert sorted(rates)[len(rates) // 2] == pytest.approx(speed_deg_s, abs=2.0)
    # the producer's own SYNC only after a cycle 1.5 periods late: rare even on a loaded machine
    assert bus.sync.sent_free - free_before <= max(3, cycles // 10)
    time.sleep(0.1)     # the wire's listener catches up
    # on the wire no θ set-point is followed by another before a SYNC latched it
    ids = [m.arbitration_id for m in wire[first_frame:]
           if m.arbitration_id in (SYNC_COB_ID, rpdo_cob_id(1, spec.node_id))]
    assert ids.count(rpdo_cob_id(1, spec.node_id)) >= cycles - 1
    assert all(not (a == b == rpdo_cob_id(1, spec.node_id)) for a, b in itertools.pairwise(ids))
    # the joint moves between every two samples of the steady ramp (4 ms apart: two of the drive's steps)
    steady = [(t, p) for t, p in samples if t0 + 0.2 < t < t0 + 1.1]
    moving = [(p2 - p1) / (t2 - t1) for (t1, p1), (t2, p2) in itertools.pairwise(steady) if t2 - t1 > 0.003]
    stopped = sum(rate < 0.3 * speed_deg_s for rate in moving) / len(moving)
    assert len(moving) > 50
    assert stopped < 0.15, f"θ stood still in {stopped:.0%} of the 4 ms windows"


@pytest.mark.timeout(60)
def test_drive_fault_becomes_drive_fault_error(bus: Epos4Bus, emulator: DriveBusEmulator) -> None:
    emulator.inject_drive_fault("r", 0x8611)
    _wait(lambda: any(f.code == EmcyCode.FOLLOWING_ERROR for f in bus.faults()), what="EMCY")
    fault = next(f for f in bus.faults() if f.code == EmcyCode.FOLLOWING_ERROR)
    assert isinstance(fault, DriveFaultError) and fault.joint == "r"
    assert "following error" in str(fault) and "0x8611" in str(fault)
    _wait(lambda: bus.axis("r").state == DriveState.FAULT, what="FAULT state")
    with pytest.raises(DriveFaultError) as exc:
        bus.axis("r").move_to(30.0)
    assert exc.value.code == 0x8611
    bus.axis("r").fault_reset()
    bus.axis("r").enable()
    assert bus.faults() == []
    assert bus.axis("r").move_to(50.0) == pytest.approx(50.0, abs=0.01)


@pytest.mark.timeout(60)
def test_heartbeat_loss_detected_both_ways(bus: Epos4Bus, emulator: DriveBusEmulator) -> None:
    emulator.set_silent("psi", True)
    _wait(lambda: any(f.joint == "psi" and f.code == EmcyCode.HEARTBEAT_ERROR for f in bus.faults()),
          what="master-side heartbeat loss")
    assert bus.heartbeat_age_s("psi") > bus.heartbeat_timeout_s
    assert bus.heartbeat_age_s("z") < bus.heartbeat_timeout_s
    # and the deaf drive, no longer hearing the master, quick-stopped itself into FAULT
    _wait(lambda: emulator.drives["psi"].state == State.FAULT, what="drive-side consumer")
    emulator.set_silent("psi", False)
    _wait(lambda: bus.heartbeat_age_s("psi") < bus.heartbeat_timeout_s, what="heartbeat back")
    _wait(lambda: bus.axis("psi").state == DriveState.FAULT, what="FAULT seen by the master")


@pytest.mark.timeout(60)
def test_shutdown_twice_leaves_drives_disabled(emulator: DriveBusEmulator, robot: Robot) -> None:
    drives = Epos4Bus.from_endpoint(robot, emulator.endpoint(), CYCLE_S, heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S)
    drives.connect()
    drives.enable_all()
    drives.axis("z").move_to(10.0)
    drives.shutdown()
    drives.shutdown()
    assert all(d.state == State.SWITCH_ON_DISABLED for d in emulator.drives.values())
    # the drives were told to stop watching before the master's heartbeat went away
    time.sleep(0.5)
    assert all(d.state == State.SWITCH_ON_DISABLED for d in emulator.drives.values())
    with pytest.raises(DeviceError):
        drives.connect()


@pytest.mark.timeout(60)
def test_no_drive_on_the_bus_is_a_clear_timeout(robot: Robot) -> None:
    server = SocketcandServer(BusHub(), "127.0.0.1", 0, "can0")
    server.start()
    try:
        drives = Epos4Bus(robot, {"interface": "socketcand", "host": "127.0.0.1", "port": server.port,
                                  "channel": "can0"}, CYCLE_S, joints=("theta",))
        with pytest.raises(DeviceTimeoutError, match="theta drive"):
            drives.connect()
        drives.shutdown()
    finally:
        server.stop()


def test_emcy_texts() -> None:
    assert "following error" in emcy_text(0x8611)
    assert "heartbeat" in emcy_text(0x8130)
    assert emcy_text(0x2399) == "current error"
    assert emcy_text(0x0001) == "unknown error"


@pytest.mark.timeout(90)
def test_driver_against_the_emulator_in_its_own_process(robot: Robot) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "sim_devices.emulators.epos4", "--speed-scale", "10"],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        endpoint = CanEndpoint(**json.loads(proc.stdout.readline()))
        assert endpoint.interface == "socketcand" and endpoint.node_ids == {"z": 1, "theta": 2, "r": 3, "psi": 4}
        drives = Epos4Bus.from_endpoint(robot, endpoint, CYCLE_S, heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S)
        try:
            drives.connect()
            drives.enable_all()
            assert drives.axis("theta").move_to(120.0) == pytest.approx(120.0, abs=0.01)
            assert abs(drives.positions()["theta"] - 120.0) <= robot.joint("theta").resolution
            assert drives.axis("theta").identity["name"].startswith("EPOS4")
        finally:
            drives.shutdown()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


@pytest.mark.timeout(90)
def test_four_axes_move_at_once_from_threads(bus: Epos4Bus, robot: Robot) -> None:
    # the control host moves every joint in its own thread (profile position, all at once)
    targets = {"z": 12.0, "theta": 100.0, "r": 45.0, "psi": 9.9}
    with ThreadPoolExecutor(max_workers=4) as pool:
        futures = {j: pool.submit(bus.axis(j).move_to, v, robot.joint(j).max_velocity / 2) for j, v in targets.items()}
        sent = {j: f.result(timeout=60) for j, f in futures.items()}
    for joint, target in targets.items():
        assert sent[joint] == pytest.approx(target, abs=1.0 / robot.joint(joint).counts_per_unit)
        assert abs(bus.positions()[joint] - target) <= robot.joint(joint).resolution


@pytest.mark.timeout(60)
def test_driver_frames_match_the_specifications(emulator: DriveBusEmulator, wire: list[can.Message],
                                                robot: Robot) -> None:
    # The bytes the driver puts on the wire, typed from the specifications (docs/protocols.md §3),
    # not from the project's own vocabulary.
    time.sleep(0.1)  # the listener is connected before the master starts
    drives = Epos4Bus.from_endpoint(robot, emulator.endpoint(), CYCLE_S, heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S)
    try:
        drives.connect()
        drives.enable_all()
        drives.axis("z").move_to(robot.joint("z").home + 5.0)
    finally:
        drives.shutdown()
    time.sleep(0.1)
    # NMT (CiA 301 §7.2.8.3.1): enter PRE-OPERATIONAL for all nodes [80 00] before remapping, then
    # start remote node [01 id] for each drive.
    nmt = _data(wire, 0x000)
    assert nmt[0] == bytes([0x80, 0x00])
    assert [d for d in nmt if d[0] == 0x01] == [bytes([0x01, n]) for n in (1, 2, 3, 4)]
    # The master's heartbeat: COB-ID 0x700 + 0x7F, one byte, 0x05 = OPERATIONAL (CiA 301
    # §7.2.8.3.2); SYNC: COB-ID 0x080 without data (CiA 301 §7.2.5).
    assert set(_data(wire, 0x77F)) == {b"\x05"}
    assert _data(wire, 0x080) and set(_data(wire, 0x080)) == {b""}
    # SDO download initiate, expedited (CiA 301 §7.2.4.3.3): 0x23 for 4 bytes, 0x2B for 2 bytes,
    # then index LE, sub-index, data LE. 0x1016 sub 1 = master 0x7F, 500 ms; 0x1017 = producer ms.
    sdo = _data(wire, 0x601)
    assert bytes([0x23, 0x16, 0x10, 0x01, 0xF4, 0x01, 0x7F, 0x00]) in sdo
    producer_ms = robot.can.heartbeat_producer_ms
    assert bytes([0x2B, 0x17, 0x10, 0x00, producer_ms & 0xFF, producer_ms >> 8, 0x00, 0x00]) in sdo
    # 0x6060 = 1 (profile position) is an expedited 1-byte download: command 0x2F.
    assert bytes([0x2F, 0x60, 0x60, 0x00, 0x01, 0x00, 0x00, 0x00]) in sdo
    # RPDO1 (COB-ID 0x200 + id) = controlword u16 LE + target i32 LE. Enabling walks CiA 402
    # transitions 2, 3, 4: shutdown 0x0006, switch on 0x0007, enable operation 0x000F (CiA 402-2
    # controlword command table; EPOS4 Firmware Specification, "Device Control"). The profile
    # position set-point is bit 4 (new set-point) with bit 5 (change immediately): 0x003F, then
    # 0x002F once the drive acknowledges; shutdown ends with disable voltage 0x0000.
    controlwords = [int.from_bytes(d[0:2], "little") for d in _data(wire, 0x201)]
    assert all(len(d) == 6 for d in _data(wire, 0x201))
    assert controlwords[:3] == [0x0006, 0x0007, 0x000F]
    handshake = controlwords.index(0x003F)
    assert controlwords[handshake + 1] == 0x002F
    assert controlwords[-1] == 0x0000
    # TPDO1 (0x180 + id) the driver mapped: statusword u16 + position i32 + mode display i8; in
    # OPERATION ENABLED the statusword reads 0x27 under mask 0x6F.
    tpdo = _data(wire, 0x181)
    assert tpdo and all(len(d) == 7 for d in tpdo)
    assert any(int.from_bytes(d[0:2], "little") & 0x6F == 0x27 for d in tpdo)


# ---------------------------------------------------------------------- master liveness (issue 11)


@pytest.mark.timeout(60)
def test_an_armed_watchdog_that_is_not_fed_stops_the_heartbeat_and_the_drives_stop(
        bus: Epos4Bus, emulator: DriveBusEmulator, robot: Robot) -> None:
    # before: the heartbeat came from a periodic sender, alive whatever the loop did
    for joint in JOINT_NAMES:
        bus.axis(joint).enter_csp()
    bus.set_targets(bus.positions())          # the loop's first set-point arms the watchdog
    assert bus.watchdog.armed
    fed_until = time.monotonic() + 1.0
    while time.monotonic() < fed_until:       # a live loop: the drives stay enabled
        bus.set_targets(bus.positions())
        time.sleep(0.02)
    assert all(d.state == State.OPERATION_ENABLED for d in emulator.drives.values())
    t_stall = time.monotonic()                # the loop stalls: nobody feeds the watchdog
    _wait(lambda: all(d.state == State.FAULT for d in emulator.drives.values()), timeout_s=10.0,
          what="every drive's consumer to quick-stop it")
    assert bus.watchdog.withheld > 0
    consumer_s = robot.can.heartbeat_consumer_ms / 1000.0
    # the master stopped sending within its feed window, so the drives never waited beyond
    # window + consumer time for a heartbeat that was sent (the frames on the wire tell)
    assert time.monotonic() - t_stall >= consumer_s
    # the drives' EMCY reaches the driver over the socketcand link a little after their state changed
    _wait(lambda: any(f.code == EmcyCode.HEARTBEAT_ERROR for f in bus.faults()), timeout_s=5.0,
          what="the heartbeat-error EMCY at the driver")


@pytest.mark.timeout(60)
def test_an_unarmed_watchdog_keeps_the_heartbeat_while_the_host_starts(bus: Epos4Bus,
                                                                       emulator: DriveBusEmulator) -> None:
    assert not bus.watchdog.armed
    time.sleep(1.5)                            # nobody reads or commands: start-up, not a stall
    assert all(d.state == State.OPERATION_ENABLED for d in emulator.drives.values())
    assert bus.watchdog.withheld == 0


@pytest.mark.timeout(60)
def test_nmt_state_and_tpdo_age_are_reported(bus: Epos4Bus, emulator: DriveBusEmulator) -> None:
    assert all(bus.axis(j).nmt_operational for j in JOINT_NAMES)
    assert all(bus.axis(j).tpdo_age_s() < HEARTBEAT_TIMEOUT_S for j in JOINT_NAMES)
    emulator.set_silent("theta", True)
    _wait(lambda: bus.axis("theta").tpdo_age_s() > 0.5, what="theta's TPDOs to age")
    assert bus.axis("z").tpdo_age_s() < 0.5


@pytest.mark.timeout(60)
def test_a_quick_stop_is_confirmed_from_the_statusword(bus: Epos4Bus, emulator: DriveBusEmulator) -> None:
    bus.quick_stop_all()                       # returns only once every statusword shows it
    assert all(bus.axis(j).stopped() for j in JOINT_NAMES)
    assert all(d.state != State.OPERATION_ENABLED for d in emulator.drives.values())


@pytest.mark.timeout(60)
@pytest.mark.parametrize("joint, escalation", [("z", "powered off"), ("theta", "halted and held powered")])
def test_an_unconfirmed_quick_stop_is_escalated_as_the_axis_can_be_held(bus: Epos4Bus, emulator: DriveBusEmulator,
                                                                       robot: Robot, joint: str,
                                                                       escalation: str) -> None:
    # before: a failed quick stop was only logged
    emulator.set_silent(joint, True)           # its statusword never comes back
    _wait(lambda: bus.axis(joint).tpdo_age_s() > bus.heartbeat_timeout_s, what="stale statusword")
    with pytest.raises(DriveFaultError) as exc:
        bus.quick_stop_all(confirm_s=0.3)
    text = str(exc.value)
    assert f"{joint}: quick stop not confirmed" in text and escalation in text, text
    holds = robot.joint(joint).holds_without_power
    assert ("(it holds without power)" in text) is holds
    others = [j for j in JOINT_NAMES if j != joint]
    assert not any(f"{j}: quick stop not confirmed" in text for j in others)


@pytest.mark.timeout(60)
def test_positions_are_taken_at_one_instant_even_between_the_drives_tpdos(bus: Epos4Bus, robot: Robot,
                                                                          emulator: DriveBusEmulator) -> None:
    """Read while θ ramps: the instant is the oldest of the drives' last TPDOs (within 1.5 SYNC periods
    of the newest), and θ is the value its encoder had then — between its last two TPDOs, never beyond.
    A silent drive does not hold the others' instant back."""
    period_s = bus.cycle_period_s
    bus.axis("theta").enter_csp()
    start = robot.joint("theta").home
    t0 = time.monotonic()
    checked = 0
    while (now := time.monotonic() - t0) < 0.6:
        bus.set_targets({"theta": start + 25.0 * now})
        positions, t_ref = bus.positions_at_one_time()
        assert t_ref is not None
        times = [bus.axis(j).tpdo_time_s() for j in JOINT_NAMES]
        assert all(t is not None for t in times)
        newest = max(t for t in times if t is not None)
        assert newest - 1.5 * period_s <= t_ref <= newest
        after = bus.axis("theta").position()          # the last TPDO (θ rises, so it bounds from above)
        assert positions["theta"] <= after + 1e-9
        assert positions["theta"] >= start - 1e-9
        checked += 1
        time.sleep(0.003)   # reads at every phase of the SYNC period
    assert checked > 50
    emulator.set_silent("psi", True)
    try:
        _wait(lambda: bus.axis("psi").tpdo_age_s() > 0.3, what="psi's TPDOs to age")
        _, t_ref = bus.positions_at_one_time()
        assert t_ref is not None and time.monotonic() - t_ref < 3 * period_s
    finally:
        emulator.set_silent("psi", False)


@pytest.mark.timeout(60)
def test_tpdos_read_late_keep_the_time_they_were_on_the_bus(bus: Epos4Bus, robot: Robot) -> None:
    """The drives' positions are stamped with their frames' bus time, not with when this host's reader got
    to them: TPDOs held back two and a half cycles (as a loaded machine holds a reader) and then read in a
    burst keep their SYNC spacing and their age."""
    period_s = bus.cycle_period_s
    axis = bus.axis("theta")
    _wait(lambda: axis.tpdo_time_s() is not None, what="a TPDO")
    with axis._cond:                      # the driver's own lock: its TPDO callback waits behind it
        held_from = time.monotonic()
        time.sleep(2.5 * period_s)
    released = time.monotonic()
    _wait(lambda: (axis.tpdo_time_s() or 0.0) > held_from + period_s, what="the held TPDOs")
    last = axis.tpdo_time_s()
    assert last is not None
    # the newest held frame was on the bus before the hold ended, not when the reader took it
    assert last <= released + 0.002
    prev = axis._prev_tpdo                 # (counts, time) of the TPDO before it, read in the same burst
    assert prev is not None
    assert last - prev[1] == pytest.approx(period_s, abs=0.004)
