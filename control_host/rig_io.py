"""The rig as the control loop, the sequencer and the stiffness routine see it: ``RigIO``.

One small protocol between the control logic and the drivers. The Zenoh control-host node
implements it over the EPOS4, Net F/T and myAHRS+ drivers; unit tests implement it with a
plain physics plant. ``read`` and ``command_csp`` never block (latest values / one
non-blocking set-point), so a control cycle waits only on the clock.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

from control_host.clock import Clock
from shared_schema.errors import DeviceError, DeviceTimeoutError
from shared_schema.messages import JointPose

NEVER_S = math.inf
"""The age of a stream that never delivered anything, seconds."""
MAX_JOINT_SHIFT_S = 0.05
"""The joints are moved on at their rate to another stream's instant by at most this (s): 2.5 cycles at
50 Hz, so a stalled drive's old rate never carries its position far."""


@dataclass(frozen=True)
class RigIdentity:
    """Who the rig's devices say they are on their wire protocols: each drive's serial number
    (CANopen 0x1018 sub 4, by joint) and the F/T transducer's calibration serial (Net F/T
    ``cfgcalsn``). A calibration file is bound to these (docs/calibration.md)."""

    drive_serials: Mapping[str, int]
    netft_serial: str

    def to_json(self) -> dict[str, object]:
        """As the calibration file stores it."""
        return {"drive_serials": dict(sorted(self.drive_serials.items())), "netft_serial": self.netft_serial}

    def differences(self, other: RigIdentity) -> list[str]:
        """How ``other`` (another reading, or a file's) differs from this one, one phrase per device."""
        out = [f"{joint} drive serial {other.drive_serials.get(joint)} ≠ {serial}"
               for joint, serial in sorted(self.drive_serials.items()) if other.drive_serials.get(joint) != serial]
        out += [f"{joint} drive serial {serial} (no such drive here)"
                for joint, serial in sorted(other.drive_serials.items()) if joint not in self.drive_serials]
        if other.netft_serial != self.netft_serial:
            out.append(f"Net F/T serial {other.netft_serial!r} ≠ {self.netft_serial!r}")
        return out


@dataclass(frozen=True)
class DriveHealth:
    """One drive as the master sees it right now."""

    joint: str
    enabled: bool                 # CiA 402 OPERATION ENABLED
    fault_code: int | None        # last EMCY / 0x603F error code while in fault, else None
    heartbeat_age_s: float        # since the drive's last heartbeat, s (inf: never heard)
    operational: bool = True      # NMT state OPERATIONAL (its heartbeat says so)
    tpdo_age_s: float = 0.0       # since the drive's last TPDO (statusword + position), s (inf: none yet)


