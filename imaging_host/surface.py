"""Depth frames → the thigh's surface points in the robot's X-Y plane at one Z (paper §2.2.1, Fig. 8).

The pipeline, per call (all lengths mm, robot coordinates: X-Y the cross-section, Y up, Z along
the thigh):

1. **Back-projection** of every valid pixel (depth ≠ 0) through the pinhole model and the
   camera-to-robot transform, vectorised over the whole frame (:func:`back_project`).
2. **Band**: keep the points with ``|Z − z| ≤ band_mm``. A thigh is nearly a prism along Z, so
   the band's points all lie on (nearly) the same cross-section curve.
3. **Upper envelope and segmentation**: in fine X bins (``fine_bin_mm``) the highest Y is the
   surface the camera sees first. Adjacent bins whose envelope steps by more than ``jump_mm``, or
   that are separated by a gap wider than ``max_gap_mm``, belong to different objects (the thigh
   hides its own flanks, so the table or floor beside it appears only after a step and a gap).
   Of the runs that arch upwards (a parabola fitted to the run rises ≥ ``min_sagitta_mm`` above
   its chord — a flat table does not), the one with the most bins is the thigh. Points of the
   thigh's X range lying more than ``jump_mm`` below the envelope (a second surface seen through a
   gap) are dropped.
4. **Outliers**: residuals normal to a local reference profile (the per-bin median), with a
   robust scale (MAD); points beyond ``outlier_k`` robust sigmas (at least ``min_outlier_mm``)
   are dropped.
5. **Binning along the surface**: points are binned by their polar angle about a provisional
   centre (an algebraic circle fit of the profile), with an angular step that makes each bin
   ``bin_mm`` long on the surface. Unlike X bins, this keeps bins short on the steep flanks,
   where an X bin would span a long, curved stretch whose mean lies inside the surface. The
   default 4 mm gives 30–45 points on the shipped phantoms (the paper extracted 29 and 32).
   Each bin is the mean of its points per frame, then the median over frames; a bin is kept
   when at least half the frames saw it.

Errors: :class:`InputError` for bad arguments or a Z the camera cannot see, :class:`FitError`
when no thigh is seen at that Z or too few points remain.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from imaging_host.camera.base import DepthImage
from shared_schema.errors import FitError, InputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

DEFAULT_BAND_MM = 2.0
DEFAULT_BIN_MM = 4.0
DEFAULT_MIN_POINTS = 8
FINE_BIN_MM = 1.0           # X resolution of the envelope; ~1.3 px per mm at the thigh's depth
JUMP_MM = 15.0              # a larger envelope step between neighbouring bins separates objects
MAX_GAP_MM = 4.0            # a wider stretch of X with no data separates objects
MIN_SAGITTA_MM = 5.0        # how far a run must arch above its chord to count as a thigh
OUTLIER_K = 4.0             # robust sigmas beyond which a point is an outlier
MIN_OUTLIER_MM = 1.5        # never reject closer than this (noise-free frames have MAD ≈ 0)
MAD_TO_SIGMA = 1.4826       # MAD of a normal distribution × this = its sigma
MAX_PROVISIONAL_RADIUS_MM = 5000.0  # beyond this the profile is flat: bin in X instead of angle


@dataclass(frozen=True, eq=False)
class SurfacePoints:
    """The surface of the thigh at ``z_mm``: points ordered along it (ascending X), robot mm.

    ``pixels_in_band`` counts, over all frames, the valid pixels whose robot Z lay in the band;
    of those, ``pixels_used`` made the points, ``pixels_not_thigh`` belonged to other objects
    (table, floor, a second surface) and ``pixels_outliers`` were rejected as outliers.
    """

    z_mm: float
    band_mm: float
    bin_mm: float
    x_mm: FloatArray
    y_mm: FloatArray
    n_frames: int
    pixels_in_band: int
    pixels_used: int
    pixels_not_thigh: int
    pixels_outliers: int

    @property
    def pixels_rejected(self) -> int:
        """Pixels in the band that did not make the points (other objects + outliers)."""
        return self.pixels_not_thigh + self.pixels_outliers

    @property
    def n_points(self) -> int:
        """Number of surface points."""
        return int(self.x_mm.size)

    def points_mm(self) -> FloatArray:
        """The points as an (N, 2) array of (X, Y) in mm, ordered along the surface."""
        return np.column_stack([self.x_mm, self.y_mm])


@dataclass(frozen=True)
class BandPoints:
    """The robot X, Y (mm) of the pixels in a Z band, with the frame each came from."""

    x_mm: FloatArray
    y_mm: FloatArray
    frame: IntArray


def back_project(frame: DepthImage) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Every valid pixel of ``frame`` as robot (X, Y, Z) in mm — three flat float64 arrays."""
    rx, ry, rz = frame.camera.robot_rays()
    tx, ty, tz = frame.camera.position_mm
    valid = frame.depth_mm != 0
    d = frame.depth_mm[valid].astype(np.float64)
    return tx + d * rx[valid], ty + d * ry[valid], tz + d * rz[valid]


