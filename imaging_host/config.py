"""The imaging host's configuration: one TOML file, loopback defaults, the rig's endpoints file.

Every section is optional; with no file at all the host runs on loopback with the simulated
rig's camera stream. ``--endpoints`` (the rig's file) fills in the rig id, the Zenoh endpoint to
connect to and the probe's OpenIGTLink address.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated

from imaging_host.camera.base import CameraModel
from imaging_host.probe.frame_clock import DEFAULT_FIT_FRAMES, MIN_FIT_FRAMES
from shared_schema.config import OneOf, Port, Positive, Range, check_fields, load_dataclass, read_toml
from shared_schema.endpoints import IgtlEndpoint, RigEndpoints
from shared_schema.errors import ConfigError
from shared_schema.keys import DEFAULT_RIG_ID, check_rig_id
from shared_schema.robot import Robot
from shared_schema.transport import ZenohSettings, zenoh_settings_from_table


@dataclass(frozen=True)
class ImagingConfig:
    """All imaging-host settings (mm, s, Hz)."""

    rig_id: str = DEFAULT_RIG_ID
    records_dir: str = "scans"
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    camera_source: Annotated[str, OneOf("rig", "astra")] = "rig"   # the simulated rig's stream | OpenNI2
    # depth frames averaged per surface extraction: 15, chosen on development subjects 0–19 with
    # bench.arc_normals (the planned probe axis against the skin's normal, p95 over the sweep: median / p90 /
    # max over 100 fits 0.228 / 0.402 / 1.354° with 5 frames, 0.206 / 0.324 / 1.001° with 10, 0.193 / 0.302 /
    # 0.402° with 15, for a grab of 0.5 s); docs/paper-notes.md
    camera_frames_per_fit: Annotated[int, Range(ge=1)] = 15
    depth_preview_hz: Annotated[float, Range(gt=0, le=30)] = 5.0  # throttled DepthFrame on imaging/depth
    probe_host: str = "127.0.0.1"         # the ultrasound's OpenIGTLink server (see ``probe``)
    probe_port: Port = 18944
    # the probe's stamps fitted by a line over this many frames (frame_clock.py); 0: the probe PC's own
    # stamps (a probe that does not acquire at a steady rate)
    probe_stamp_fit_frames: Annotated[int, Range(ge=0, le=1000)] = DEFAULT_FIT_FRAMES
    fit_method: Annotated[str, OneOf("fast", "paper")] = "fast"
    band_mm: Annotated[float, Range(gt=0, le=20)] = 2.0
    screening_criterion: str = "hida2018_tmt"
    screening_file: str = ""
    frame_pose_max_gap_s: Positive = 0.2  # a frame farther than this from any ControlState gets no pose
    probe_stale_s: Annotated[float, Range(gt=0, le=30)] = 3.0  # no US frame this long mid-scan: abort (1 s: too tight)
    phantom: str = ""                     # what the subject is, when it is a phantom (for the record)
    # Where the depth camera sits (robot coordinates): the rig's own measurement. Unset: the robot
    # description's nominal pose (the drawing). Later the calibration file overrides both.
    camera_position_mm: tuple[float, float, float] | None = None
    camera_rotation: tuple[tuple[float, float, float], tuple[float, float, float],
                           tuple[float, float, float]] | None = None  # rows; columns = camera axes

    def __post_init__(self) -> None:
        check_rig_id(self.rig_id)
        check_fields(self, "imaging config")
        if 0 < self.probe_stamp_fit_frames < MIN_FIT_FRAMES:
            raise ConfigError(f"imaging config probe_stamp_fit_frames must be 0 (the probe's own stamps) or "
                              f"{MIN_FIT_FRAMES}–1000, got {self.probe_stamp_fit_frames}")

    @property
    def probe(self) -> IgtlEndpoint:
        """The probe's OpenIGTLink server, as the one address type of the endpoints file."""
        return IgtlEndpoint(host=self.probe_host, port=self.probe_port)

    def camera_model(self, robot: Robot) -> CameraModel:
        """The depth camera as this host knows it: the description's factory intrinsics and its
        nominal pose, with ``camera_position_mm`` / ``camera_rotation`` where configured (mm).

        Never the rig's true pose: a camera does not report where it is mounted (docs/world.md).
        """
        spec = robot.camera
        if self.camera_position_mm is not None:
            spec = replace(spec, position_mm=self.camera_position_mm)
        if self.camera_rotation is not None:
            spec = replace(spec, rotation=self.camera_rotation)
        return CameraModel.from_spec(spec)

    def with_endpoints(self, ep: RigEndpoints) -> ImagingConfig:
        """This config pointed at a (simulated) rig: its id, Zenoh endpoint and probe server."""
        return replace(self, rig_id=ep.rig_id, probe_host=ep.igtl.host, probe_port=ep.igtl.port,
                       zenoh=self.zenoh.plus_connect(ep.zenoh_listen))


def load_imaging_config(path: str | Path | None = None) -> ImagingConfig:
    """Read the host config (TOML: top-level keys of :class:`ImagingConfig` plus a [zenoh] table)."""
    if path is None:
        return ImagingConfig()
    where = f"imaging config {path}"
    data = read_toml(path, "imaging config")
    zenoh = zenoh_settings_from_table(data.pop("zenoh", None), where, Path(path).parent)
    return load_dataclass(ImagingConfig, data, where, zenoh=zenoh)
