"""Thickness statistics of a scan: per angle (binned like the paper's Table 4) and per slice.

Inputs are the accepted/rejected per-frame measurements with the θ and Z they were tagged
with. ``mean_mm``/``std_mm`` are over every accepted frame (sample SD); ``per_angle`` gives
the mean in each θ bin (default 10° wide, centred on multiples of 10° like Table 4).

A frame counts only if it was taken during a sweep; it counts as out of contact when its
tagged radial force is at or below the control host's "in contact" threshold
(``force_contact_n`` of the control config, which the control host sends in every ScanStatus
and the record keeps in its header) — one threshold for the supervisor and the statistics.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from shared_schema import messages as m


@dataclass(frozen=True)
class FrameThickness:
    """One frame's outcome (θ deg and Z mm it was tagged with, thickness mm)."""

    theta_deg: float | None
    z_mm: float | None
    accepted: bool
    thickness_mm: float | None
    in_contact: bool = True


def _mean_sd(values: Sequence[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    mean = math.fsum(values) / len(values)
    if len(values) < 2:
        return mean, 0.0
    var = math.fsum((v - mean) ** 2 for v in values) / (len(values) - 1)
    return mean, math.sqrt(var)


def thickness_stats(frames: Iterable[FrameThickness], bin_deg: float = 10.0) -> m.ThicknessStats:
    """The thickness statistics of these frames (``bin_deg``: width of the θ bins, deg)."""
    rows = list(frames)
    measured = [f for f in rows if f.accepted and f.thickness_mm is not None]
    rejected = [f for f in rows if not f.accepted and f.in_contact]
    bins: dict[float, list[float]] = {}
    for f in measured:
        if f.theta_deg is None or f.thickness_mm is None:
            continue
        centre = math.floor(f.theta_deg / bin_deg + 0.5) * bin_deg  # halves round up, not to even
        bins.setdefault(centre, []).append(f.thickness_mm)
    per_angle = []
    for centre in sorted(bins):
        mean, sd = _mean_sd(bins[centre])
        if mean is None or sd is None:  # a bin exists only with a value in it
            continue
        per_angle.append(m.AngleThickness(theta_deg=centre, thickness_mm=mean, std_mm=sd, n=len(bins[centre])))
    mean, sd = _mean_sd([f.thickness_mm for f in measured if f.thickness_mm is not None])
    return m.ThicknessStats(per_angle=tuple(per_angle), mean_mm=mean, std_mm=sd, n_frames_measured=len(measured),
                            n_frames_rejected=len(rejected),
                            n_frames_no_contact=sum(1 for f in rows if not f.in_contact))


def frame_outcome(phase: m.ScanPhase | None, force_n: float | None, theta_deg: float | None, z_mm: float | None,
                  accepted: bool, thickness_mm: float | None, contact_force_n: float) -> FrameThickness | None:
    """How one frame counts in the statistics; None when it was not taken during a sweep.

    In contact: the tagged radial force ``force_n`` is above ``contact_force_n`` (N). The same
    rule for live frames (the node) and recorded ones (replay, with the record's threshold), so
    a replay reproduces the live table.
    """
    if phase is not m.ScanPhase.SWEEP:
        return None
    in_contact = force_n is not None and force_n > contact_force_n
    return FrameThickness(theta_deg, z_mm, accepted, thickness_mm, in_contact)


def frame_outcome_of_line(line: m.FrameLine, accepted: bool, thickness_mm: float | None,
                          contact_force_n: float) -> FrameThickness | None:
    """:func:`frame_outcome` of a recorded frame, with a (re-)measured ``accepted``/``thickness_mm``."""
    pose = line.pose
    return frame_outcome(line.phase, line.force_n, pose.theta_deg if pose else None, pose.z_mm if pose else None,
                         accepted, thickness_mm, contact_force_n)


@dataclass(frozen=True)
class IndentationFrame:
    """One frame of the screening indentation (:mod:`imaging_host.screening`): the radial force it
    was tagged with (N), its pose (θ deg, Z mm, r mm), the measurement (mm), whether it was in
    contact, the imaging depth (mm: rows × axial spacing) and what the detector may add (RF, VI mm;
    echo intensity, mean 0–255 grey level of the muscle)."""

    force_n: float | None
    theta_deg: float | None
    z_mm: float | None
    r_mm: float | None
    accepted: bool
    thickness_mm: float | None
    in_contact: bool
    depth_mm: float | None = None
    rf_mm: float | None = None
    vi_mm: float | None = None
    echo_intensity: float | None = None


def indentation_frame(phase: m.ScanPhase | None, force_n: float | None, pose: m.JointPose | None, accepted: bool,
                      thickness_mm: float | None, contact_force_n: float, depth_mm: float | None = None, *,
                      rf_mm: float | None = None, vi_mm: float | None = None,
                      echo_intensity: float | None = None) -> IndentationFrame | None:
    """How one frame counts for the screening; None when it was not taken during the indentation.

    In contact: tagged force above ``contact_force_n`` (N), the rule of :func:`frame_outcome`.
    """
    if phase is not m.ScanPhase.INDENTATION:
        return None
    return IndentationFrame(force_n, pose.theta_deg if pose else None, pose.z_mm if pose else None,
                            pose.r_mm if pose else None, accepted, thickness_mm,
                            force_n is not None and force_n > contact_force_n, depth_mm, rf_mm, vi_mm, echo_intensity)


def indentation_frame_of_line(line: m.FrameLine, accepted: bool, thickness_mm: float | None, contact_force_n: float,
                              depth_mm: float | None = None) -> IndentationFrame | None:
    """:func:`indentation_frame` of a recorded frame, with a (re-)measured ``accepted``/``thickness_mm``."""
    return indentation_frame(line.phase, line.force_n, line.pose, accepted, thickness_mm, contact_force_n, depth_mm)


def summary_without_record(final: m.ScanStatus, reason: str) -> m.ScanSummary:
    """The summary when the imaging host never closed the record: the control side only.

    ``status`` is aborted (there is no record); ``control_status`` says how the control host
    ended; ``reason`` says why there is no record.
    """
    control = final.control
    req = final.request
    return m.ScanSummary(
        scan_id=final.scan_id, status=m.RecordStatus.ABORTED, reason=reason, phantom=None,
        subject_id=req.subject_id if req else "", sex=req.sex if req else m.Sex.UNKNOWN, slices=(),
        force=control.force if control else None,
        psi_tracking_error_deg=control.psi_tracking_error_deg if control else None,
        thickness=thickness_stats(()), screening=None, loop=control.loop if control else None,
        hosts=control.hosts if control else m.Hosts(), duration_s=control.duration_s if control else 0.0,
        contact_force_n=final.contact_force_n, calibration=final.calibration,
        end_state=control.end_state if control else None, fault_code=control.fault_code if control else None,
        control_status=(m.RecordStatus.COMPLETE if final.phase is m.ScanPhase.COMPLETE else m.RecordStatus.ABORTED))
