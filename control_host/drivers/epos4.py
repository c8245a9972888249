"""The production driver of the four Maxon EPOS4 drives: CANopen (CiA 301/402) via ``canopen``.

One :class:`Epos4Bus` owns the ``canopen.Network`` (any python-can interface: ``socketcan``,
``pcan``, or ``socketcand`` for the simulated rig) and one :class:`Epos4Axis` per joint. At
:meth:`Epos4Bus.connect` it checks every drive answers, maps the PDOs in PRE-OPERATIONAL by SDO

* RPDO1 = controlword + target position, event-driven (applied on arrival),
* TPDO1 = statusword + position actual + mode display, sent on every SYNC,

(the mode is written by SDO: a second RPDO carrying the controlword would send a stale copy of
it — docs/library-notes.md §3), writes the rig's values from the robot description (limits, ramps,
heartbeat: :data:`shared_schema.devices.epos4.RIG_OBJECTS`), the bus cycle (SYNC and CSP interpolation
periods, the control loop's period: :data:`~shared_schema.devices.epos4.CYCLE_OBJECTS`), the drives' heartbeat
producer (0x1017) and consumer of the master's heartbeat (0x1016), starts the master heartbeat and the
SYNC producer, and puts the drives in OPERATIONAL. Positions on the wire are increments; the API speaks
joint units (mm, deg).

Master liveness: the master heartbeat is not a free-running periodic sender. A watchdog thread
(:class:`MasterHeartbeat`) sends it only while the code driving the rig feeds it — every read of
the positions, every CSP set-point and every blocking wait of the driver feeds it — so a stalled
control loop stops the heartbeat and the drives' own consumer (0x1016) quick-stops them. The
watchdog free-runs until the first CSP set-point (or :meth:`Epos4Bus.arm_watchdog`), so a host
that is still starting up does not trip the drives.

A quick stop is confirmed from the statusword; a drive that does not confirm it is escalated as
the robot description says it can be held (``holds_without_power``): powered off if it holds
without power, else halted and held powered — never unpowered so that gravity moves it.

The control loop calls :meth:`Epos4Bus.set_targets` each cycle; it packs one RPDO an axis and then the
SYNC that latches them (:mod:`control_host.drivers.canopen_sync`), and never waits for the bus. Blocking
calls (enable, ``move_to``) wait on TPDOs with timeouts.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import can
import canopen
from canopen import SdoAbortedError, SdoCommunicationError
from canopen.emcy import EmcyError

from control_host.drivers.canopen_sync import SyncProducer
from control_host.drivers.cia402 import emcy_text
from control_host.loop_timer import READER_PRIORITY_OFFSET, realtime_thread
from shared_schema.devices.cia402 import (
    DEVICE_TYPE_CIA402_PROFILE,
    HEARTBEAT_COB_BASE,
    IDENTITY_SERIAL_SUB,
    N_PDO,
    TRANS_EVENT,
    TRANS_EVERY_SYNC,
    Command,
    Controlword,
    DriveState,
    EmcyCode,
    NmtState,
    Obj,
    OpMode,
    Statusword,
    rpdo_cob_id,
    tpdo_cob_id,
)
from shared_schema.devices.epos4 import cycle_values, rig_defaults, rig_od, velocity_rpm
from shared_schema.endpoints import CanEndpoint
from shared_schema.errors import (
    DeviceConnectionError,
    DeviceError,
    DeviceTimeoutError,
    DriveFaultError,
    SafetyLimitError,
)
from shared_schema.robot import JOINT_NAMES, JointSpec, Robot
from shared_schema.threads import Workers

logger = logging.getLogger(__name__)

MASTER_NODE_ID = 0x7F
"""The node id under which the master produces its heartbeat (0x700 + id)."""
FRAME_STAMP_MAX_AGE_S = 0.05
"""A CAN frame's own timestamp (socketcan's kernel stamp, socketcand's) older than this when it is read, or
newer than the read, is not on this host's clock (a gateway with its own): the read time is used."""
SDO_TIMEOUT_S = 1.0
NOTIFIER_CYCLE_S = 0.1
STATE_STEP_TIMEOUT_S = 2.0
MODE_TIMEOUT_S = 2.0
HANDSHAKE_TIMEOUT_S = 2.0
FIRST_CONTACT_TIMEOUT_S = 2.0
SOCKETCAND_PROBE_S = 2.0   # a socketcand server that does not accept a TCP connection this soon is not there
MOVE_MARGIN_S = 2.0
SHUTDOWN_WAIT_S = 2.0
HEARTBEAT_LOSS_FACTOR = 6
"""The master calls a drive lost after this many of its heartbeat periods without one (and never
sooner than the drives' own consumer timeout): long enough to ride out scheduling stalls."""
QUICK_STOP_CONFIRM_S = 0.5
"""How long the statusword may take to show a quick stop before it is escalated (s)."""
MASTER_FEED_WINDOW_PERIODS = 2
"""The master heartbeat is sent while the watchdog was fed within this many heartbeat periods."""
_STOPPED_STATES = frozenset({DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED,
                             DriveState.READY_TO_SWITCH_ON, DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE})
