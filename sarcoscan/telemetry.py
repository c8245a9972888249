"""Every Rerun entity path and how each message is drawn — the one telemetry module.

Paths mirror the physical tree: ``world/rig/...`` for the mechanism in robot
coordinates (mm, Y up), ``camera/depth`` for the depth preview, ``us/bmode`` for the ultrasound
image with its detected boundaries, ``plots/...`` for time series. Besides the message
timeline (``stamp``, from ``stamp_ns``), force/r/ψ/thickness are also logged on a ``theta_mdeg``
sequence timeline so a time-series view plotted against it reads like the paper's Fig. 17.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from shared_schema import messages as m
from shared_schema.robot import Robot

# entity paths (one place)
WORLD = "world"
ARCH = "world/rig/arch"
PROBE = "world/rig/probe"
CONTACT = "world/rig/contact"
SURFACE_POINTS = "world/surface/points"
SURFACE_ARCS = "world/surface/arcs"
DEPTH = "camera/depth"
BMODE = "us/bmode"
BOUNDARIES = "us/bmode/boundaries"
FORCE_MEASURED = "plots/force/measured"
FORCE_REFERENCE = "plots/force/reference"
R_PLANNED = "plots/r/planned"
R_MEASURED = "plots/r/measured"
PSI_PLANNED = "plots/psi/planned"
PSI_MEASURED = "plots/psi/ahrs"
THICKNESS = "plots/thickness"
STATUS = "log/status"

THETA_TIMELINE = "theta_mdeg"
STAMP_TIMELINE = "stamp"


def blueprint() -> rrb.Blueprint:
    """The layout sent once: 3-D rig, B-mode, depth, and the Fig. 17-like plots."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(origin=WORLD, name="rig"), rrb.Spatial2DView(origin=DEPTH, name="depth")),
            rrb.Vertical(
                rrb.Spatial2DView(origin="us", name="ultrasound"),
                rrb.TimeSeriesView(origin="plots/force", name="radial force (N)"),
                rrb.TimeSeriesView(origin="plots/r", name="r (mm)"),
                rrb.TimeSeriesView(origin="plots/psi", name="ψ (deg)"),
                rrb.TimeSeriesView(origin=THICKNESS, name="thickness (mm)"),
            ),
        ),
        collapse_panels=True,
    )


def log_static(rec: rr.RecordingStream, robot: Robot) -> None:
    """The rig's fixed geometry and series styles (static)."""
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
    t = np.linspace(math.radians(robot.joint("theta").min), math.radians(robot.joint("theta").max), 80)
    arch = np.column_stack([robot.arch_radius_mm * np.cos(t), robot.arch_radius_mm * np.sin(t), np.zeros_like(t)])
    rec.log(ARCH, rr.LineStrips3D([arch], colors=[[150, 150, 150]]), static=True)
    for path, colour, name in ((FORCE_MEASURED, [220, 60, 40], "measured"), (FORCE_REFERENCE, [0, 0, 0], "F_ref"),
                               (R_MEASURED, [40, 90, 220], "measured"), (R_PLANNED, [120, 120, 120], "planned"),
                               (PSI_MEASURED, [40, 160, 70], "AHRS"), (PSI_PLANNED, [120, 120, 120], "planned"),
                               (THICKNESS, [150, 40, 160], "thickness")):
        rec.log(path, rr.SeriesLines(colors=[colour], names=name), static=True)


def _stamp(rec: rr.RecordingStream, stamp_ns: int) -> None:
    rec.set_time(STAMP_TIMELINE, timestamp=stamp_ns / 1e9)


def _theta(rec: rr.RecordingStream, theta_deg: float) -> None:
    rec.set_time(THETA_TIMELINE, sequence=round(theta_deg * 1000))


def probe_points(pose: m.JointPose, probe_offset_mm: float) -> tuple[list[float], list[float]]:
    """O' and P in robot coordinates (mm) for a pose (Eq. 3 geometry)."""
    th, ps = math.radians(pose.theta_deg), math.radians(pose.psi_deg)
    d = pose.r_mm + probe_offset_mm
    o = [d * math.cos(th), d * math.sin(th), pose.z_mm]
    p = [o[0] - probe_offset_mm * math.cos(th + ps), o[1] - probe_offset_mm * math.sin(th + ps), pose.z_mm]
    return o, p


