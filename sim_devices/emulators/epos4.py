"""Four simulated Maxon EPOS4 drives (CiA 301 + CiA 402) on a socketcand-compatible bus.

Each drive is a ``canopen.LocalNode`` (SDO server, NMT slave, heartbeat producer, EMCY producer)
on its own ``canopen.Network`` over a :class:`~sim_devices.emulators.socketcand.HubBus`, so one
node can be cut off the bus (``can_silent``) without touching the others. Its dictionary is the
shipped EPOS4 EDS with the rig's values (:func:`shared_schema.devices.epos4.rig_od`). On top of
the library, :class:`Epos4Drive` composes

* the CiA 402 state machine and error log (:mod:`.epos4_state`): quick stop, fault reaction,
  fault reset on the rising edge of controlword bit 7, EMCY + 0x603F/0x1001/0x1003;
* the motion profiles (:mod:`.epos4_motion`): profile position with the strict handshake on a
  trapezoid, cyclic synchronous position following 0x607A from SYNC to SYNC, software limits;
* the PDO glue ``LocalNode`` lacks (:mod:`.epos4_pdo`, docs/library-notes.md §3);
* the heartbeat consumer (:mod:`.epos4_nmt`) that quick-stops the drive into Fault when the
  master's heartbeat stops — off until 0x1016 is written, as on a real EPOS4 — and NMT resets.
* the rig's injected faults (:mod:`.epos4_faults`): ``drive_ignore``, ``drive_preop``,
  ``tpdo_stall``; and, on the bus, ``can_bus_off`` (:mod:`.socketcand`).

Motion is stepped by one thread at ``STEP_HZ`` on the monotonic clock; ``speed_scale`` multiplies
every velocity and acceleration limit so tests can run moves quickly. docs/protocols.md §3.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Mapping
from typing import Any

import canopen
from canopen import SdoAbortedError

from shared_schema.devices.cia402 import (
    COMM_AREA,
    FUNCTION_MASK,
    HEARTBEAT_COB_BASE,
    IDENTITY_SERIAL_SUB,
    NMT_COB_ID,
    NODE_ID_MASK,
    PDO_AREA,
    STANDARD_ID_MASK,
    SYNC_COB_ID,
    DriveState,
    EmcyCode,
    NmtCommand,
    Obj,
    OpMode,
    QuickStopOption,
    SdoAbort,
    Statusword,
)
from shared_schema.devices.epos4 import rig_od, set_default
from shared_schema.endpoints import CanEndpoint
from shared_schema.errors import ConfigError
from shared_schema.robot import JOINT_NAMES, CanSpec, JointSpec, Robot
from shared_schema.threads import Service
from sim_devices.emulators.epos4_faults import PRE_OPERATIONAL, InjectedFaults
from sim_devices.emulators.epos4_motion import DriveParameters, MotionProfiles
from sim_devices.emulators.epos4_nmt import HeartbeatConsumer
from sim_devices.emulators.epos4_pdo import PdoGlue
from sim_devices.emulators.epos4_state import AT_REST, RAMPING, ErrorLog, PowerStateMachine, state_bits
from sim_devices.emulators.socketcand import BusHub, HubBus, SocketcandServer
from sim_devices.world.build import Build

logger = logging.getLogger(__name__)

State = DriveState
"""The drive's CiA 402 state (``Epos4Drive.state``); the name tests and the rig import."""
Emcy = EmcyCode

STEP_HZ = 500.0
MAX_STEP_S = 0.02
"""Longer scheduling gaps are integrated in steps of at most this, so a stall cannot jump a limit."""
NOTIFIER_CYCLE_S = 0.1

SIM_DEVICE_NAME = "EPOS4 (sarcoscan sim)"
SIM_SOFTWARE_VERSION = "0170h sim"
SIM_SERIAL_BASE = 0x5A5C_0000
"""Identity of the emulated drives (0x1008, 0x100A, 0x1018 sub 4 = base + node id)."""
SUPPORTED_MODES = (OpMode.PROFILE_POSITION, OpMode.CYCLIC_SYNC_POSITION)
"""The modes the emulator implements (0x6502 of the EDS says the same)."""