"""Statusword states in which a drive no longer follows set-points (a confirmed quick stop)."""
GONE_AFTER_S = 1.0
"""At shutdown, a drive silent this long is not asked anything (each SDO would only time out)."""

_ENABLE_PATH: Mapping[DriveState, Command] = {
    DriveState.SWITCH_ON_DISABLED: Command.SHUTDOWN,
    DriveState.READY_TO_SWITCH_ON: Command.SWITCH_ON,
    DriveState.SWITCHED_ON: Command.ENABLE_OPERATION,
    DriveState.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
    DriveState.NOT_READY_TO_SWITCH_ON: Command.DISABLE_VOLTAGE,
}
"""The next controlword on the way to OPERATION ENABLED from each state."""


def _finite(value: float, what: str) -> float:
    if not math.isfinite(value):
        raise SafetyLimitError(f"{what} must be a finite number, got {value}")
    return float(value)


def frame_time_s(frame_epoch_s: float | None) -> float:
    """When a received CAN frame was on the bus, on the monotonic clock (s).

    The frame's own timestamp (epoch s) is taken where the bus put it — socketcan's kernel stamp at
    reception, socketcand's as it read the bus — and is the drives' position time to within the bus's
    transfer, whatever this host's reader thread was doing; the read time would add the reader's delay,
    several ms on a loaded machine. A stamp that is not plausibly on this host's clock (missing, in the
    future, or older than :data:`FRAME_STAMP_MAX_AGE_S`) gives the read time instead."""
    now_mono, now_epoch = time.monotonic(), time.time()
    if frame_epoch_s is None or not math.isfinite(frame_epoch_s):
        return now_mono
    age_s = now_epoch - frame_epoch_s
    if not 0.0 <= age_s <= FRAME_STAMP_MAX_AGE_S:
        return now_mono
    return now_mono - age_s


