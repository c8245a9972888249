"""Four simulated Maxon EPOS4 drives (CiA 301 + CiA 402) on a socketcand-compatible bus.

Each drive is a ``canopen.LocalNode`` (SDO server, NMT slave, heartbeat producer, EMCY producer)
on its own ``canopen.Network`` over a :class:`~sim_devices.emulators.socketcand.HubBus`, so one
node can be cut off the bus (``can_silent``) without touching the others. On top of the library:

* the CiA 402 state machine (statusword masks of PROTOCOLS.md §3.3), quick stop, fault reset on
  the rising edge of controlword bit 7;
* profile position with the strict handshake — a set-point is taken only on a rising edge of
  controlword bit 4, acknowledged by statusword bit 12, and bit 10 reports arrival — on a
  trapezoidal profile from 0x6081/0x6083/0x6084;
* cyclic synchronous position: 0x607A sampled at each SYNC and followed within one SYNC
  period, bounded by the maximum profile velocity 0x607F;
* the PDO glue ``LocalNode`` lacks (TECH-NOTES §3): RPDOs written into the dictionary (fields
  before the controlword, as the drive applies a PDO as one), TPDOs sent on SYNC, PDO maps
  reloaded after the master rewrites them;
* EMCY + Fault (0x603F, 0x1001, 0x1003) on an injected fault; a heartbeat consumer (0x1016) that
  quick-stops the drive into Fault when the master's heartbeat stops — off until 0x1016 is
  written, as on a real EPOS4; software position limits (0x607D).

Motion is stepped by one thread at ``STEP_HZ`` on the monotonic clock; ``speed_scale`` multiplies
every velocity and acceleration limit so tests can run moves quickly.
"""

from __future__ import annotations

import enum
import logging
import math
import struct
import threading
import time
from collections.abc import Mapping
from typing import Any

import canopen
from canopen import SdoAbortedError
from canopen.pdo import PdoMap

from shared_schema.endpoints import CanEndpoint
from shared_schema.errors import ConfigError
from shared_schema.robot import JOINT_NAMES, CanSpec, JointSpec, Robot
from sim_devices.emulators.epos4_od import (
    SECONDS_PER_MINUTE,
    SUPPORTED_MODES_BITS,
    Obj,
    build_od,
)
from sim_devices.emulators.socketcand import BusHub, HubBus, SocketcandServer

logger = logging.getLogger(__name__)

STEP_HZ = 500.0
MAX_STEP_S = 0.02
"""Longer scheduling gaps are integrated in steps of at most this, so a stall cannot jump a limit."""
NOTIFIER_CYCLE_S = 0.1
SYNC_COB_ID = 0x080
NMT_COB_ID = 0x000
STANDARD_ID_MASK = 0x7FF
HEARTBEAT_BASE = 0x700
FUNCTION_MASK = 0x780
NODE_MASK = 0x7F
RPDO_SYNC_MAX_TRANS = 240
DEFAULT_SYNC_PERIOD_S = 0.01
TRANS_EVENT_MIN = 254
INHIBIT_UNIT_S = 100e-6
COMM_AREA_FIRST = 0x1000
COMM_AREA_LAST = 0x1FFF
ABORT_VALUE_RANGE = 0x06090030
ABORT_PARAM_INCOMPATIBLE = 0x06040043
POSITION_EPS_INC = 0.5

ERROR_REG_GENERIC = 0x01
ERROR_REG_CURRENT = 0x02
ERROR_REG_VOLTAGE = 0x04
ERROR_REG_TEMPERATURE = 0x08
ERROR_REG_COMMUNICATION = 0x10
ERROR_REG_PROFILE = 0x20