def drive_od(spec: JointSpec, can_spec: CanSpec, serial_number: int | None = None) -> canopen.ObjectDictionary:
    """The dictionary of the emulated drive of joint ``spec``: the EPOS4 EDS with the rig's values
    and the emulator's identity (0x1018 sub 4 = ``serial_number``, default base + node id)."""
    od = rig_od(spec, can_spec)
    set_default(od, Obj.DEVICE_NAME, 0, SIM_DEVICE_NAME)
    set_default(od, Obj.SOFTWARE_VERSION, 0, SIM_SOFTWARE_VERSION)
    serial = SIM_SERIAL_BASE + spec.node_id if serial_number is None else serial_number
    set_default(od, Obj.IDENTITY, IDENTITY_SERIAL_SUB, serial)
    return od


class Epos4Drive:
    """One simulated EPOS4: a LocalNode with the CiA 402 logic and motion of one joint."""

    def __init__(self, spec: JointSpec, can_spec: CanSpec, hub: BusHub, channel: str,
                 speed_scale: float = 1.0, serial_number: int | None = None, encoder_zero: float = 0.0) -> None:
        if not (speed_scale > 0.0 and math.isfinite(speed_scale)):
            raise ConfigError(f"speed_scale must be a finite number > 0, got {speed_scale}")
        self.spec = spec
        self.node_id = spec.node_id
        self.speed_scale = speed_scale
        self.encoder_zero = encoder_zero  # what the encoder reads with the joint truly at 0 (joint units)
        self._lock = threading.RLock()
        self.od = drive_od(spec, can_spec, serial_number)
        # canopen's own annotations are partial: keep the node untyped at this boundary
        self.node: Any = canopen.LocalNode(self.node_id, self.od)
        self.bus = HubBus(hub, channel=f"{channel}-node{self.node_id}", accept=self._accepts)
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        self.params = DriveParameters(self.node, spec.encoder_quadcounts, speed_scale)
        self.motion = MotionProfiles(self.params, float(spec.to_counts(spec.home)))
        self.power = PowerStateMachine(on_enable=self.motion.hold, on_power_off=self.motion.power_off,
                                       on_fault_reset=self._fault_reset)
        self.errors = ErrorLog()
        self.pdo = PdoGlue(self.node, self.network, self._lock, on_sync=self._on_sync)
        self.heartbeat = HeartbeatConsumer(self.network, self._lock)
        self.injected = InjectedFaults(self.motion, self.node.nmt, self.pdo, self._lock)
        # before add_node subscribes it: drive_preop drops an NMT start before the slave sees it
        nmt: Any = self.node.nmt
        nmt.on_command = self.injected.guard_nmt(nmt.on_command)
        self.mode = OpMode.NONE
        self.started = False

    @property
    def state(self) -> DriveState:
        """The CiA 402 state."""
        return self.power.state

    @property
    def position_inc(self) -> float:
        """Actual position, increments."""
        return self.injected.actual_inc()

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Attach to the bus, boot (boot-up message) and enter PRE-OPERATIONAL with heartbeats."""
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.network.add_node(self.node)
        self.network.connect()
        self.network.subscribe(NMT_COB_ID, self._on_nmt)
        self.pdo.attach()
        self.node.nmt.send_command(NmtCommand.RESET_NODE)  # boot-up frame
        self.node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)  # starts the heartbeat
        self.started = True

    def stop(self) -> None:
        """Stop heartbeats and detach from the bus. Safe to call twice."""
        if not self.started:
            return
        self.started = False
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()

    def set_silent(self, silent: bool) -> None:
        """Cut the node off the bus (it neither sends nor hears anything) or reconnect it."""
        self.bus.silent = silent

    def _accepts(self, can_id: int) -> bool:
        # Only what a node would look at: broadcast NMT/SYNC, its own ids, and heartbeats.
        return (can_id in (NMT_COB_ID, self.pdo.sync_cob_id) or can_id & NODE_ID_MASK == self.node_id
                or can_id & FUNCTION_MASK == HEARTBEAT_COB_BASE)

    # ----------------------------------------------------------------- dictionary hooks
    def statusword(self) -> int:
        """The current statusword (0x6041)."""
        with self._lock:
            state = self.power.state
            sw = state_bits(state) | Statusword.REMOTE
            if self.motion.internal_limit:
                sw |= Statusword.INTERNAL_LIMIT
            if state == DriveState.OPERATION_ENABLED:
                if self.mode == OpMode.PROFILE_POSITION:
                    sw |= self.motion.ppm_status(self.power.halt)
                elif self.mode == OpMode.CYCLIC_SYNC_POSITION:
                    sw |= Statusword.SET_POINT_ACK
            elif state in AT_REST:
                sw |= Statusword.TARGET_REACHED
            return int(sw)

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        with self._lock:
            if index == Obj.STATUSWORD:
                return self.statusword()
            if index == Obj.POSITION_ACTUAL:
                return round(self.injected.actual_inc())
            if index == Obj.POSITION_DEMAND:
                return round(self.motion.demand_inc)
            if index == Obj.VELOCITY_ACTUAL:
                return round(self.params.rpm(self.injected.actual_velocity_inc_s()))
            if index == Obj.MODES_DISPLAY:
                return int(self.mode)
            if index == Obj.ERROR_CODE:
                return self.errors.code
            if index == Obj.ERROR_REGISTER:
                return self.errors.register
            if index == Obj.ERROR_HISTORY:
                return self.errors.history_entry(subindex)
        return None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = od.decode_raw(data)
        with self._lock:
            if index == Obj.CONTROLWORD:
                self._on_controlword(int(value))
            elif index == Obj.MODES_OF_OPERATION:
                self._on_mode(int(value))
            elif index == Obj.HEARTBEAT_CONSUMER and subindex == 1:
                self.heartbeat.configure(int(value))
            elif index == Obj.ERROR_HISTORY:
                if value != 0:
                    raise SdoAbortedError(SdoAbort.VALUE_RANGE)
                self.errors.history.clear()
            elif index in PDO_AREA:
                self.pdo.dirty = True
            elif index == Obj.SYNC_COB_ID:
                self.pdo.set_sync_cob_id(int(value) & STANDARD_ID_MASK)
            elif index == Obj.QUICK_STOP_OPTION and value not in tuple(QuickStopOption):
                raise SdoAbortedError(SdoAbort.VALUE_RANGE)

    def _on_mode(self, value: int) -> None:
        try:
            mode = OpMode(value)
        except ValueError:
            raise SdoAbortedError(SdoAbort.VALUE_RANGE) from None  # the master sees the abort code
        if mode != OpMode.NONE and mode not in SUPPORTED_MODES:
            raise SdoAbortedError(SdoAbort.VALUE_RANGE)
        if mode != self.mode:
            self.mode = mode
            self.motion.change_mode()

    def _on_controlword(self, controlword: int) -> None:
        previous = self.power.controlword_written(controlword)
        if (previous is not None and self.power.state == DriveState.OPERATION_ENABLED
                and self.mode == OpMode.PROFILE_POSITION):
            self.motion.ppm_handshake(controlword, previous)

    def _on_sync(self) -> None:
        if self.power.state == DriveState.OPERATION_ENABLED and self.mode == OpMode.CYCLIC_SYNC_POSITION:
            self.motion.latch_csp_goal()

    # ----------------------------------------------------------------- faults
    def fault(self, code: int) -> None:
        """Enter FAULT REACTION ACTIVE (quick-stop ramp, then FAULT) and send EMCY ``code``."""
        with self._lock:
            if not self.power.fault():
                return
            register = self.errors.record(code)
            self.motion.drop_set_points()
        self.node.emcy.send(code, register)

    def _fault_reset(self) -> None:
        self.errors.reset()
        self.motion.internal_limit = False
        self.node.emcy.reset()

    def clear_fault(self) -> None:
        """Leave FAULT as a fault reset would (used when the rig clears injected faults)."""
        with self._lock:
            if self.power.state == DriveState.FAULT:
                self.power.state = DriveState.SWITCH_ON_DISABLED
                self._fault_reset()

    def check_consumer(self, now_s: float) -> None:
        """Raise the heartbeat event if the watched producer has been silent too long."""
        if self.heartbeat.lost(now_s):
            logger.warning("node %d: master heartbeat lost, quick stop", self.node_id)
            self.fault(EmcyCode.HEARTBEAT_ERROR)

    def send_event_tpdos(self, now_s: float) -> None:
        """Send the event-driven TPDOs that are due at ``now_s`` (monotonic s)."""
        self.pdo.send_event_tpdos(now_s)

    # ----------------------------------------------------------------- NMT
    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        command = data[0]
        if command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            reset_node = command == NmtCommand.RESET_NODE
            with self._lock:
                # Back to the defaults: every object (reset node) or the communication area
                # 0x1000–0x1FFF (reset communication); the master must configure again.
                for index in list(self.node.data_store):
                    if reset_node or index in COMM_AREA:
                        del self.node.data_store[index]
                self.heartbeat.configure(0)
                self.pdo.set_sync_cob_id(SYNC_COB_ID)
                self.pdo.dirty = True
                if reset_node:
                    self.power.power_off(DriveState.SWITCH_ON_DISABLED)
                    self.mode = OpMode.NONE
                if self.injected.holds_preop:
                    self.injected.preop_from = PRE_OPERATIONAL  # where a reset leaves it anyway
            self.node.nmt.send_command(NmtCommand.RESET_NODE)
            self.node.nmt.send_command(NmtCommand.ENTER_PRE_OPERATIONAL)
        elif command == NmtCommand.START and not self.injected.holds_preop:  # drive_preop ignores it
            self.pdo.reload()

    # ----------------------------------------------------------------- motion
    def step(self, dt_s: float) -> None:
        """Advance the motion by ``dt_s`` seconds."""
        with self._lock:
            while dt_s > 0.0:
                h = min(dt_s, MAX_STEP_S)
                dt_s -= h
                self._step(h)

    def _step(self, dt_s: float) -> None:
        motion = self.motion
        before = motion.position_inc
        state = self.power.state
        if state == DriveState.OPERATION_ENABLED and self.mode == OpMode.PROFILE_POSITION:
            motion.step_ppm(dt_s, self.power.halt)
        elif state == DriveState.OPERATION_ENABLED and self.mode == OpMode.CYCLIC_SYNC_POSITION:
            motion.step_csp(dt_s)
        elif state in RAMPING:
            motion.ramp_to_stop(self.params.quick_stop_decel_inc_s2(), dt_s)
            if motion.velocity_inc_s == 0.0:
                self.power.ramp_ended(self.params.quick_stop_option())
        else:
            motion.velocity_inc_s = 0.0
        motion.enforce_limits(before)

    def joint_position(self) -> float:
        """Motor-side joint position (mm or deg), as the encoder reads it."""
        with self._lock:
            return self.spec.from_counts(round(self.injected.actual_inc()))

    def true_position(self) -> float:
        """Where the joint's motor side really is (mm or deg): the encoder's reading less its zero offset."""
        return self.joint_position() - self.encoder_zero


class DriveBusEmulator(Service):
    """The rig's CAN bus: four EPOS4 drives behind a socketcand-compatible TCP server."""

    def __init__(self, robot: Robot, host: str = "127.0.0.1", port: int = 0, channel: str = "can0",
                 speed_scale: float = 1.0, build: Build | None = None) -> None:
        super().__init__("epos4")
        self.robot = robot
        self.host = host
        self.port = port
        self.channel = channel
        self.speed_scale = speed_scale
        self.hub = BusHub()
        self.server = SocketcandServer(self.hub, host, port, channel)
        # the build gives each drive its serial number (0x1018) and its encoder's zero offset
        self.drives: dict[str, Epos4Drive] = {
            name: Epos4Drive(robot.joint(name), robot.can, self.hub, channel, speed_scale,
                             serial_number=None if build is None else build.serials.epos4[name],
                             encoder_zero=0.0 if build is None else build.encoder_zero(name))
            for name in JOINT_NAMES
        }

    def start(self) -> None:
        """Listen on TCP, boot the four drives and start the motion thread; a second call does nothing."""
        if self._workers.started:
            return
        self.server.start()
        self.port = self.server.port
        for drive in self.drives.values():
            drive.start()
        self._workers.start(self._run, "motion")

    def _release(self) -> None:
        # After the motion thread ended: the drives leave the bus, then the server closes its sockets.
        for drive in self.drives.values():
            drive.stop()
        self.server.stop()

    def _run(self) -> None:
        period = 1.0 / STEP_HZ
        last = time.monotonic()
        deadline = last
        while not self._workers.stopping:
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                deadline = time.monotonic()  # overrun: do not try to catch up with a burst
            now = time.monotonic()
            dt, last = now - last, now
            for drive in self.drives.values():
                drive.step(dt)
                drive.check_consumer(now)
                drive.send_event_tpdos(now)

    def motor_positions(self) -> Mapping[str, float]:
        """True motor-side position of each joint, joint units (mm or deg): what the world moves."""
        return {name: drive.true_position() for name, drive in self.drives.items()}

    def inject_drive_fault(self, joint: str, code: int = EmcyCode.FOLLOWING_ERROR) -> None:
        """Make ``joint``'s drive fail: EMCY ``code``, quick-stop reaction, then FAULT."""
        self.drives[self.robot.joint(joint).name].fault(code)

    def set_silent(self, joint: str, silent: bool) -> None:
        """``can_silent``: the node stops transmitting and ignores every frame (or talks again)."""
        self.drives[self.robot.joint(joint).name].set_silent(silent)

    def ignore_motion(self, joint: str, on: bool) -> None:
        """``drive_ignore``: the drive answers and reports the target reached, the axis stays put."""
        self.drives[self.robot.joint(joint).name].injected.ignore_motion(on)

    def drop_to_preop(self, joint: str, on: bool) -> None:
        """``drive_preop``: the drive drops to NMT PRE-OPERATIONAL (heartbeat 0x7F, no PDOs)."""
        self.drives[self.robot.joint(joint).name].injected.drop_to_preop(on)

    def stall_tpdos(self, joint: str, on: bool) -> None:
        """``tpdo_stall``: the drive sends no TPDO; SDO and heartbeat still answer."""
        self.drives[self.robot.joint(joint).name].injected.stall_tpdos(on)

    def set_bus_off(self, on: bool) -> None:
        """``can_bus_off``: the link to the master carries no frame either way (socketcand)."""
        self.server.set_bus_off(on)

    def clear_faults(self) -> None:
        """End every injected fault: the link carries frames, all nodes talk again, drives in FAULT
        are reset, and every drive's injected faults end."""
        self.server.set_bus_off(False)
        for drive in self.drives.values():
            drive.set_silent(False)
            drive.injected.clear()
            drive.clear_fault()

    def endpoint(self) -> CanEndpoint:
        """Where the control host finds this bus (python-can ``socketcand`` interface)."""
        return CanEndpoint(interface="socketcand", host=self.host, port=self.port, channel=self.channel,
                           node_ids={name: spec.node_id for name, spec in self.robot.joints.items()})


def main(argv: list[str] | None = None) -> int:
    """Run the drive bus alone (for benches and manual tests): prints its endpoint as one JSON
    line on stdout, then serves until SIGINT/SIGTERM."""
    import argparse
    import json
    import signal
    from dataclasses import asdict

    from shared_schema.robot import load_robot

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--channel", default="can0")
    parser.add_argument("--speed-scale", type=float, default=1.0)
    parser.add_argument("--robot", default=None, help="robot description TOML (default: the shipped one)")
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    emu = DriveBusEmulator(load_robot(args.robot), args.host, args.port, args.channel, args.speed_scale)
    emu.start()
    try:
        print(json.dumps(asdict(emu.endpoint())), flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        emu.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
