"""The control host's Zenoh node: scan, abort, stiffness, EStop, state and status, liveliness.

The control loop runs on a scan thread of its own (the sequencer); Zenoh callbacks only
validate, hand over and set flags (``ExternalSignals``). ControlState goes through a queue to a
publisher thread, so the loop never waits on Zenoh. Every ScanStatus carries the arcs the slice is
planned with and the "in contact" threshold; the final one carries the control side of the summary
(:class:`shared_schema.messages.ControlSummary`: force, ψ tracking, loop timing, per-slice ends).

The interlock (docs/safety.md, "EStop, latch and reset"): an EStop, a fault that ended a motion
with a quick stop, or a start that finds a drive faulted or r not retracted (a crash) **latches**;
while latched every motion request is refused with the reason, and only an operator's
``sarcoscan estop --reset`` (ResetRequest) clears it, refused while the cause persists. The drives
stay disabled at start-up and are enabled by the first motion an operator asks for; nothing but a
reset clears a drive fault. ``sarcoscan release`` (ReleaseRequest) raises r slowly, force-watched,
to free a patient after a quick stop in contact — the one motion allowed while latched.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import zenoh

from control_host.calibration import (
    AHRS_SECTION,
    GRAVITY_SECTION,
    CalibrationRejected,
    CalibrationStopped,
    ahrs_bias_from_section,
    ahrs_from_gravity_fit,
    check_ahrs_calibration,
    check_gravity_calibration,
    gravity_from_section,
    run_gravity_calibration,
)
from control_host.calibration_file import CalibrationFile, CalibrationFileError, load_calibration, store_sections
from control_host.camera_calibration import (
    CAMERA_SECTION,
    PROBE_OFFSET_SECTION,
    TARGET_TIMEOUT_S,
    CameraCalibration,
    camera_from_section,
    check_sphere_fit,
    fit_camera_and_probe_offset,
    probe_offset_from_section,
    run_target_poses,
)
from control_host.clock import Clock, MonotonicClock
from control_host.gravity import FeedbackModel, GravityModel, axial_reading_n
from control_host.host_config import ControlHostConfig
from control_host.in_air import RETRACTED_TOL_MM
from control_host.plan_track import PlanLike
from control_host.planner import PlanMethod, plan_sweep
from control_host.rig_io import JointSpeeds, Measurements, Move, MoveWatch, RigIO, pose_with
from control_host.safety import ExternalSignals, FaultCode, SafetySupervisor
from control_host.scan_job import (
    PlannedScan,
    Planner,
    RequestRejected,
    plan_scan,
    resolve_scan,
    resolve_stiffness,
)
from control_host.sequencer import ScanOutcome, ScanSequencer, SequencerCycle
from control_host.stiffness import run_stiffness
from control_host.summary import control_summary
from control_host.temporal_calibration import (
    TEMPORAL_SECTION,
    check_temporal_calibration,
    run_temporal_calibration,
    temporal_from_section,
)
from shared_schema import messages as m
from shared_schema.codec import decode
from shared_schema.errors import ConfigError, DeviceError, InputError, SarcoscanError, SchemaError
from shared_schema.keys import Keys
from shared_schema.messages import Stiffness
from shared_schema.node import (
    Declarations,
    DecodeCounter,
    TypedPublisher,
    call,
    serve,
    serve_in_thread,
    subscribe,
)
from shared_schema.robot import JOINT_NAMES, Robot
from shared_schema.threads import Workers
from shared_schema.transport import close_session

log = logging.getLogger(__name__)

SENDER = "control"
ARCFIT_TIMEOUT_S = 10.0
FRAME_MOTION_TIMEOUT_S = 10.0
IDLE_STATE_PERIOD_S = 0.1
ESTOP_CONFIRM_S = 1.5          # the drives must be out of OPERATION ENABLED this soon after an EStop, s
MAX_RELEASE_SPEED_MM_S = 5.0   # ``sarcoscan release`` raises r at most this fast, mm/s
RELEASE_FORCE_RISE_N = 0.5     # releasing, the axial force may not rise more than this above its start, N
RESET_SETTLE_S = 0.2           # after a fault reset, the drives' TPDOs show the new state within this, s
RIG_LOST_S = 1.0
"""Every device silent this long (no drive heartbeat, F/T record or AHRS sentence; each streams at
≥ 10 Hz) while no motion runs: the rig is lost, a latched fault (in a motion the stale limits of
60-400 ms trip first). The operator's reset reopens every link of a rig whose links went silent."""

NOT_LATCHING: frozenset[FaultCode] = frozenset({
    FaultCode.SCAN_ABORT, FaultCode.IMAGING_LOST, FaultCode.NO_CONTACT, FaultCode.SETTLE_TIMEOUT,
    FaultCode.PLAN_REJECTED, FaultCode.ARCS_UNAVAILABLE})
"""Ends after which the rig is whole (it lifted off, went home or never moved): no latch. Every other
fault that ends a motion latches until ``sarcoscan estop --reset``."""


class ClosableRig(RigIO, Protocol):
    """A RigIO that owns device connections and lets the host enable and reset its drives."""

    def enable(self, joints: tuple[str, ...] = ...) -> None:
        """Bring the drives to OPERATION ENABLED; a drive in FAULT refuses (DriveFaultError)."""
        ...

    def reset_faults(self, joints: tuple[str, ...] = ...) -> None:
        """Fault reset (the operator's reset); the drives stay disabled."""
        ...

    def start_move(self, pose: m.JointPose, speeds: JointSpeeds, joints: tuple[str, ...] = ...) -> Move:
        """Profile-position move of ``joints`` (default all); returns at once."""
        ...

    def close(self) -> None: ...