class State(enum.IntEnum):
    """CiA 402 power state machine states."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


STATE_BITS: Mapping[State, int] = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0031,
    State.SWITCHED_ON: 0x0033,
    State.OPERATION_ENABLED: 0x0037,
    State.QUICK_STOP_ACTIVE: 0x0017,
    State.FAULT_REACTION_ACTIVE: 0x001F,
    State.FAULT: 0x0008,
}
"""Statusword bits 0–6 per state (bit 4 = voltage enabled, bit 5 = quick stop *not* active)."""


class Cw(enum.IntFlag):
    """Controlword (0x6040) bits."""

    SWITCH_ON = 0x0001
    ENABLE_VOLTAGE = 0x0002
    QUICK_STOP = 0x0004  # active low
    ENABLE_OPERATION = 0x0008
    NEW_SET_POINT = 0x0010
    CHANGE_IMMEDIATELY = 0x0020
    RELATIVE = 0x0040
    FAULT_RESET = 0x0080
    HALT = 0x0100


class Sw(enum.IntFlag):
    """Statusword (0x6041) bits beyond the state bits."""

    REMOTE = 0x0200
    TARGET_REACHED = 0x0400
    INTERNAL_LIMIT = 0x0800
    SET_POINT_ACK = 0x1000  # PPM; in CSP: drive follows the command value


class Mode(enum.IntEnum):
    """Modes of operation (0x6060) the emulator implements."""

    NONE = 0
    PROFILE_POSITION = 1
    CYCLIC_SYNC_POSITION = 8


MODE_SUPPORT_BIT: Mapping[Mode, int] = {Mode.PROFILE_POSITION: 0x01, Mode.CYCLIC_SYNC_POSITION: 0x80}


class QuickStopOption(enum.IntEnum):
    """0x605A values the emulator honours."""

    RAMP_THEN_DISABLED = 2
    RAMP_THEN_STAY = 6


class Emcy(enum.IntEnum):
    """EMCY codes the emulator raises (maxon EPOS4 firmware specification)."""

    NO_ERROR = 0x0000
    HEARTBEAT_ERROR = 0x8130
    FOLLOWING_ERROR = 0x8611
    SOFTWARE_POSITION_LIMIT = 0x8612


_CMD_MASK_DISABLE_VOLTAGE = (0x0082, 0x0000)
_CMD_MASK_QUICK_STOP = (0x0086, 0x0002)
_CMD_MASK_SHUTDOWN = (0x0087, 0x0006)
_CMD_MASK_SWITCH_ON = (0x008F, 0x0007)
_CMD_MASK_ENABLE = (0x008F, 0x000F)


def _is(cw: int, mask_value: tuple[int, int]) -> bool:
    return cw & mask_value[0] == mask_value[1]


def error_register_for(code: int) -> int:
    """The 0x1001 error register bits for EMCY ``code`` (CiA 301 categories)."""
    register = ERROR_REG_GENERIC
    group = code & 0xF000
    if group == 0x2000:
        register |= ERROR_REG_CURRENT
    elif group == 0x3000:
        register |= ERROR_REG_VOLTAGE
    elif group == 0x4000:
        register |= ERROR_REG_TEMPERATURE
    elif code & 0xFF00 == 0x8100:
        register |= ERROR_REG_COMMUNICATION
    else:
        register |= ERROR_REG_PROFILE
    return register


class Epos4Drive:
    """One simulated EPOS4: a LocalNode with the CiA 402 logic and motion of one joint.

    Positions are held in increments (float, reported rounded), velocities in increments/s.
    """

    def __init__(self, spec: JointSpec, can_spec: CanSpec, hub: BusHub, channel: str,
                 speed_scale: float = 1.0) -> None:
        if not (speed_scale > 0.0 and math.isfinite(speed_scale)):
            raise ConfigError(f"speed_scale must be a finite number > 0, got {speed_scale}")
        self.spec = spec
        self.node_id = spec.node_id
        self.speed_scale = speed_scale
        self._lock = threading.RLock()
        self._inc_per_rev = float(spec.encoder_quadcounts)
        self.od = build_od(spec, can_spec.heartbeat_producer_ms, can_spec.sync_period_ms)
        # canopen's own annotations are partial: keep the node untyped at this boundary
        self.node: Any = canopen.LocalNode(self.node_id, self.od)
        self.bus = HubBus(hub, channel=f"{channel}-node{self.node_id}", accept=self._accepts)
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        # motion and 402 state (guarded by _lock)
        self.state = State.SWITCH_ON_DISABLED
        self.mode = Mode.NONE
        self.position_inc = float(spec.to_counts(spec.home))
        self.velocity_inc_s = 0.0
        self._demand_inc = self.position_inc
        self._cw = 0
        self._ppm_target: float | None = None
        self._ppm_pending: float | None = None
        self._set_point_ack = False
        self._internal_limit = False
        self._csp_goal = self.position_inc
        self._csp_velocity = 0.0
        self._error_code = 0
        self._error_register = 0
        self._history: list[int] = []
        # PDO glue
        self._pdo_dirty = True
        self._sync_count = 0
        self._pending_rpdo: dict[int, bytes] = {}
        self._sync_cob_id = SYNC_COB_ID  # 0x1005: the master may move SYNC to another id
        self._event_sent: dict[int, tuple[bytes, float]] = {}  # cob-id → (data, monotonic s)
        # heartbeat consumer (0x1016): off until configured
        self._consumer_node = 0
        self._consumer_timeout_s = 0.0
        self._consumer_last_s: float | None = None
        self.started = False

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Attach to the bus, boot (boot-up message) and enter PRE-OPERATIONAL with heartbeats."""
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.network.add_node(self.node)
        self.network.connect()
        self.network.subscribe(self._sync_cob_id, self._on_sync)
        self.network.subscribe(NMT_COB_ID, self._on_nmt)
        for rpdo in self.node.rpdo.map.values():
            rpdo.add_callback(self._on_rpdo)
        self._reload_pdos()
        self.node.nmt.send_command(canopen.nmt.NMT_COMMANDS["RESET"])  # boot-up frame
        self.node.nmt.send_command(canopen.nmt.NMT_COMMANDS["PRE-OPERATIONAL"])  # starts heartbeat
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
        return (can_id in (NMT_COB_ID, self._sync_cob_id) or can_id & NODE_MASK == self.node_id
                or can_id & FUNCTION_MASK == HEARTBEAT_BASE)

    # ----------------------------------------------------------------- units
    def _rpm_to_inc_s(self, rpm: float) -> float:
        return rpm * self._inc_per_rev / SECONDS_PER_MINUTE * self.speed_scale

    def _param_u32(self, index: int, subindex: int = 0) -> int:
        value: int = struct.unpack("<L", self.node.get_data(index, subindex))[0]
        return value

    def _param_i32(self, index: int, subindex: int) -> int:
        value: int = struct.unpack("<l", self.node.get_data(index, subindex))[0]
        return value

    def _limits_inc(self) -> tuple[int, int]:
        return (self._param_i32(Obj.SOFTWARE_LIMITS, 1), self._param_i32(Obj.SOFTWARE_LIMITS, 2))

    def _max_velocity_inc_s(self) -> float:
        return self._rpm_to_inc_s(self._param_u32(Obj.MAX_PROFILE_VELOCITY))

    def _clamp_target(self, target: float) -> float:
        lo, hi = self._limits_inc()
        clamped = min(hi, max(lo, target))
        self._internal_limit = clamped != target
        return clamped

    # ----------------------------------------------------------------- dictionary hooks
    def statusword(self) -> int:
        """The current statusword (0x6041)."""
        with self._lock:
            sw = STATE_BITS[self.state] | Sw.REMOTE
            if self._internal_limit:
                sw |= Sw.INTERNAL_LIMIT
            if self.state == State.OPERATION_ENABLED:
                if self.mode == Mode.PROFILE_POSITION:
                    if self._set_point_ack:
                        sw |= Sw.SET_POINT_ACK
                    halted = bool(self._cw & Cw.HALT) and self.velocity_inc_s == 0.0
                    if halted or (self._ppm_target is None and self._ppm_pending is None):
                        sw |= Sw.TARGET_REACHED  # with halt: "velocity reached zero" (CiA 402)
                elif self.mode == Mode.CYCLIC_SYNC_POSITION:
                    sw |= Sw.SET_POINT_ACK
            elif self.state in (State.SWITCHED_ON, State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED):
                sw |= Sw.TARGET_REACHED
            return int(sw)

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        with self._lock:
            if index == Obj.STATUSWORD:
                return self.statusword()
            if index == Obj.POSITION_ACTUAL:
                return round(self.position_inc)
            if index == Obj.POSITION_DEMAND:
                return round(self._demand_inc)
            if index == Obj.VELOCITY_ACTUAL:
                return round(self.velocity_inc_s / self.speed_scale / self._inc_per_rev * SECONDS_PER_MINUTE)
            if index == Obj.MODES_DISPLAY:
                return int(self.mode)
            if index == Obj.ERROR_CODE:
                return self._error_code
            if index == Obj.ERROR_REGISTER:
                return self._error_register
            if index == Obj.ERROR_HISTORY:
                if subindex == 0:
                    return len(self._history)
                return self._history[subindex - 1] if subindex <= len(self._history) else 0
        return None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = od.decode_raw(data)
        with self._lock:
            if index == Obj.CONTROLWORD:
                self._on_controlword(int(value))
            elif index == Obj.MODES_OF_OPERATION:
                self._on_mode(int(value))
            elif index == Obj.HEARTBEAT_CONSUMER and subindex == 1:
                self._configure_consumer(int(value))
            elif index == Obj.ERROR_HISTORY:
                if value != 0:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                self._history.clear()
            elif Obj.RPDO_COMM <= index <= Obj.TPDO_MAP + 0x1FF:
                self._pdo_dirty = True
            elif index == Obj.SYNC_COB_ID:
                self._set_sync_cob_id(int(value) & STANDARD_ID_MASK)
            elif index == Obj.QUICK_STOP_OPTION and value not in tuple(QuickStopOption):
                raise SdoAbortedError(ABORT_VALUE_RANGE)

    def _on_mode(self, value: int) -> None:
        try:
            mode = Mode(value)
        except ValueError:
            raise SdoAbortedError(ABORT_VALUE_RANGE) from None
        if mode != Mode.NONE and not SUPPORTED_MODES_BITS & MODE_SUPPORT_BIT[mode]:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if mode != self.mode:
            self.mode = mode
            self._ppm_target = None
            self._ppm_pending = None
            self._set_point_ack = False
            self._csp_goal = self.position_inc
            self._csp_velocity = 0.0

    # ----------------------------------------------------------------- state machine
    def _on_controlword(self, cw: int) -> None:
        previous = self._cw
        self._cw = cw
        rising = cw & ~previous
        if self.state == State.FAULT:
            if rising & Cw.FAULT_RESET:
                self._leave_fault()
            return
        if self.state == State.FAULT_REACTION_ACTIVE:
            return
        if cw & Cw.FAULT_RESET:
            return  # bit 7 high: no state command is taken (CiA 402)
        self._transition(cw)
        if self.state == State.OPERATION_ENABLED and self.mode == Mode.PROFILE_POSITION:
            self._ppm_handshake(cw, previous)

    def _transition(self, cw: int) -> None:
        s = self.state
        if _is(cw, _CMD_MASK_DISABLE_VOLTAGE):
            self._disable(State.SWITCH_ON_DISABLED)
        elif _is(cw, _CMD_MASK_QUICK_STOP):
            if s == State.OPERATION_ENABLED:
                self.state = State.QUICK_STOP_ACTIVE
            elif s in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON):
                self._disable(State.SWITCH_ON_DISABLED)
        elif _is(cw, _CMD_MASK_SHUTDOWN):
            if s in (State.SWITCH_ON_DISABLED, State.SWITCHED_ON, State.OPERATION_ENABLED):
                self._disable(State.READY_TO_SWITCH_ON)
        elif _is(cw, _CMD_MASK_SWITCH_ON):
            if s in (State.READY_TO_SWITCH_ON, State.OPERATION_ENABLED):
                self._disable(State.SWITCHED_ON)
        elif _is(cw, _CMD_MASK_ENABLE) and s in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                                                  State.QUICK_STOP_ACTIVE):
            self._enable()

    def _enable(self) -> None:
        self.state = State.OPERATION_ENABLED
        self.velocity_inc_s = 0.0
        self._ppm_target = None
        self._ppm_pending = None
        self._set_point_ack = False
        self._csp_goal = self.position_inc
        self._csp_velocity = 0.0
        self._demand_inc = self.position_inc

    def _disable(self, state: State) -> None:
        # The power stage is off outside OPERATION ENABLED: the motor stops where it is.
        self.state = state
        self.velocity_inc_s = 0.0
        self._ppm_target = None
        self._ppm_pending = None
        self._set_point_ack = False

    def _ppm_handshake(self, cw: int, previous: int) -> None:
        if cw & Cw.NEW_SET_POINT and not previous & Cw.NEW_SET_POINT:
            raw = float(self._param_i32(Obj.TARGET_POSITION, 0))
            base = self._ppm_target if self._ppm_target is not None else self.position_inc
            target = self._clamp_target(base + raw if cw & Cw.RELATIVE else raw)
            if cw & Cw.CHANGE_IMMEDIATELY or self._ppm_target is None:
                self._ppm_target = target
                self._ppm_pending = None
            else:
                self._ppm_pending = target
            self._set_point_ack = True
        elif not cw & Cw.NEW_SET_POINT:
            self._set_point_ack = False

    def fault(self, code: int) -> None:
        """Enter FAULT REACTION ACTIVE (quick-stop ramp, then FAULT) and send EMCY ``code``."""
        with self._lock:
            if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                return
            self._error_code = code
            self._error_register = error_register_for(code)
            self._history.insert(0, code)
            del self._history[8:]
            moving = self.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
            self.state = State.FAULT_REACTION_ACTIVE if moving else State.FAULT
            self._ppm_target = None
            self._ppm_pending = None
            self._set_point_ack = False
            register = self._error_register
        self.node.emcy.send(code, register)

    def _leave_fault(self) -> None:
        self.state = State.SWITCH_ON_DISABLED
        self._error_code = 0
        self._error_register = 0
        self._internal_limit = False
        self.node.emcy.reset()

    def clear_fault(self) -> None:
        """Leave FAULT as a fault reset would (used when the rig clears injected faults)."""
        with self._lock:
            if self.state == State.FAULT:
                self._leave_fault()

    # ----------------------------------------------------------------- heartbeat consumer
    def _configure_consumer(self, value: int) -> None:
        node = (value >> 16) & NODE_MASK
        time_ms = value & 0xFFFF
        if self._consumer_node:
            self.network.unsubscribe(HEARTBEAT_BASE + self._consumer_node, self._on_master_heartbeat)
        self._consumer_last_s = None
        if node == 0 or time_ms == 0:
            self._consumer_node = 0
            self._consumer_timeout_s = 0.0
            return
        self._consumer_node = node
        self._consumer_timeout_s = time_ms / 1000.0
        self.network.subscribe(HEARTBEAT_BASE + node, self._on_master_heartbeat)

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            # When the frame reached the bus (hub stamp), not when this thread got to it: a busy
            # process must not mistake its own queueing delay for a silent master.
            queued_s = min(max(time.time() - timestamp, 0.0), 1.0)
            self._consumer_last_s = time.monotonic() - queued_s  # monitoring starts at the first heartbeat

    def check_consumer(self, now_s: float) -> None:
        """Raise the heartbeat event if the watched producer has been silent too long."""
        with self._lock:
            last = self._consumer_last_s
            if last is None or self._consumer_timeout_s <= 0.0 or now_s - last <= self._consumer_timeout_s:
                return
            self._consumer_last_s = None  # one event per loss; re-armed by the next heartbeat
        logger.warning("node %d: master heartbeat lost, quick stop", self.node_id)
        self.fault(Emcy.HEARTBEAT_ERROR)

    # ----------------------------------------------------------------- NMT and PDOs
    def _nmt_operational(self) -> bool:
        return bool(self.node.nmt.state == "OPERATIONAL")

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        command = data[0]
        if command in (canopen.nmt.NMT_COMMANDS["RESET"], canopen.nmt.NMT_COMMANDS["RESET COMMUNICATION"]):
            reset_node = command == canopen.nmt.NMT_COMMANDS["RESET"]
            with self._lock:
                # Back to the defaults: every object (reset node) or the communication area
                # 0x1000–0x1FFF (reset communication); the master must configure again.
                for index in list(self.node.data_store):
                    if reset_node or COMM_AREA_FIRST <= index <= COMM_AREA_LAST:
                        del self.node.data_store[index]
                self._configure_consumer(0)
                self._set_sync_cob_id(SYNC_COB_ID)
                self._pdo_dirty = True
                if reset_node:
                    self._disable(State.SWITCH_ON_DISABLED)
                    self.mode = Mode.NONE
            self.node.nmt.send_command(canopen.nmt.NMT_COMMANDS["RESET"])
            self.node.nmt.send_command(canopen.nmt.NMT_COMMANDS["PRE-OPERATIONAL"])
        elif command == canopen.nmt.NMT_COMMANDS["OPERATIONAL"]:
            self._reload_pdos()

    def _reload_pdos(self) -> None:
        with self._lock:
            self.node.rpdo.read(from_od=False)
            self.node.tpdo.read(from_od=False)
            self._pdo_dirty = False
            self._pending_rpdo.clear()
            self._event_sent.clear()

    def _on_rpdo(self, pdo_map: PdoMap) -> None:
        if not self._nmt_operational():
            return
        data = bytes(pdo_map.data)
        if self._pdo_dirty:
            self._reload_pdos()
            pdo_map.data = bytearray(data)
        if not pdo_map.enabled or len(data) * 8 < pdo_map.length:
            return
        if pdo_map.trans_type is not None and pdo_map.trans_type <= RPDO_SYNC_MAX_TRANS:
            self._pending_rpdo[int(pdo_map.cob_id or 0)] = data  # applied at the next SYNC
            return
        self._apply_rpdo(pdo_map)

    def _apply_rpdo(self, pdo_map: PdoMap) -> None:
        # The drive applies a PDO as a whole: every other field before the controlword, so a
        # new set-point edge in the same frame latches the target that came with it.
        variables = sorted(pdo_map.map, key=lambda v: v.index == Obj.CONTROLWORD)
        with self._lock:
            for var in variables:
                if var.length:
                    self.node.set_data(var.index, var.subindex, var.get_data())

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self._nmt_operational():
            return
        if self._pdo_dirty:
            self._reload_pdos()
        with self._lock:
            self._sync_count += 1
            pending, self._pending_rpdo = self._pending_rpdo, {}
            for rpdo in self.node.rpdo.map.values():
                if rpdo.cob_id in pending:
                    rpdo.data = bytearray(pending[rpdo.cob_id])
                    self._apply_rpdo(rpdo)
            if self.state == State.OPERATION_ENABLED and self.mode == Mode.CYCLIC_SYNC_POSITION:
                self._latch_csp_goal()
            frames = []
            for tpdo in self.node.tpdo.map.values():
                trans = tpdo.trans_type
                if not tpdo.enabled or trans is None or not 1 <= trans <= RPDO_SYNC_MAX_TRANS:
                    continue
                if self._sync_count % trans:
                    continue
                self._fill_tpdo(tpdo)
                frames.append(tpdo)
        for tpdo in frames:
            tpdo.transmit()

    def _set_sync_cob_id(self, cob_id: int) -> None:
        if cob_id != self._sync_cob_id:
            self.network.unsubscribe(self._sync_cob_id, self._on_sync)
            self._sync_cob_id = cob_id
            self.network.subscribe(cob_id, self._on_sync)

    def _interpolation_period_s(self) -> float:
        # 0x60C2: value × 10^index s (CiA 402); 0x1006 (µs) if it is unset.
        value = self.node.get_data(Obj.INTERPOLATION_PERIOD, 1)[0]
        index = struct.unpack("b", self.node.get_data(Obj.INTERPOLATION_PERIOD, 2))[0]
        if value:
            return float(value * 10.0 ** index)
        return self._param_u32(Obj.SYNC_PERIOD) / 1e6 or DEFAULT_SYNC_PERIOD_S

    def _fill_tpdo(self, tpdo: PdoMap) -> bytes:
        for var in tpdo.map:
            if var.length:
                var.set_data(self.node.get_data(var.index, var.subindex))
        return bytes(tpdo.data)

    def send_event_tpdos(self, now_s: float) -> None:
        """Event-driven TPDOs (transmission type 254/255): sent when their data change, no more
        often than the inhibit time (100 µs units), and at least every event-timer period (ms)."""
        if not self._nmt_operational() or self._pdo_dirty:
            return
        frames: list[tuple[int, bytes]] = []
        with self._lock:
            for tpdo in self.node.tpdo.map.values():
                trans = tpdo.trans_type
                if not tpdo.enabled or trans is None or trans < TRANS_EVENT_MIN or tpdo.cob_id is None:
                    continue
                data = self._fill_tpdo(tpdo)
                last_data, last_s = self._event_sent.get(tpdo.cob_id, (b"", -math.inf))
                inhibit_s = (tpdo.inhibit_time or 0) * INHIBIT_UNIT_S
                timer_s = (tpdo.event_timer or 0) / 1000.0
                due = data != last_data or (timer_s > 0.0 and now_s - last_s >= timer_s)
                if due and now_s - last_s >= inhibit_s:
                    self._event_sent[tpdo.cob_id] = (data, now_s)
                    frames.append((tpdo.cob_id, data))
        for cob_id, data in frames:
            self.network.send_message(cob_id, data)

    def _latch_csp_goal(self) -> None:
        goal = self._clamp_target(float(self._param_i32(Obj.TARGET_POSITION, 0)))
        period_s = self._interpolation_period_s()
        vmax = self._max_velocity_inc_s()
        # Reach the new command within one SYNC period, no faster than the velocity limit: the
        # actual position trails the command by about one period (the drive's interpolation lag).
        self._csp_goal = goal
        self._csp_velocity = max(-vmax, min(vmax, (goal - self.position_inc) / period_s))

    # ----------------------------------------------------------------- motion
    def step(self, dt_s: float) -> None:
        """Advance the motion by ``dt_s`` seconds (increments, increments/s)."""
        with self._lock:
            while dt_s > 0.0:
                h = min(dt_s, MAX_STEP_S)
                dt_s -= h
                self._step(h)

    def _step(self, dt: float) -> None:
        before = self.position_inc
        s = self.state
        if s == State.OPERATION_ENABLED:
            if self.mode == Mode.PROFILE_POSITION:
                self._step_ppm(dt)
            elif self.mode == Mode.CYCLIC_SYNC_POSITION:
                self._step_csp(dt)
            else:
                self.velocity_inc_s = 0.0
        elif s in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            self._ramp_to_stop(self._rpm_to_inc_s(self._param_u32(Obj.QUICK_STOP_DECEL)), dt)
            if self.velocity_inc_s == 0.0:
                if s == State.FAULT_REACTION_ACTIVE:
                    self.state = State.FAULT
                elif self._quick_stop_option() == QuickStopOption.RAMP_THEN_DISABLED:
                    self._disable(State.SWITCH_ON_DISABLED)
        else:
            self.velocity_inc_s = 0.0
        self._enforce_limits(before)

    def _quick_stop_option(self) -> int:
        value: int = struct.unpack("<h", self.node.get_data(Obj.QUICK_STOP_OPTION, 0))[0]
        return value

    def _ramp_to_stop(self, decel: float, dt: float) -> None:
        v = self.velocity_inc_s
        dv = decel * dt
        v = 0.0 if abs(v) <= dv else v - math.copysign(dv, v)
        self.position_inc += 0.5 * (self.velocity_inc_s + v) * dt
        self.velocity_inc_s = v
        self._demand_inc = self.position_inc

    def _step_ppm(self, dt: float) -> None:
        accel = self._rpm_to_inc_s(self._param_u32(Obj.PROFILE_ACCEL))
        decel = self._rpm_to_inc_s(self._param_u32(Obj.PROFILE_DECEL))
        if self._cw & Cw.HALT or self._ppm_target is None:
            self._ramp_to_stop(decel, dt)
            return
        vmax = min(self._rpm_to_inc_s(self._param_u32(Obj.PROFILE_VELOCITY)), self._max_velocity_inc_s())
        if vmax <= 0.0 or accel <= 0.0 or decel <= 0.0:
            return  # a zero profile parameter: the drive does not move (EPOS4 refuses the set-point)
        remaining = self._ppm_target - self.position_inc
        v = self.velocity_inc_s
        direction = math.copysign(1.0, remaining) if remaining else 0.0
        # Trapezoid: the fastest speed at the end of this step from which the decel still stops
        # at the target, counting the distance the step itself covers (average of old and new).
        ahead = max(0.0, v * direction)
        c = 2.0 * decel * abs(remaining) - decel * dt * ahead
        disc = (decel * dt) ** 2 + 4.0 * c
        v_stop = max(0.0, (math.sqrt(disc) - decel * dt) / 2.0) if disc > 0.0 else 0.0
        v_allowed = min(vmax, v_stop)
        v_wanted = direction * v_allowed
        if v_wanted > v:
            v = min(v_wanted, v + (accel if v >= 0 else decel) * dt)
        else:
            v = max(v_wanted, v - (accel if v <= 0 else decel) * dt)
        step = 0.5 * (self.velocity_inc_s + v) * dt
        if abs(remaining) <= POSITION_EPS_INC or (direction and step * direction >= abs(remaining)):
            self.position_inc = self._ppm_target
            self.velocity_inc_s = 0.0
            self._ppm_target, self._ppm_pending = self._ppm_pending, None
        else:
            self.position_inc += step
            self.velocity_inc_s = v
        self._demand_inc = self.position_inc

    def _step_csp(self, dt: float) -> None:
        remaining = self._csp_goal - self.position_inc
        step = self._csp_velocity * dt
        if step == 0.0 or abs(step) >= abs(remaining) or math.copysign(1.0, step) != math.copysign(1.0, remaining):
            self.position_inc = self._csp_goal
            self.velocity_inc_s = 0.0
            self._csp_velocity = 0.0
        else:
            self.position_inc += step
            self.velocity_inc_s = self._csp_velocity
        self._demand_inc = self._csp_goal

    def _enforce_limits(self, before: float) -> None:
        # Stop at a software limit; never move further out. An axis already outside (the master
        # narrowed 0x607D) stays where it is rather than jumping to the limit.
        lo, hi = self._limits_inc()
        if self.position_inc > hi and self.position_inc > before:
            self.position_inc = max(before, float(hi))
        elif self.position_inc < lo and self.position_inc < before:
            self.position_inc = min(before, float(lo))
        else:
            return
        self.velocity_inc_s = 0.0
        self._internal_limit = True

    def joint_position(self) -> float:
        """Motor-side joint position (mm or deg)."""
        with self._lock:
            return self.spec.from_counts(round(self.position_inc))