class Epos4Axis:
    """One EPOS4 drive on one joint. Joint units (mm or deg) in and out."""

    def __init__(self, bus: Epos4Bus, spec: JointSpec) -> None:
        self.bus = bus
        self.spec = spec
        self.joint = spec.name
        self.od = rig_od(spec, bus.robot.can)
        self.node = canopen.RemoteNode(spec.node_id, self.od)
        self.node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self._statusword: int | None = None
        self._position_inc = spec.to_counts(spec.home)
        self._mode_display = OpMode.NONE
        self._tpdo_count = 0
        self._tpdo_s: float | None = None
        self._prev_tpdo: tuple[int, float] | None = None   # the TPDO before the last: (position inc, monotonic s)
        self._heartbeat_s: float | None = None
        self._nmt_state: int | None = None
        self._emcy: list[DriveFaultError] = []
        self._controlword = int(Command.DISABLE_VOLTAGE)
        self._target_inc = self._position_inc
        self._profile_velocity_rpm: int | None = None
        self.identity: dict[str, Any] = {}
        self._cw_var: Any = None  # RPDO1 / TPDO1 fields, set by configure()
        self._target_var: Any = None
        self._sw_var: Any = None
        self._pos_var: Any = None
        self._mode_var: Any = None

    def __repr__(self) -> str:
        return f"<Epos4Axis {self.joint} node {self.spec.node_id}>"

    # ------------------------------------------------------------------ set-up
    def attach(self, network: canopen.Network) -> None:
        """Add the node to the network and hook its heartbeat, EMCY and (later) TPDO callbacks."""
        network.add_node(self.node)
        self.node.nmt.add_heartbeat_callback(self._on_heartbeat)
        self.node.emcy.add_callback(self._on_emcy)

    def identify(self) -> dict[str, Any]:
        """Check the node answers SDO and is a CiA 402 drive; returns its identity (0x1008–0x100A
        strings and the 0x1018 serial number)."""
        device_type = self._sdo_read(Obj.DEVICE_TYPE)
        if device_type & 0xFFFF != DEVICE_TYPE_CIA402_PROFILE:
            raise DeviceConnectionError(
                f"{self.joint} drive (node {self.spec.node_id}) is not a CiA 402 drive "
                f"(0x1000 = 0x{device_type:08X}); check the node id")
        self.identity = {"device_type": device_type, "name": self._sdo_read(Obj.DEVICE_NAME),
                         "hardware_version": self._sdo_read(Obj.HARDWARE_VERSION),
                         "software_version": self._sdo_read(Obj.SOFTWARE_VERSION),
                         # 0x1018 sub 4: the drive's serial number, what a calibration file is bound to
                         "serial_number": int(self._sdo_read(Obj.IDENTITY, IDENTITY_SERIAL_SUB))}
        return self.identity

    def configure(self, consumer_ms: int, cycle_s: float) -> None:
        """In PRE-OPERATIONAL: map RPDO1/TPDO1, download the rig's values (limits, profile ramps,
        heartbeat producer time — the defaults of :data:`~shared_schema.devices.epos4.RIG_OBJECTS` in this
        axis's dictionary, in that order), then the bus cycle ``cycle_s`` (s) as SYNC and CSP interpolation
        periods, and make the drive watch the master's heartbeat with ``consumer_ms`` (ms), all by SDO."""
        node = self.node
        for n in range(1, N_PDO + 1):
            rpdo = node.rpdo[n]
            rpdo.clear()
            rpdo.cob_id = rpdo_cob_id(n, self.spec.node_id)
            rpdo.enabled = n == 1
            tpdo = node.tpdo[n]
            tpdo.clear()
            tpdo.cob_id = tpdo_cob_id(n, self.spec.node_id)
            tpdo.enabled = n == 1
        rpdo1 = node.rpdo[1]
        self._cw_var = rpdo1.add_variable(Obj.CONTROLWORD)
        self._target_var = rpdo1.add_variable(Obj.TARGET_POSITION)
        rpdo1.trans_type = TRANS_EVENT
        tpdo1 = node.tpdo[1]
        self._sw_var = tpdo1.add_variable(Obj.STATUSWORD)
        self._pos_var = tpdo1.add_variable(Obj.POSITION_ACTUAL)
        self._mode_var = tpdo1.add_variable(Obj.MODES_DISPLAY)
        tpdo1.trans_type = TRANS_EVERY_SYNC
        self._sdo_call(node.rpdo.save)
        self._sdo_call(node.tpdo.save)
        tpdo1.add_callback(self._on_tpdo)
        # The drive's own limit stops a bad command even if this process dies mid-move.
        rig = rig_defaults(self.od)
        for (index, subindex), value in (*rig.items(), *cycle_values(cycle_s).items()):
            self._sdo_write(index, value, subindex if subindex else None)
        self._profile_velocity_rpm = rig[Obj.PROFILE_VELOCITY, 0]
        self._sdo_write(Obj.HEARTBEAT_CONSUMER, (MASTER_NODE_ID << 16) | consumer_ms, 1)
        self._target_inc = self._sdo_read(Obj.POSITION_ACTUAL)
        self._position_inc = self._target_inc

    @property
    def configured(self) -> bool:
        """True once the PDOs are mapped (commands can be sent)."""
        return self._cw_var is not None

    def stop_watching_master(self) -> None:
        """Turn the drive's heartbeat consumer off (0x1016 = 0), before the master's heartbeat stops."""
        self._sdo_write(Obj.HEARTBEAT_CONSUMER, 0, 1)

    # ------------------------------------------------------------------ SDO helpers
    def _sdo_call(self, fn: Callable[[], Any]) -> Any:
        self.bus.watchdog.feed()
        try:
            return fn()
        except SdoAbortedError as exc:
            raise DeviceError(f"{self.joint} drive (node {self.spec.node_id}) refused an SDO: {exc}") from exc
        except SdoCommunicationError as exc:
            raise DeviceTimeoutError(f"{self.joint} drive (node {self.spec.node_id}) does not answer SDO "
                                     f"({exc}); is it powered and on the bus?") from exc
        except can.CanError as exc:
            raise DeviceConnectionError(f"CAN bus error talking to the {self.joint} drive: {exc}") from exc

    def _sdo_read(self, index: int, subindex: int | None = None) -> Any:
        obj = self.node.sdo[index] if subindex is None else self.node.sdo[index][subindex]
        return self._sdo_call(lambda: obj.raw)

    def _sdo_write(self, index: int, value: int, subindex: int | None = None) -> None:
        obj = self.node.sdo[index] if subindex is None else self.node.sdo[index][subindex]

        def write() -> None:
            obj.raw = value

        self._sdo_call(write)

    # ------------------------------------------------------------------ callbacks
    def _on_tpdo(self, pdo_map: Any) -> None:
        with self._cond:
            self._statusword = int(self._sw_var.raw)
            if self._tpdo_s is not None:
                self._prev_tpdo = (self._position_inc, self._tpdo_s)
            self._position_inc = int(self._pos_var.raw)
            try:
                self._mode_display = OpMode(int(self._mode_var.raw))
            except ValueError:
                self._mode_display = OpMode.NONE
            self._tpdo_count += 1
            self._tpdo_s = frame_time_s(getattr(pdo_map, "timestamp", None))
            self._cond.notify_all()

    def _on_heartbeat(self, state: int) -> None:
        with self._cond:
            self._heartbeat_s = time.monotonic()
            self._nmt_state = state

    def _on_emcy(self, entry: EmcyError) -> None:
        with self._cond:
            if entry.code == EmcyCode.NO_ERROR:
                self._emcy.clear()
            else:
                self._emcy.append(DriveFaultError(
                    f"{self.joint} drive (node {self.spec.node_id}): EMCY 0x{entry.code:04X} "
                    f"{emcy_text(entry.code)} (error register 0x{entry.register:02X})",
                    code=entry.code, joint=self.joint))
            self._cond.notify_all()

    # ------------------------------------------------------------------ state
    @property
    def statusword(self) -> int | None:
        """The last statusword from TPDO1 (None before the first)."""
        with self._cond:
            return self._statusword

    @property
    def state(self) -> DriveState:
        """The CiA 402 state from the last TPDO."""
        sw = self.statusword
        return DriveState.NOT_READY_TO_SWITCH_ON if sw is None else DriveState.from_statusword(sw)

    @property
    def mode(self) -> OpMode:
        """The mode the drive displays (0x6061, from TPDO1)."""
        with self._cond:
            return self._mode_display

    def position(self) -> float:
        """Position actual, joint units (mm or deg), from the last TPDO."""
        with self._cond:
            return self.spec.from_counts(self._position_inc)

    def tpdo_time_s(self) -> float | None:
        """When the last TPDO1 arrived (monotonic s; None if none yet)."""
        with self._cond:
            return self._tpdo_s

    def _last_two_tpdos(self) -> tuple[int, tuple[int, float, int, float] | None]:
        """(the last TPDO's position inc, and (inc, s) of the one before and of the last — None unless two
        came, the later one later)."""
        with self._cond:
            last, t_last, prev = self._position_inc, self._tpdo_s, self._prev_tpdo
        if t_last is None or prev is None or t_last <= prev[1]:
            return last, None
        return last, (prev[0], prev[1], last, t_last)

    def position_at(self, t_s: float) -> float:
        """Position actual (joint units) at monotonic ``t_s``, interpolated between the last two TPDOs
        (held at either end: never extrapolated), so positions of drives whose TPDOs arrived at slightly
        different times can be taken at one instant."""
        last, pair = self._last_two_tpdos()
        if pair is None or t_s >= pair[3]:
            return self.spec.from_counts(last)
        p0, t0, p1, t1 = pair
        w = max(0.0, (t_s - t0) / (t1 - t0))
        return (p0 + w * (p1 - p0)) / self.spec.counts_per_unit

    def velocity(self) -> float:
        """How fast the joint moved between the last two TPDOs (mm/s or deg/s; 0 before two came)."""
        _, pair = self._last_two_tpdos()
        if pair is None:
            return 0.0
        p0, t0, p1, t1 = pair
        return (p1 - p0) / self.spec.counts_per_unit / (t1 - t0)

    def position_counts(self) -> int:
        """Position actual, increments, from the last TPDO."""
        with self._cond:
            return self._position_inc

    def heartbeat_age_s(self) -> float:
        """Seconds since the drive's last heartbeat (``inf`` if none yet)."""
        with self._cond:
            last = self._heartbeat_s
        return math.inf if last is None else time.monotonic() - last

    def tpdo_age_s(self) -> float:
        """Seconds since the drive's last TPDO1 (statusword + position; ``inf`` if none yet)."""
        with self._cond:
            last = self._tpdo_s
        return math.inf if last is None else time.monotonic() - last

    @property
    def nmt_operational(self) -> bool:
        """True if the drive's last heartbeat said NMT OPERATIONAL (its PDOs run)."""
        with self._cond:
            return self._nmt_state == NmtState.OPERATIONAL

    def faults(self) -> list[DriveFaultError]:
        """Active faults: EMCYs not yet reset, a FAULT state, a lost heartbeat."""
        with self._cond:
            faults = list(self._emcy)
            sw = self._statusword
        if sw is not None and DriveState.from_statusword(sw) in (DriveState.FAULT,
                                                                  DriveState.FAULT_REACTION_ACTIVE) and not faults:
            faults.append(DriveFaultError(f"{self.joint} drive (node {self.spec.node_id}) is in FAULT",
                                          code=0, joint=self.joint))
        age = self.heartbeat_age_s()
        if age > self.bus.heartbeat_timeout_s:
            faults.append(DriveFaultError(
                f"{self.joint} drive (node {self.spec.node_id}): heartbeat lost "
                f"({'never heard' if math.isinf(age) else f'{age:.2f} s ago'}); check power and cable",
                code=EmcyCode.HEARTBEAT_ERROR, joint=self.joint))
        return faults

    def _raise_if_faulted(self) -> None:
        faults = self.faults()
        if faults:
            raise faults[0]

    def _wait(self, predicate: Callable[[], bool], timeout_s: float, what: str, check_faults: bool = True) -> None:
        """Wait (TPDO-driven) until ``predicate()``; raise DriveFaultError / DeviceTimeoutError."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                self.bus.watchdog.feed()   # this thread is alive and acting on the drive
                if predicate():
                    return
                if check_faults and self._emcy:
                    raise self._emcy[0]
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.05))
        if check_faults:
            self._raise_if_faulted()
        raise DeviceTimeoutError(f"{self.joint} drive (node {self.spec.node_id}): timed out after "
                                 f"{timeout_s:.1f} s waiting for {what} (statusword "
                                 f"{'none' if self._statusword is None else hex(self._statusword)})")

    def wait_for_tpdo(self, timeout_s: float = 1.0) -> None:
        """Block until the next TPDO1 arrives (DeviceTimeoutError otherwise)."""
        with self._cond:
            start = self._tpdo_count
        self._wait(lambda: self._tpdo_count > start, timeout_s, "a TPDO", check_faults=False)

    def wait_for_heartbeat(self, timeout_s: float = 1.0) -> None:
        """Block until a heartbeat of the drive has been heard (DeviceTimeoutError otherwise)."""
        self._wait(lambda: self._heartbeat_s is not None, timeout_s, "a heartbeat", check_faults=False)

    # ------------------------------------------------------------------ RPDO
    def _send(self, controlword: int, target_inc: int | None = None) -> None:
        """Pack and send RPDO1 (controlword + target). Never waits for the bus to answer."""
        if self._cw_var is None:
            raise DeviceError(f"the {self.joint} drive is not configured yet; call Epos4Bus.connect() first")
        with self._send_lock:
            self._controlword = controlword
            if target_inc is not None:
                self._target_inc = target_inc
            self._cw_var.raw = controlword
            self._target_var.raw = self._target_inc
            try:
                self.node.rpdo[1].transmit()
            except (can.CanError, OSError) as exc:
                raise DeviceConnectionError(f"cannot send to the {self.joint} drive: {exc}") from exc

    # ------------------------------------------------------------------ commands
    def enable(self, timeout_s: float = STATE_STEP_TIMEOUT_S) -> None:
        """Walk the CiA 402 state machine to OPERATION ENABLED, holding the current position.

        Raises DriveFaultError if the drive is in FAULT (call :meth:`fault_reset` first).
        """
        self.wait_for_tpdo(timeout_s)
        hold = self.position_counts()
        for _ in range(len(DriveState) + 2):
            state = self.state
            if state == DriveState.OPERATION_ENABLED:
                return
            if state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
                self._raise_if_faulted()
                raise DriveFaultError(f"{self.joint} drive is in FAULT; reset it first", joint=self.joint)
            self._send(int(_ENABLE_PATH[state]), hold)
            self._wait(self._state_is_not(state), timeout_s, f"leaving {state.name}")
        raise DeviceTimeoutError(f"{self.joint} drive did not reach OPERATION ENABLED (now {self.state.name})")

    def _state_is_not(self, state: DriveState) -> Callable[[], bool]:
        return lambda: self.state != state

    def disable(self) -> None:
        """Power stage off (disable voltage → SWITCH ON DISABLED); does not wait."""
        self._send(int(Command.DISABLE_VOLTAGE))

    def quick_stop(self) -> None:
        """Quick stop: the drive brakes on its quick-stop ramp (0x6085); does not wait."""
        self._send(int(Command.QUICK_STOP))

    def stopped(self) -> bool:
        """True if a fresh statusword (newer than the heartbeat timeout) shows the drive stopped."""
        return self.tpdo_age_s() <= self.bus.heartbeat_timeout_s and self.state in _STOPPED_STATES

    def halt_and_hold(self) -> None:
        """Escalation for an axis that does not hold without power: halt (bit 8) with the target
        pinned where the axis is, power kept on; does not wait."""
        self._send(int(Command.ENABLE_OPERATION) | Controlword.HALT, self.position_counts())

    def fault_reset(self, timeout_s: float = STATE_STEP_TIMEOUT_S) -> None:
        """Reset a fault (rising edge of controlword bit 7) and wait for SWITCH ON DISABLED."""
        if self.state not in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return
        self._wait(lambda: self.state == DriveState.FAULT, timeout_s, "the fault reaction to end",
                   check_faults=False)
        self._send(int(Command.DISABLE_VOLTAGE))
        self._send(int(Command.FAULT_RESET))
        self._wait(lambda: self.state == DriveState.SWITCH_ON_DISABLED, timeout_s, "the fault reset",
                   check_faults=False)
        self._send(int(Command.DISABLE_VOLTAGE))
        with self._cond:
            self._emcy.clear()

    def _set_mode(self, mode: OpMode, timeout_s: float = MODE_TIMEOUT_S) -> None:
        if self.mode == mode:
            return
        self._sdo_write(Obj.MODES_OF_OPERATION, int(mode))
        self._wait(lambda: self._mode_display == mode, timeout_s, f"mode {mode.name}")

    def clamp(self, value: float) -> float:
        """``value`` (joint units) validated finite and limited to the joint's range."""
        return self.spec.clamp(_finite(value, f"{self.joint} target"))

    def move_to(self, value: float, velocity: float | None = None, timeout_s: float | None = None) -> float:
        """Profile-position move to ``value`` (mm or deg) at ``velocity`` (mm/s or deg/s, default
        the joint's maximum); blocks until the drive reports the target reached (statusword bit 10)
        and returns the position commanded (clamped to the limits, on the increment grid)."""
        target = self.clamp(value)
        speed = self.spec.max_velocity if velocity is None else _finite(velocity, f"{self.joint} velocity")
        if speed <= 0:
            raise SafetyLimitError(f"{self.joint} velocity must be > 0, got {speed}")
        speed = min(speed, self.spec.max_velocity)
        self._raise_if_faulted()
        if self.state != DriveState.OPERATION_ENABLED:
            raise DeviceError(f"{self.joint} drive is {self.state.name}, not OPERATION ENABLED; enable it first")
        self._set_mode(OpMode.PROFILE_POSITION)
        rpm = velocity_rpm(self.spec, speed)
        if rpm != self._profile_velocity_rpm:
            self._sdo_write(Obj.PROFILE_VELOCITY, rpm)
            self._profile_velocity_rpm = rpm
        counts = self.spec.to_counts(target)
        if timeout_s is None:
            distance = abs(target - self.position())
            timeout_s = 2.0 * (distance / speed + 2.0 * speed / self.spec.max_accel) + MOVE_MARGIN_S
        enable = int(Command.ENABLE_OPERATION)
        # Strict handshake: new set-point (bit 4) → wait for acknowledge (bit 12) → drop bit 4 →
        # wait for bit 12 low and target reached (bit 10).
        self._send(enable | Controlword.NEW_SET_POINT | Controlword.CHANGE_IMMEDIATELY, counts)
        self._wait(lambda: bool((self._statusword or 0) & Statusword.SET_POINT_ACK), HANDSHAKE_TIMEOUT_S,
                   "the set-point acknowledge (bit 12)")
        self._send(enable | Controlword.CHANGE_IMMEDIATELY)
        sw_done = Statusword.TARGET_REACHED

        def arrived() -> bool:
            sw = self._statusword or 0
            return bool(sw & sw_done) and not sw & Statusword.SET_POINT_ACK

        self._wait(arrived, timeout_s, f"target {target:.3f} {self.spec.unit} (bit 10)")
        # "target reached" is the drive's word; the encoder is the proof (a drive that acknowledges
        # and reports arrival without moving — found by the fault matrix — must not pass for home)
        reached = self.spec.from_counts(counts)
        measured = self.position()
        if not abs(measured - reached) <= self.spec.following_error_max:
            raise DeviceError(f"{self.joint} drive reports the target {reached:.2f} {self.spec.unit} reached, "
                              f"but measures {measured:.2f} {self.spec.unit} (limit "
                              f"{self.spec.following_error_max:g} {self.spec.unit})")
        return reached

    def enter_csp(self, timeout_s: float = MODE_TIMEOUT_S) -> None:
        """Switch to cyclic synchronous position, first pinning the target to where the axis is."""
        self._send(int(Command.ENABLE_OPERATION) if self.state == DriveState.OPERATION_ENABLED
                   else self._controlword, self.position_counts())
        self._set_mode(OpMode.CYCLIC_SYNC_POSITION, timeout_s)

    def set_target(self, value: float) -> float:
        """CSP: command ``value`` (mm or deg) for the next SYNC; non-blocking. Returns the value sent
        (clamped to the limits, on the increment grid)."""
        target = self.clamp(value)
        if self._mode_display != OpMode.CYCLIC_SYNC_POSITION:
            raise DeviceError(f"{self.joint} drive is not in CSP (mode {self._mode_display.name}); "
                              "call enter_csp() first")
        counts = self.spec.to_counts(target)
        self._send(int(Command.ENABLE_OPERATION), counts)
        return self.spec.from_counts(counts)


