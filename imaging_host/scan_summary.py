"""Thickness statistics of a scan: per angle (binned like the paper's Table 4) and per slice.

Inputs are the accepted/rejected per-frame measurements with the θ and Z they were tagged
with. ``mean_mm``/``std_mm`` are over every accepted frame (sample SD); ``per_angle`` gives
the mean in each θ bin (default 10° wide, centred on multiples of 10° like Table 4).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class FrameThickness:
    """One frame's outcome."""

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


def thickness_stats(frames: Iterable[FrameThickness], bin_deg: float = 10.0) -> dict[str, Any]:
    """The ``thickness`` object of the scan summary for these frames."""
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
        per_angle.append({"theta_deg": centre, "thickness_mm": mean, "std_mm": sd, "n": len(bins[centre])})
    mean, sd = _mean_sd([f.thickness_mm for f in measured if f.thickness_mm is not None])
    return {
        "per_angle": per_angle,
        "mean_mm": mean,
        "std_mm": sd,
        "n_frames_measured": len(measured),
        "n_frames_rejected": len(rejected),
        "n_frames_no_contact": sum(1 for f in rows if not f.in_contact),
    }


CONTACT_FORCE_N = 0.5
"""A frame whose tagged radial force is below this is counted as out of contact (N)."""


def frame_outcome(phase: str | None, force_n: float | None, theta_deg: float | None, z_mm: float | None,
                  accepted: bool, thickness_mm: float | None) -> FrameThickness | None:
    """How one frame counts in the statistics; None when it was not taken during a sweep.

    The same rule for live frames (the node) and recorded ones (replay), so a replay
    reproduces the live table.
    """
    if phase != "sweep":
        return None
    in_contact = force_n is not None and force_n > CONTACT_FORCE_N
    return FrameThickness(theta_deg, z_mm, accepted, thickness_mm, in_contact)