class DriveBusEmulator:
    """The rig's CAN bus: four EPOS4 drives behind a socketcand-compatible TCP server."""

    def __init__(self, robot: Robot, host: str = "127.0.0.1", port: int = 0, channel: str = "can0",
                 speed_scale: float = 1.0) -> None:
        self.robot = robot
        self.host = host
        self.port = port
        self.channel = channel
        self.speed_scale = speed_scale
        self.hub = BusHub()
        self.server = SocketcandServer(self.hub, host, port, channel)
        self.drives: dict[str, Epos4Drive] = {
            name: Epos4Drive(robot.joint(name), robot.can, self.hub, channel, speed_scale)
            for name in JOINT_NAMES
        }
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = False

    def start(self) -> None:
        """Listen on TCP, boot the four drives and start the motion thread."""
        if self._started:
            return
        self._started = True
        self.server.start()
        self.port = self.server.port
        for drive in self.drives.values():
            drive.start()
        self._thread = threading.Thread(target=self._run, name="epos4-motion", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop motion, drives and server; joins threads, closes sockets. Idempotent."""
        if not self._started:
            return
        self._started = False
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for drive in self.drives.values():
            drive.stop()
        self.server.stop()

    def __enter__(self) -> DriveBusEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        period = 1.0 / STEP_HZ
        last = time.monotonic()
        deadline = last
        while not self._stop.is_set():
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
        """Motor-side position of each joint, joint units (mm or deg)."""
        return {name: drive.joint_position() for name, drive in self.drives.items()}

    def inject_drive_fault(self, joint: str, code: int = Emcy.FOLLOWING_ERROR) -> None:
        """Make ``joint``'s drive fail: EMCY ``code``, quick-stop reaction, then FAULT."""
        self.drives[self.robot.joint(joint).name].fault(code)

    def set_silent(self, joint: str, silent: bool) -> None:
        """``can_silent``: the node stops transmitting and ignores every frame (or talks again)."""
        self.drives[self.robot.joint(joint).name].set_silent(silent)

    def clear_faults(self) -> None:
        """End every injected fault: all nodes talk again and drives in FAULT are reset."""
        for drive in self.drives.values():
            drive.set_silent(False)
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
