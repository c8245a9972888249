"""``RigIO`` over the production drivers: EPOS4 ×4 (CANopen), Net F/T (RDT), myAHRS+ (serial).

The same adapter serves the real rig and the simulated one (the endpoints file only changes
addresses). ``read`` and ``command_csp`` never block; ``start_move`` starts all joints at once,
each axis in its own profile-position move, and returns a handle the caller polls every cycle.

The drives are **not** enabled when the rig is opened: the control host enables them for the
first motion an operator asks for (:meth:`HardwareRig.enable`), and only an operator's reset
clears their faults (:meth:`HardwareRig.reset_faults`) — a restart never does (docs/safety.md).

Homing: the shipped rigs power up with valid positions (the simulated drives start at the
robot's home; a real rig with absolute encoders or a homing run in EPOS Studio does too), so
``home`` is a profile-position move to the robot description's home pose. A rig that needs a
CiA 402 homing method sets it on the drives and enables ``homing = "always"`` — see docs/control.md.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import closing, contextmanager

from control_host.drivers.epos4 import Epos4Bus
from control_host.drivers.myahrs import AhrsDriver
from control_host.drivers.netft import NetFtDriver
from control_host.host_config import ControlHostConfig
from control_host.rig_io import NEVER_S, DriveHealth, JointSpeeds, Measurements, RigIdentity
from shared_schema.devices.cia402 import DriveState
from shared_schema.errors import DeviceError, DeviceTimeoutError
from shared_schema.messages import JointPose
from shared_schema.robot import JOINT_NAMES, Robot

log = logging.getLogger(__name__)

MOVE_THREAD_TIMEOUT_S = 60.0      # an axis thread gives up waiting for "target reached" after this, s
QUICK_STOP_REPEAT_S = (0.1, 0.3)  # the quick stop is sent again this long after, s


class AxisMoves:
    """The profile-position moves of one ``start_move``, one daemon thread per axis."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: set[str] = set()
        self._error: DeviceError | None = None

    def start(self, joint: str, run: Callable[[], object]) -> None:
        """Run ``run`` (one axis's blocking move) on a thread of its own."""
        with self._lock:
            self._pending.add(joint)

        def body() -> None:
            try:
                run()
            except DeviceError as exc:
                with self._lock:
                    self._error = self._error or exc
            except Exception as exc:  # a driver bug: report it as a failed move, never lose it
                with self._lock:
                    self._error = self._error or DeviceError(f"{joint} move failed: {type(exc).__name__}: {exc}")
            finally:
                with self._lock:
                    self._pending.discard(joint)

        threading.Thread(target=body, name=f"move-{joint}", daemon=True).start()

    def done(self) -> bool:
        """True when every axis arrived; raises the first axis's ``DeviceError``."""
        with self._lock:
            if self._error is not None:
                raise self._error
            return not self._pending


