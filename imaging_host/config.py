"""The imaging host's configuration: one TOML file, loopback defaults, the rig's endpoints file.

Every section is optional; with no file at all the host runs on loopback with the simulated
rig's camera stream. ``--endpoints`` (the rig's file) fills in the rig id, the Zenoh endpoint to
connect to and the probe's OpenIGTLink address.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

from shared_schema.endpoints import RigEndpoints
from shared_schema.errors import ConfigError
from shared_schema.keys import DEFAULT_RIG_ID, check_rig_id
from shared_schema.transport import ZenohSettings, zenoh_settings_from_table


@dataclass(frozen=True)
class ImagingConfig:
    """All imaging-host settings (mm, s, Hz)."""

    rig_id: str = DEFAULT_RIG_ID
    records_dir: str = "scans"
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    camera_source: str = "rig"            # "rig" (the simulated rig's stream) | "astra" (OpenNI2)
    camera_frames_per_fit: int = 5        # depth frames averaged per surface extraction
    depth_preview_hz: float = 5.0         # throttled DepthFrame on imaging/depth for the viewer
    probe_host: str = "127.0.0.1"
    probe_port: int = 18944
    fit_method: str = "fast"
    band_mm: float = 2.0
    screening_criterion: str = "hida2018_tmt"
    screening_file: str = ""
    frame_pose_max_gap_s: float = 0.2     # a frame farther than this from any ControlState gets no pose
    phantom: str = ""                     # what the subject is, when it is a phantom (for the record)

    def __post_init__(self) -> None:
        check_rig_id(self.rig_id)
        if self.camera_source not in ("rig", "astra"):
            raise ConfigError(f"camera source must be 'rig' or 'astra', got {self.camera_source!r}")
        if self.camera_frames_per_fit < 1:
            raise ConfigError("camera_frames_per_fit must be at least 1")
        if not (0 < self.depth_preview_hz <= 30 and math.isfinite(self.depth_preview_hz)):
            raise ConfigError("depth_preview_hz must be in (0, 30]")
        if not (0 < self.band_mm <= 20):
            raise ConfigError("band_mm must be in (0, 20] mm")
        if self.fit_method not in ("fast", "paper"):
            raise ConfigError(f"fit method must be 'fast' or 'paper', got {self.fit_method!r}")
        if not (0 < self.probe_port < 65536):
            raise ConfigError(f"probe port {self.probe_port} is not a TCP port")

    def with_endpoints(self, ep: RigEndpoints) -> ImagingConfig:
        """This config pointed at a (simulated) rig: its id, Zenoh endpoint and probe server."""
        return replace(self, rig_id=ep.rig_id, probe_host=ep.igtl.host, probe_port=ep.igtl.port,
                       zenoh=self.zenoh.plus_connect(ep.zenoh_listen))


def load_imaging_config(path: str | Path | None = None) -> ImagingConfig:
    """Read the host config (TOML: top-level keys of :class:`ImagingConfig` plus a [zenoh] table)."""
    if path is None:
        return ImagingConfig()
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read imaging config {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"imaging config {path} is not valid TOML: {exc}") from None
    zen = zenoh_settings_from_table(data.pop("zenoh", None), str(path), Path(path).parent)
    names = {f for f in ImagingConfig.__dataclass_fields__ if f != "zenoh"}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"imaging config {path}: unknown key(s) {', '.join(sorted(unknown))}")
    try:
        return ImagingConfig(zenoh=zen, **data)
    except TypeError as exc:
        raise ConfigError(f"imaging config {path}: {exc}") from None
