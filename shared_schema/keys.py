"""Every Zenoh key expression of sarcoscan, built in this one place (docs/architecture.md)."""

from __future__ import annotations

import re
from dataclasses import dataclass

from shared_schema.errors import ConfigError

DEFAULT_RIG_ID = "rig0"
_RIG_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
SCAN_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,79}$")
"""A scan id: 1-80 letters, digits, ``_`` or ``-``, starting with a letter or digit. It names the
record's folder, so it holds no ``.`` (no ``..``, no hidden folder) and no separator."""


def check_rig_id(rig_id: str) -> str:
    """``rig_id`` if it is a valid single key chunk (letters, digits, ``_``, ``-``), else ConfigError."""
    if not _RIG_ID.match(rig_id):
        raise ConfigError(f"rig id {rig_id!r} must be 1-64 letters, digits, '_' or '-'")
    return rig_id


def is_scan_id(scan_id: str) -> bool:
    """Whether ``scan_id`` matches :data:`SCAN_ID_PATTERN` (a safe folder name)."""
    return SCAN_ID_PATTERN.fullmatch(scan_id) is not None


def replay_rig_id(rig_id: str) -> str:
    """The rig id a replay publishes under, never the live rig's."""
    return rig_id if rig_id.endswith("-replay") else f"{rig_id}-replay"


@dataclass(frozen=True)
class Keys:
    """The key expressions of one rig."""

    rig: str = DEFAULT_RIG_ID

    def __post_init__(self) -> None:
        check_rig_id(self.rig)

    @property
    def root(self) -> str:
        """Everything of this rig: ``sarco/<rig>/**``."""
        return f"sarco/{self.rig}/**"

    # imaging host
    @property
    def arcfit(self) -> str:
        return f"sarco/{self.rig}/imaging/arcfit"

    @property
    def target(self) -> str:
        """Where the calibration sphere is (TargetRequest → TargetFix)."""
        return f"sarco/{self.rig}/imaging/target"

    @property
    def frame_motion(self) -> str:
        """How the ultrasound image moved over a window (FrameMotionRequest → FrameMotion)."""
        return f"sarco/{self.rig}/imaging/us/motion"

    @property
    def surface(self) -> str:
        return f"sarco/{self.rig}/imaging/surface"

    @property
    def depth(self) -> str:
        return f"sarco/{self.rig}/imaging/depth"

    @property
    def us_frame(self) -> str:
        return f"sarco/{self.rig}/imaging/us/frame"

    @property
    def thickness(self) -> str:
        return f"sarco/{self.rig}/imaging/us/thickness"

    @property
    def scan_result(self) -> str:
        return f"sarco/{self.rig}/imaging/scan/result"

    # control host
    @property
    def scan(self) -> str:
        return f"sarco/{self.rig}/control/scan"

    @property
    def stiffness(self) -> str:
        return f"sarco/{self.rig}/control/stiffness"

    @property
    def state(self) -> str:
        return f"sarco/{self.rig}/control/state"

    @property
    def scan_status(self) -> str:
        return f"sarco/{self.rig}/control/scan/status"

    @property
    def scan_abort(self) -> str:
        return f"sarco/{self.rig}/control/scan/abort"

    @property
    def reset(self) -> str:
        """Queryable: clear the EStop / fault latch (ResetRequest → Ack)."""
        return f"sarco/{self.rig}/control/reset"

    @property
    def calibrate(self) -> str:
        """Queryable: the gravity calibration in air (CalibrateRequest → Ack)."""
        return f"sarco/{self.rig}/control/calibrate"

    @property
    def release(self) -> str:
        """Queryable: retract r slowly after a quick stop in contact (ReleaseRequest → Ack)."""
        return f"sarco/{self.rig}/control/release"

    # anyone
    @property
    def estop(self) -> str:
        return f"sarco/{self.rig}/estop"

    @property
    def estop_ack(self) -> str:
        """The control host's EStopAck: the quick stop it confirms."""
        return f"sarco/{self.rig}/estop/ack"

    @property
    def fault(self) -> str:
        return f"sarco/{self.rig}/fault"

    def alive(self, host: str) -> str:
        """Liveliness token of ``host`` (``imaging`` or ``control``)."""
        if host not in ("imaging", "control"):
            raise ConfigError(f"no liveliness token for host {host!r}")
        return f"sarco/{self.rig}/alive/{host}"

    # the simulated rig only
    @property
    def sim_depth(self) -> str:
        return f"sim/{self.rig}/astra/depth"

    @property
    def sim_info(self) -> str:
        return f"sim/{self.rig}/astra/info"

    @property
    def sim_fault(self) -> str:
        return f"sim/{self.rig}/fault"
