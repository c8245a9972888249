"""Depth frames → the thigh's surface points in the robot's X-Y plane at one Z (paper §2.2.1, Fig. 8).

The pipeline, per call (all lengths mm, robot coordinates: X-Y the cross-section, Y up, Z along
the thigh):

1. **Back-projection** of every valid pixel (depth ≠ 0) through the pinhole model and the
   camera-to-robot transform, vectorised over the whole frame (:func:`back_project`).
2. **Band**: keep the points with ``|Z − z| ≤ band_mm``. A thigh is nearly a prism along Z, so
   the band's points all lie on (nearly) the same cross-section curve.
3. **Upper envelope and segmentation** (per frame): in fine X bins (``fine_bin_mm``) the upper
   envelope is the surface the camera sees first — taken as a high quantile of Y per bin
   (``ENVELOPE_QUANTILE``) rather than the maximum, so single spikes do not lead it. Adjacent
   bins whose envelope steps by more than ``jump_mm``, or that are separated by a gap wider
   than ``max_gap_mm``, belong to different objects (the thigh hides its own flanks, so the
   table or floor beside it appears only after a step and a gap). Of the runs that arch
   upwards (a parabola fitted to the run rises ≥ ``min_sagitta_mm`` above its chord — a flat
   table does not), the one with the most bins is the thigh. Points of the thigh's X range
   lying more than ``jump_mm`` below the envelope (a second surface seen through a gap) are
   dropped.
4. **Outliers** (per frame): residuals normal to a local reference profile (the per-bin
   median), with a robust scale (MAD); points beyond ``outlier_k`` robust sigmas (at least
   ``min_outlier_mm``) are dropped.
5. **Binning along the surface**: points are binned by polar angle about a provisional circle
   (an algebraic circle fit of each frame's profile, median over frames), with an angular step
   that makes each bin ``bin_mm`` long on the surface. Unlike X bins, this keeps bins short on
   the steep flanks, where an X bin would span a long, curved stretch whose mean lies inside
   the surface. The angle is that of the point where the pixel's *ray* meets the provisional
   circle, not that of the noisy point: depth noise moves a point along its ray, so binning by
   the point would sort the grazing flanks by their noise and pull them inwards (measured on
   the rig's frames: radius −0.24 mm, centre +0.27 mm high; by ray: −0.05 / +0.04 mm). The
   default 4 mm gives 35–50 points on the shipped phantoms (the paper extracted 29 and 32),
   with the flanks seen down to ~75° from the top. Each bin is the mean of its points per frame, then the median
   over frames; a bin is kept when at least half the frames saw it, so one frame in which the
   subject moved, or that shows no thigh at all, does not move the result.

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
ENVELOPE_QUANTILE = 0.75  # the envelope: a high quantile of Y per bin, not the max, so spikes do not lead it
MAD_TO_SIGMA = 1.4826       # MAD of a normal distribution × this = its sigma
MAX_PROVISIONAL_RADIUS_MM = 5000.0  # beyond this the profile is flat: bin in X instead of angle


@dataclass(frozen=True, eq=False)
class SurfacePoints:
    """The surface of the thigh at ``z_mm``: points ordered along it from −X to +X, robot mm.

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
class SurfaceParams:
    """The tuning of surface extraction (all mm); the defaults suit the Astra at 0.35–0.6 m."""

    fine_bin_mm: float = FINE_BIN_MM
    jump_mm: float = JUMP_MM
    max_gap_mm: float = MAX_GAP_MM
    min_sagitta_mm: float = MIN_SAGITTA_MM
    outlier_k: float = OUTLIER_K
    min_outlier_mm: float = MIN_OUTLIER_MM

    def __post_init__(self) -> None:
        for name in ("fine_bin_mm", "jump_mm", "min_outlier_mm", "outlier_k"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"surface parameter {name} must be positive, got {value}")
        for name in ("max_gap_mm", "min_sagitta_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"surface parameter {name} must be >= 0, got {value}")


@dataclass(frozen=True, eq=False)
class _BandPoints:
    """Band points (robot X, Y in mm) with the X-Y direction of the ray each was seen along."""

    x_mm: FloatArray
    y_mm: FloatArray
    ray_x: FloatArray
    ray_y: FloatArray

    def take(self, mask: npt.NDArray[np.bool_]) -> _BandPoints:
        return _BandPoints(self.x_mm[mask], self.y_mm[mask], self.ray_x[mask], self.ray_y[mask])


@dataclass(frozen=True, eq=False)
class _FrameSurface:
    """One frame's thigh points (after outliers) and its reference profile, robot mm."""

    points: _BandPoints
    origin_mm: tuple[float, float]   # the camera's X, Y: where the rays start
    profile_x_mm: FloatArray
    profile_y_mm: FloatArray
    n_band: int
    n_not_thigh: int
    n_outliers: int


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
    band = _band(frame, z_mm, band_mm)
    return band.x_mm, band.y_mm


def _band(frame: DepthImage, z_mm: float, band_mm: float) -> _BandPoints:
    rx, ry, rz = frame.camera.robot_rays()
    tx, ty, tz = frame.camera.position_mm
    d = frame.depth_mm.astype(np.float32)
    offset = d * rz
    offset -= np.float32(z_mm - tz)
    np.abs(offset, out=offset)
    # depth 0 gives offset |z - tz|; exclude it explicitly in case that is inside the band
    idx = np.flatnonzero((offset <= np.float32(band_mm)) & (frame.depth_mm != 0))
    dd = frame.depth_mm.ravel()[idx].astype(np.float64)
    ray_x = rx.ravel()[idx].astype(np.float64)
    ray_y = ry.ravel()[idx].astype(np.float64)
    return _BandPoints(tx + dd * ray_x, ty + dd * ray_y, ray_x, ray_y)


def view_z_range_mm(frame: DepthImage) -> tuple[float, float] | None:
    """The robot Z range (mm) the camera's view spans between the nearest and farthest depth it measured.

    None if the frame holds no data. Z is linear in depth along each ray and the rays' Z slope is
    linear across the image, so the extremes lie at the image corners at the extreme depths.
    """
    valid = frame.depth_mm[frame.depth_mm != 0]
    if valid.size == 0:
        return None
    _, _, rz = frame.camera.robot_rays()
    tz = frame.camera.position_mm[2]
    corners = np.array([rz[0, 0], rz[0, -1], rz[-1, 0], rz[-1, -1]], dtype=np.float64)
    depths = np.array([valid.min(), valid.max()], dtype=np.float64)
    z = tz + np.outer(depths, corners)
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


def _raise_empty_band(frames: Sequence[DepthImage], z_mm: float, band_mm: float) -> None:
    ranges = [r for r in (view_z_range_mm(f) for f in frames) if r is not None]
    if not ranges:
        raise FitError("the depth frames hold no data at all (every pixel is 0): is the camera covered?")
    lo = min(r[0] for r in ranges)
    hi = max(r[1] for r in ranges)
    if z_mm + band_mm < lo or z_mm - band_mm > hi:
        raise InputError(f"Z = {z_mm:g} mm is outside the camera's view: at the depths it measures, it sees "
                         f"Z {lo:.0f} to {hi:.0f} mm")
    raise FitError(f"no depth data within ±{band_mm:g} mm of Z = {z_mm:g} mm (in the camera's view, "
                   f"Z {lo:.0f} to {hi:.0f} mm, but nothing there): is the thigh in place?")


@dataclass(frozen=True)
class _Bins:
    """Points grouped by bin: ``order`` sorts the points by (bin, Y); groups are contiguous."""

    order: IntArray
    ids: IntArray      # the bin id of each group
    starts: IntArray   # start of each group in ``order``
    counts: IntArray

    def quantile_index(self, q: float) -> IntArray:
        """Index (into the sorted order) of each group's ``q`` quantile of Y (lower of ties)."""
        return np.asarray(self.starts + np.floor(q * (self.counts - 1)).astype(np.intp))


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


def _select_thigh(x: FloatArray, y: FloatArray, z_mm: float, p: SurfaceParams
                  ) -> tuple[npt.NDArray[np.bool_], FloatArray, FloatArray]:
    """Mask of the band points on the thigh, and the thigh's reference profile (bin centre X, median Y)."""
    x0 = x.min()
    bin_of = np.floor((x - x0) / p.fine_bin_mm).astype(np.intp)
    groups = _group(bin_of, y)
    y_sorted = y[groups.order]
    env = y_sorted[groups.quantile_index(ENVELOPE_QUANTILE)]
    max_gap_bins = max(0, round(p.max_gap_mm / p.fine_bin_mm))
    centres = x0 + (groups.ids + 0.5) * p.fine_bin_mm
    best: tuple[int, int] | None = None
    for a, b in _runs(groups.ids, env, max_gap_bins, p.jump_mm):
        if _sagitta_mm(centres[a:b], env[a:b]) < p.min_sagitta_mm:
            continue
        if best is None or (b - a) > (best[1] - best[0]):
            best = (a, b)
    if best is None:
        raise FitError(f"no thigh seen at Z = {z_mm:g} mm: {x.size} depth points there, but none form a "
                       f"surface arching up by {p.min_sagitta_mm:g} mm or more (only a flat or broken surface)")
    a, b = best
    # per point: in one of the run's bins, and not far below that bin's envelope
    in_run = np.zeros(groups.ids.size, dtype=bool)
    in_run[a:b] = True
    point_group = np.repeat(np.arange(groups.ids.size), groups.counts)
    sorted_mask = in_run[point_group] & (y_sorted >= env[point_group] - p.jump_mm)
    mask = np.empty_like(sorted_mask)
    mask[groups.order] = sorted_mask
    # reference profile: per-bin median Y of the kept points
    kept = _group(bin_of[mask], y[mask])
    ys = y[mask][kept.order]
    median = 0.5 * (ys[kept.quantile_index(0.5)] + ys[kept.starts + kept.counts // 2])
    return mask, x0 + (kept.ids + 0.5) * p.fine_bin_mm, median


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


def _frame_surface(band: _BandPoints, origin_mm: tuple[float, float], z_mm: float,
                   p: SurfaceParams) -> _FrameSurface:
    """One frame's band points → its thigh points without outliers, and its reference profile."""
    x, y = band.x_mm, band.y_mm
    thigh, prof_x, prof_y = _select_thigh(x, y, z_mm, p)
    kept = band.take(thigh)
    outlier = _outliers(kept.x_mm, kept.y_mm, prof_x, prof_y, p.outlier_k, p.min_outlier_mm)
    return _FrameSurface(points=kept.take(~outlier), origin_mm=origin_mm, profile_x_mm=prof_x,
                         profile_y_mm=prof_y, n_band=int(x.size), n_not_thigh=int(x.size - kept.x_mm.size),
                         n_outliers=int(np.count_nonzero(outlier)))


def _provisional_circle(x: FloatArray, y: FloatArray) -> tuple[float, float, float] | None:
    """Algebraic (Kåsa) circle through a profile: centre X, Y and radius (mm), or None if flat."""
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


def _binning_circle(surfaces: Sequence[_FrameSurface]) -> tuple[float, float, float] | None:
    """The median over frames of each frame's provisional circle (robust to one odd frame)."""
    circles = [c for c in (_provisional_circle(s.profile_x_mm, s.profile_y_mm) for s in surfaces)
               if c is not None]
    if not circles:
        return None
    cx, cy, r = np.median(np.array(circles), axis=0)
    return float(cx), float(cy), float(r)


def _surface_bins(points: _BandPoints, origin_mm: tuple[float, float],
                  circle: tuple[float, float, float] | None, bin_mm: float) -> IntArray:
    """Bin index of each point along the surface, increasing with X, each bin ~``bin_mm`` long.

    A point is binned by where its *ray* meets the provisional circle, not by where its noisy
    depth put it: depth noise moves a point along its ray, so binning by the point itself would
    sort the points by their noise where the rays graze the flanks (the farther, deeper points
    landing in the outer bins) and pull the flanks inwards. Binning by the ray keeps each bin's
    mean unbiased. Rays that pass beside the circle use their closest approach to its centre.
    """
    if circle is None:
        return np.floor(points.x_mm / bin_mm).astype(np.intp)
    cx, cy, r = circle
    ox, oy = origin_mm[0] - cx, origin_mm[1] - cy
    dx, dy = points.ray_x, points.ray_y
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy                      # half the linear coefficient
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / a, -b / a)
    hx, hy = ox + t * dx, oy + t * dy
    # angle from +Y towards +X: 0 on top, ±90° at the sides, wraps only at the (unseen) bottom
    angle = np.arctan2(hx, hy)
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
                    params: SurfaceParams | None = None) -> SurfacePoints:
    """The thigh's surface at robot ``z_mm`` (mm) from one or more depth frames (module docstring).

    Returns points ordered along the surface from −X to +X (by angle about the thigh's centre,
    which stays in surface order even past the equator of a thigh seen obliquely), one per
    ``bin_mm`` of surface, each the median over frames. Raises InputError for bad arguments or a Z outside the view,
    FitError when no thigh is seen at that Z or fewer than ``min_points`` points remain.
    """
    _check_args(frames, z_mm, band_mm, bin_mm, min_points)
    p = SurfaceParams() if params is None else params
    surfaces: list[tuple[int, _FrameSurface]] = []
    first_error: FitError | None = None
    n_band = n_rejected = 0
    for i, frame in enumerate(frames):
        band = _band(frame, z_mm, band_mm)
        n_band += band.x_mm.size
        if band.x_mm.size == 0:
            continue
        origin = frame.camera.position_mm
        try:
            surfaces.append((i, _frame_surface(band, (origin[0], origin[1]), z_mm, p)))
        except FitError as exc:  # this frame shows no thigh; the others may (median over frames)
            first_error = first_error or exc
            n_rejected += band.x_mm.size
    if n_band == 0:
        _raise_empty_band(frames, z_mm, band_mm)
    if not surfaces:
        assert first_error is not None
        raise first_error
    circle = _binning_circle([s for _, s in surfaces])
    bins = np.concatenate([_surface_bins(s.points, s.origin_mm, circle, bin_mm) for _, s in surfaces])
    x = np.concatenate([s.points.x_mm for _, s in surfaces])
    y = np.concatenate([s.points.y_mm for _, s in surfaces])
    frame_of = np.concatenate([np.full(s.points.x_mm.size, i, dtype=np.intp) for i, s in surfaces])
    px, py = _median_over_frames(bins, frame_of, x, y, len(frames))
    # bins come out in increasing angle (or X): that is the order along the surface
    if px.size < min_points:
        raise FitError(f"too few surface points at Z = {z_mm:g} mm: {px.size} (need at least {min_points}); "
                       f"the thigh is barely visible there")
    return SurfacePoints(z_mm=float(z_mm), band_mm=float(band_mm), bin_mm=float(bin_mm), x_mm=px, y_mm=py,
                         n_frames=len(frames), pixels_in_band=int(n_band), pixels_used=int(x.size),
                         pixels_not_thigh=n_rejected + sum(s.n_not_thigh for _, s in surfaces),
                         pixels_outliers=sum(s.n_outliers for _, s in surfaces))
