"""The rig's endpoints file (``sarcoscan rig --endpoints FILE``): where every device listens.

Written by the (simulated) rig once every emulator listens; read by the hosts and the CLI so
they find every device and the Zenoh endpoint without further configuration (DESIGN §6).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from shared_schema.errors import ConfigError


@dataclass(frozen=True)
class CanEndpoint:
    interface: str
    host: str
    port: int
    channel: str
    node_ids: dict[str, int]


@dataclass(frozen=True)
class NetFtEndpoint:
    host: str
    rdt_port: int
    http_port: int


@dataclass(frozen=True)
class AhrsEndpoint:
    port: str
    baudrate: int


@dataclass(frozen=True)
class IgtlEndpoint:
    host: str
    port: int


@dataclass(frozen=True)
class RigEndpoints:
    """The whole endpoints file."""

    rig_id: str
    zenoh_listen: tuple[str, ...]
    can: CanEndpoint
    netft: NetFtEndpoint
    ahrs: AhrsEndpoint
    igtl: IgtlEndpoint
    pid: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The JSON object of DESIGN §6."""
        return {
            "rig_id": self.rig_id,
            "pid": self.pid,
            "zenoh": {"listen": list(self.zenoh_listen)},
            "can": asdict(self.can),
            "netft": asdict(self.netft),
            "ahrs": asdict(self.ahrs),
            "igtl": asdict(self.igtl),
            **self.extra,
        }

    def write(self, path: str | Path) -> None:
        """Write atomically (readers never see a half-written file)."""
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(self.to_json(), fh, indent=2)
            fh.write("\n")
        os.replace(tmp, target)


def load_endpoints(path: str | Path) -> RigEndpoints:
    """Read an endpoints file; ConfigError (one clear line) if it is missing or malformed."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read endpoints file {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"endpoints file {path} is not JSON: {exc.msg} at line {exc.lineno}") from None
    try:
        can = data["can"]
        return RigEndpoints(
            rig_id=str(data["rig_id"]),
            pid=int(data.get("pid", 0)),
            zenoh_listen=tuple(str(e) for e in data["zenoh"]["listen"]),
            can=CanEndpoint(interface=str(can["interface"]), host=str(can["host"]), port=int(can["port"]),
                            channel=str(can["channel"]),
                            node_ids={str(k): int(v) for k, v in dict(can["node_ids"]).items()}),
            netft=NetFtEndpoint(host=str(data["netft"]["host"]), rdt_port=int(data["netft"]["rdt_port"]),
                                http_port=int(data["netft"]["http_port"])),
            ahrs=AhrsEndpoint(port=str(data["ahrs"]["port"]), baudrate=int(data["ahrs"]["baudrate"])),
            igtl=IgtlEndpoint(host=str(data["igtl"]["host"]), port=int(data["igtl"]["port"])),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"endpoints file {path} is missing or has a bad field: {exc}") from None
