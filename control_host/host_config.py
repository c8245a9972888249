"""The control host's configuration file: devices, Zenoh, and the control settings.

One TOML file per host (DESIGN §6). Top level: ``rig_id``, ``robot_file`` (a rig's own robot
description); tables ``[zenoh]``, ``[can]``, ``[netft]``, ``[ahrs]``, and ``[control]`` (every
threshold and gain, :mod:`control_host.config`). With ``--endpoints`` (the simulated rig's
file) every device address comes from the rig, and the Zenoh session connects to it.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from control_host.config import ControlConfig, control_config_from_mapping
from shared_schema.endpoints import RigEndpoints
from shared_schema.errors import ConfigError
from shared_schema.keys import DEFAULT_RIG_ID, check_rig_id
from shared_schema.transport import ZenohSettings, zenoh_settings_from_table


@dataclass(frozen=True)
class CanSettings:
    """python-can bus arguments: ``socketcan`` + ``can0`` on the real rig, ``socketcand`` on the sim."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    host: str = ""
    port: int = 0

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``canopen.Network.connect`` / ``can.Bus``."""
        kwargs: dict[str, Any] = {"interface": self.interface, "channel": self.channel}
        if self.interface == "socketcand":
            kwargs.update(host=self.host, port=self.port, tcp_tune=True)
        else:
            kwargs["bitrate"] = self.bitrate
        return kwargs


@dataclass(frozen=True)
class NetFtSettings:
    """Where the Net F/T box is (192.168.1.1 is ATI's factory address)."""

    host: str = "192.168.1.1"
    rdt_port: int = 49152
    http_port: int = 80


@dataclass(frozen=True)
class AhrsSettings:
    """The myAHRS+ serial port."""

    port: str = "/dev/ttyACM0"
    baudrate: int = 115200


@dataclass(frozen=True)
class ControlHostConfig:
    """Everything the control host needs to start."""

    rig_id: str = DEFAULT_RIG_ID
    robot_file: str = ""
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    can: CanSettings = field(default_factory=CanSettings)
    netft: NetFtSettings = field(default_factory=NetFtSettings)
    ahrs: AhrsSettings = field(default_factory=AhrsSettings)
    control: ControlConfig = field(default_factory=ControlConfig)
    rig_pid: int = 0
    realtime_priority: int = 20     # SCHED_FIFO priority of the whole process (0: normal scheduling)
    lock_memory: bool = False       # mlockall: no page faults in the loop (set on the lab PC)

    def __post_init__(self) -> None:
        check_rig_id(self.rig_id)
        if not 0 <= self.realtime_priority <= 99:
            raise ConfigError(f"realtime_priority must be 0 (off) to 99, got {self.realtime_priority}")

    def with_endpoints(self, ep: RigEndpoints) -> ControlHostConfig:
        """Point every device and the Zenoh session at the (simulated) rig of ``ep``."""
        return replace(
            self, rig_id=ep.rig_id, rig_pid=ep.pid, zenoh=self.zenoh.plus_connect(ep.zenoh_listen),
            can=CanSettings(interface=ep.can.interface, channel=ep.can.channel, host=ep.can.host, port=ep.can.port,
                            bitrate=self.can.bitrate),
            netft=NetFtSettings(host=ep.netft.host, rdt_port=ep.netft.rdt_port, http_port=ep.netft.http_port),
            ahrs=AhrsSettings(port=ep.ahrs.port, baudrate=ep.ahrs.baudrate))


def _table(cls: type[Any], data: Any, where: str) -> Any:
    if data is None:
        return cls()
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} must be a table")
    names = set(cls.__dataclass_fields__)
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    try:
        return cls(**data)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_control_host_config(path: str | Path | None = None) -> ControlHostConfig:
    """Read the control host's TOML file (``None``: loopback defaults)."""
    if path is None:
        return ControlHostConfig()
    where = str(path)
    try:
        data = dict(tomllib.loads(Path(path).read_text(encoding="utf-8")))
    except OSError as exc:
        raise ConfigError(f"cannot read control host config {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"control host config {path} is not valid TOML: {exc}") from None
    base = Path(path).resolve().parent
    known = {"rig_id", "robot_file", "zenoh", "can", "netft", "ahrs", "control", "realtime_priority", "lock_memory"}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    control = control_config_from_mapping(data.get("control", {}), f"{where} [control]")
    if control.calibration_file and not Path(control.calibration_file).is_absolute():
        control = replace(control, calibration_file=str(base / control.calibration_file))
    robot_file = str(data.get("robot_file", ""))
    if robot_file and not Path(robot_file).is_absolute():
        robot_file = str(base / robot_file)
    return ControlHostConfig(
        rig_id=str(data.get("rig_id", DEFAULT_RIG_ID)), robot_file=robot_file,
        zenoh=zenoh_settings_from_table(data.get("zenoh"), where, base),
        can=_table(CanSettings, data.get("can"), f"{where} [can]"),
        netft=_table(NetFtSettings, data.get("netft"), f"{where} [netft]"),
        ahrs=_table(AhrsSettings, data.get("ahrs"), f"{where} [ahrs]"),
        control=control, realtime_priority=int(data.get("realtime_priority", 20)),
        lock_memory=bool(data.get("lock_memory", False)))
