"""Re-run the thickness analysis on a recorded scan's frames (for replay and audits).

Each frame's PNG is measured again with the current algorithm and counted by the same rule
as live (:func:`imaging_host.scan_summary.frame_outcome`), using the pose, force and phase it
was tagged with when it was recorded.
"""

from __future__ import annotations

from typing import Any

from imaging_host.record import ScanRecord
from imaging_host.scan_summary import FrameThickness, frame_outcome, thickness_stats
from imaging_host.thickness import ThicknessParams, measure_thickness


def reanalyze(record: ScanRecord, params: ThicknessParams | None = None) -> dict[str, Any]:
    """``{"thickness": …, "slices": [{"slice", "thickness"}]}`` recomputed from the frames on disk."""
    per_slice: dict[int, list[FrameThickness]] = {}
    for line in record.frames:
        pose = line.get("pose") or {}
        if not line.get("file"):
            continue
        est = measure_thickness(record.frame_image(line), float(line["axial_spacing_mm"]),
                                float(line["lateral_spacing_mm"]), params=params)
        outcome = frame_outcome(line.get("phase"), line.get("force_n"), pose.get("theta_deg"), pose.get("z_mm"),
                                est.accepted, est.thickness_mm)
        if outcome is not None:
            per_slice.setdefault(int(line.get("slice", 0)), []).append(outcome)
    everything = [f for frames in per_slice.values() for f in frames]
    return {
        "thickness": thickness_stats(everything),
        "slices": [{"slice": i, "thickness": thickness_stats(per_slice[i])} for i in sorted(per_slice)],
    }