def band_points(frame: DepthImage, z_mm: float, band_mm: float) -> tuple[FloatArray, FloatArray]:
    """Robot (X, Y) in mm of the valid pixels of ``frame`` whose robot Z is within ``band_mm`` of ``z_mm``.

    Computes Z for the whole frame first (one multiply-add in float32) and X, Y only for the
    pixels in the band, which is what keeps a 640×480 frame within a few milliseconds.
    """
    rx, ry, rz = frame.camera.robot_rays()
    tx, ty, tz = frame.camera.position_mm
    d = frame.depth_mm.astype(np.float32)
    offset = d * rz
    offset -= np.float32(z_mm - tz)
    np.abs(offset, out=offset)
    # depth 0 gives offset |z - tz|; exclude it explicitly in case that is inside the band
    idx = np.flatnonzero((offset <= np.float32(band_mm)) & (frame.depth_mm != 0))
    dd = frame.depth_mm.ravel()[idx].astype(np.float64)
    return tx + dd * rx.ravel()[idx], ty + dd * ry.ravel()[idx]


def view_z_range_mm(frame: DepthImage) -> tuple[float, float] | None:
    """The robot Z range (mm) that the valid pixels of ``frame`` cover, or None if it has none."""
    _, _, z = back_project(frame)
    if z.size == 0:
        return None
    return float(z.min()), float(z.max())


def _check_args(frames: Sequence[DepthImage], z_mm: float, band_mm: float, bin_mm: float,
                min_points: int) -> None:
    if len(frames) == 0:
        raise InputError("surface extraction needs at least one depth frame")
    if not math.isfinite(z_mm):
        raise InputError(f"Z must be a finite length in mm, got {z_mm}")
    if not (math.isfinite(band_mm) and band_mm > 0):
        raise InputError(f"band must be a positive half-width in mm, got {band_mm}")
    if not (math.isfinite(bin_mm) and bin_mm > 0):
        raise InputError(f"bin width must be a positive length in mm, got {bin_mm}")
    if min_points < 3:
        raise InputError(f"min_points must be at least 3, got {min_points}")


def collect_band(frames: Sequence[DepthImage], z_mm: float, band_mm: float) -> BandPoints:
    """The band points of every frame pooled together, tagged with their frame index.

    Raises InputError if ``z_mm`` is outside what the camera sees, FitError if the frames hold no
    depth data near it.
    """
    xs, ys, fs = [], [], []
    for i, frame in enumerate(frames):
        x, y = band_points(frame, z_mm, band_mm)
        xs.append(x)
        ys.append(y)
        fs.append(np.full(x.size, i, dtype=np.intp))
    x_all = np.concatenate(xs)
    if x_all.size == 0:
        _raise_empty_band(frames, z_mm, band_mm)
    return BandPoints(x_all, np.concatenate(ys), np.concatenate(fs))


def _raise_empty_band(frames: Sequence[DepthImage], z_mm: float, band_mm: float) -> None:
    ranges = [r for r in (view_z_range_mm(f) for f in frames) if r is not None]
    if not ranges:
        raise FitError("the depth frames hold no data at all (every pixel is 0): is the camera covered?")
    lo = min(r[0] for r in ranges)
    hi = max(r[1] for r in ranges)
    if z_mm + band_mm < lo or z_mm - band_mm > hi:
        raise InputError(f"Z = {z_mm:g} mm is outside the camera's view: at the depths it sees, it covers "
                         f"Z {lo:.0f} to {hi:.0f} mm")
    raise FitError(f"no depth data within ±{band_mm:g} mm of Z = {z_mm:g} mm (the camera sees Z {lo:.0f} "
                   f"to {hi:.0f} mm, but nothing there at this Z): is the thigh in place?")


@dataclass(frozen=True)
class _Bins:
    """Points grouped by bin: ``order`` sorts the points by (bin, Y); groups are contiguous."""

    order: IntArray
    ids: IntArray      # the bin id of each group
    starts: IntArray   # start of each group in ``order``
    counts: IntArray