@dataclass(frozen=True)
class JointSpeeds:
    """Profile-position speeds per joint (mm/s, deg/s)."""

    z_mm_s: float
    theta_deg_s: float
    r_mm_s: float
    psi_deg_s: float

    def __post_init__(self) -> None:
        for name in ("z_mm_s", "theta_deg_s", "r_mm_s", "psi_deg_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"JointSpeeds.{name} must be a positive speed, got {value}")


@dataclass(frozen=True)
class Measurements:
    """Everything one control cycle reads from the rig, taken at one instant.

    Ages are seconds since the newest sample of each stream arrived (``NEVER_S`` if none).
    ``ft`` is (fx, fy, fz N, tx, ty, tz N·m) in the sensor frame, as the Net F/T box reports it.
    ``ahrs_roll_deg`` is the roll of the ψ frame against gravity (θ + ψ − 90° when level).
    """

    joints: JointPose | None                     # measured joint positions (encoders)
    positions_valid: bool                        # drives referenced (homed) since power-up
    ft: tuple[float, float, float, float, float, float] | None
    ft_age_s: float
    ahrs_roll_deg: float | None
    ahrs_age_s: float
    drives: Mapping[str, DriveHealth] = field(default_factory=dict)
    ft_problem: str | None = None                # what the F/T driver saw wrong (status word, saturation)
    # when the positions were received (the drives' TPDOs, sampled at the SYNC before), Unix ns;
    # None: unknown (the cycle's own clock stands in). Pose tags are stamped with it.
    joints_epoch_ns: int | None = None
    # how fast each joint moved between the drives' last two TPDOs (mm/s, deg/s); None: not known
    joints_rate: JointPose | None = None
    # the positions' instant, s before the read (as the ages of the other streams)
    joints_age_s: float = 0.0

    def joints_at_age(self, age_s: float) -> JointPose | None:
        """The joint positions as they were ``age_s`` (s) before the read: moved on at ``joints_rate`` from
        their own instant (by at most :data:`MAX_JOINT_SHIFT_S`), so another stream's sample (the AHRS's)
        is compared with the encoders at its own time. The drives send their positions once a cycle, at
        the SYNC after the loop's set-points, so at the read they are about a cycle old: at the sweep's
        25 °/s, 0.5° of θ behind a fresh AHRS sample. ``joints`` as they are when the rate is not known."""
        if self.joints is None or self.joints_rate is None or not math.isfinite(age_s):
            return self.joints
        shift_s = min(MAX_JOINT_SHIFT_S, max(-MAX_JOINT_SHIFT_S, self.joints_age_s - age_s))
        rate = self.joints_rate.joints()
        return JointPose.from_joints({j: v + rate[j] * shift_s for j, v in self.joints.joints().items()})

    def drive(self, joint: str) -> DriveHealth | None:
        """The health of ``joint``'s drive, or None if the rig did not report it."""
        return self.drives.get(joint)


class Move(Protocol):
    """A profile-position move in flight (:meth:`RigIO.start_move`)."""

    def done(self) -> bool:
        """True once every axis reports its target reached; raises ``DeviceError`` on a drive fault."""
        ...


class RigIO(Protocol):
    """What the control logic drives. Joint units: mm and degrees; positions as JointPose."""

    def read(self) -> Measurements:
        """The newest measurements; never blocks."""
        ...

    def command_csp(self, pose: JointPose) -> JointPose:
        """Send one cyclic-synchronous set-point to all four drives (non-blocking).

        Returns the pose actually sent (after the driver's quantisation).
        """
        ...

    def enter_csp(self) -> None:
        """Switch all drives to cyclic synchronous position, holding the present position."""
        ...

    def start_move(self, pose: JointPose, speeds: JointSpeeds) -> Move:
        """Start a profile-position move of all joints to ``pose`` and return at once.

        The caller polls :meth:`Move.done` every cycle, so it can act on an EStop, a ScanAbort or
        the supervisor while the axes travel (:func:`watched_move`). A new move or a quick stop
        supersedes the one in flight. Raises ``DeviceError`` if the move cannot be started.
        """
        ...

    def home(self, timeout_s: float) -> None:
        """Reference the drives (CiA 402 homing), leaving each joint at its home position."""
        ...

    def quick_stop(self) -> None:
        """CiA 402 quick stop on every drive that answers (never raises for a dead drive)."""
        ...

    def bias_force(self) -> tuple[float, ...] | None:
        """Tare the F/T sensor at the present load (Net F/T bias command).

        Returns the load tared away, untared (fx, fy, fz N, tx, ty, tz N·m), None if unknown.
        """
        ...

    def identity(self) -> RigIdentity:
        """The devices' identities as read when the links were opened (never blocks)."""
        ...


MoveWatch = Callable[[Measurements], None]
"""Called with each cycle's measurements while a move runs; raises to end the move (the watcher
has stopped the rig by then)."""


def watched_move(rig: RigIO, clock: Clock, period_s: float, pose: JointPose, speeds: JointSpeeds,
                 timeout_s: float, watch: MoveWatch | None = None) -> JointPose:
    """A profile-position move polled every ``period_s`` (s): each cycle reads the rig and hands the
    measurements to ``watch`` (EStop, ScanAbort, supervisor, force in air), so a move is stopped
    within one cycle, not when it ends. Returns the measured pose on arrival; raises
    ``DeviceTimeoutError`` after ``timeout_s`` (s), ``DeviceError`` on a drive fault, and whatever
    ``watch`` raises."""
    move = rig.start_move(pose, speeds)
    t0 = clock.now_s()
    t_next = t0
    while True:
        meas = rig.read()
        if watch is not None:
            watch(meas)
        if move.done():
            joints = rig.read().joints
            if joints is None:
                raise DeviceError("no joint positions after the move")
            return joints
        if clock.now_s() - t0 > timeout_s:
            raise DeviceTimeoutError(f"move to {pose} not finished within {timeout_s:g} s")
        t_next += period_s
        clock.sleep_until(t_next)


def pose_with(pose: JointPose, **changes: float) -> JointPose:
    """``pose`` with some joints replaced, e.g. ``pose_with(p, r_mm=60.0)``."""
    unknown = set(changes) - set(JointPose.FIELD_OF_JOINT.values())
    if unknown:
        raise ValueError(f"unknown joint field(s) {sorted(unknown)}")
    return dataclasses.replace(pose, **changes)