class Interlock:
    """The latch: why motion is refused (None: it is not), and a generation that counts latches.

    Thread-safe; the node holds :attr:`lock` while it changes the latch together with the
    ExternalSignals, so an EStop is never erased between a check and a clear.
    """

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self._code: str | None = None
        self._reason: str | None = None
        self.generation = 0

    def latch(self, code: str, reason: str) -> bool:
        """Latch with ``reason`` (the first one is kept); True if it was not latched before."""
        with self.lock:
            self.generation += 1
            if self._reason is not None:
                return False
            self._code, self._reason = code, reason
            return True

    @property
    def reason(self) -> str | None:
        """Why the host is latched, or None."""
        with self.lock:
            return self._reason

    @property
    def code(self) -> str | None:
        """The latching fault's code, or None."""
        with self.lock:
            return self._code

    def clear(self) -> None:
        """Unlatch (the operator's reset)."""
        with self.lock:
            self._code = self._reason = None


@dataclass
class _Job:
    """An accepted scan: its id, the request and the plans the sequencer runs."""

    scan_id: str
    request: m.ScanRequest
    scan: PlannedScan
    calibration: m.CalibrationRef | None = None   # the calibration file taken at the scan's start
    frame_delay_s: float | None = None            # its temporal section (None: frames taken as stamped)

    @property
    def arcs(self) -> dict[float, tuple[m.Arc, ...]]:
        """The arcs each slice was planned on, by Z (mm)."""
        return {s.z_mm: s.arcs for s in self.scan.slices}

    @property
    def n_steps(self) -> dict[float, int]:
        """Planned poses per slice, by Z (mm)."""
        return {s.z_mm: s.n_poses for s in self.scan.slices}