class MasterHeartbeat:
    """The master's heartbeat (0x700 + 0x7F, state OPERATIONAL), sent only while it is fed.

    Every ``period_s`` the sender thread sends one heartbeat if :meth:`feed` was called within
    the last ``MASTER_FEED_WINDOW_PERIODS`` periods — or if the watchdog is not armed yet (start-up).
    A stalled loop stops feeding, the heartbeat stops, and the drives' consumer quick-stops them
    within the feed window plus their consumer time.
    """

    def __init__(self, network: canopen.Network, period_s: float) -> None:
        self._network = network
        self.period_s = period_s
        self.window_s = MASTER_FEED_WINDOW_PERIODS * period_s
        self._fed_s = time.monotonic()
        self._armed = False
        self.withheld = 0          # heartbeats not sent because nobody fed the watchdog
        self.sent = 0
        self._workers = Workers("master-heartbeat", join_timeout_s=2.0)

    def start(self) -> None:
        """Start the sender thread (idempotent)."""
        if self.period_s > 0 and not self._workers.started:
            self._workers.start(self._run, "tx")

    def arm(self) -> None:
        """From now on, send only while fed."""
        if not self._armed:
            self._fed_s = time.monotonic()
            self._armed = True

    @property
    def armed(self) -> bool:
        """True once the heartbeat depends on being fed."""
        return self._armed

    def feed(self) -> None:
        """The rig's driver is alive (a plain store: callable from any thread, never blocks)."""
        self._fed_s = time.monotonic()

    def stop(self) -> None:
        """Stop sending (shutdown)."""
        self._workers.stop()

    def _run(self) -> None:
        realtime_thread(READER_PRIORITY_OFFSET)
        data = bytes([NmtState.OPERATIONAL])
        next_s = time.monotonic()
        while not self._workers.stop_event.wait(max(0.0, next_s - time.monotonic())):
            next_s += self.period_s
            now = time.monotonic()
            if next_s < now:   # woke late (a stall of this thread): no burst of catch-up frames
                next_s = now + self.period_s
            if self._armed and now - self._fed_s > self.window_s:
                if self.withheld == 0 or self.withheld % 10 == 0:
                    logger.error("master heartbeat withheld: not fed for %.0f ms (control loop stalled?)",
                                 (now - self._fed_s) * 1e3)
                self.withheld += 1
                continue
            bus = self._network.bus
            if bus is None:
                continue
            try:
                # straight to the bus, as a periodic sender would: Network.send_message also
                # re-raises the receiver thread's errors, which must not end the heartbeat
                bus.send(can.Message(arbitration_id=HEARTBEAT_COB_BASE + MASTER_NODE_ID, data=data,
                                     is_extended_id=False))
                self.sent += 1
            except Exception as exc:  # a bus error now must not end the heartbeat for good
                logger.warning("master heartbeat not sent: %s", exc)