def log_state(rec: rr.RecordingStream, s: m.ControlState, probe_offset_mm: float) -> None:
    """One ControlState: the probe in 3-D and the force/r/ψ series."""
    _stamp(rec, s.stamp_ns)
    _theta(rec, s.measured.theta_deg)
    o, p = probe_points(s.measured, probe_offset_mm)
    rec.log(PROBE, rr.LineStrips3D([[o, p]], colors=[[30, 30, 30]], radii=1.5))
    rec.log(CONTACT, rr.Points3D([p], radii=2.0, colors=[[220, 30, 30]]))
    if s.force_comp_n is not None:
        rec.log(FORCE_MEASURED, rr.Scalars(s.force_comp_n))
    if s.force_ref_n is not None:
        rec.log(FORCE_REFERENCE, rr.Scalars(s.force_ref_n))
    rec.log(R_MEASURED, rr.Scalars(s.measured.r_mm))
    if s.planned is not None:
        rec.log(R_PLANNED, rr.Scalars(s.planned.r_mm))
        rec.log(PSI_PLANNED, rr.Scalars(s.planned.psi_deg))
    if s.psi_ahrs_deg is not None:
        rec.log(PSI_MEASURED, rr.Scalars(s.psi_ahrs_deg))


def log_surface(rec: rr.RecordingStream, s: m.SurfaceSlice) -> None:
    """The surface points of the last fit at their Z."""
    _stamp(rec, s.stamp_ns)
    pts = np.column_stack([s.x_mm, s.y_mm, np.full_like(s.x_mm, s.z_mm)])
    rec.log(SURFACE_POINTS, rr.Points3D(pts, radii=1.0, colors=[[255, 170, 0]]))


def log_arcs(rec: rr.RecordingStream, arcs: Sequence[m.Arc], z_mm: float, stamp_ns: int) -> None:
    """The arcs a slice was planned with, drawn at its Z (mm)."""
    _stamp(rec, stamp_ns)
    strips = []
    for a in arcs:
        t = np.radians(np.linspace(a.from_deg, a.to_deg, 60))
        strips.append(np.column_stack([a.center_x_mm + a.radius_mm * np.cos(t),
                                       a.center_y_mm + a.radius_mm * np.sin(t), np.full_like(t, z_mm)]))
    rec.log(SURFACE_ARCS, rr.LineStrips3D(strips, colors=[[0, 120, 255]]))


def log_depth(rec: rr.RecordingStream, d: m.DepthFrame) -> None:
    """The throttled depth preview."""
    _stamp(rec, d.stamp_ns)
    rec.log(DEPTH, rr.DepthImage(d.depth_mm, meter=1000.0))


def log_us_frame(rec: rr.RecordingStream, f: m.UsFrame) -> None:
    """One B-mode frame (JPEG-compressed for the viewer; the record keeps the lossless PNG)."""
    _stamp(rec, f.stamp_ns)
    rec.log(BMODE, rr.Image(f.image).compress(jpeg_quality=85))


def log_thickness(rec: rr.RecordingStream, t: m.ThicknessMeasurement, axial_spacing_mm: float,
                  width_px: int) -> None:
    """The detected boundaries over the B-mode image, and the thickness series."""
    _stamp(rec, t.stamp_ns)
    if t.theta_deg is not None:
        _theta(rec, t.theta_deg)
    if not t.accepted or t.superficial_depth_mm is None or t.deep_depth_mm is None or axial_spacing_mm <= 0:
        rec.log(BOUNDARIES, rr.Clear(recursive=False))
        return
    rows = [t.superficial_depth_mm / axial_spacing_mm, t.deep_depth_mm / axial_spacing_mm]
    rec.log(BOUNDARIES, rr.LineStrips2D([[[0, y], [width_px, y]] for y in rows], colors=[[0, 255, 0], [255, 0, 255]]))
    if t.thickness_mm is not None:
        rec.log(THICKNESS, rr.Scalars(t.thickness_mm))


def log_status(rec: rr.RecordingStream, s: m.ScanStatus) -> None:
    """Scan phase changes as text."""
    _stamp(rec, s.stamp_ns)
    rec.log(STATUS, rr.TextLog(f"{s.scan_id} {s.phase} {s.progress:.0%} {s.message}"))