def _group(bin_of: IntArray, y: FloatArray) -> _Bins:
    order = np.lexsort((y, bin_of))
    sorted_bins = bin_of[order]
    starts = np.flatnonzero(np.r_[True, sorted_bins[1:] != sorted_bins[:-1]])
    counts = np.diff(np.r_[starts, sorted_bins.size])
    return _Bins(order=order, ids=sorted_bins[starts], starts=starts, counts=counts)


def _runs(ids: IntArray, env: FloatArray, max_gap_bins: int, jump_mm: float) -> list[tuple[int, int]]:
    """Split groups (by index range [a, b)) where the bins are far apart or the envelope steps."""
    breaks = np.flatnonzero((np.diff(ids) > max_gap_bins + 1) | (np.abs(np.diff(env)) > jump_mm)) + 1
    edges = np.r_[0, breaks, ids.size]
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges)]


def _sagitta_mm(x: FloatArray, y: FloatArray) -> float:
    """How far a parabola fitted to (x, y) rises above its chord across the x range (mm)."""
    if x.size < 5:
        return 0.0
    centre = x.mean()
    a = np.polyfit(x - centre, y, 2)[0]
    half = (x.max() - x.min()) / 2.0
    return float(-a * half * half)


def _select_thigh(points: BandPoints, z_mm: float, fine_bin_mm: float, jump_mm: float,
                  max_gap_mm: float, min_sagitta_mm: float) -> tuple[npt.NDArray[np.bool_], FloatArray,
                                                                     FloatArray]:
    """Mask of the band points on the thigh, and the thigh's reference profile (bin centre X, median Y)."""
    x0 = points.x_mm.min()
    bin_of = np.floor((points.x_mm - x0) / fine_bin_mm).astype(np.intp)
    groups = _group(bin_of, points.y_mm)
    y_sorted = points.y_mm[groups.order]
    env = y_sorted[groups.starts + groups.counts - 1]  # highest Y per bin
    max_gap_bins = max(0, round(max_gap_mm / fine_bin_mm))
    centres = x0 + (groups.ids + 0.5) * fine_bin_mm
    best: tuple[int, int] | None = None
    for a, b in _runs(groups.ids, env, max_gap_bins, jump_mm):
        if _sagitta_mm(centres[a:b], env[a:b]) < min_sagitta_mm:
            continue
        if best is None or (b - a) > (best[1] - best[0]):
            best = (a, b)
    if best is None:
        raise FitError(f"no thigh seen at Z = {z_mm:g} mm: {points.x_mm.size} depth points there, but none "
                       f"form a surface arching up by {min_sagitta_mm:g} mm or more (only a flat or "
                       f"broken surface)")
    a, b = best
    # per-point: in one of the run's bins, and not far below that bin's envelope
    in_run = np.zeros(groups.ids.size, dtype=bool)
    in_run[a:b] = True
    point_group = np.repeat(np.arange(groups.ids.size), groups.counts)
    sorted_mask = in_run[point_group] & (y_sorted >= env[point_group] - jump_mm)
    mask = np.empty_like(sorted_mask)
    mask[groups.order] = sorted_mask
    # reference profile: per-bin median Y of the kept points
    kept = _group(bin_of[mask], points.y_mm[mask])
    ys = points.y_mm[mask][kept.order]
    lo = kept.starts + (kept.counts - 1) // 2
    hi = kept.starts + kept.counts // 2
    median = 0.5 * (ys[lo] + ys[hi])
    return mask, x0 + (kept.ids + 0.5) * fine_bin_mm, median


def _outliers(x: FloatArray, y: FloatArray, prof_x: FloatArray, prof_y: FloatArray, k: float,
              min_mm: float) -> npt.NDArray[np.bool_]:
    """True for points farther than k robust sigmas (≥ ``min_mm``) from the profile, along its normal."""
    if prof_x.size < 2:
        return np.zeros(x.size, dtype=bool)
    slope = np.gradient(prof_y, prof_x)
    ref = np.interp(x, prof_x, prof_y)
    normal_residual = (y - ref) / np.sqrt(1.0 + np.interp(x, prof_x, slope) ** 2)
    med = np.median(normal_residual)
    sigma = MAD_TO_SIGMA * float(np.median(np.abs(normal_residual - med)))
    return np.asarray(np.abs(normal_residual - med) > max(k * sigma, min_mm))