class Epos4Bus:
    """The CAN bus with the four EPOS4 drives, driven as a CANopen master."""

    def __init__(self, robot: Robot, can_kwargs: Mapping[str, Any], cycle_period_s: float,
                 joints: Iterable[str] = JOINT_NAMES, heartbeat_timeout_s: float | None = None) -> None:
        """``can_kwargs`` go to ``can.Bus`` (interface, channel, bitrate, host, port, …);
        ``cycle_period_s`` is the bus cycle (s): the control loop's period, the SYNC period and the
        drives' CSP interpolation period (ConfigError if 0x60C2 cannot hold it);
        ``heartbeat_timeout_s`` is how long a drive may be silent before it counts as lost
        (default: six of its heartbeat periods, at least the drives' own consumer timeout)."""
        cycle_values(cycle_period_s)  # refused here, not at connect, if the drives cannot take it
        self.robot = robot
        self.can_kwargs = dict(can_kwargs)
        self.can_kwargs.setdefault("bitrate", robot.can.bitrate)  # ignored by socketcand / virtual
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        self.cycle_period_s = cycle_period_s
        self.sync = SyncProducer(self.network, cycle_period_s)
        self.axes: dict[str, Epos4Axis] = {name: Epos4Axis(self, robot.joint(name)) for name in joints}
        self.heartbeat_timeout_s = heartbeat_timeout_s if heartbeat_timeout_s is not None else max(
            HEARTBEAT_LOSS_FACTOR * robot.can.heartbeat_producer_ms, robot.can.heartbeat_consumer_ms) / 1000.0
        self.watchdog = MasterHeartbeat(self.network, robot.can.master_heartbeat_ms / 1000.0)
        self._connected = False
        self._closed = False

    @classmethod
    def from_endpoint(cls, robot: Robot, endpoint: CanEndpoint, cycle_period_s: float,
                      heartbeat_timeout_s: float | None = None, **kwargs: Any) -> Epos4Bus:
        """A bus for the rig's endpoints-file entry (``interface``, ``host``, ``port``, ``channel``) with a
        cycle of ``cycle_period_s`` (s); ``kwargs`` are extra ``can.Bus`` arguments."""
        return cls(robot, {**endpoint.bus_kwargs(), **kwargs}, cycle_period_s,
                   heartbeat_timeout_s=heartbeat_timeout_s)

    def axis(self, joint: str) -> Epos4Axis:
        """The axis of ``joint``."""
        try:
            return self.axes[joint]
        except KeyError:
            raise DeviceError(f"no drive for joint {joint!r}; axes are {', '.join(self.axes)}") from None

    def __enter__(self) -> Epos4Bus:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def connect(self) -> None:
        """Open the bus, check and configure every drive, start heartbeat + SYNC, go OPERATIONAL."""
        if self._connected:
            return
        if self._closed:
            raise DeviceError("this Epos4Bus was shut down; make a new one")
        can_spec = self.robot.can
        for ax in self.axes.values():
            ax.attach(self.network)
        try:
            self._check_reachable()
            self.network.connect(**self.can_kwargs)
        except (can.CanError, OSError, TimeoutError) as exc:
            raise DeviceConnectionError(f"cannot open the CAN bus {self.can_kwargs}: {exc}") from exc
        self._connected = True
        try:
            self.network.nmt.state = "PRE-OPERATIONAL"  # broadcast: stops PDOs while we remap
            for ax in self.axes.values():
                ax.identify()
            # The master's heartbeat runs before any drive is told to watch it.
            self.watchdog.start()
            for ax in self.axes.values():
                ax.configure(can_spec.heartbeat_consumer_ms, self.cycle_period_s)
            self.sync.start()
            for ax in self.axes.values():
                ax.node.nmt.state = "OPERATIONAL"
            for ax in self.axes.values():
                ax.wait_for_tpdo(FIRST_CONTACT_TIMEOUT_S)
                ax.wait_for_heartbeat(FIRST_CONTACT_TIMEOUT_S)
        except Exception:
            self.shutdown()
            raise

    def _check_reachable(self) -> None:
        """A socketcand server that refuses the connection, said at once: python-can's socketcand
        interface retries for 10 s before it gives up (an operator's reset while the rig is away)."""
        kw = self.can_kwargs
        if kw.get("interface") != "socketcand":
            return
        with socket.create_connection((str(kw["host"]), int(kw["port"])), timeout=SOCKETCAND_PROBE_S):
            pass

    def enable_all(self, reset_faults: bool = False, timeout_s: float = STATE_STEP_TIMEOUT_S) -> None:
        """Bring every drive to OPERATION ENABLED (optionally resetting faults first)."""
        for ax in self.axes.values():
            if reset_faults:
                ax.fault_reset(timeout_s)
            ax.enable(timeout_s)

    def arm_watchdog(self) -> None:
        """From now on the master heartbeat stops unless the watchdog is fed (the first CSP
        set-point arms it too)."""
        self.watchdog.arm()

    def positions(self) -> dict[str, float]:
        """Every joint's position actual, joint units, from the latest TPDOs (non-blocking).

        Reading them feeds the master-heartbeat watchdog: whoever drives the rig reads it."""
        self.watchdog.feed()
        return {name: ax.position() for name, ax in self.axes.items()}

    def positions_at_one_time(self) -> tuple[dict[str, float], float | None]:
        """Every joint's position at one instant, and that instant (monotonic s; None: no TPDO yet).

        The drives sample at one SYNC but their TPDOs reach this host a little apart, and a read that
        falls between them would mix this SYNC's positions with the last one's under one stamp — some
        joints a SYNC period older than the stamp says. So the instant is the oldest of the drives'
        last TPDOs (among those within one and a half SYNC periods of the newest: a silent drive is the
        supervisor's, not a reason to hold every joint back) and each joint is interpolated to it
        between its last two TPDOs. Feeds the master-heartbeat watchdog like :meth:`positions`."""
        self.watchdog.feed()
        times = {name: ax.tpdo_time_s() for name, ax in self.axes.items()}
        known = [t for t in times.values() if t is not None]
        if not known:
            return {name: ax.position() for name, ax in self.axes.items()}, None
        window_s = 1.5 * self.cycle_period_s
        newest = max(known)
        t_ref = min(t for t in known if t >= newest - window_s)
        return {name: ax.position_at(t_ref) for name, ax in self.axes.items()}, t_ref

    def velocities(self) -> dict[str, float]:
        """Every joint's speed between its last two TPDOs, mm/s or deg/s (:meth:`Epos4Axis.velocity`)."""
        return {name: ax.velocity() for name, ax in self.axes.items()}

    def faults(self) -> list[DriveFaultError]:
        """Every active fault on the bus (EMCY, FAULT state, lost heartbeat)."""
        return [f for ax in self.axes.values() for f in ax.faults()]

    def heartbeat_age_s(self, joint: str) -> float:
        """Seconds since ``joint``'s drive last sent a heartbeat."""
        return self.axis(joint).heartbeat_age_s()

    def set_targets(self, targets: Mapping[str, float]) -> dict[str, float]:
        """CSP: send a target to each named axis, then the SYNC that latches them all (non-blocking);
        returns what was sent. One call a cycle: the drives move toward these targets for one cycle.

        Arms and feeds the master-heartbeat watchdog (a CSP set-point comes from the loop)."""
        self.watchdog.arm()
        self.watchdog.feed()
        with self.sync.cycle():
            return {joint: self.axis(joint).set_target(value) for joint, value in targets.items()}

    def quick_stop_all(self, confirm_s: float = QUICK_STOP_CONFIRM_S) -> None:
        """Quick-stop every drive, confirm it from the statusword within ``confirm_s`` (s), escalate.

        A drive whose statusword does not show it stopped (still OPERATION ENABLED, or no fresh
        TPDO) is escalated as its joint can be held: powered off (disable voltage) if it holds
        without power (brake, self-locking gear), else halted and held powered (an axis gravity
        can move is never unpowered). Raises DriveFaultError naming each escalated drive after
        escalating; a dead bus raises DeviceError only after every drive was tried.
        """
        errors: list[str] = []
        for ax in self.axes.values():
            try:
                ax.quick_stop()
            except DeviceError as exc:
                errors.append(str(exc))
        deadline = time.monotonic() + confirm_s
        pending = list(self.axes.values())
        while pending and time.monotonic() < deadline:
            self.watchdog.feed()   # the thread stopping the rig is alive
            pending = [ax for ax in pending if not ax.stopped()]
            if pending:
                time.sleep(0.005)
        if not pending and not errors:
            return
        escalated: list[str] = []
        for ax in pending:
            try:
                if ax.spec.holds_without_power:
                    ax.disable()
                    escalated.append(f"{ax.joint}: quick stop not confirmed (state {ax.state.name}); powered off "
                                     "(it holds without power)")
                else:
                    ax.halt_and_hold()
                    escalated.append(f"{ax.joint}: quick stop not confirmed (state {ax.state.name}); halted and "
                                     "held powered (it does not hold without power)")
            except DeviceError as exc:
                escalated.append(f"{ax.joint}: quick stop not confirmed and the escalation failed: {exc}")
        for text in escalated:
            logger.error("quick stop escalated: %s", text)
        raise DriveFaultError("quick stop: " + "; ".join(errors + escalated),
                              joint=pending[0].joint if pending else None)

    def shutdown(self) -> None:
        """Disable every drive, stop watching/producing heartbeats and SYNC, close the bus.

        Safe to call twice; best effort for drives that no longer answer."""
        if self._closed:
            return
        self._closed = True
        if not self._connected:
            return
        for ax in self.axes.values():
            if not ax.configured:
                continue
            try:
                ax.disable()
            except DeviceError as exc:
                logger.warning("shutdown: %s", exc)
        deadline = time.monotonic() + SHUTDOWN_WAIT_S
        for ax in self.axes.values():
            while (ax.state in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE)
                   and time.monotonic() < deadline and ax.heartbeat_age_s() < GONE_AFTER_S):
                time.sleep(0.01)
        for ax in self.axes.values():
            if ax.heartbeat_age_s() < GONE_AFTER_S:
                try:
                    ax.stop_watching_master()
                except DeviceError as exc:
                    logger.warning("shutdown: %s", exc)
        self.sync.stop()
        self.watchdog.stop()
        try:
            self.network.disconnect()
        except (can.CanError, OSError) as exc:
            logger.warning("shutdown: closing the CAN bus: %s", exc)
        self._connected = False


__all__ = ["MASTER_NODE_ID", "Epos4Axis", "Epos4Bus", "MasterHeartbeat"]
