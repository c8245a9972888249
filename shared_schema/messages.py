"""Every message that crosses Zenoh, as a frozen dataclass with unit-named fields.

Common header (every message): ``rig_id``, ``sender``, ``seq`` (per sender and key, from 0),
``stamp_ns`` (Unix epoch, ns, the sender's clock at the time the data refers to). The class
attribute ``TYPE`` is the wire tag; the schema version lives in :mod:`shared_schema.codec`.
Lengths are mm, angles degrees, forces newtons, unless a field name says otherwise.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from shared_schema.errors import SchemaError


def _require_finite(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if value is not None and not math.isfinite(value):
            raise SchemaError(f"{type(obj).__name__}.{name} must be finite, got {value}")


@dataclass(frozen=True, kw_only=True)
class Message:
    """Header shared by every message."""

    TYPE: ClassVar[str] = ""
    rig_id: str
    sender: str
    seq: int = 0
    stamp_ns: int = 0


# --------------------------------------------------------------------------- shared pieces


@dataclass(frozen=True, kw_only=True)
class JointPose:
    """A position of the four joints: Z (mm), θ (deg), r (mm), ψ (deg)."""

    z_mm: float
    theta_deg: float
    r_mm: float
    psi_deg: float

    def __post_init__(self) -> None:
        _require_finite(self, "z_mm", "theta_deg", "r_mm", "psi_deg")


@dataclass(frozen=True, kw_only=True)
class Arc:
    """One fitted circular arc in the X-Y plane of the robot (the fit-arcs JSON arc object)."""

    center_x_mm: float
    center_y_mm: float
    radius_mm: float
    n_points: int
    first_index: int
    last_index: int
    from_deg: float
    to_deg: float

    def __post_init__(self) -> None:
        _require_finite(self, "center_x_mm", "center_y_mm", "radius_mm", "from_deg", "to_deg")
        if self.radius_mm <= 0:
            raise SchemaError(f"Arc.radius_mm must be positive, got {self.radius_mm}")


class ScanPhase(enum.StrEnum):
    """Where a scan is (ScanStatus.phase, ControlState.phase)."""

    IDLE = "idle"
    HOMING = "homing"
    MOVING_Z = "moving_z"
    FITTING = "fitting"
    PLANNING = "planning"
    POSITIONING = "positioning"
    APPROACH = "approach"
    SWEEP = "sweep"
    LIFT_OFF = "lift_off"
    RETRACTING = "retracting"
    COMPLETE = "complete"
    ABORTED = "aborted"


class SafetyState(enum.StrEnum):
    """The supervisor's verdict for one cycle."""

    OK = "ok"
    RETRACTING = "retracting"
    STOPPED = "stopped"


class Sex(enum.StrEnum):
    """Sex of the subject, for the sex-specific screening cut-offs."""

    MALE = "male"
    FEMALE = "female"
    UNKNOWN = "unknown"


# --------------------------------------------------------------------------- imaging host


@dataclass(frozen=True, kw_only=True)
class ArcFitRequest(Message):
    """Ask the imaging host for the arcs of the thigh surface at one Z."""

    TYPE: ClassVar[str] = "ArcFitRequest"
    z_mm: float
    arcs: str = "1"  # "N" or "auto"
    method: str = "fast"  # "fast" | "paper"
    n_frames: int = 5
    band_mm: float = 2.0

    def __post_init__(self) -> None:
        _require_finite(self, "z_mm", "band_mm")


@dataclass(frozen=True, kw_only=True)
class ArcFit(Message):
    """The fitted arcs at one Z, with the points they were fitted to (robot X-Y, mm)."""

    TYPE: ClassVar[str] = "ArcFit"
    z_mm: float
    method: str
    arcs: tuple[Arc, ...]
    total_error_mm: float
    average_error_mm: float
    points_x_mm: npt.NDArray[np.float64]
    points_y_mm: npt.NDArray[np.float64]
    n_frames: int


@dataclass(frozen=True, kw_only=True)
class SurfaceSlice(Message):
    """The surface points used for the last fit (robot X-Y at ``z_mm``)."""

    TYPE: ClassVar[str] = "SurfaceSlice"
    z_mm: float
    x_mm: npt.NDArray[np.float64]
    y_mm: npt.NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class CameraInfo(Message):
    """Pinhole intrinsics (px) and the camera-to-robot transform (4×4, mm)."""

    TYPE: ClassVar[str] = "CameraInfo"
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    robot_from_camera: npt.NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class DepthFrame(Message):
    """A depth image, uint16 mm, 0 = no data (the rig's camera stream and the viewer preview)."""

    TYPE: ClassVar[str] = "DepthFrame"
    frame_seq: int
    depth_mm: npt.NDArray[np.uint16]
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float


@dataclass(frozen=True, kw_only=True)
class UsFrame(Message):
    """One B-mode frame tagged with the pose and force at its time of acquisition.

    ``image`` rows run along the beam (axial, from the transducer face), columns across the
    aperture (lateral). ``stamp_ns`` is the acquisition time.
    """

    TYPE: ClassVar[str] = "UsFrame"
    scan_id: str
    frame_seq: int
    image: npt.NDArray[np.uint8]
    axial_spacing_mm: float
    lateral_spacing_mm: float
    pose: JointPose | None
    force_n: float | None
    frames_missed: int = 0