def _provisional_circle(x: FloatArray, y: FloatArray) -> tuple[float, float, float] | None:
    """Algebraic (Kåsa) circle through the profile: centre X, Y and radius (mm), or None if flat."""
    if x.size < 3:
        return None
    a = np.column_stack([x, y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(a, -(x * x + y * y), rcond=None)
    cx, cy = -sol[0] / 2.0, -sol[1] / 2.0
    r2 = cx * cx + cy * cy - sol[2]
    if not (np.isfinite(r2) and r2 > 0):
        return None
    r = math.sqrt(r2)
    # the centre of a thigh's curvature lies below its surface; anything else is no dome
    if r > MAX_PROVISIONAL_RADIUS_MM or cy >= y.max():
        return None
    return float(cx), float(cy), r


def _surface_bins(x: FloatArray, y: FloatArray, prof_x: FloatArray, prof_y: FloatArray,
                  bin_mm: float) -> IntArray:
    """Bin index of each point along the surface, increasing with X, each bin ~``bin_mm`` long."""
    circle = _provisional_circle(prof_x, prof_y)
    if circle is None:
        return np.floor(x / bin_mm).astype(np.intp)
    cx, cy, r = circle
    # angle from +Y towards +X: 0 on top, ±90° at the sides, wraps only at the (unseen) bottom
    angle = np.arctan2(x - cx, y - cy)
    return np.floor(angle / (bin_mm / r)).astype(np.intp)


def _median_over_frames(bins: IntArray, frame: IntArray, x: FloatArray, y: FloatArray,
                        n_frames: int) -> tuple[FloatArray, FloatArray]:
    """Per bin: mean of its points in each frame, then the median over frames seeing it (≥ half)."""
    b0 = bins.min()
    n_bins = int(bins.max() - b0 + 1)
    key = frame * n_bins + (bins - b0)
    size = n_frames * n_bins
    count = np.bincount(key, minlength=size).reshape(n_frames, n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_x = np.bincount(key, weights=x, minlength=size).reshape(n_frames, n_bins) / count
        mean_y = np.bincount(key, weights=y, minlength=size).reshape(n_frames, n_bins) / count
    seen = count > 0
    keep = seen.sum(axis=0) * 2 >= n_frames
    if not keep.any():
        return np.empty(0), np.empty(0)
    if n_frames == 1:
        return mean_x[0, keep], mean_y[0, keep]
    mean_x[~seen] = np.nan
    mean_y[~seen] = np.nan
    return np.nanmedian(mean_x[:, keep], axis=0), np.nanmedian(mean_y[:, keep], axis=0)


def extract_surface(frames: Sequence[DepthImage], z_mm: float, *, band_mm: float = DEFAULT_BAND_MM,
                    bin_mm: float = DEFAULT_BIN_MM, min_points: int = DEFAULT_MIN_POINTS,
                    fine_bin_mm: float = FINE_BIN_MM, jump_mm: float = JUMP_MM, max_gap_mm: float = MAX_GAP_MM,
                    min_sagitta_mm: float = MIN_SAGITTA_MM, outlier_k: float = OUTLIER_K,
                    min_outlier_mm: float = MIN_OUTLIER_MM) -> SurfacePoints:
    """The thigh's surface at robot ``z_mm`` (mm) from one or more depth frames (module docstring).

    Returns points ordered along the surface by ascending X, one per ``bin_mm`` of surface,
    each the median over frames. Raises InputError for bad arguments or a Z outside the view,
    FitError when no thigh is seen at that Z or fewer than ``min_points`` points remain.
    """
    _check_args(frames, z_mm, band_mm, bin_mm, min_points)
    band = collect_band(frames, z_mm, band_mm)
    thigh, prof_x, prof_y = _select_thigh(band, z_mm, fine_bin_mm, jump_mm, max_gap_mm, min_sagitta_mm)
    x, y, frame = band.x_mm[thigh], band.y_mm[thigh], band.frame[thigh]
    outlier = _outliers(x, y, prof_x, prof_y, outlier_k, min_outlier_mm)
    x, y, frame = x[~outlier], y[~outlier], frame[~outlier]
    bins = _surface_bins(x, y, prof_x, prof_y, bin_mm)
    px, py = _median_over_frames(bins, frame, x, y, len(frames))
    order = np.argsort(px, kind="stable")
    px, py = px[order], py[order]
    if px.size < min_points:
        raise FitError(f"too few surface points at Z = {z_mm:g} mm: {px.size} (need at least {min_points}); "
                       f"the thigh is barely visible there")
    n_band = int(band.x_mm.size)
    n_thigh = int(np.count_nonzero(thigh))
    return SurfacePoints(z_mm=float(z_mm), band_mm=float(band_mm), bin_mm=float(bin_mm), x_mm=px, y_mm=py,
                         n_frames=len(frames), pixels_in_band=n_band, pixels_used=int(x.size),
                         pixels_not_thigh=n_band - n_thigh, pixels_outliers=int(np.count_nonzero(outlier)))