class ControlNode:
    """The control host. ``start()`` connects devices and Zenoh; ``stop()`` leaves the rig safe."""

    def __init__(self, config: ControlHostConfig, robot: Robot, rig_factory: Callable[[], ClosableRig],
                 clock: Clock | None = None) -> None:
        self.config = config
        self._nominal_robot = robot    # the description; ``robot`` is it with the calibrated H
        self.robot = robot
        self.camera_calibration: CameraCalibration | None = None
        self.frame_delay_s: float | None = None
        self.keys = Keys(config.rig_id)
        self._rig_factory = rig_factory
        self.clock = clock or MonotonicClock(timer_slack_ns=config.control.timer_slack_ns)
        self.signals = ExternalSignals(imaging_alive=False)
        self.decode_errors = DecodeCounter()
        self._busy = threading.Lock()      # held while a scan, the stiffness routine, a release or a reset runs
        self._job: _Job | None = None
        self.interlock = Interlock()
        self._loop_running = False         # a loop that polls the signals every cycle is running
        self._stiffness_running = False
        self._acks: queue.Queue[str] = queue.Queue(maxsize=256)
        self.acks_dropped = 0
        self._states: queue.Queue[m.ControlState] = queue.Queue(maxsize=1000)
        self._workers = Workers("control")
        self._stop = self._workers.stop_event
        self._stopped = False
        self._decls = Declarations(owner="control")
        self._session: zenoh.Session | None = None
        self.rig: ClosableRig | None = None
        self.states_dropped = 0
        self._stream_ages: dict[str, float] = {}
        self.gravity = gravity_from_section(None, robot, "")
        self.ahrs_roll_bias_deg = 0.0
        self.calibration: CalibrationFile | None = None
        self.calibration_problem: str | None = None   # why the configured file is refused (scans refused too)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Connect the devices, then open Zenoh and declare everything (the token last)."""
        self.rig = self._rig_factory()
        self._take_calibration()
        crash = self._start_problems(self.rig.read())
        if crash:
            self.interlock.latch("crash", "at start-up " + "; ".join(crash) + ": a previous run may have ended "
                                 "mid-motion — free the patient (sarcoscan release), then sarcoscan estop --reset")
            log.warning("latched: %s", self.interlock.reason)
        self._session = self._decls.session = self.config.zenoh.open()
        s, k, d = self._session, self.keys, self._decls
        self._pub_state = d.add(TypedPublisher(s, k.state, express=True))
        self._pub_status = d.add(TypedPublisher(s, k.scan_status))
        self._pub_fault = d.add(TypedPublisher(s, k.fault))
        self._pub_ack = d.add(TypedPublisher(s, k.estop_ack, express=True))
        d.extend([
            # raw: anything on the EStop key stops the rig, decodable or not
            s.declare_subscriber(k.estop, self._on_estop_sample),
            serve_in_thread(s, k.scan, m.ScanRequest, self._on_scan, self.decode_errors, name="scan"),
            serve(s, k.scan_abort, m.ScanAbort, self._on_abort, self.decode_errors),
            serve_in_thread(s, k.stiffness, m.StiffnessRequest, self._on_stiffness, self.decode_errors,
                            name="stiffness"),
            serve_in_thread(s, k.reset, m.ResetRequest, self._on_reset, self.decode_errors, name="reset"),
            serve_in_thread(s, k.release, m.ReleaseRequest, self._on_release, self.decode_errors, name="release"),
            serve_in_thread(s, k.calibrate, m.CalibrateRequest, self._on_calibrate, self.decode_errors,
                            name="calibrate"),
            subscribe(s, k.fault, m.Fault, self._on_fault, self.decode_errors),
            s.liveliness().declare_subscriber(k.alive("imaging"), self._on_imaging_alive, history=True),
        ])
        self._workers.start(self._state_publisher, "state-pub")
        self._workers.start(self._idle_states, "idle-state")
        self._workers.start(self._estop_acker, "estop-ack")
        if self.interlock.reason is not None:
            self._publish_fault("crash", self.interlock.reason)
        d.add(s.liveliness().declare_token(k.alive("control")))

    def stop(self) -> None:
        """Abort any scan (lift off, home), close the devices and Zenoh. Safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        self.signals.request_abort("control host stopping")
        # wait for the scan thread to bring the probe off the skin
        if self._busy.acquire(timeout=self.config.control.retract_timeout_s + 30.0):
            self._busy.release()
        self._workers.stop()
        if self.rig is not None:
            self.rig.close()
        self._decls.close()
        if self._session is not None:
            close_session(self._session)

    # ------------------------------------------------------------------ requests

    def _reject(self, reasons: list[str], by_state: bool = False) -> m.ScanReply:
        return m.ScanReply(rig_id=self.config.rig_id, sender=SENDER, accepted=False, scan_id="",
                           reasons=tuple(reasons), refused_by_state=by_state)

    # ------------------------------------------------------------------ the interlock

    def _start_problems(self, meas: Measurements) -> list[str]:
        """What a start-up finds that says the last run ended mid-motion (a crash): a faulted drive, r
        not retracted ([] if none)."""
        found = [f"the {j} drive is in fault (0x{d.fault_code:04X})"
                 for j, d in sorted(meas.drives.items()) if d.fault_code is not None]
        r_max = self.robot.joint("r").max
        if meas.joints is not None and not meas.joints.r_mm >= r_max - RETRACTED_TOL_MM:
            found.append(f"r is not retracted ({meas.joints.r_mm:.1f} mm, fully retracted {r_max:g} mm): "
                         "the probe may be on the patient")
        return found

    def _latch(self, code: str, reason: str) -> None:
        with self.interlock.lock:
            if self.interlock.latch(code, reason):
                log.warning("latched (%s): %s", code, reason)

    def _take_calibration(self) -> None:
        """(Re)read the configured calibration file against the rig's devices: at start-up, after a
        reconnect and before each scan, so a new calibration is taken without a restart. A refused
        file leaves the host on the description's nominal values and refuses scans until it is
        replaced (by a calibration routine) or removed; it is never used."""
        path = self.config.control.calibration_file
        rig = self.rig
        nominal = gravity_from_section(None, self._nominal_robot, "")
        if path is None or rig is None:
            self._use_calibration(None, None, nominal, 0.0, self._nominal_robot, None, None)
            return
        try:
            cal = load_calibration(path, rig.identity(), self.config.rig_id)
            where = f"calibration file {path}"
            gravity = gravity_from_section(cal.section(GRAVITY_SECTION) if cal else None, self._nominal_robot, where)
            ahrs_bias = ahrs_bias_from_section(cal.section(AHRS_SECTION) if cal else None, where)
            camera = camera_from_section(cal.section(CAMERA_SECTION) if cal else None, where)
            h_mm = probe_offset_from_section(cal.section(PROBE_OFFSET_SECTION) if cal else None, where)
            frame_delay_s = temporal_from_section(cal.section(TEMPORAL_SECTION) if cal else None, where)
            robot = self._nominal_robot if h_mm is None else self._nominal_robot.with_probe_offset(h_mm)
        except (CalibrationFileError, ConfigError) as exc:
            if self.calibration_problem != str(exc):
                log.error("calibration refused: %s", exc)
            self._use_calibration(None, str(exc), nominal, 0.0, self._nominal_robot, None, None)
            return
        if cal is not None and (self.calibration is None or self.calibration.ref != cal.ref):
            log.info("calibration %s of %s (%s)", cal.ref.id, cal.ref.date, ", ".join(sorted(cal.sections)))
        self._use_calibration(cal, None, gravity, ahrs_bias, robot, camera, frame_delay_s)

    def _use_calibration(self, cal: CalibrationFile | None, problem: str | None, gravity: GravityModel,
                         ahrs_roll_bias_deg: float, robot: Robot, camera: CameraCalibration | None,
                         frame_delay_s: float | None) -> None:
        """What the host runs on from now: the file (None: uncalibrated or refused, ``problem`` why) and the
        values taken from it or the description's nominal ones (``frame_delay_s`` None: frames untimed)."""
        self.calibration, self.calibration_problem = cal, problem
        self.gravity, self.ahrs_roll_bias_deg = gravity, ahrs_roll_bias_deg
        self.robot, self.camera_calibration = robot, camera
        self.frame_delay_s = frame_delay_s

    def _calibration_refusal(self) -> str | None:
        """Why a scan or the stiffness routine must not run on the configured calibration (None: it may)."""
        self._take_calibration()
        if self.calibration_problem is None:
            return None
        return (f"calibration refused: {self.calibration_problem} (run sarcoscan calibrate gravity to replace it, "
                "or remove the file to scan uncalibrated)")

    def _refusal(self) -> str | None:
        """Why a motion request is refused now (None: it may run)."""
        reason = self.interlock.reason
        if reason is None:
            return None
        return f"latched: {reason} — sarcoscan estop --reset to clear it"

    def _claim_motion(self) -> str | None:
        """Take the busy lock for a motion and forget an old ScanAbort; the reason it cannot (None: taken).

        Under the interlock's lock: an EStop that lands now latches first and is then refused here,
        or lands after and stays in the signals — never erased by the clear.
        """
        if not self._busy.acquire(blocking=False):
            return "a scan, the stiffness routine or a release is already running"
        with self.interlock.lock:
            refusal = self._refusal()
            if refusal is not None:
                self._busy.release()
                return refusal
            self.signals.clear_requests()   # only an old abort can be there: an EStop would have latched
        return None

    def _enable_for_motion(self) -> str | None:
        """Enable the drives for the motion about to run; the reason it must not run (None: go).

        Never resets a fault: a drive in FAULT latches the host instead.
        """
        rig = self.rig
        if rig is None:
            return "no rig"
        try:
            rig.enable()
        except DeviceError as exc:
            self._latch("drive_fault", f"drives could not be enabled: {exc}")
            rig.quick_stop()
            return self._refusal()
        with self.interlock.lock:
            refusal = self._refusal()
        if refusal is not None:   # an EStop during the enable: the enable may have undone its quick stop
            rig.quick_stop()
        return refusal

    def _latch_after(self, code: FaultCode | str | None, end_state: str, reason: str) -> None:
        """Latch after a motion that ended with a fault the rig is not whole after."""
        if code is None:
            return
        if code in NOT_LATCHING and "quick-stopped" not in end_state:
            return
        self._latch(str(code), f"{code}: {reason}")

    def _on_estop_sample(self, sample: zenoh.Sample) -> None:
        """Anything on the EStop key: act first (quick stop when no loop runs to do it next cycle),
        then decode for the reason, latch, and queue the confirmation."""
        rig = self.rig
        if not self._loop_running and rig is not None:
            rig.quick_stop()
        request_id, sender, reason = "", "?", "emergency stop (undecodable EStop payload)"
        try:
            msg = decode(sample.payload.to_bytes(), m.EStop)
            request_id, sender = msg.request_id[:64], msg.sender[:64]
            reason = (msg.reason or "emergency stop")[:200]
        except SchemaError as exc:
            self.decode_errors.record(str(sample.key_expr), exc)
        except Exception as exc:  # whatever the payload does to the decoder, the rig is stopped
            log.warning("EStop payload could not be read: %s", exc)
        with self.interlock.lock:
            self.signals.estop(reason)
            self.interlock.latch("estop", f"EStop from {sender}: {reason}")
        if not self._loop_running and rig is not None:
            rig.quick_stop()   # again: a motion that was about to start may have enabled the drives meanwhile
        log.warning("EStop from %s: %s", sender, reason)
        try:
            self._acks.put_nowait(request_id)
        except queue.Full:
            self.acks_dropped += 1
        self._publish_fault("estop", f"emergency stop from {sender}: {reason}")

    def _stop_problem(self, meas: Measurements) -> str | None:
        """Why the drives cannot be confirmed stopped (None: every drive answers, none enabled)."""
        problems = []
        for joint in ("z", "theta", "r", "psi"):
            d = meas.drive(joint)
            if d is None or not d.heartbeat_age_s <= self.config.control.heartbeat_timeout_s:
                problems.append(f"{joint} drive does not answer")
            elif d.enabled:
                problems.append(f"{joint} drive still OPERATION ENABLED")
        return "; ".join(problems) or None

    def _estop_acker(self) -> None:
        """Confirm each EStop once the drives are out of OPERATION ENABLED (EStopAck), or say why not."""
        while not self._stop.is_set():
            try:
                first = self._acks.get(timeout=0.2)
            except queue.Empty:
                continue
            deadline = time.monotonic() + ESTOP_CONFIRM_S
            problem: str | None = "no rig"
            while self.rig is not None:
                problem = self._stop_problem(self.rig.read())
                if problem is None or time.monotonic() >= deadline:
                    break
                time.sleep(0.02)
            if problem is not None and self.rig is not None:
                self.rig.quick_stop()
            ids = [first]
            while True:
                try:
                    ids.append(self._acks.get_nowait())
                except queue.Empty:
                    break
            text = "quick stop confirmed: no drive enabled" if problem is None else f"not confirmed: {problem}"
            for request_id in dict.fromkeys(ids):
                self._pub_ack.put(m.EStopAck(rig_id=self.config.rig_id, sender=SENDER, request_id=request_id,
                                             stopped=problem is None, text=text))

    def _ack(self, ok: bool, text: str) -> m.Ack:
        return m.Ack(rig_id=self.config.rig_id, sender=SENDER, ok=ok, text=text)

    def _reset_problems(self, meas: Measurements) -> list[str]:
        """Causes that persist and refuse a reset ([] if none)."""
        cfg = self.config.control
        found: list[str] = []
        if meas.joints is None:
            found.append("no joint positions from the drives")
        for joint in ("z", "theta", "r", "psi"):
            d = meas.drive(joint)
            if d is None or not d.heartbeat_age_s <= cfg.heartbeat_timeout_s:
                found.append(f"the {joint} drive does not answer")
            elif d.fault_code is not None:
                found.append(f"the {joint} drive fault 0x{d.fault_code:04X} persists after a fault reset")
        if meas.ft is None or not meas.ft_age_s <= cfg.ft_stale_s:
            found.append("no fresh F/T data")
        if meas.ahrs_roll_deg is None or not meas.ahrs_age_s <= cfg.ahrs_stale_s:
            found.append("no fresh AHRS data")
        r_max = self.robot.joint("r").max
        if meas.joints is not None and not meas.joints.r_mm >= r_max - RETRACTED_TOL_MM:
            found.append(f"the probe is not retracted (r {meas.joints.r_mm:.1f} mm, fully retracted {r_max:g} mm): "
                         "run sarcoscan release first")
        return found

    def _silent_links(self, meas: Measurements) -> list[str]:
        """The device links silent for RIG_LOST_S: the CAN bus (no drive's heartbeat), the F/T, the AHRS."""
        beats = [d.heartbeat_age_s for d in (meas.drive(j) for j in JOINT_NAMES) if d is not None]
        silent = []
        if not beats or not min(beats) <= RIG_LOST_S:
            silent.append("no drive heartbeat")
        if not meas.ft_age_s <= RIG_LOST_S:
            silent.append("no F/T record")
        if not meas.ahrs_age_s <= RIG_LOST_S:
            silent.append("no AHRS sentence")
        return silent

    def _watch_rig(self, meas: Measurements) -> None:
        """Idle: latch when every device has gone silent (the rig powered off, or the simulated rig
        killed); the operator's reset reconnects it once it is back."""
        silent = self._silent_links(meas)
        if len(silent) < 3 or self.interlock.code == FaultCode.RIG_LOST:
            return
        reason = f"rig lost: {', '.join(silent)} for {RIG_LOST_S:g} s — when it is back, sarcoscan estop --reset"
        self._latch(FaultCode.RIG_LOST, reason)
        self._publish_fault(FaultCode.RIG_LOST, reason)

    def _reconnect(self) -> ClosableRig:
        """Close every device link and open them again (the rig factory): after a rig was lost, or a
        link of it went silent. Raises what opening raises."""
        old, self.rig = self.rig, None   # the idle publisher leaves the rig alone meanwhile
        if old is not None:
            try:
                old.close()
            except Exception as exc:  # a link already broken: close the rest, then open anew
                log.warning("closing the lost rig's links: %s", exc)
        rig = self._rig_factory()
        self.rig = rig
        log.warning("rig links reopened")
        self._take_calibration()   # a device may have been replaced meanwhile
        return rig

    def _on_reset(self, req: m.ResetRequest) -> m.Ack:
        """The operator's reset: reconnect a rig whose links went silent, fault-reset the drives, then
        clear the latch unless a cause persists."""
        if not self._busy.acquire(blocking=False):
            return self._ack(False, "reset refused: a motion is running (EStop it, or let it end)")
        try:
            rig = self.rig
            silent = self._silent_links(rig.read()) if rig is not None else ["no rig"]
            if rig is None or silent:
                try:
                    rig = self._reconnect()
                except Exception as exc:  # the rig is not back (yet): say so, the latch holds
                    return self._ack(False, f"reset refused: the rig cannot be reached ({', '.join(silent)}): {exc}")
            generation = self.interlock.generation
            was = self.interlock.reason
            problems: list[str] = []
            try:
                rig.reset_faults()
            except DeviceError as exc:
                problems.append(f"fault reset failed: {exc}")
            self.clock.sleep_until(self.clock.now_s() + RESET_SETTLE_S)
            problems.extend(self._reset_problems(rig.read()))
            if problems:
                return self._ack(False, "reset refused: " + "; ".join(problems))
            with self.interlock.lock:
                if self.interlock.generation != generation:
                    return self._ack(False, f"reset refused: latched again during the reset ({self.interlock.reason})")
                self.interlock.clear()
                self.signals.clear_requests()
            log.warning("reset by %s: %s", req.sender[:64], was or "nothing latched")
            return self._ack(True, f"reset: cleared ({was})" if was else "reset: nothing was latched")
        finally:
            self._busy.release()

    def _on_release(self, req: m.ReleaseRequest) -> m.Ack:
        """Raise r to fully retracted at ``req.speed_mm_s``, r alone, watched every cycle (EStop,
        ScanAbort, a rising force); allowed while latched — it frees the patient."""
        speed = req.speed_mm_s
        if not (math.isfinite(speed) and 0 < speed <= MAX_RELEASE_SPEED_MM_S):
            raise InputError(f"release speed {speed:g} mm/s must be in (0, {MAX_RELEASE_SPEED_MM_S:g}] mm/s")
        rig = self.rig
        if rig is None:
            return self._ack(False, "release refused: no rig")
        if not self._busy.acquire(blocking=False):
            return self._ack(False, "release refused: a motion is running")
        try:
            with self.interlock.lock:
                watch_abort = self.interlock.reason is None
                if watch_abort:   # not latched: no EStop in the signals, only an old abort to forget
                    self.signals.clear_requests()
            return self._release(rig, speed, watch_abort)
        finally:
            self._busy.release()

    def _release(self, rig: ClosableRig, speed_mm_s: float, watch_abort: bool) -> m.Ack:
        cfg = self.config.control
        generation = self.interlock.generation   # any EStop from now on latches again: it stops the release
        r_max = self.robot.joint("r").max
        meas = rig.read()
        if meas.joints is None:
            return self._ack(False, "release refused: no joint positions from the drives")
        r0 = meas.joints.r_mm
        if r0 >= r_max - RETRACTED_TOL_MM:
            return self._ack(True, f"released: r already retracted ({r0:.1f} mm)")
        if meas.ft is None or not meas.ft_age_s <= cfg.ft_stale_s:
            return self._ack(False, "release refused: no fresh F/T data to watch the force with")
        f0 = axial_reading_n(meas.ft, cfg.ft_axis, cfg.ft_axis_sign)
        try:
            rig.reset_faults(("r",))
            rig.enable(("r",))
            move = rig.start_move(pose_with(meas.joints, r_mm=r_max),
                                  JointSpeeds(1.0, 1.0, speed_mm_s, 1.0), ("r",))
        except DeviceError as exc:
            rig.quick_stop()
            return self._ack(False, f"release failed: {exc}")
        self._loop_running = True
        try:
            timeout_s = (r_max - r0) / speed_mm_s * 2.0 + 10.0
            t0 = self.clock.now_s()
            t_next = t0
            while True:
                meas = rig.read()
                sig = self.signals.snapshot()
                stop = None
                if self.interlock.generation != generation:
                    stop = f"latched again ({self.interlock.reason})"
                elif watch_abort and sig.abort_reason is not None:
                    stop = f"aborted: {sig.abort_reason}"
                elif meas.ft is not None and meas.ft_age_s <= cfg.ft_stale_s:
                    f = axial_reading_n(meas.ft, cfg.ft_axis, cfg.ft_axis_sign)
                    if not f <= f0 + RELEASE_FORCE_RISE_N:
                        stop = f"the force rose to {f:.2f} N (from {f0:.2f} N) while releasing"
                if stop is None and self.clock.now_s() - t0 > timeout_s:
                    stop = f"r not retracted within {timeout_s:.0f} s"
                if stop is not None:
                    rig.quick_stop()
                    return self._ack(False, f"release stopped: {stop}")
                if move.done():
                    r1 = rig.read().joints
                    return self._ack(True, f"released: r {r0:.1f} → {r1.r_mm if r1 else float('nan'):.1f} mm")
                t_next += cfg.period_s
                self.clock.sleep_until(t_next)
        except DeviceError as exc:
            rig.quick_stop()
            return self._ack(False, f"release failed: {exc}")
        finally:
            self._loop_running = False

    def _arcs_for(self, req: m.ScanRequest, z_mm: float) -> tuple[m.Arc, ...]:
        if req.given_arcs:
            return req.given_arcs
        if self._session is None:
            raise InputError("not connected")
        cam = self.camera_calibration   # the imaging host gets the rig's camera calibration with each request
        fit = call(self._session, self.keys.arcfit,
                   m.ArcFitRequest(rig_id=self.config.rig_id, sender=SENDER, z_mm=z_mm, arcs=req.arcs,
                                   method=req.fit_method,
                                   camera_robot_from_camera=cam.robot_from_camera if cam is not None else (),
                                   camera_focal_scale=cam.focal_scale if cam is not None else 1.0),
                   m.ArcFit, ARCFIT_TIMEOUT_S)
        return fit.arcs

    def _planner(self, method: PlanMethod) -> Planner:
        def planner(arcs: tuple[m.Arc, ...], a: float, b: float, d: float) -> PlanLike:
            return plan_sweep(arcs, a, b, d, method=method, robot=self.robot)

        return planner

    def _feedback(self) -> FeedbackModel:
        return FeedbackModel.from_config(self.config.control, self.gravity, self.ahrs_roll_bias_deg)

    def _on_scan(self, req: m.ScanRequest) -> m.ScanReply:
        """Resolve, validate and plan every slice before answering: the accepted job carries the plans.

        Out of range → rejected (the CLI exits 2); latched or busy → refused by state (exit 1).
        An EStop at any point before the scan thread starts refuses it with nothing moved.
        """
        cfg = self.config.control
        try:
            spec = resolve_scan(req, cfg, self.robot)
        except RequestRejected as exc:
            return self._reject(list(exc.reasons))
        if req.given_arcs and not self.config.allow_given_arcs:
            return self._reject(["given_arcs is not allowed by this control host's configuration "
                                 "(allow_given_arcs): the arcs come from the imaging host"])
        if req.rig_id != self.config.rig_id:
            return self._reject([f"rig id {req.rig_id[:64]!r} is not this rig's ({self.config.rig_id})"])
        refusal = self._claim_motion()
        if refusal is not None:
            return self._reject([refusal], by_state=True)
        started = False
        try:
            if not self.signals.snapshot().imaging_alive and not req.given_arcs:
                return self._reject(["the imaging host is not running (no liveliness token)"], by_state=True)
            refusal = self._calibration_refusal()
            if refusal is not None:
                return self._reject([refusal], by_state=True)
            try:
                planned = plan_scan(spec, lambda z: self._arcs_for(req, z), self._planner(spec.plan_method), cfg,
                                    self.robot)
            except SarcoscanError as exc:
                return self._reject([str(exc)])
            refusal = self._refusal() or self._enable_for_motion()
            if refusal is not None:
                return self._reject([refusal], by_state=True)
            scan_id = _new_scan_id()
            self._job = _Job(scan_id, req, planned, self.calibration.ref if self.calibration else None,
                             self.frame_delay_s)
            self._workers.start(lambda: self._run_scan(self._job_or_fail()), f"scan-{scan_id}")
            started = True
            return m.ScanReply(rig_id=self.config.rig_id, sender=SENDER, accepted=True, scan_id=scan_id)
        finally:
            if not started:
                self._busy.release()

    def _job_or_fail(self) -> _Job:
        job = self._job
        if job is None:
            raise RuntimeError("scan thread started without a job")
        return job

    def _on_abort(self, req: m.ScanAbort) -> m.Ack:
        job = self._job
        if job is None:
            if self._stiffness_running:
                self.signals.request_abort((req.reason or "operator abort")[:200])
                return self._ack(True, "aborting the stiffness routine")
            return self._ack(False, "no scan is running")
        if req.scan_id and req.scan_id != job.scan_id:
            return self._ack(False, f"scan {req.scan_id[:64]} is not the running scan ({job.scan_id})")
        self.signals.request_abort((req.reason or "operator abort")[:200])
        return self._ack(True, f"aborting {job.scan_id}")

    def _on_fault(self, msg: m.Fault) -> None:
        # the imaging host cannot write the running scan's record, or gets no ultrasound frames: a
        # scan without its record or its images is worthless, so it is aborted safely (lift off,
        # home) like an operator abort
        job = self._job
        if msg.source == "imaging" and msg.code in m.SCAN_ENDING_IMAGING_FAULTS and job is not None \
                and msg.scan_id in ("", job.scan_id):
            self.signals.request_abort(f"imaging host: {msg.text}")

    def _on_imaging_alive(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        self.signals.set_imaging_alive(alive)
        if not alive and self._job is not None:
            log.warning("imaging host lost during scan %s", self._job.scan_id)

    # ------------------------------------------------------------------ the scan

    def _status(self, job: _Job, phase: m.ScanPhase, progress: float, slice_index: int, message: str,
                control: m.ControlSummary | None = None) -> None:
        z = job.request.z_mm[min(slice_index, len(job.request.z_mm) - 1)]
        self._pub_status.put(m.ScanStatus(
            rig_id=self.config.rig_id, sender=SENDER, scan_id=job.scan_id, phase=phase,
            progress=min(1.0, max(0.0, progress)), slice_index=slice_index, message=message, request=job.request,
            slice_z_mm=z, theta_range_deg=(job.request.theta_from_deg, job.request.theta_to_deg),
            n_steps=job.n_steps.get(z, 0), arcs=job.arcs.get(z, ()),
            contact_force_n=self.config.control.force_contact_n, control=control, calibration=job.calibration,
            frame_delay_s=job.frame_delay_s))

    def _run_scan(self, job: _Job) -> None:
        try:
            rig = self.rig
            if rig is None:
                raise RuntimeError("no rig")
            req = job.request

            def on_status(phase: m.ScanPhase, progress: float, slice_index: int, message: str) -> None:
                if phase not in (m.ScanPhase.COMPLETE, m.ScanPhase.ABORTED):  # the final one carries stats
                    self._status(job, phase, progress, slice_index, message)

            def on_cycle(c: SequencerCycle) -> None:
                self._queue_state(job.scan_id, c)

            self._stream_ages.clear()
            self._status(job, m.ScanPhase.HOMING, 0.0, 0, "scan accepted")
            # no reset here: the drives were enabled for this scan (never a fault reset), and an
            # EStop that came meanwhile is still in the signals — the preflight refuses on it
            sequencer = ScanSequencer(rig, self.clock, self.config.control, self.robot, self._feedback(),
                                      signals=self.signals, on_status=on_status, on_cycle=on_cycle)
            self._loop_running = True
            try:
                outcome = sequencer.run(job.scan)
            finally:
                self._loop_running = False
            phase = m.ScanPhase.COMPLETE if outcome.status == "complete" else m.ScanPhase.ABORTED
            if phase is m.ScanPhase.ABORTED:
                self._latch_after(outcome.fault_code, outcome.end_state, outcome.reason)
                self._publish_fault(str(outcome.fault_code or "aborted"), outcome.reason, job.scan_id)
            self._status(job, phase, 1.0, len(req.z_mm) - 1, outcome.reason, self._stats(outcome))
        except Exception as exc:
            log.exception("scan %s failed", job.scan_id)
            if self.rig is not None:
                self.rig.quick_stop()
            self._latch("internal", f"scan {job.scan_id} failed: {exc}")
            self._publish_fault("internal", f"scan failed: {exc}", job.scan_id)
            self._status(job, m.ScanPhase.ABORTED, 1.0, 0, f"internal error: {exc}")
        finally:
            self._job = None
            self._busy.release()

    def _stats(self, o: ScanOutcome) -> m.ControlSummary:
        # stream ages: the oldest F/T and AHRS sample any cycle of this scan saw (how close to the stale limits it ran)
        hosts = m.Hosts(control=m.HostInfo(pid=os.getpid()), rig=m.HostInfo(pid=self.config.rig_pid or None))
        return control_summary(o, self._stream_ages, hosts)

    def _queue_state(self, scan_id: str, c: SequencerCycle) -> None:
        r = c.report
        ages = self._stream_ages
        for name, age in (("ft", r.feedback.ft_age_s), ("ahrs", r.feedback.ahrs_age_s)):
            if math.isfinite(age):
                ages[name] = max(ages.get(name, 0.0), age)
        meas = r.measurements.joints
        if meas is None:
            return
        fb = r.feedback
        planned = r.command.planned
        state = m.ControlState(
            # stamped when the positions were measured (the TPDOs' arrival): what the pose tags interpolate
            rig_id=self.config.rig_id, sender=SENDER, stamp_ns=r.measurements.joints_epoch_ns or _epoch_ns(),
            scan_id=scan_id, cycle=r.cycle,
            phase=c.phase, commanded=r.sent or r.command.pose, measured=meas, planned=planned,
            psi_ahrs_deg=fb.psi_ahrs_deg, force_raw_n=fb.force_axial_n, force_comp_n=fb.force_comp_n,
            force_ref_n=c.force_ref_n, loop_period_ms=r.period_s * 1000.0, overruns=r.overruns,
            safety=r.verdict.state, safety_reason=r.verdict.reason)
        try:
            self._states.put_nowait(state)
        except queue.Full:
            self.states_dropped += 1

    def _state_publisher(self) -> None:
        while not self._stop.is_set():
            try:
                state = self._states.get(timeout=0.2)
            except queue.Empty:
                continue
            self._pub_state.put(state)

    def _idle_states(self) -> None:
        """ControlState at 10 Hz while no loop runs, so viewers and the imaging host see the rig."""
        cycle = 0
        while not self._stop.wait(IDLE_STATE_PERIOD_S):
            # a running loop reads (and so feeds the drives' heartbeat watchdog) itself: reading here
            # too would keep the heartbeat alive for a stalled loop (stiffness runs with no job)
            rig = self.rig
            if self._job is not None or self._loop_running or rig is None:
                continue
            meas = rig.read()
            self._watch_rig(meas)
            if meas.joints is None:
                continue
            cycle += 1
            cfg = self.config.control
            fb_force = None if meas.ft is None else axial_reading_n(meas.ft, cfg.ft_axis, cfg.ft_axis_sign)
            state = m.ControlState(
                rig_id=self.config.rig_id, sender=SENDER, scan_id="", cycle=cycle, phase=m.ScanPhase.IDLE,
                commanded=meas.joints, measured=meas.joints, planned=None, psi_ahrs_deg=None,
                force_raw_n=fb_force, force_comp_n=None, force_ref_n=None,
                loop_period_ms=IDLE_STATE_PERIOD_S * 1000.0, overruns=0, safety=m.SafetyState.OK)
            try:
                self._states.put_nowait(state)
            except queue.Full:
                self.states_dropped += 1

    # ------------------------------------------------------------------ stiffness

    def _on_stiffness(self, req: m.StiffnessRequest) -> m.StiffnessResult:
        """Out of range → an error reply (the CLI exits 2); latched or busy → ok False with the reason
        (exit 1); else the routine, which ScanAbort and EStop stop."""
        problems = resolve_stiffness(req, self.robot)
        if problems:
            raise InputError("stiffness rejected: " + "; ".join(problems))

        def result(ok: bool, reason: str, out: Stiffness | None = None) -> m.StiffnessResult:
            return m.StiffnessResult(
                rig_id=self.config.rig_id, sender=SENDER, ok=ok, reason=reason,
                stiffness_n_per_mm=_finite_or_none(out.stiffness_n_per_mm if out else None),
                force_initial_n=_finite_or_none(out.force_initial_n if out else None),
                force_final_n=_finite_or_none(out.force_final_n if out else None),
                push_mm=_finite_or_none(out.push_mm if out else None))

        refusal = self._claim_motion()
        if refusal is not None:
            return result(False, f"refused: {refusal}")
        try:
            if self.rig is None:
                return result(False, "refused: no rig")
            refusal = self._calibration_refusal() or self._enable_for_motion()
            if refusal is not None:
                return result(False, f"refused: {refusal}")
            self._stiffness_running = self._loop_running = True
            try:
                out = run_stiffness(self.rig, self.clock, self.config.control, self.robot, self._feedback(),
                                    req.push_mm, signals=self.signals, z_mm=req.z_mm)
            finally:
                self._stiffness_running = self._loop_running = False
            if not out.ok:
                self._latch_after(out.fault_code, "quick-stopped" if out.fault_code not in NOT_LATCHING else "",
                                  out.reason)
            return result(out.ok, out.reason, out)
        finally:
            self._busy.release()

    def _on_calibrate(self, req: m.CalibrateRequest) -> m.Ack:
        """A calibration routine (``req.routine``), refused by state like any motion; every move and
        sample is watched each cycle (EStop, ScanAbort, a stale sensor, a drive): a trip quick-stops
        and latches. Written to the calibration file only when its residuals are within bounds."""
        path = self.config.control.calibration_file
        if path is None:
            raise ConfigError("no calibration file: set calibration_file in the control config "
                              "(or start the control host with --calibration FILE)")
        refusal = self._claim_motion()
        if refusal is not None:
            return self._ack(False, f"refused: {refusal}")
        try:
            rig = self.rig
            if rig is None:
                return self._ack(False, "refused: no rig")
            refusal = self._enable_for_motion()
            if refusal is not None:
                return self._ack(False, f"refused: {refusal}")
            cfg = self.config.control
            supervisor = SafetySupervisor(cfg, self.robot)
            feedback = self._feedback()

            def watch(meas: Measurements) -> None:
                verdict = supervisor.check(self.clock.now_s(), meas, feedback.derive(meas), self.signals.snapshot(),
                                           require_imaging=False)
                if verdict.tripped:
                    rig.quick_stop()
                    raise CalibrationStopped(verdict.code or FaultCode.DEVICE_ERROR, verdict.reason)

            self._loop_running = True
            try:
                sections, texts = self._run_routines(req.routine, rig, watch)
            except CalibrationStopped as exc:
                self._latch_after(exc.code, "quick-stopped", exc.reason)
                return self._ack(False, f"calibration stopped: {exc.reason}")
            except (CalibrationRejected, InputError) as exc:   # the routine ended with r retracted: the rig is whole
                return self._ack(False, f"calibration rejected: {exc}")
            except DeviceError as exc:
                rig.quick_stop()
                self._latch("device_error", f"calibration: {exc}")
                return self._ack(False, f"calibration failed: {exc}")
            finally:
                self._loop_running = False
            store_sections(path, rig.identity(), self.config.rig_id, sections)
            self._take_calibration()   # in use from now on, as read back from the file
            ref = self.calibration.ref if self.calibration is not None else None
            said = texts[0][1] if len(texts) == 1 else "; ".join(f"{name}: {text}" for name, text in texts)
            return self._ack(True, f"{req.routine.value}: {said}; written to {path} as calibration "
                                   f"{ref.id if ref else '?'}")
        finally:
            self._busy.release()

    def _run_routines(self, routine: m.CalibrationRoutine, rig: RigIO,
                      watch: MoveWatch) -> tuple[dict[str, dict[str, Any]], list[tuple[str, str]]]:
        """Run ``routine`` (``all``: gravity and ahrs from one set of poses, then camera and probe-offset from
        another, the AHRS bias just measured in use) and check each fit; the sections to store (only when
        every one passed) and (name, line) for each. CalibrationRejected, CalibrationStopped or DeviceError stop it."""
        cfg, R = self.config.control, m.CalibrationRoutine
        nominal = self._nominal_robot
        sections: dict[str, dict[str, Any]] = {}
        texts: list[tuple[str, str]] = []
        ahrs_bias_deg = self.ahrs_roll_bias_deg
        if routine in (R.GRAVITY, R.AHRS, R.ALL):
            cal = run_gravity_calibration(rig, self.clock, cfg, nominal, watch=watch)
            check_gravity_calibration(cal, nominal)
            if routine is not R.AHRS:
                sections[GRAVITY_SECTION] = cal.to_section()
                texts.append((GRAVITY_SECTION, cal.text()))
            if routine is not R.GRAVITY:
                ahrs = ahrs_from_gravity_fit(cal)
                check_ahrs_calibration(ahrs)
                sections[AHRS_SECTION], ahrs_bias_deg = ahrs.to_section(), ahrs.roll_bias_deg
                texts.append((AHRS_SECTION, ahrs.text()))
        if routine in (R.CAMERA, R.PROBE_OFFSET, R.ALL):
            if not self.signals.snapshot().imaging_alive:
                raise CalibrationRejected("the imaging host is not running (no liveliness token): it locates the "
                                          "target")
            samples = run_target_poses(rig, self.clock, cfg, nominal, self._locate_target, ahrs_bias_deg, watch=watch)
            fit = fit_camera_and_probe_offset(samples, nominal)
            check_sphere_fit(fit, nominal)
            if routine is not R.PROBE_OFFSET:
                sections[CAMERA_SECTION] = fit.camera.to_section()
                texts.append((CAMERA_SECTION, fit.camera.text()))
            if routine is not R.CAMERA:
                sections[PROBE_OFFSET_SECTION] = fit.probe_offset.to_section()
                texts.append((PROBE_OFFSET_SECTION, fit.probe_offset.text()))
        if routine in (R.TEMPORAL, R.ALL):
            if not self.signals.snapshot().imaging_alive:
                raise CalibrationRejected("the imaging host is not running (no liveliness token): it measures the "
                                          "image's motion")
            temporal = run_temporal_calibration(rig, self.clock, cfg, self.robot, self._feedback(), self._frame_motion,
                                                signals=self.signals, watch=watch)
            check_temporal_calibration(temporal)
            sections[TEMPORAL_SECTION] = temporal.to_section()
            texts.append((TEMPORAL_SECTION, temporal.text()))
        return sections, texts

    def _frame_motion(self, from_ns: int, to_ns: int) -> m.FrameMotion:
        """Ask the imaging host how the ultrasound image moved over [from_ns, to_ns] (frame stamps, epoch ns)."""
        if self._session is None:
            raise InputError("not connected")
        return call(self._session, self.keys.frame_motion,
                    m.FrameMotionRequest(rig_id=self.config.rig_id, sender=SENDER, from_ns=from_ns, to_ns=to_ns),
                    m.FrameMotion, FRAME_MOTION_TIMEOUT_S)

    def _locate_target(self, expected_mm: tuple[float, float, float]) -> m.TargetFix:
        """Ask the imaging host where the calibration sphere is (expected at ``expected_mm``, robot mm)."""
        if self._session is None:
            raise InputError("not connected")
        x, y, z = expected_mm
        return call(self._session, self.keys.target,
                    m.TargetRequest(rig_id=self.config.rig_id, sender=SENDER, predicted_x_mm=x, predicted_y_mm=y,
                                    predicted_z_mm=z, radius_mm=self._nominal_robot.target.radius_mm),
                    m.TargetFix, TARGET_TIMEOUT_S)

    def _publish_fault(self, code: str, text: str, scan_id: str = "") -> None:
        self._pub_fault.put(m.Fault(rig_id=self.config.rig_id, sender=SENDER, source="control", code=code,
                                    text=text, scan_id=scan_id))


def _finite_or_none(v: float | None) -> float | None:
    return v if v is not None and math.isfinite(v) else None


def _epoch_ns() -> int:
    return time.time_ns()


def _new_scan_id() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + uuid.uuid4().hex[:6]
