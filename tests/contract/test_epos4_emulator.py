"""Contract: the EPOS4 emulator against canopen's own master (RemoteNode / BaseNode402) over socketcand.

The master here is the library's, not ours: what passes here is the protocol, not a private agreement.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from shared_schema.robot import Robot, load_robot
from sim_devices.emulators.epos4 import DriveBusEmulator, State
from sim_devices.emulators.epos4_od import DEVICE_TYPE_CIA402, build_od, export_eds
from tests.contract.conftest import EPOS4_SPEED_SCALE as SPEED_SCALE

MASTER_ID = 0x7F
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT = 0x0800
SW_ACK = 0x1000
CW_ENABLE = 0x0F
CW_NEW_SET_POINT = 0x10


@pytest.fixture(scope="module")
def robot() -> Robot:
    return load_robot()


@pytest.fixture
def network(emulator: DriveBusEmulator) -> Iterator[canopen.Network]:
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.1
    net.connect(interface="socketcand", host=emulator.host, port=emulator.port, channel=emulator.channel)
    try:
        yield net
    finally:
        net.sync.stop()
        net.disconnect()


def _node402(network: canopen.Network, robot: Robot, joint: str) -> BaseNode402:
    spec = robot.joint(joint)
    node = BaseNode402(spec.node_id, build_od(spec, 50, 10.0))
    # generous timeouts: the machine is shared and loaded
    node.TIMEOUT_SWITCH_STATE_FINAL = 5.0
    node.TIMEOUT_SWITCH_STATE_SINGLE = 2.0
    node.TIMEOUT_SWITCH_OP_MODE = 2.0
    node.TIMEOUT_CHECK_TPDO = 1.0
    node.sdo.RESPONSE_TIMEOUT = 1.0
    network.add_node(node)
    return node


def _configure(node: BaseNode402, network: canopen.Network) -> None:
    """Remap as a master would (RPDO1 = controlword + target, TPDO1 = status + position + mode)."""
    node.nmt.state = "PRE-OPERATIONAL"
    node.rpdo.read()
    node.tpdo.read()
    for n in (2, 3, 4):
        node.rpdo[n].clear()
        node.rpdo[n].enabled = False
        node.tpdo[n].clear()
        node.tpdo[n].enabled = False
    node.rpdo[1].clear()
    node.rpdo[1].add_variable(0x6040)
    node.rpdo[1].add_variable(0x607A)
    node.rpdo[1].trans_type = 255
    node.rpdo[1].enabled = True
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].add_variable(0x6064)
    node.tpdo[1].add_variable(0x6061)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.rpdo.save()
    node.tpdo.save()
    node.setup_402_state_machine(read_pdos=True)
    node.nmt.state = "OPERATIONAL"
    if network.sync._task is None:
        network.sync.start(0.01)


def _wait(predicate: Callable[[], bool], timeout_s: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


def _wait_emcy(node: BaseNode402, code: int, timeout_s: float = 5.0) -> Any:
    """The first logged EMCY with ``code`` (canopen's own ``emcy.wait`` misses one that came early)."""
    _wait(lambda: any(e.code == code for e in node.emcy.log), timeout_s, f"EMCY 0x{code:04X}")
    return next(e for e in node.emcy.log if e.code == code)


def _send(node: BaseNode402, cw: int, target: int | None = None) -> None:
    rpdo = node.rpdo[1]
    if target is not None:
        rpdo["Target position"].raw = target
    rpdo["Controlword"].raw = cw
    rpdo.transmit()


@pytest.mark.timeout(60)
def test_identity_limits_and_sdo_errors(emulator: DriveBusEmulator, network: canopen.Network, robot: Robot) -> None:
    for joint in ("z", "theta", "r", "psi"):
        spec = robot.joint(joint)
        node = canopen.RemoteNode(spec.node_id, build_od(spec, 50, 10.0))
        node.sdo.RESPONSE_TIMEOUT = 1.0
        network.add_node(node)
        assert node.sdo[0x1000].raw == DEVICE_TYPE_CIA402
        assert node.sdo[0x1008].raw.startswith("EPOS4")  # segmented upload
        assert node.sdo[0x607D][1].raw == spec.to_counts(spec.min)
        assert node.sdo[0x607D][2].raw == spec.to_counts(spec.max)
        assert node.sdo[0x6064].raw == spec.to_counts(spec.home)
        assert node.sdo[0x1016][1].raw == 0, "heartbeat consumer must be off until the master sets it"
        with pytest.raises(canopen.SdoAbortedError) as exc:
            node.sdo[0x6041].raw = 0
        assert exc.value.code == 0x06010002
        with pytest.raises(canopen.SdoAbortedError):
            node.sdo.upload(0x2345, 0)
        assert node.nmt.wait_for_heartbeat(2.0) == "PRE-OPERATIONAL"


@pytest.mark.timeout(60)
def test_state_machine_and_strict_ppm_handshake(emulator: DriveBusEmulator, network: canopen.Network,
                                                robot: Robot) -> None:
    spec = robot.joint("z")
    node = _node402(network, robot, "z")
    _configure(node, network)
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    node.op_mode = "PROFILED POSITION"
    assert node.op_mode == "PROFILED POSITION"
    start = spec.to_counts(spec.home)
    target = spec.to_counts(30.0)
    # A target without the bit-4 edge is not taken.
    _send(node, CW_ENABLE, target)
    time.sleep(0.2)
    node.check_statusword()
    assert node.tpdo_values[0x6064] == start
    assert not node.statusword & SW_ACK
    # Rising edge of bit 4 → acknowledge (bit 12), target reached (bit 10) drops.
    _send(node, CW_ENABLE | CW_NEW_SET_POINT, target)
    _wait(lambda: bool(node.statusword & SW_ACK), what="set-point acknowledge")
    # Holding bit 4 high: a changed target is NOT a new set-point.
    _send(node, CW_ENABLE | CW_NEW_SET_POINT, spec.to_counts(150.0))
    _send(node, CW_ENABLE, spec.to_counts(150.0))
    _wait(lambda: not node.statusword & SW_ACK, what="acknowledge to clear")
    _wait(lambda: bool(node.statusword & SW_TARGET_REACHED) and node.tpdo_values[0x6064] == target,
          what="arrival at the first target")
    time.sleep(0.1)
    assert node.tpdo_values[0x6064] == target
    assert emulator.motor_positions()["z"] == pytest.approx(spec.from_counts(target))


@pytest.mark.timeout(60)
def test_software_limit_clamps_a_ppm_target(emulator: DriveBusEmulator, network: canopen.Network,
                                            robot: Robot) -> None:
    spec = robot.joint("psi")
    node = _node402(network, robot, "psi")
    _configure(node, network)
    node.state = "OPERATION ENABLED"
    node.op_mode = "PROFILED POSITION"
    _send(node, CW_ENABLE | CW_NEW_SET_POINT, spec.to_counts(spec.max + 20.0))
    _wait(lambda: bool(node.statusword & SW_ACK))
    _send(node, CW_ENABLE)
    _wait(lambda: bool(node.statusword & SW_TARGET_REACHED) and not node.statusword & SW_ACK, what="arrival")
    assert node.tpdo_values[0x6064] == spec.to_counts(spec.max)
    assert node.statusword & SW_INTERNAL_LIMIT


@pytest.mark.timeout(60)
def test_csp_follows_target_each_sync(emulator: DriveBusEmulator, network: canopen.Network, robot: Robot) -> None:
    spec = robot.joint("theta")
    node = _node402(network, robot, "theta")
    _configure(node, network)
    home = spec.to_counts(spec.home)
    _send(node, 0x06, home)
    node.state = "OPERATION ENABLED"
    node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
    assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION"
    tpdos: list[int] = []
    node.tpdo[1].add_callback(lambda m: tpdos.append(int(m["Position actual value"].raw)))
    goal = spec.to_counts(spec.home + 10.0)
    steps = 50
    for i in range(1, steps + 1):
        _send(node, CW_ENABLE, home + (goal - home) * i // steps)
        time.sleep(0.01)
    _wait(lambda: node.tpdo_values[0x6064] == goal, what="CSP to reach the last target")
    assert len(tpdos) >= 20, "TPDO1 must come with every SYNC"
    moving = [p for p in tpdos if home < p < goal]
    assert len(moving) >= 5, "the axis must move through intermediate positions, not jump"
    assert all(b >= a for a, b in itertools.pairwise(tpdos)), "monotonic ramp"


@pytest.mark.timeout(60)
def test_emcy_fault_and_fault_reset(emulator: DriveBusEmulator, network: canopen.Network, robot: Robot) -> None:
    node = _node402(network, robot, "r")
    _configure(node, network)
    node.state = "OPERATION ENABLED"
    emulator.inject_drive_fault("r", 0x8611)
    emcy = _wait_emcy(node, 0x8611)
    assert emcy.register & 0x01
    _wait(lambda: node.state == "FAULT", what="FAULT state")
    assert node.sdo[0x603F].raw == 0x8611
    assert node.sdo[0x1001].raw & 0x01
    assert node.sdo[0x1003][0].raw >= 1 and node.sdo[0x1003][1].raw & 0xFFFF == 0x8611
    # bit 7 held high is not an edge; only 0 → 1 resets
    _send(node, 0x00)
    _send(node, 0x80)
    _wait(lambda: node.state == "SWITCH ON DISABLED", what="fault reset")
    _wait(lambda: any(e.code == 0 for e in node.emcy.log), what="EMCY error reset")
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"


@pytest.mark.timeout(60)
def test_heartbeat_consumer_off_until_configured_then_quick_stops(
        emulator: DriveBusEmulator, network: canopen.Network, robot: Robot) -> None:
    spec = robot.joint("z")
    node = _node402(network, robot, "z")
    _configure(node, network)
    node.state = "OPERATION ENABLED"
    # No master heartbeat at all, consumer not configured: the drive stays enabled.
    time.sleep(0.6)
    assert node.state == "OPERATION ENABLED"
    heartbeat = network.send_periodic(0x700 + MASTER_ID, bytes([0x05]), 0.05)
    try:
        node.sdo[0x1016][1].raw = (MASTER_ID << 16) | 500  # generous: the test machine is loaded
        time.sleep(0.6)
        assert node.state == "OPERATION ENABLED", "a live master must not trip the consumer"
        # start a move so the quick stop has something to stop
        node.op_mode = "PROFILED POSITION"
        _send(node, CW_ENABLE | CW_NEW_SET_POINT, spec.to_counts(180.0))
        _wait(lambda: bool(node.statusword & SW_ACK))
        _send(node, CW_ENABLE)
    finally:
        heartbeat.stop()
    _wait_emcy(node, 0x8130)
    _wait(lambda: node.state == "FAULT", what="FAULT after the quick-stop ramp")
    stopped_at = emulator.motor_positions()["z"]
    time.sleep(0.2)
    assert emulator.motor_positions()["z"] == stopped_at
    assert stopped_at < 180.0


@pytest.mark.timeout(60)
def test_can_silent_node_neither_talks_nor_listens(emulator: DriveBusEmulator, network: canopen.Network,
                                                   robot: Robot) -> None:
    node = _node402(network, robot, "psi")
    _configure(node, network)
    node.state = "OPERATION ENABLED"
    emulator.set_silent("psi", True)
    node.sdo.RESPONSE_TIMEOUT = 0.3
    with pytest.raises(canopen.SdoCommunicationError):
        node.sdo.upload(0x1000, 0)
    with pytest.raises(canopen.nmt.NmtError):
        node.nmt.wait_for_heartbeat(0.5)
    _send(node, 0x00)  # disable voltage, sent while the node is deaf
    time.sleep(0.2)
    assert emulator.drives["psi"].state == State.OPERATION_ENABLED
    emulator.clear_faults()
    node.sdo.RESPONSE_TIMEOUT = 1.0
    assert node.sdo[0x1000].raw == DEVICE_TYPE_CIA402
    assert node.nmt.wait_for_heartbeat(2.0) == "OPERATIONAL"


@pytest.mark.timeout(60)
def test_heartbeat_producer_follows_0x1017(emulator: DriveBusEmulator, network: canopen.Network,
                                           robot: Robot) -> None:
    node = _node402(network, robot, "theta")
    beats: list[float] = []
    node.nmt.add_heartbeat_callback(lambda state: beats.append(time.monotonic()))
    node.sdo[0x1017].raw = 20
    time.sleep(0.1)
    beats.clear()
    time.sleep(1.0)
    assert len(beats) >= 25, f"{len(beats)} heartbeats in 1 s at a 20 ms period"
    node.sdo[0x1017].raw = 0
    time.sleep(0.1)
    beats.clear()
    time.sleep(0.3)
    assert beats == [], "0x1017 = 0 stops the heartbeat"


@pytest.mark.timeout(60)
def test_csp_is_bounded_by_the_velocity_limit(emulator: DriveBusEmulator, network: canopen.Network,
                                              robot: Robot) -> None:
    spec = robot.joint("theta")
    node = _node402(network, robot, "theta")
    _configure(node, network)
    home = spec.to_counts(spec.home)
    _send(node, 0x06, home)
    node.state = "OPERATION ENABLED"
    node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
    jump_deg = 60.0
    goal = spec.to_counts(spec.home + jump_deg)
    t0 = time.monotonic()
    _send(node, CW_ENABLE, goal)
    _wait(lambda: node.tpdo_values[0x6064] == goal, what="CSP to reach a far target")
    elapsed = time.monotonic() - t0
    # the drive may not go faster than 0x607F (scaled): a slow machine only makes this longer
    assert elapsed >= 0.9 * jump_deg / (spec.max_velocity * SPEED_SCALE)


@pytest.mark.timeout(60)
def test_ppm_relative_and_halt(emulator: DriveBusEmulator, network: canopen.Network, robot: Robot) -> None:
    spec = robot.joint("r")
    node = _node402(network, robot, "r")
    _configure(node, network)
    node.state = "OPERATION ENABLED"
    node.op_mode = "PROFILED POSITION"
    home = spec.to_counts(spec.home)
    step = -spec.to_counts(5.0)
    cw_relative = 0x40
    _send(node, CW_ENABLE | CW_NEW_SET_POINT | cw_relative, step)
    _wait(lambda: bool(node.statusword & SW_ACK))
    _send(node, CW_ENABLE | cw_relative, step)
    _wait(lambda: bool(node.statusword & SW_TARGET_REACHED) and not node.statusword & SW_ACK, what="arrival")
    assert node.tpdo_values[0x6064] == home + step
    # halt (bit 8) mid-move: the drive stops short of the target and reports target reached (stopped)
    far = spec.to_counts(spec.min)
    _send(node, CW_ENABLE | CW_NEW_SET_POINT, far)
    _wait(lambda: bool(node.statusword & SW_ACK))
    _send(node, CW_ENABLE)
    _wait(lambda: node.tpdo_values[0x6064] < home + step, what="motion")
    _send(node, CW_ENABLE | 0x100)
    _wait(lambda: bool(node.statusword & SW_TARGET_REACHED), what="halt to report standstill")
    time.sleep(0.05)  # let the TPDO that carried the bit finish updating the cached position
    stopped = node.tpdo_values[0x6064]
    time.sleep(0.1)
    assert far < node.tpdo_values[0x6064] == stopped < home + step


def test_exported_eds_round_trips(tmp_path: Path, robot: Robot) -> None:
    spec = robot.joint("psi")
    path = export_eds(spec, tmp_path / "epos4_psi.eds")
    od = canopen.import_od(str(path), node_id=spec.node_id)
    assert od[0x1000].default == DEVICE_TYPE_CIA402
    assert od[0x607D][2].default == spec.to_counts(spec.max)
    assert {0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x607A, 0x1016, 0x1017, 0x1A00} <= set(od.keys())


@pytest.mark.timeout(60)
def test_nmt_reset_node_boots_with_factory_settings(emulator: DriveBusEmulator, network: canopen.Network,
                                                    robot: Robot) -> None:
    node = _node402(network, robot, "z")
    _configure(node, network)
    node.state = "OPERATION ENABLED"
    node.sdo[0x1016][1].raw = (MASTER_ID << 16) | 200
    states: list[int] = []
    node.nmt.add_heartbeat_callback(states.append)
    node.nmt.state = "RESET"
    _wait(lambda: 0 in states, what="the boot-up frame")
    assert node.nmt.wait_for_heartbeat(2.0) == "PRE-OPERATIONAL"
    assert node.sdo[0x1016][1].raw == 0, "reset node turns the heartbeat consumer off again"
    assert node.sdo[0x1A00][0].raw == 2, "PDO mapping back to the factory layout"
    assert node.sdo[0x6041].raw & 0x4F == 0x40, "SWITCH ON DISABLED after a reset"


@pytest.mark.timeout(60)
def test_event_driven_tpdo_on_change_and_event_timer(emulator: DriveBusEmulator, network: canopen.Network,
                                                     robot: Robot) -> None:
    node = _node402(network, robot, "psi")
    node.nmt.state = "PRE-OPERATIONAL"
    node.tpdo.read()
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].trans_type = 255
    node.tpdo[1].event_timer = 100
    node.tpdo[1].inhibit_time = 50  # 5 ms
    node.tpdo.save()
    node.rpdo.read()
    node.setup_402_state_machine(read_pdos=False)
    arrivals: list[float] = []
    node.tpdo[1].add_callback(lambda m: arrivals.append(time.monotonic()))
    node.nmt.state = "OPERATIONAL"  # no SYNC on the bus at all
    time.sleep(1.0)
    assert 5 <= len(arrivals) <= 15, f"{len(arrivals)} TPDOs in 1 s with a 100 ms event timer"
    node.sdo[0x6040].raw = 0x06  # shutdown → READY TO SWITCH ON: a change is sent at once
    _wait(lambda: node.tpdo_values.get(0x6041, 0) & 0x6F == 0x21, timeout_s=5.0, what="event TPDO")


@pytest.mark.timeout(60)
def test_sync_cob_id_follows_0x1005(emulator: DriveBusEmulator, network: canopen.Network, robot: Robot) -> None:
    node = _node402(network, robot, "theta")
    _configure(node, network)
    network.sync.stop()
    node.sdo[0x1005].raw = 0x0A0
    count: list[int] = []
    node.tpdo[1].add_callback(lambda m: count.append(1))
    for _ in range(5):
        network.send_message(0x080, b"")  # the old SYNC id: no longer a SYNC for this drive
        time.sleep(0.02)
    time.sleep(0.1)
    assert count == []
    for _ in range(5):
        network.send_message(0x0A0, b"")
        time.sleep(0.02)
    _wait(lambda: len(count) == 5, what="one TPDO per SYNC on the new id")
