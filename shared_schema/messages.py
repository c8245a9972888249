"""Every message that crosses Zenoh, and the scan summary and record, as frozen dataclasses.

Common header (every message): ``rig_id``, ``sender``, ``seq`` (per sender and key, from 0),
``stamp_ns`` (Unix epoch, ns, the sender's clock at the time the data refers to). The class
attribute ``TYPE`` is the wire tag; the wire schema version lives in :mod:`shared_schema.codec`.
Lengths are mm, angles degrees, forces newtons, unless a field name says otherwise.

The scan summary (what ``sarcoscan scan --json`` prints, ScanResult.summary, the final scan.json)
and the record's lines are typed here too, with their own :data:`RECORD_SCHEMA_VERSION`
(docs/record.md). Enum-like values are StrEnums: their string values travel on the wire, in the
record and in ``--json``, so any MessagePack or JSON reader reads plain strings.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import numpy.typing as npt

from shared_schema.codec import SAY_NULL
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
    MAX_WIRE_BYTES: ClassVar[int] = 1 << 20
    """The largest payload of this type a host decodes (bytes); a bigger one is dropped unread, so a
    hostile multi-megabyte message cannot hold a decoding thread (and Python's GIL) for long."""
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

    FIELD_OF_JOINT: ClassVar[dict[str, str]] = {"z": "z_mm", "theta": "theta_deg", "r": "r_mm", "psi": "psi_deg"}
    """The one joint-name ↔ field mapping (joint names as in the robot description)."""

    def __post_init__(self) -> None:
        _require_finite(self, "z_mm", "theta_deg", "r_mm", "psi_deg")

    @classmethod
    def from_joints(cls, values: Mapping[str, float]) -> JointPose:
        """A pose from ``{"z": mm, "theta": deg, "r": mm, "psi": deg}``."""
        return cls(**{f: float(values[j]) for j, f in cls.FIELD_OF_JOINT.items()})

    def joints(self) -> dict[str, float]:
        """This pose as ``{"z": mm, "theta": deg, "r": mm, "psi": deg}``."""
        return {j: float(getattr(self, f)) for j, f in self.FIELD_OF_JOINT.items()}

    def joint(self, name: str) -> float:
        """The value of joint ``name`` (mm or deg)."""
        return float(getattr(self, self.FIELD_OF_JOINT[name]))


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
    INDENTATION = "indentation"   # the slow push at the mid-thigh slice's anterior site (screening)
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


class Target(enum.StrEnum):
    """What lies on the rig: a thigh (the deep boundary is the femur) or a phantom (no bone)."""

    THIGH = "thigh"
    PHANTOM = "phantom"


class CalibrationRoutine(enum.StrEnum):
    """A calibration routine the control host runs on the rig (docs/calibration.md)."""

    GRAVITY = "gravity"
    AHRS = "ahrs"
    CAMERA = "camera"
    PROBE_OFFSET = "probe-offset"
    TEMPORAL = "temporal"
    ALL = "all"


class Leg(enum.StrEnum):
    """Which leg is scanned (the operator says; the rig cannot tell)."""

    LEFT = "left"
    RIGHT = "right"
    UNKNOWN = "unknown"


class RecordStatus(enum.StrEnum):
    """How a scan ended (ScanResult.status, the summary's and scan.json's ``status``)."""

    RUNNING = "running"      # scan.json while the scan runs (or after a crash left it so)
    COMPLETE = "complete"
    ABORTED = "aborted"
    # record schema 2: the record itself is not whole. INCOMPLETE: a write failed (disk full, I/O
    # error) and the scan was aborted; ``reason`` names the error. INTERRUPTED: the imaging host
    # found the record still "running" at its start-up (it died mid-scan); the record has no summary.
    INCOMPLETE = "incomplete"
    INTERRUPTED = "interrupted"


class SliceStatus(enum.StrEnum):
    """How one Z slice ended on the control host."""

    COMPLETE = "complete"
    ABORTED = "aborted"
    NOT_RUN = "not_run"


class ScreeningResult(enum.StrEnum):
    """The screening verdict of a mean thickness against a cut-off."""

    BELOW_CUTOFF = "below_cutoff"
    ABOVE_CUTOFF = "above_cutoff"
    INDETERMINATE = "indeterminate"


RECORD_SCHEMA_VERSION = 2
"""Version of the scan summary and record layout (docs/record.md: what a reader accepts; 2: the
screening verdict is decided on the anterior zero-force TMT of the indentation step)."""


def mid_thigh_z(z_mm: tuple[float, ...], requested_mm: float | None = None) -> float | None:
    """The Z (mm) of the mid-thigh slice, where the screening indentation runs.

    ``requested_mm`` when given (it must be one of ``z_mm``: the request check says so), else
    the middle of the sorted ``z_mm`` — the smaller of the two middle ones for an even count;
    None without slices.
    """
    if requested_mm is not None:
        return requested_mm
    if not z_mm:
        return None
    ordered = sorted(z_mm)
    return ordered[(len(ordered) - 1) // 2]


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
    # the rig's camera calibration (the control host's file, docs/calibration.md): the camera-to-robot
    # transform (16 floats, row-major 4×4, mm) and true / factory focal length; () and 1: the host's own
    camera_robot_from_camera: tuple[float, ...] = ()
    camera_focal_scale: float = 1.0

    def __post_init__(self) -> None:
        _require_finite(self, "z_mm", "band_mm", "camera_focal_scale")
        # bounded: the arc-fit worker reads this many depth frames before it can answer anyone
        if not 0 <= self.n_frames <= MAX_ARCFIT_FRAMES:
            raise SchemaError(f"ArcFitRequest.n_frames must be 0 (the host's default) to {MAX_ARCFIT_FRAMES}, "
                              f"got {self.n_frames}")
        if not 0.0 <= self.band_mm <= MAX_ARCFIT_BAND_MM:
            raise SchemaError(f"ArcFitRequest.band_mm must be 0 (the host's default) to {MAX_ARCFIT_BAND_MM:g} mm, "
                              f"got {self.band_mm}")
        check_camera_calibration(self, self.camera_robot_from_camera, self.camera_focal_scale)


def check_camera_calibration(obj: object, transform: tuple[float, ...], focal_scale: float) -> None:
    """SchemaError unless ``transform`` is empty or 16 finite floats, and ``focal_scale`` within ±10 % of 1."""
    name = type(obj).__name__
    if len(transform) not in (0, 16) or not all(isinstance(v, float) and math.isfinite(v) for v in transform):
        raise SchemaError(f"{name}.camera_robot_from_camera must be empty or 16 finite floats (a row-major 4×4)")
    if not 0.9 <= focal_scale <= 1.1:
        raise SchemaError(f"{name}.camera_focal_scale must be within 0.9-1.1, got {focal_scale}")


@dataclass(frozen=True, kw_only=True)
class TargetRequest(Message):
    """Ask the imaging host where the calibration sphere is (the camera routine, docs/calibration.md).

    ``predicted_*_mm`` where the control host expects it (robot mm, from the nominal kinematics): the
    sphere is searched within ``search_mm`` of it in the imaging host's camera model; ``radius_mm`` the
    sphere's radius; ``n_frames`` depth frames averaged (0: the host's default)."""

    TYPE: ClassVar[str] = "TargetRequest"
    predicted_x_mm: float
    predicted_y_mm: float
    predicted_z_mm: float
    radius_mm: float
    search_mm: float = 40.0
    n_frames: int = 10

    def __post_init__(self) -> None:
        _require_finite(self, "predicted_x_mm", "predicted_y_mm", "predicted_z_mm", "radius_mm", "search_mm")
        if not 0 <= self.n_frames <= MAX_ARCFIT_FRAMES:
            raise SchemaError(f"TargetRequest.n_frames must be 0 to {MAX_ARCFIT_FRAMES}, got {self.n_frames}")
        if not 1.0 <= self.radius_mm <= 50.0:
            raise SchemaError(f"TargetRequest.radius_mm must be 1-50 mm, got {self.radius_mm}")
        if not 5.0 <= self.search_mm <= 100.0:
            raise SchemaError(f"TargetRequest.search_mm must be 5-100 mm, got {self.search_mm}")


@dataclass(frozen=True, kw_only=True)
class TargetFix(Message):
    """The sphere's centre in the camera frame as the camera reports it (mm: back-projected with the
    frames' factory intrinsics ``fx_px``… — no pose, no calibration applied), the RMS distance of its
    surface points from the fitted sphere (mm) and how many points and frames it rests on."""

    TYPE: ClassVar[str] = "TargetFix"
    x_mm: float
    y_mm: float
    z_mm: float
    residual_mm: float
    n_points: int
    n_frames: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float


MAX_FRAME_DELAY_S = 0.5
"""The largest ultrasound frame delay a temporal calibration may find and a ScanStatus carry (s)."""
MAX_MOTION_WINDOW_NS = 15_000_000_000
"""The longest window of ultrasound frames one FrameMotionRequest may ask for (15 s; the routine's is 8 s)."""
MAX_MOTION_FRAMES = 1200
"""The most frames one FrameMotion answer carries (15 s of a probe at up to 80 frames/s)."""


@dataclass(frozen=True, kw_only=True)
class FrameMotionRequest(Message):
    """Ask the imaging host how the ultrasound image moved along its depth axis over a window (the
    temporal calibration, docs/calibration.md): the frames stamped within [``from_ns``, ``to_ns``]
    (epoch ns, the frames' own stamps as received, no delay applied)."""

    TYPE: ClassVar[str] = "FrameMotionRequest"
    from_ns: int
    to_ns: int

    def __post_init__(self) -> None:
        if not 0 < self.to_ns - self.from_ns <= MAX_MOTION_WINDOW_NS or self.from_ns <= 0:
            raise SchemaError(f"FrameMotionRequest needs 0 < from_ns < to_ns within {MAX_MOTION_WINDOW_NS / 1e9:g} s, "
                              f"got {self.from_ns}..{self.to_ns}")


@dataclass(frozen=True, kw_only=True)
class FrameMotion(Message):
    """The answer: for each frame in the window its stamp (epoch ns, as received), how far its content
    lies deeper than in the window's first frame (mm; negative: moved up) and the peak correlation of
    the two frames' axial profiles (imaging_host/frame_motion.py), and the frames' axial spacing (mm)."""

    TYPE: ClassVar[str] = "FrameMotion"
    stamps_ns: npt.NDArray[np.int64]
    shift_mm: npt.NDArray[np.float64]
    correlation: npt.NDArray[np.float64]
    axial_spacing_mm: float

    def __post_init__(self) -> None:
        _require_finite(self, "axial_spacing_mm")
        n = len(self.stamps_ns)
        if not (self.stamps_ns.ndim == self.shift_mm.ndim == self.correlation.ndim == 1
                and len(self.shift_mm) == len(self.correlation) == n):
            raise SchemaError("FrameMotion: stamps_ns, shift_mm and correlation must be 1-D of one length")
        if n > MAX_MOTION_FRAMES:
            raise SchemaError(f"FrameMotion carries at most {MAX_MOTION_FRAMES} frames, got {n}")
        if not self.axial_spacing_mm > 0:
            raise SchemaError(f"FrameMotion.axial_spacing_mm must be positive, got {self.axial_spacing_mm}")


MAX_ARCFIT_FRAMES = 90
"""Depth frames one arc fit may average (3 s of the camera at 30 fps)."""
MAX_ARCFIT_BAND_MM = 20.0
"""The widest Z band of surface points one arc fit may take (mm)."""


@dataclass(frozen=True, kw_only=True)
class ArcFit(Message):
    """The fitted arcs at one Z, with the points they were fitted to (robot X-Y, mm)."""

    TYPE: ClassVar[str] = "ArcFit"
    MAX_WIRE_BYTES: ClassVar[int] = 16 << 20   # the surface points of a fit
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
    MAX_WIRE_BYTES: ClassVar[int] = 16 << 20   # the surface points of a fit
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
    MAX_WIRE_BYTES: ClassVar[int] = 16 << 20   # images: 640 × 480 × 2 B and more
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
    MAX_WIRE_BYTES: ClassVar[int] = 16 << 20   # images: 640 × 480 × 2 B and more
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
    # where the RF/VI septum was seen (mm, displayed), and the muscle's mean grey level (0–255)
    rf_mm: float | None = None
    vi_mm: float | None = None
    echo_intensity: float | None = None


# --------------------------------------------------------------------------- the scan summary


@dataclass(frozen=True, kw_only=True)
class ForceSummary:
    """Radial force F_r over every sweep cycle of the scan (N); ``n`` samples."""

    ref_n: float
    mean_n: float | None
    std_n: float | None
    max_n: float | None
    n: int


@dataclass(frozen=True, kw_only=True)
class PsiTracking:
    """|ψ_AHRS − ψ_planned| over the sweeps, deg (the --json names ``mean`` and ``max``)."""

    mean: float | None
    max: float | None


@dataclass(frozen=True, kw_only=True)
class StreamAges:
    """The oldest F/T and AHRS sample any control cycle of the scan used, ms (None: never seen)."""

    ft: float | None = None
    ahrs: float | None = None


@dataclass(frozen=True, kw_only=True)
class LoopSummary:
    """Control loop timing over the scan: nominal rate (Hz), period p99 and max (ms), overruns."""

    rate_hz: float
    period_p99_ms: float | None
    period_max_ms: float | None
    overruns: int
    n_cycles: int
    stream_age_max_ms: StreamAges = field(default_factory=StreamAges)


@dataclass(frozen=True, kw_only=True)
class HostInfo:
    """One process of the rig: its pid (None: unknown) and, after the demo, its exit status."""

    pid: int | None
    exit_status: int | None = None


@dataclass(frozen=True, kw_only=True)
class Hosts:
    """The processes that took part in a scan."""

    control: HostInfo | None = None
    rig: HostInfo | None = None
    imaging: HostInfo | None = None


@dataclass(frozen=True, kw_only=True)
class ControlSliceSummary:
    """One Z slice as the control host ran it: planned poses reached, measured θ at the ends (deg)."""

    z_mm: float
    status: SliceStatus
    n_steps: int
    theta_first_deg: float | None
    theta_last_deg: float | None


@dataclass(frozen=True, kw_only=True)
class ControlSummary:
    """The control side of the scan summary, on the final ScanStatus (complete or aborted).

    ``end_state`` says where the rig was left ("home", "retracted, quick-stopped", …);
    ``fault_code`` is the Fault code of an abort (None when complete); ``duration_s`` is the
    control host's time from the first move to the end.
    """

    force: ForceSummary
    psi_tracking_error_deg: PsiTracking
    loop: LoopSummary
    slices: tuple[ControlSliceSummary, ...]
    end_state: str
    fault_code: str | None
    hosts: Hosts
    duration_s: float


@dataclass(frozen=True, kw_only=True)
class AngleThickness:
    """Mean muscle thickness of the frames in one θ bin centred on ``theta_deg`` (sample SD, mm)."""

    theta_deg: float
    thickness_mm: float
    std_mm: float
    n: int


@dataclass(frozen=True, kw_only=True)
class ThicknessStats:
    """Thickness over a set of sweep frames: per θ bin (like the paper's Table 4) and overall."""

    per_angle: tuple[AngleThickness, ...]
    mean_mm: float | None
    std_mm: float | None
    n_frames_measured: int
    n_frames_rejected: int      # in contact, but no thickness found
    n_frames_no_contact: int    # tagged force at or below the "in contact" threshold


@dataclass(frozen=True, kw_only=True)
class TmtForceFit:
    """The indentation's thickness against measured force: a linear fit t = tmt_0n + slope·F.

    ``n_frames``: accepted anterior frames fitted; ``n_frames_rejected``: indentation frames in
    contact without a thickness; ``n_frames_outliers``: accepted frames left out of the fit, a
    millimetre or more off the robust line (a boundary that jumped in that frame; 0 in records
    written before it was counted); ``rms_mm``: RMS residual of the fit; ``force_min_n``/``max_n``:
    the fitted force range. Eq. 20's cross-check: ``stiffness_n_per_mm`` = the slope of force
    against indentation (−r) over the same frames, and ``tmt_0n_by_indentation_mm`` the thickness
    fitted against r at the r where that force line reaches 0 N.
    """

    n_frames: int
    n_frames_rejected: int
    slope_mm_per_n: float | None
    rms_mm: float | None
    force_min_n: float | None
    force_max_n: float | None
    stiffness_n_per_mm: float | None = None
    tmt_0n_by_indentation_mm: float | None = None
    n_frames_outliers: int = 0


@dataclass(frozen=True, kw_only=True)
class ScreeningSite:
    """Where the screening quantity was measured: leg, the mid-thigh slice's Z (mm), the anterior θ
    (deg, mean over the fitted frames) and the imaging depth of those frames (mm)."""

    leg: Leg
    z_mm: float | None
    theta_deg: float | None
    imaging_depth_mm: float | None


@dataclass(frozen=True, kw_only=True)
class CalibrationRef:
    """Which calibration a scan used: the calibration file's ``id`` (new at every write) and its
    ``date`` (UTC, ISO 8601, of that write); the file itself stays on the control host."""

    id: str
    date: str


@dataclass(frozen=True, kw_only=True)
class Screening:
    """The screening line: the criterion's key, its cut-off for the subject's sex (mm), the verdict.

    Since record schema 2 the verdict is on ``tmt_0n_mm``, the anterior TMT extrapolated to 0 N
    from the indentation step (``fit``); ``reasons`` says why it is indeterminate (codes:
    ``not_requested``, ``sex_unknown``, ``no_indentation``, ``too_few_frames``, ``outliers``,
    ``fit_residual``), ``tmt_fref_mm``
    is the fit at ``force_ref_n``. RF, VI and echo intensity (mean 0–255 grey level of the muscle,
    gain-dependent) stay None until the detector reports them; ``calibration`` None: uncalibrated.
    """

    criterion: str
    cutoff_mm: float | None
    result: ScreeningResult
    text: str
    citation: str
    reasons: tuple[str, ...] = ()
    tmt_0n_mm: float | None = None
    tmt_fref_mm: float | None = None
    force_ref_n: float | None = None
    rf_mm: float | None = None
    vi_mm: float | None = None
    echo_intensity: float | None = None
    fit: TmtForceFit | None = None
    site: ScreeningSite | None = None
    target: Target = Target.THIGH
    calibration: CalibrationRef | None = field(default=None, metadata=SAY_NULL)
    software_version: str = ""
    protocol_differences: tuple[str, ...] = ()


@dataclass(frozen=True, kw_only=True)
class SliceSummary:
    """One Z slice of the summary: the arcs the control host planned it with, its θ range (deg),
    its planned step count, its thickness statistics and (when the control host said) its end."""

    z_mm: float
    arcs: tuple[Arc, ...]
    theta_range_deg: tuple[float, float] | None
    n_steps: int
    thickness: ThicknessStats
    status: SliceStatus | None = None


@dataclass(frozen=True, kw_only=True)
class RecordFiles:
    """Where a scan's files are (absolute paths); the demo adds its own."""

    record: str
    scan_json: str
    frames: str
    control: str
    report: str | None = None
    rrd: str | None = None
    truth_log: str | None = None
    logs: str | None = None


@dataclass(frozen=True, kw_only=True)
class DemoTiming:
    """Wall time of the demo's stages, s."""

    startup: float
    scan: float
    shutdown: float
    total: float


@dataclass(frozen=True, kw_only=True)
class ScanSummary:
    """The scan summary: what ``sarcoscan scan --json`` prints and the final scan.json holds.

    ``force``, ``psi_tracking_error_deg`` and ``loop`` are None when the control host sent no
    final status (the imaging host stopped, or the control host was lost). ``contact_force_n``
    is the "in contact" threshold (N) the thickness counts used: the control config's
    ``force_contact_n``. ``control_status`` is set only when no record exists (the control
    host's own end, the summary's status then being aborted). ``calibration``: the calibration file
    the control host scanned with (None: uncalibrated, or no status said).
    """

    schema_version: int = RECORD_SCHEMA_VERSION
    scan_id: str
    status: RecordStatus
    reason: str
    phantom: str | None
    subject_id: str
    sex: Sex
    slices: tuple[SliceSummary, ...]
    force: ForceSummary | None
    psi_tracking_error_deg: PsiTracking | None
    thickness: ThicknessStats
    screening: Screening | None
    loop: LoopSummary | None
    hosts: Hosts
    duration_s: float
    contact_force_n: float
    calibration: CalibrationRef | None = field(default=None, metadata=SAY_NULL)
    end_state: str | None = None
    fault_code: str | None = None
    control_status: RecordStatus | None = None
    files: RecordFiles | None = None
    demo_timing_s: DemoTiming | None = None


# --------------------------------------------------------------------------- the scan record


@dataclass(frozen=True, kw_only=True)
class ScanSettings:
    """The request's scan settings, as the record keeps them (the ScanRequest fields of the same names)."""

    z_mm: tuple[float, ...]
    theta_from_deg: float
    theta_to_deg: float
    dtheta_deg: float
    force_ref_n: float
    theta_speed_deg_s: float
    arcs: str
    fit_method: str
    plan_method: str
    mid_thigh_z_mm: float | None = None   # the slice the screening indentation runs on (None: the default rule)
    target: Target = Target.THIGH
    leg: Leg = Leg.UNKNOWN
    screening: bool = True   # False: a sweep-only scan, no screening indentation (true in older records)


@dataclass(frozen=True, kw_only=True)
class RecordHeader:
    """scan.json as written when a scan starts (status ``running``); the summary's fields join it at the end.

    ``started_ns`` is the imaging host's epoch time (ns) at the first status of the scan;
    ``contact_force_n`` the control host's "in contact" threshold (N), so a replay counts frames
    the way the live scan did; ``calibration`` the control host's calibration file for the scan
    (None: uncalibrated).
    """

    schema_version: int = RECORD_SCHEMA_VERSION
    scan_id: str
    started_ns: int
    phantom: str | None
    subject_id: str
    sex: Sex
    settings: ScanSettings | None
    hosts: Hosts
    contact_force_n: float
    calibration: CalibrationRef | None = field(default=None, metadata=SAY_NULL)
    status: RecordStatus = RecordStatus.RUNNING
    reason: str = ""


@dataclass(frozen=True, kw_only=True)
class FrameThicknessLine:
    """The thickness measured in one recorded frame (depths mm from the probe face)."""

    accepted: bool
    thickness_mm: float | None
    superficial_depth_mm: float | None
    deep_depth_mm: float | None
    confidence: float
    reason: str
    rf_mm: float | None = None
    vi_mm: float | None = None
    echo_intensity: float | None = None


@dataclass(frozen=True, kw_only=True)
class FrameLine:
    """One line of frames.jsonl: an ultrasound frame, what it was tagged with and what was measured.

    ``stamp_ns`` is the frame's stamp as the probe side put it (epoch ns); ``phase``, ``pose`` and ``force_n`` the
    control state it was tagged with (None: untagged); ``file`` the PNG, relative to the record.
    """

    stamp_ns: int
    frame_seq: int
    slice_index: int
    phase: ScanPhase | None
    pose: JointPose | None
    force_n: float | None
    axial_spacing_mm: float
    lateral_spacing_mm: float
    frames_missed: int
    thickness: FrameThicknessLine
    file: str
    # the acquisition time the pose tag is for: ``steady_stamp_ns`` less the temporal calibration's frame
    # delay (no delay known: ``steady_stamp_ns``); None in records written before steady stamps
    acquired_ns: int | None = None
    # ``stamp_ns`` on the probe stream's fitted steady clock (imaging_host/probe/frame_clock.py; the
    # probe's own stamp while no line was fitted); None in records written before steady stamps
    steady_stamp_ns: int | None = None


@dataclass(frozen=True, kw_only=True)
class ScanResult(Message):
    """End of a scan: status and the scan summary."""

    TYPE: ClassVar[str] = "ScanResult"
    scan_id: str
    status: RecordStatus  # complete | aborted
    reason: str
    record_dir: str
    summary: ScanSummary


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
    arcs: str = "auto"   # as many arcs as the surface needs (an information criterion), joined tangentially
    fit_method: str = "fast"
    plan_method: str = "exact"
    subject_id: str = ""
    sex: Sex = Sex.UNKNOWN
    given_arcs: tuple[Arc, ...] = ()
    mid_thigh_z_mm: float | None = None   # one of z_mm; None: the middle slice (mid_thigh_z)
    target: Target = Target.THIGH
    leg: Leg = Leg.UNKNOWN
    # False: sweeps only, no screening indentation and no verdict (repeatability runs, a phantom check)
    screening: bool = True


@dataclass(frozen=True, kw_only=True)
class ScanReply(Message):
    """Accepted (with the new scan id) or rejected with the reasons."""

    TYPE: ClassVar[str] = "ScanReply"
    accepted: bool
    scan_id: str
    reasons: tuple[str, ...] = ()
    # True when a valid request was refused by the host's state (latched, busy): the CLI exits 1;
    # False for a request out of range or unplannable (exit 2)
    refused_by_state: bool = False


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
    # The arcs the control host planned the current slice with (fitted by the imaging host or given
    # in the request): what the record keeps.
    arcs: tuple[Arc, ...] = ()
    # The control config's "in contact" threshold (N): the imaging host counts frames with it.
    contact_force_n: float
    # On the final status (complete/aborted): the control side of the summary.
    control: ControlSummary | None = None
    # The calibration the control host took at the scan's start (None: uncalibrated).
    calibration: CalibrationRef | None = field(default=None, metadata=SAY_NULL)
    # Its temporal section: how much later than acquisition the ultrasound frames are stamped, against
    # the control host's pose stamps (s; None: not calibrated, the stamps are taken as they are).
    frame_delay_s: float | None = None

    def __post_init__(self) -> None:
        d = self.frame_delay_s
        if d is not None and not (math.isfinite(d) and abs(d) <= MAX_FRAME_DELAY_S):
            raise SchemaError(f"ScanStatus.frame_delay_s must be within ±{MAX_FRAME_DELAY_S:g} s, got {d}")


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
class Stiffness:
    """k = ΔF/Δr of the push: k (N/mm), F_i and F_f (N), the measured push Δr (mm), or why it failed."""

    ok: bool
    stiffness_n_per_mm: float | None
    force_initial_n: float | None
    force_final_n: float | None
    push_mm: float | None
    reason: str = ""


@dataclass(frozen=True, kw_only=True)
class StiffnessResult(Stiffness, Message):
    """The stiffness routine's answer (the header's fields come first on the wire, as in every message)."""

    TYPE: ClassVar[str] = "StiffnessResult"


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
    """Stop the rig now (quick stop); latches until ``sarcoscan estop --reset`` (ResetRequest).

    Anything on the EStop key stops the rig, decodable or not; ``request_id`` (the sender's own
    token) comes back in the :class:`EStopAck` that confirms the stop.
    """

    TYPE: ClassVar[str] = "EStop"
    reason: str = "operator emergency stop"
    request_id: str = ""


@dataclass(frozen=True, kw_only=True)
class EStopAck(Message):
    """The control host's answer to an EStop (``sarco/<rig>/estop/ack``), once it acted on it.

    ``stopped``: every drive is out of OPERATION ENABLED (quick stop active, or disabled);
    ``request_id``: the EStop's (empty for an EStop that could not be decoded).
    """

    TYPE: ClassVar[str] = "EStopAck"
    request_id: str
    stopped: bool
    text: str = ""


@dataclass(frozen=True, kw_only=True)
class ResetRequest(Message):
    """``sarcoscan estop --reset``: leave an EStop, a latched fault or a crash found at start-up.

    The answer is an :class:`Ack`: ok when the latch is cleared, else the reason it persists.
    """

    TYPE: ClassVar[str] = "ResetRequest"
    reason: str = "operator reset"


@dataclass(frozen=True, kw_only=True)
class CalibrateRequest(Message):
    """``sarcoscan calibrate ROUTINE``: run a calibration routine on the rig (docs/calibration.md),
    stored in the control host's calibration file. The answer is an :class:`Ack` (the fit and its
    residuals in ``text``)."""

    TYPE: ClassVar[str] = "CalibrateRequest"
    routine: CalibrationRoutine = CalibrationRoutine.GRAVITY


@dataclass(frozen=True, kw_only=True)
class ReleaseRequest(Message):
    """``sarcoscan release``: after a quick stop in contact, raise r slowly (mm/s) under force
    supervision until it is fully retracted. The answer is an :class:`Ack`."""

    TYPE: ClassVar[str] = "ReleaseRequest"
    speed_mm_s: float = 3.0


class ImagingFault(enum.StrEnum):
    """The imaging host's Fault codes. The first two end the running scan: the control host aborts it."""

    RECORD_WRITE = "record_write"   # the scan record cannot be written (disk full, I/O error)
    PROBE_STALE = "probe_stale"     # no ultrasound frame for ``probe_stale_s`` while the scan runs
    BAD_SCAN_ID = "bad_scan_id"     # a status names a scan id that is no safe folder name: not recorded


SCAN_ENDING_IMAGING_FAULTS = frozenset({ImagingFault.RECORD_WRITE, ImagingFault.PROBE_STALE})
"""Imaging faults after which the running scan is worthless (no record, no frames): it is aborted."""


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
    """``sim/<rig>/fault``: inject a fault (``name`` and its colon-separated args).

    ``when`` arms it instead (``contact``, ``sweep`` or ``moving``: the rig injects it once its
    world meets that); empty = at once, which is also what a sender that predates the field means.
    """

    TYPE: ClassVar[str] = "FaultInjection"
    name: str
    args: tuple[str, ...] = ()
    when: str = ""


MESSAGE_TYPES: tuple[type[Message], ...] = (
    ArcFitRequest, ArcFit, SurfaceSlice, CameraInfo, DepthFrame, UsFrame, ThicknessMeasurement,
    ScanResult, ScanRequest, ScanReply, ScanStatus, ScanAbort, StiffnessRequest, StiffnessResult,
    ControlState, EStop, Fault, Ack, FaultInjection, EStopAck, ResetRequest, ReleaseRequest,
    CalibrateRequest,
)
"""Every message type, for :func:`shared_schema.codec.decode_any`."""

REGISTRY: dict[str, type[Message]] = {cls.TYPE: cls for cls in MESSAGE_TYPES}
