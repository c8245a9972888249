"""How far the ultrasound image moved along its depth axis, frame by frame (the temporal calibration).

The temporal calibration (docs/calibration.md) pushes the probe in and out on the skin while the
drives' positions are logged; pushed in by Δr, the tissue under the face is compressed by Δr and
every echo below the skin comes up in the image by about as much. This module gives the image side
of that: each frame's **axial profile** — the mean grey level of each row over the centre half of
the columns (averaging a few hundred columns leaves the boundaries' echoes and washes out speckle),
smoothed over :data:`PROFILE_SMOOTH_MM` — and the shift of that profile against the window's first
frame by normalised cross-correlation with a parabolic sub-row peak.

Nothing here knows the anatomy: the septa, the fascia, the femur or a ham's deep surface all move
with the push, and a correlation over the whole depth takes them all. The rows within
:data:`SKIP_NEAR_MM` of the face are left out: the skin and its reverberation stay at the face.

:class:`MotionBuffer` keeps the profiles of the last frames (a ring, thread-safe); the imaging host
fills it from every frame and answers a FrameMotionRequest for a window of stamps from it.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter1d

from shared_schema.errors import InputError

SKIP_NEAR_MM = 4.0
"""Rows this close to the face (mm) are not used: skin and reverberation do not move with a push."""
PROFILE_SMOOTH_MM = 0.4
"""Gaussian σ (mm) the profile is smoothed with before correlation (a few speckle cells)."""
MAX_SHIFT_MM = 6.0
"""The largest shift searched (mm): the routine's push is ±1 mm, a stiff thigh's compression less."""
BUFFER_FRAMES = 1200
"""Frames the buffer keeps (40 s at 30 frames/s): the routine's window is 10 s."""


@dataclass(frozen=True)
class FrameProfile:
    """One frame's axial profile (grey level per row, from :data:`SKIP_NEAR_MM` down) and its spacing."""

    stamp_ns: int
    axial_spacing_mm: float
    profile: npt.NDArray[np.float32]