class HardwareRig:
    """The rig behind its three drivers; ``close()`` disables the drives and closes every link.

    Code that owns the rig for a block opens it with :func:`open_hardware_rig`.
    """

    def __init__(self, config: ControlHostConfig, robot: Robot, ahrs_rate_hz: float = 100.0) -> None:
        self.robot = robot
        self._closed = False
        self._lock = threading.Lock()
        self.bus = Epos4Bus(robot, config.can.bus_kwargs(), config.control.period_s)  # the bus cycle is the loop's
        self.netft: NetFtDriver | None = None
        self.ahrs: AhrsDriver | None = None
        self._stop_generation = 0
        try:
            self.bus.connect()
            self.netft = NetFtDriver.from_endpoint(config.netft)
            self.ahrs = AhrsDriver.from_endpoint(config.ahrs, rate_hz=ahrs_rate_hz)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ RigIO

    def read(self) -> Measurements:
        """Newest encoder positions, F/T sample and AHRS roll, with ages and drive health."""
        now_ns = time.monotonic_ns()
        positions, sampled_s = self.bus.positions_at_one_time()
        ft_sample = self.netft.latest() if self.netft else None
        ahrs_sample = self.ahrs.latest() if self.ahrs else None
        drives = {}
        faults = {f.joint: f.code for f in self.bus.faults()}
        for joint in JOINT_NAMES:
            ax = self.bus.axis(joint)
            drives[joint] = DriveHealth(joint=joint, enabled=ax.state is DriveState.OPERATION_ENABLED,
                                        fault_code=faults.get(joint), heartbeat_age_s=ax.heartbeat_age_s(),
                                        operational=ax.nmt_operational, tpdo_age_s=ax.tpdo_age_s())
        # the positions' own time: the instant they were taken at (positions_at_one_time); stamping
        # with the read (up to a loop period later) made every pose tag lag
        joints_epoch_ns = (time.time_ns() - int(1e9 * (time.monotonic() - sampled_s))
                           if sampled_s is not None else None)
        return Measurements(
            joints=JointPose.from_joints(positions),
            positions_valid=True,
            joints_epoch_ns=joints_epoch_ns,
            joints_rate=JointPose.from_joints(self.bus.velocities()),
            joints_age_s=now_ns / 1e9 - sampled_s if sampled_s is not None else 0.0,
            ft=ft_sample.wrench if ft_sample else None,
            ft_age_s=(now_ns - ft_sample.recv_monotonic_ns) / 1e9 if ft_sample else NEVER_S,
            ahrs_roll_deg=ahrs_sample.roll_deg if ahrs_sample else None,
            ahrs_age_s=(now_ns - ahrs_sample.recv_monotonic_ns) / 1e9 if ahrs_sample else NEVER_S,
            drives=drives,
            ft_problem=ft_sample.problem if ft_sample else None,
        )

    def command_csp(self, pose: JointPose) -> JointPose:
        """One CSP set-point to all four drives (clamped and quantised by the driver)."""
        sent = self.bus.set_targets(pose.joints())
        return JointPose.from_joints(sent)

    def enter_csp(self) -> None:
        """All drives to cyclic synchronous position, holding where they are."""
        for joint in JOINT_NAMES:
            self.bus.axis(joint).enter_csp()

    def start_move(self, pose: JointPose, speeds: JointSpeeds, joints: Sequence[str] = JOINT_NAMES,
                   timeout_s: float = MOVE_THREAD_TIMEOUT_S) -> AxisMoves:
        """Start a profile-position move of ``joints`` (default all) to ``pose``; returns at once.

        Each axis runs its set-point handshake and waits for "target reached" on a daemon thread
        of its own (never a shared pool: a move a quick stop interrupted may wait out its
        ``timeout_s`` without holding up the next one).
        """
        speed = {"z": speeds.z_mm_s, "theta": speeds.theta_deg_s, "r": speeds.r_mm_s, "psi": speeds.psi_deg_s}
        target = pose.joints()
        moves = AxisMoves()
        for j in joints:
            moves.start(j, functools.partial(self.bus.axis(j).move_to, target[j], speed[j], timeout_s))
        return moves

    def move_to(self, pose: JointPose, speeds: JointSpeeds, timeout_s: float) -> JointPose:
        """Blocking profile-position move of every joint (bench tools; the hosts use ``start_move``)."""
        moves = self.start_move(pose, speeds, timeout_s=timeout_s)
        deadline = time.monotonic() + timeout_s + 5.0
        while not moves.done():
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(f"move to {pose} not finished within {timeout_s:g} s")
            time.sleep(0.01)
        return JointPose.from_joints(self.bus.positions())

    def home(self, timeout_s: float) -> None:
        """Move to the robot's home pose (see the module docstring on homing)."""
        home = {j: self.robot.joint(j).home for j in JOINT_NAMES}
        speeds = JointSpeeds(*(self.robot.joint(j).max_velocity / 2 for j in JOINT_NAMES))
        self.move_to(JointPose.from_joints(home), speeds, timeout_s)

    def enable(self, joints: Sequence[str] = JOINT_NAMES) -> None:
        """Bring ``joints``' drives to OPERATION ENABLED without resetting any fault (a drive in
        FAULT raises ``DriveFaultError``: only an operator's reset clears it)."""
        with self._lock:
            self._stop_generation += 1
        for j in joints:
            self.bus.axis(j).enable()

    def reset_faults(self, joints: Sequence[str] = JOINT_NAMES) -> None:
        """Fault reset (rising edge of bit 7) on ``joints``' drives; they stay disabled."""
        for j in joints:
            self.bus.axis(j).fault_reset()

    def quick_stop(self) -> None:
        """Quick stop on every drive that answers; never raises, never waits.

        Sent again 0.1 s and 0.3 s later unless the drives were enabled since: a profile move's
        handshake that was between its set-point and its "enable operation" when the first one
        went out would otherwise bring a drive back (CiA 402 transition 16).
        """
        try:
            self.bus.quick_stop_all()
        except Exception as exc:  # a dead bus must not stop the safety path from finishing
            log.error("quick stop: %s", exc)
        with self._lock:
            generation = self._stop_generation
        for delay_s in QUICK_STOP_REPEAT_S:
            timer = threading.Timer(delay_s, self._repeat_quick_stop, args=(generation,))
            timer.daemon = True
            timer.start()

    def _repeat_quick_stop(self, generation: int) -> None:
        with self._lock:
            if self._closed or generation != self._stop_generation:
                return
        try:
            self.bus.quick_stop_all()
        except Exception as exc:  # best effort, as the first one
            log.error("quick stop (repeat): %s", exc)

    def bias_force(self) -> tuple[float, ...] | None:
        """Tare the F/T sensor (Net F/T bias command); returns the untared load tared away (None: unknown)."""
        return self.netft.bias() if self.netft is not None else None

    def identity(self) -> RigIdentity:
        """The drives' 0x1018 serial numbers and the Net F/T's calibration serial, read at connect."""
        return RigIdentity(drive_serials={j: int(self.bus.axis(j).identity["serial_number"]) for j in JOINT_NAMES},
                           netft_serial=self.netft.config.calibration_serial if self.netft is not None else "")

    def close(self) -> None:
        """Disable the drives and close every link (safe twice)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for closer in (self.bus.shutdown, *(d.close for d in (self.netft, self.ahrs) if d is not None)):
            try:
                closer()
            except Exception as exc:  # close the others even if one link is already broken
                log.warning("closing %s: %s", getattr(closer, "__self__", closer), exc)


@contextmanager
def open_hardware_rig(config: ControlHostConfig, robot: Robot, ahrs_rate_hz: float = 100.0) -> Iterator[HardwareRig]:
    """``with open_hardware_rig(config, robot) as rig:`` — the connected, enabled rig, closed on exit
    (for bench tools; the control host enables the drives only for an operator's motion).

    ``ahrs_rate_hz`` is the attitude rate asked of the myAHRS+ (Hz). The drives are enabled without
    a fault reset (a faulted drive raises). Leaving the block, normally or by an exception,
    disables the drives and closes every link.
    """
    with closing(HardwareRig(config, robot, ahrs_rate_hz=ahrs_rate_hz)) as rig:
        rig.enable()
        yield rig