@dataclass(frozen=True, kw_only=True)
class ThicknessMeasurement(Message):
    """Muscle thickness measured automatically in one US frame."""

    TYPE: ClassVar[str] = "ThicknessMeasurement"
    scan_id: str
    frame_seq: int
    theta_deg: float | None
    z_mm: float | None
    accepted: bool
    thickness_mm: float | None
    superficial_depth_mm: float | None
    deep_depth_mm: float | None
    confidence: float
    reason: str = ""


@dataclass(frozen=True, kw_only=True)
class ScanResult(Message):
    """End of a scan: status and the scan summary (the JSON object of DESIGN §6)."""

    TYPE: ClassVar[str] = "ScanResult"
    scan_id: str
    status: str  # "complete" | "aborted"
    reason: str
    record_dir: str
    summary: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- control host


@dataclass(frozen=True, kw_only=True)
class ScanRequest(Message):
    """Ask the control host for a scan: one slice per Z, in order."""

    TYPE: ClassVar[str] = "ScanRequest"
    z_mm: tuple[float, ...]
    theta_from_deg: float = 45.0
    theta_to_deg: float = 127.0
    dtheta_deg: float = 0.5
    force_ref_n: float = 2.5
    theta_speed_deg_s: float = 25.0
    arcs: str = "1"
    fit_method: str = "fast"
    plan_method: str = "exact"
    subject_id: str = ""
    sex: Sex = Sex.UNKNOWN
    given_arcs: tuple[Arc, ...] = ()


@dataclass(frozen=True, kw_only=True)
class ScanReply(Message):
    """Accepted (with the new scan id) or rejected with the reasons."""

    TYPE: ClassVar[str] = "ScanReply"
    accepted: bool
    scan_id: str
    reasons: tuple[str, ...] = ()


@dataclass(frozen=True, kw_only=True)
class ScanStatus(Message):
    """Progress of a scan."""

    TYPE: ClassVar[str] = "ScanStatus"
    scan_id: str
    phase: ScanPhase
    progress: float  # 0..1 over the whole scan
    slice_index: int
    message: str = ""
    request: ScanRequest | None = None
    slice_z_mm: float | None = None
    theta_range_deg: tuple[float, float] | None = None
    n_steps: int = 0
    # On the final status (complete/aborted): the control side of the summary — force, ψ tracking,
    # loop timing, per-slice steps — as a JSON-compatible object (DESIGN §6 scan summary).
    stats: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class ScanAbort(Message):
    """Stop the running scan: lift off, home, record marked aborted."""

    TYPE: ClassVar[str] = "ScanAbort"
    scan_id: str = ""  # empty: whatever scan runs
    reason: str = "operator abort"


@dataclass(frozen=True, kw_only=True)
class StiffnessRequest(Message):
    """The thigh-stiffness routine of §3.1 (Eq. 20)."""

    TYPE: ClassVar[str] = "StiffnessRequest"
    z_mm: float | None = None
    push_mm: float = 10.0


@dataclass(frozen=True, kw_only=True)
class StiffnessResult(Message):
    """k = ΔF/Δr of the push."""

    TYPE: ClassVar[str] = "StiffnessResult"
    ok: bool
    stiffness_n_per_mm: float | None
    force_initial_n: float | None
    force_final_n: float | None
    push_mm: float | None
    reason: str = ""


@dataclass(frozen=True, kw_only=True)
class ControlState(Message):
    """Published every control cycle."""

    TYPE: ClassVar[str] = "ControlState"
    scan_id: str
    cycle: int
    phase: ScanPhase
    commanded: JointPose
    measured: JointPose
    planned: JointPose | None
    psi_ahrs_deg: float | None
    force_raw_n: float | None
    force_comp_n: float | None
    force_ref_n: float | None
    loop_period_ms: float
    overruns: int
    safety: SafetyState
    safety_reason: str = ""


@dataclass(frozen=True, kw_only=True)
class EStop(Message):
    """Stop the rig now (quick stop)."""

    TYPE: ClassVar[str] = "EStop"
    reason: str = "operator emergency stop"


@dataclass(frozen=True, kw_only=True)
class Fault(Message):
    """Something went wrong; ``code`` is a stable identifier, ``text`` says what to do."""

    TYPE: ClassVar[str] = "Fault"
    source: str
    code: str
    text: str
    scan_id: str = ""


@dataclass(frozen=True, kw_only=True)
class Ack(Message):
    """Generic reply to a command (abort, fault injection)."""

    TYPE: ClassVar[str] = "Ack"
    ok: bool
    text: str = ""


# --------------------------------------------------------------------------- rig only


@dataclass(frozen=True, kw_only=True)
class FaultInjection(Message):
    """``sim/<rig>/fault``: inject a fault (``name`` and its colon-separated args)."""

    TYPE: ClassVar[str] = "FaultInjection"
    name: str
    args: tuple[str, ...] = ()


MESSAGE_TYPES: tuple[type[Message], ...] = (
    ArcFitRequest, ArcFit, SurfaceSlice, CameraInfo, DepthFrame, UsFrame, ThicknessMeasurement,
    ScanResult, ScanRequest, ScanReply, ScanStatus, ScanAbort, StiffnessRequest, StiffnessResult,
    ControlState, EStop, Fault, Ack, FaultInjection,
)
"""Every message type, for :func:`shared_schema.codec.decode_any`."""

REGISTRY: dict[str, type[Message]] = {cls.TYPE: cls for cls in MESSAGE_TYPES}