def axial_profile(image: npt.NDArray[np.uint8], axial_spacing_mm: float) -> npt.NDArray[np.float32]:
    """The mean grey level of each row over the centre half of the columns, rows within
    :data:`SKIP_NEAR_MM` (mm) of the face left out, smoothed by :data:`PROFILE_SMOOTH_MM` (mm)."""
    if image.ndim != 2 or image.shape[0] < 8 or image.shape[1] < 4:
        raise InputError(f"an ultrasound image must be 2-D with at least 8 rows and 4 columns, got {image.shape}")
    if not (math.isfinite(axial_spacing_mm) and axial_spacing_mm > 0):
        raise InputError(f"axial spacing must be a positive number of mm, got {axial_spacing_mm}")
    w = image.shape[1]
    centre = image[:, w // 4: w - w // 4].astype(np.float32)
    rows = centre.mean(axis=1)
    skip = min(image.shape[0] - 4, math.ceil(SKIP_NEAR_MM / axial_spacing_mm))
    return np.asarray(gaussian_filter1d(rows[skip:], PROFILE_SMOOTH_MM / axial_spacing_mm), dtype=np.float32)


def profile_shift(reference: npt.NDArray[np.float32], profile: npt.NDArray[np.float32],
                  axial_spacing_mm: float, max_shift_mm: float = MAX_SHIFT_MM) -> tuple[float, float]:
    """(shift mm, peak correlation): how far ``profile``'s content lies deeper than ``reference``'s
    (positive: deeper), by the peak of their normalised cross-correlation over lags within
    ``max_shift_mm`` (mm) — each lag normalised over its own overlap — refined by a parabola through
    the peak and its neighbours."""
    n = min(len(reference), len(profile))
    max_lag = min(n // 3, math.ceil(max_shift_mm / axial_spacing_mm))
    a = reference[:n].astype(np.float64)
    b = profile[:n].astype(np.float64)
    lags = np.arange(-max_lag, max_lag + 1)
    # Σ a[i]·b[i + k] for every lag k at C speed; the overlap's sums from cumulative sums
    sxy = np.correlate(b, a, mode="full")[n - 1 + lags]
    ca = np.concatenate(([0.0], np.cumsum(a)))
    cb = np.concatenate(([0.0], np.cumsum(b)))
    ca2 = np.concatenate(([0.0], np.cumsum(a * a)))
    cb2 = np.concatenate(([0.0], np.cumsum(b * b)))
    pos = np.maximum(lags, 0)
    neg = np.maximum(-lags, 0)
    a_lo, a_hi = neg, n - pos            # the reference's rows in the overlap: [a_lo, a_hi)
    b_lo, b_hi = pos, n - neg            # the profile's rows in the overlap
    count = (n - np.abs(lags)).astype(np.float64)
    sx, sy = ca[a_hi] - ca[a_lo], cb[b_hi] - cb[b_lo]
    sxx, syy = ca2[a_hi] - ca2[a_lo], cb2[b_hi] - cb2[b_lo]
    cov = sxy - sx * sy / count
    den = np.sqrt(np.maximum(sxx - sx * sx / count, 0.0) * np.maximum(syy - sy * sy / count, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        scores = np.where(den > 0, cov / np.where(den > 0, den, 1.0), -1.0)
    k = int(np.argmax(scores))
    frac = 0.0
    if 0 < k < len(scores) - 1:
        lo, mid, hi = scores[k - 1], scores[k], scores[k + 1]
        curv = lo - 2 * mid + hi
        if curv < 0:
            frac = 0.5 * (lo - hi) / curv
    return (k - max_lag + frac) * axial_spacing_mm, float(scores[k])


class MotionBuffer:
    """The axial profiles of the newest :data:`BUFFER_FRAMES` frames, by stamp; thread-safe."""

    def __init__(self, capacity: int = BUFFER_FRAMES) -> None:
        self._frames: deque[FrameProfile] = deque(maxlen=capacity)
        self._lock = threading.Lock()
        self._busy = threading.Lock()   # one window's shifts at a time: a second request is refused, not queued

    def add(self, stamp_ns: int, image: npt.NDArray[np.uint8], axial_spacing_mm: float) -> None:
        """Keep one frame's profile (a frame older than the newest is dropped: stamps only go forward)."""
        entry = FrameProfile(stamp_ns, axial_spacing_mm, axial_profile(image, axial_spacing_mm))
        with self._lock:
            if self._frames and stamp_ns <= self._frames[-1].stamp_ns:
                return
            self._frames.append(entry)

    def shifts(self, from_ns: int, to_ns: int) -> tuple[list[int], list[float], list[float], float]:
        """(stamps ns, shift mm, peak correlation, axial spacing mm) of the frames stamped within
        [``from_ns``, ``to_ns``], each against the first of them. InputError when the window holds fewer
        than two frames or the imaging depth changed within it."""
        with self._lock:
            frames = list(self._frames)
        stamps = [f.stamp_ns for f in frames]
        chosen = frames[bisect.bisect_left(stamps, from_ns): bisect.bisect_right(stamps, to_ns)]
        if len(chosen) < 2:
            raise InputError(f"{len(chosen)} ultrasound frame(s) in the window of "
                             f"{(to_ns - from_ns) / 1e9:.1f} s: is the probe streaming?")
        spacing = chosen[0].axial_spacing_mm
        if any(f.axial_spacing_mm != spacing or len(f.profile) != len(chosen[0].profile) for f in chosen):
            raise InputError("the imaging depth changed within the window: frames of different spacing")
        if not self._busy.acquire(blocking=False):
            raise InputError("the image's motion is being measured for another request: ask again")
        try:
            ref = chosen[0].profile
            out = [profile_shift(ref, f.profile, spacing) for f in chosen]
        finally:
            self._busy.release()
        return [f.stamp_ns for f in chosen], [s for s, _ in out], [c for _, c in out], spacing
