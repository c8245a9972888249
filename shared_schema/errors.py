"""The one exception hierarchy of sarcoscan.

Every error the product raises on purpose derives from :class:`SarcoscanError`; the CLI turns
any of them into exit status 2 (or 1 for an aborted scan) and one line on stderr.
"""

from __future__ import annotations


class SarcoscanError(Exception):
    """Base of every deliberate sarcoscan error. Its message says what to do."""


class ConfigError(SarcoscanError):
    """A configuration file, robot description or command-line value is wrong.

    From a file, the one line names the file and the dotted key (shared_schema.config).
    """


class SchemaError(SarcoscanError):
    """A wire message could not be decoded: garbage, truncated, wrong type, version or field."""


class InputError(SarcoscanError):
    """An input file or request is malformed or out of range (bad CSV, degenerate points, …)."""


class FitError(InputError):
    """Arc fitting is impossible for these points (too few, collinear, non-finite)."""


class PlanningError(InputError):
    """A trajectory would leave the robot's limits or is geometrically unreachable."""

    def __init__(self, message: str, joint: str | None = None, limit: float | None = None,
                 theta_deg: float | None = None) -> None:
        super().__init__(message)
        self.joint = joint
        self.limit = limit
        self.theta_deg = theta_deg


class DeviceError(SarcoscanError):
    """A device misbehaved."""


class DeviceConnectionError(DeviceError):
    """A device cannot be reached (wrong address, cable, emulator not running)."""


class DeviceTimeoutError(DeviceError):
    """A device did not answer in time, or its data stream went stale."""


class DriveFaultError(DeviceError):
    """A drive reported a fault (EMCY or 0x603F); ``code`` is the CiA 301/402 error code."""

    def __init__(self, message: str, code: int = 0, joint: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.joint = joint


class SafetyLimitError(SarcoscanError):
    """A command or a measurement crossed a safety limit; the rig has been made safe."""
