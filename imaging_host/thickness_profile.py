"""Building blocks of the thickness detector: lateral band profiles, ridge candidates, tracking, edges.

Everything here works on one frame's *band matrix*: the central part of the image averaged laterally in
bands (rows × bands, float32, axially smoothed). Levels are plain gray levels of that matrix; the caller
turns them into decisions relative to the image's own statistics (``Levels``), never to constants.

Speed (a frame must take a few ms of CPU): the per-band numpy work is done for whole matrices at once
where it can be — the window maxima and peak rises that tracking looks up (:class:`Peaks`,
:class:`WindowPeaks`), integer sums for the band means — and always with the very same floating-point
operations as the straightforward code, so that results do not change by a bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter1d
from scipy.signal import find_peaks

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Bands:
    """The central part of a frame averaged in lateral bands."""

    values: F32                 # rows × bands, smoothed axially
    x_mm: F64                   # band centres, mm from the centre line
    centre: int                 # index of the band on the centre line
    first_col: int              # image columns [first_col, last_col) were used
    last_col: int
    coupled_fraction: float     # of the used image lines that carry echo
    # Bands taken from a wider band matrix of the same frame (make_band_pair) keep it and the index of their
    # first band in it: the tracking maps are then computed once, on the wider matrix, for both.
    outer: Bands | None = field(default=None, compare=False, repr=False)
    outer_band: int = field(default=0, compare=False, repr=False)
    _peaks: dict[tuple[int, int], Peaks] = field(default_factory=dict, compare=False, repr=False)
    _windows: dict[int, WindowPeaks] = field(default_factory=dict, compare=False, repr=False)

    def maps_source(self) -> tuple[Bands, int]:
        """The band matrix whose tracking maps these bands use, and the index of their first band in it."""
        return (self, 0) if self.outer is None else (self.outer, self.outer_band)

    def peaks(self, gap_rows: int, context_rows: int) -> Peaks:
        """:func:`band_peaks` of ``values`` (computed once per window sizes, rows)."""
        key = (gap_rows, context_rows)
        if key not in self._peaks:
            self._peaks[key] = band_peaks(self.values, gap_rows, context_rows)
        return self._peaks[key]

    def window_peaks(self, half: int) -> WindowPeaks:
        """The :class:`WindowPeaks` of ``values`` for windows of ±``half`` rows (one per half-height)."""
        if half not in self._windows:
            self._windows[half] = WindowPeaks(self.values, half)
        return self._windows[half]


@dataclass(frozen=True)
class Levels:
    """The frame's own gray-level statistics (of the band matrix), the yardstick of every threshold."""

    floor: float    # a low percentile: shadow / noise / anechoic level
    high: float     # a high percentile: the bright echoes
    span: float     # high − floor, ≥ 1


@dataclass(frozen=True)
class Ridge:
    """A bright ridge of the central profile (row index, gray levels)."""

    row: int
    peak: float
    above: float    # mean level in a window just above (shallower), NaN at the top
    below: float    # mean level in a window just below (deeper), NaN at the bottom


@dataclass(frozen=True)
class Track:
    """A ridge followed across the bands (depths mm from the face)."""

    depth_mm: float          # fitted peak depth at the centre line
    fraction: float          # of all bands where it was found
    near_fraction: float     # of the bands within the fit width kept by the fit
    rms_mm: float            # fit residual of the kept bands
    rise: float              # median rise of the ridge over its surroundings (gray levels)


def make_bands(img: npt.NDArray[np.uint8], dz: float, dx: float, *, central_fraction: float,
               max_half_width_mm: float, band_width_mm: float, smooth_sigma_mm: float,
               echo_floor: float) -> Bands:
    """Average the central columns of ``img`` in bands ``band_width_mm`` wide (the middle one centred on the
    centre line, column ``(n − 1)/2``), over at most ±``max_half_width_mm`` and ``central_fraction`` of the
    width, and smooth each band axially (σ ``smooth_sigma_mm``). ``echo_floor``: gray level a line must
    exceed on average to count as coupled."""
    layout = _BandLayout.of(img.shape[1], dx, central_fraction, max_half_width_mm, band_width_mm)
    line_means, echo_ref = _line_levels(img)
    return _bands(layout, _band_values(img, layout, dz, smooth_sigma_mm), line_means, echo_ref, echo_floor, dx)


def make_band_pair(img: npt.NDArray[np.uint8], dz: float, dx: float, *, central_fraction: float,
                   max_half_width_mm: float, wide_fraction: float, wide_half_width_mm: float,
                   band_width_mm: float, smooth_sigma_mm: float, echo_floor: float) -> tuple[Bands, Bands]:
    """:func:`make_bands` over (``central_fraction``, ``max_half_width_mm``) and over the wider
    (``wide_fraction``, ``wide_half_width_mm``) with the same band width and smoothing: (central, wide).
    Both lie on the same grid of bands, so the central ones are taken from the wide ones — the same numbers,
    each band being averaged and smoothed on its own — and share their tracking maps."""
    n_cols = img.shape[1]
    inner = _BandLayout.of(n_cols, dx, central_fraction, max_half_width_mm, band_width_mm)
    outer = _BandLayout.of(n_cols, dx, wide_fraction, wide_half_width_mm, band_width_mm)
    line_means, echo_ref = _line_levels(img)
    wide_vals = _band_values(img, outer, dz, smooth_sigma_mm)
    wide = _bands(outer, wide_vals, line_means, echo_ref, echo_floor, dx)
    offset, rest = divmod(inner.first_col - outer.first_col, outer.width)
    if inner.width != outer.width or rest or offset < 0 or offset + inner.n_bands > outer.n_bands:
        # not on the wide grid (an image edge clipped one of them): computed on its own
        vals = _band_values(img, inner, dz, smooth_sigma_mm)
        return _bands(inner, vals, line_means, echo_ref, echo_floor, dx), wide
    vals = np.ascontiguousarray(wide_vals[:, offset:offset + inner.n_bands])
    return _bands(inner, vals, line_means, echo_ref, echo_floor, dx, outer=wide, outer_band=offset), wide


@dataclass(frozen=True)
class _BandLayout:
    """Which image columns the bands average: ``n_bands`` bands of ``width`` columns from ``first_col``."""

    n_cols: int         # of the image
    width: int
    first_col: int
    n_bands: int

    @property
    def last_col(self) -> int:
        """One past the last column used."""
        return self.first_col + self.n_bands * self.width

    @staticmethod
    def of(n_cols: int, dx: float, central_fraction: float, max_half_width_mm: float,
           band_width_mm: float) -> _BandLayout:
        """The layout of :func:`make_bands` (the middle band centred on column (n − 1)/2; ``dx`` mm)."""
        centre_col = (n_cols - 1) / 2.0
        width = max(1, round(band_width_mm / dx))
        if width % 2 != n_cols % 2:
            width += 1
        width = min(width, n_cols)
        half_span = min(0.5 * central_fraction * n_cols, max_half_width_mm / dx)
        n_side = max(0, math.floor((half_span - 0.5 * width) / width))
        first_col = round(centre_col - (width - 1) / 2.0) - n_side * width
        first_col = max(0, first_col)
        n_bands = max(1, min(2 * n_side + 1, (n_cols - first_col) // width))
        return _BandLayout(n_cols, width, first_col, n_bands)


def _line_levels(img: npt.NDArray[np.uint8]) -> tuple[F64, float]:
    """The mean gray level of every image line, and their 90th percentile (the echo reference)."""
    # an exact integer sum divided in float64: the same values as ``img.mean(axis=0)``, faster
    line_means = _sums(img, axis=0) / img.shape[0]
    return line_means, float(percentile(line_means, 90))


def _band_values(img: npt.NDArray[np.uint8], layout: _BandLayout, dz: float, smooth_sigma_mm: float) -> F32:
    """The band matrix: each band's columns averaged, then smoothed axially (σ ``smooth_sigma_mm``)."""
    region = img[:, layout.first_col:layout.last_col]
    w = layout.width
    # Exact integer sums (column k of each band added at once), divided in float64 and rounded to float32
    # as numpy's float32 mean does: the same values as
    # ``region.astype(np.float32).reshape(rows, bands, width).mean(axis=2)``, several times faster.
    sums: npt.NDArray[np.integer[Any]] = region[:, 0::w].astype(np.uint16 if w <= 257 else np.int32)
    for k in range(1, w):  # (uint16: 257 · 255 < 2**16)
        sums += region[:, k::w]
    means: F64 = sums / w
    smoothed: F32 = gaussian_filter1d(means.astype(np.float32), sigma=max(smooth_sigma_mm / dz, 0.5), axis=0,
                                      mode="nearest")
    return smoothed.astype(np.float32)


def _bands(layout: _BandLayout, vals: F32, line_means: F64, echo_ref: float, echo_floor: float, dx: float,
           outer: Bands | None = None, outer_band: int = 0) -> Bands:
    """Assemble :class:`Bands`: band positions (mm) and the coupled fraction of the lines used."""
    # a line carries echo when it is clearly above the darkest lines of the frame and above the noise
    used = line_means[layout.first_col:layout.last_col].astype(np.float32)
    coupled = np.count_nonzero(used > max(echo_floor, 0.25 * echo_ref)) / used.size  # = np.mean of the test
    centre_col = (layout.n_cols - 1) / 2.0
    x_mm = np.asarray((layout.first_col + layout.width * np.arange(layout.n_bands) + (layout.width - 1) / 2.0
                       - centre_col) * dx, dtype=np.float64)
    centre = int(np.argmin(np.abs(x_mm)))
    return Bands(values=vals, x_mm=x_mm, centre=centre, first_col=layout.first_col, last_col=layout.last_col,
                 coupled_fraction=coupled, outer=outer, outer_band=outer_band)


def row_means_f32(img: npt.NDArray[np.uint8]) -> F32:
    """The mean of each row of a uint8 image as float32: the same values as
    ``img.astype(np.float32).mean(axis=1)`` (an exact integer sum, divided in float64 and rounded)."""
    means: F64 = _sums(img, axis=1) / img.shape[1]
    return means.astype(np.float32)


def _sums(img: npt.NDArray[np.uint8], axis: int) -> npt.NDArray[np.int32]:
    """Exact sums of a uint8 image along ``axis`` (0: per column, 1: per row), as int32."""
    out = cv2.reduce(np.ascontiguousarray(img), axis, cv2.REDUCE_SUM, dtype=cv2.CV_32S)
    return np.asarray(out, dtype=np.int32).ravel()


def levels_of(values: F32) -> Levels:
    """Floor (2nd percentile) and high (99th percentile) of a band matrix, gray levels."""
    lo, hi = percentiles(values, (2.0, 99.0))
    return Levels(floor=float(lo), high=float(hi), span=max(1.0, float(hi - lo)))


def percentile(values: F32 | F64, q: float) -> np.floating[Any]:
    """``np.percentile(values, q)`` of finite values for a number ``q`` (0–100), bit for bit and of the same
    type (the array's precision), without its overhead (several times its cost on small arrays)."""
    return _percentiles(values, (q,), weak=True)[0]


def percentiles(values: F32 | F64, qs: tuple[float, ...]) -> list[np.floating[Any]]:
    """``np.percentile(values, qs)`` of finite values for a tuple ``qs`` (0–100), bit for bit (float64)."""
    return _percentiles(values, qs, weak=False)


def _percentiles(values: F32 | F64, qs: tuple[float, ...], weak: bool) -> list[np.floating[Any]]:
    """Numpy's "linear" percentile: the order statistics on either side of the virtual index (n − 1)·q/100,
    interpolated with numpy's ``_lerp`` arithmetic. ``weak``: ``q`` was a Python number (the fraction is a
    Python float and the result keeps the array's precision), else a sequence (a float64 fraction)."""
    flat = values.ravel()
    n = flat.size
    picks: list[tuple[int, int, float | np.float64]] = []
    for q in qs:
        virtual = (n - 1) * (np.float64(q) / 100)
        below = np.floor(virtual)
        if virtual >= n - 1:
            k_lo = k_hi = n - 1
        elif virtual < 0:
            k_lo = k_hi = 0
        else:
            k_lo, k_hi = int(below), int(below) + 1
        gamma = virtual - below
        picks.append((k_lo, k_hi, float(gamma) if weak else gamma))
    part = np.partition(flat, sorted({k for k_lo, k_hi, _ in picks for k in (k_lo, k_hi)}))
    out = []
    for k_lo, k_hi, t in picks:
        a, b = part[k_lo], part[k_hi]
        diff = b - a
        out.append(b - diff * (1 - t) if t >= 0.5 else a + diff * t)
    return out


def window_median(profile: F32, lo: int, hi: int) -> float:
    """Median of ``profile[lo:hi]`` (clipped to the profile; finite gray levels), NaN when empty."""
    lo, hi = max(0, lo), min(len(profile), hi)
    return median(profile[lo:hi]) if hi > lo else float("nan")


def median(values: F32 | F64) -> float:
    """``np.median`` of a non-empty 1-D array of finite values, bit for bit (the middle value, or the mean
    of the two middle ones in the array's own precision), without its overhead (a third of the cost)."""
    n = len(values)
    h = n // 2
    if n % 2:
        return float(np.partition(values, h)[h])
    part = np.partition(values, (h - 1, h))
    return float((part[h - 1] + part[h]) / 2)


def candidates(profile: F32, dz: float, prominence: float, gap_mm: float, context_mm: float) -> list[Ridge]:
    """Bright ridges of ``profile`` with at least ``prominence`` (gray levels), ≥ 0.3 mm apart, with the
    mean levels of ``context_mm`` windows just above and below them (``gap_mm`` kept out)."""
    rows, _ = find_peaks(profile, prominence=prominence, distance=max(1, round(0.3 / dz)))
    gap, ctx = round(gap_mm / dz), max(2, round(context_mm / dz))
    n = len(profile)
    csum = np.empty(n + 1)   # csum[i] = sum of profile[:i]
    csum[0] = 0.0
    np.cumsum(profile, dtype=np.float64, out=csum[1:])
    a_lo, a_hi = _clip_rows(rows - gap - ctx, n), _clip_rows(rows - gap, n)
    b_lo, b_hi = _clip_rows(rows + gap + 1, n), _clip_rows(rows + gap + 1 + ctx, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        above = np.where(a_hi > a_lo, (csum[a_hi] - csum[a_lo]) / (a_hi - a_lo), np.nan)
        below = np.where(b_hi > b_lo, (csum[b_hi] - csum[b_lo]) / (b_hi - b_lo), np.nan)
    # tolist(): Python ints and floats at once (the same values as int() / float() of each element)
    return [Ridge(row=r, peak=v, above=a, below=b) for r, v, a, b in
            zip(rows.tolist(), profile[rows].tolist(), above.tolist(), below.tolist(), strict=True)]


@dataclass(frozen=True)
class Followed:
    """Ridges followed across the bands: per ridge (axis 0) and band (axis 1) the sub-sample peak row
    (NaN where not found) and its rise over the mean of the levels beside it (gray levels)."""

    rows: F64
    rises: F64


def follow(bands: Bands, seed_rows: list[int], dz: float, *, step_mm: float, gap_mm: float, context_mm: float,
           min_rise: float, half_width_mm: float = math.inf) -> Followed:
    """Follow each ridge seeded at ``seed_rows`` of the centre band outward, band by band, all ridges at
    once: in each band the maximum within ±``step_mm`` of the depth extrapolated from the last two bands
    counts when it is inside the window and rises ≥ ``min_rise`` over the mean of the ``context_mm``
    windows beside it (``gap_mm`` kept out); only bands within ±``half_width_mm`` (others stay NaN)."""
    n_rows, n_bands = bands.values.shape
    k = len(seed_rows)
    rows = np.full((k, n_bands), np.nan)
    rises = np.full((k, n_bands), np.nan)
    if k == 0:
        return Followed(rows, rises)
    centre = bands.centre
    sides = [_side_bands(bands, -1, half_width_mm), _side_bands(bands, 1, half_width_mm)]
    if k <= _FEW_RIDGES:
        _follow_few(bands, seed_rows, sides, rows, rises, dz, step_mm=step_mm, gap_mm=gap_mm,
                    context_mm=context_mm, min_rise=min_rise)
        return Followed(rows, rises)
    # What a window finds is the same whichever ridge looks there: the maximum of every window and the rise
    # of every peak are found for the whole band matrix at once (and shared by the passes over it), so that
    # following is a look-up per band. (The per-band numpy work on a handful of ridges was the main cost.)
    # Band indices of the maps are those of the matrix they belong to: ours + band0.
    src, band0 = bands.maps_source()
    peaks = src.peaks(round(gap_mm / dz), max(2, round(context_mm / dz)))
    lo_band, hi_band = (sides[0][-1] if sides[0] else centre), (sides[1][-1] if sides[1] else centre)
    cells = src.window_peaks(max(1, round(step_mm / dz))).covering(band0 + lo_band, band0 + hi_band + 1)

    # the peaks that count (rising enough; False for NaN), the others NaN: one look-up less per step
    counts = peaks.rises >= min_rise
    peak_rows = np.where(counts, peaks.rows, np.nan)
    peak_rises = np.where(counts, peaks.rises, np.nan)

    def look_up(centres: F64, band: int | npt.NDArray[np.intp]) -> tuple[F64, F64]:
        # The window centred on each centre, rounded to the nearest row; NaN or outside the frame: row −1 or
        # n_rows, both the row of "no window".
        cell = cells[np.fmin(np.fmax(np.rint(centres), -1.0), n_rows).astype(np.intp), band]
        return peak_rows[cell], peak_rises[cell]

    rows[:, centre], rises[:, centre] = look_up(np.asarray(seed_rows, dtype=np.float64), band0 + centre)
    # Both sides at once: track j follows ridge j to the left, track k + j to the right.
    n_steps = max(len(b) for b in sides)
    band_of = np.full((n_steps, 2 * k), cells.shape[1] - 1, dtype=np.intp)  # last column: no band, nothing
    for side, b in enumerate(sides):
        band_of[:len(b), side * k:(side + 1) * k] = band0 + np.asarray(b, dtype=np.intp)[:, None]
    got_rows = np.empty((n_steps, 2 * k))
    got_rises = np.empty((n_steps, 2 * k))
    prev = np.concatenate([rows[:, centre], rows[:, centre]])
    prev2 = np.full(2 * k, np.nan)
    for s in range(n_steps):
        predicted = np.where(np.isnan(prev2), prev, 2.0 * prev - prev2)
        found, got_rises[s] = look_up(predicted, band_of[s])
        got_rows[s] = found
        lost = np.isnan(found)
        prev2 = np.where(lost, prev2, prev)
        prev = np.where(lost, prev, found)
    for side, b in enumerate(sides):
        rows[:, b] = got_rows[:len(b), side * k:(side + 1) * k].T
        rises[:, b] = got_rises[:len(b), side * k:(side + 1) * k].T
    return Followed(rows, rises)


_FEW_RIDGES = 2
"""Up to this many ridges are followed one by one in plain Python (:func:`_follow_few`): the whole-matrix
maps and numpy's per-call cost would outweigh the few windows looked at (the femur is one ridge)."""


def _follow_few(bands: Bands, seed_rows: list[int], sides: list[list[int]], rows: F64, rises: F64, dz: float, *,
                step_mm: float, gap_mm: float, context_mm: float, min_rise: float) -> None:
    """:func:`follow` for a few ridges, window by window: the same windows, maxima (first one, as
    ``np.argmax``), rounding (half to even, as ``np.rint``) and float64 arithmetic, so the same results,
    written into ``rows`` and ``rises`` (ridges × bands, NaN where not found)."""
    src, band0 = bands.maps_source()
    peaks = src.peaks(round(gap_mm / dz), max(2, round(context_mm / dz)))
    vals = src.values
    n_rows, n_src = vals.shape
    half = max(1, round(step_mm / dz))

    def look_up(centre: float, band: int) -> tuple[float, float]:
        if not math.isfinite(centre):
            return math.nan, math.nan
        c = round(centre)
        if c - half < 0 or c + half >= n_rows:   # the window must lie inside the frame
            return math.nan, math.nan
        j = int(np.argmax(vals[c - half:c + half + 1, band0 + band]))
        if not 0 < j < 2 * half:                  # a maximum on the window's edge does not count
            return math.nan, math.nan
        cell = (c - half + j) * n_src + band0 + band
        rise = peaks.rises.item(cell)
        return (peaks.rows.item(cell), rise) if rise >= min_rise else (math.nan, math.nan)

    for i, seed in enumerate(seed_rows):
        rows[i, bands.centre], rises[i, bands.centre] = look_up(float(seed), bands.centre)
        for side in sides:
            prev, prev2 = float(rows[i, bands.centre]), math.nan
            for b in side:
                row, rise = look_up(prev if math.isnan(prev2) else 2.0 * prev - prev2, b)
                rows[i, b], rises[i, b] = row, rise
                if not math.isnan(row):
                    prev, prev2 = row, prev


def _side_bands(bands: Bands, direction: int, half_width_mm: float) -> list[int]:
    """The bands beside the centre band going ``direction`` (−1 or 1), in order, up to the first one beyond
    ±``half_width_mm``."""
    out = []
    b = bands.centre + direction
    while 0 <= b < len(bands.x_mm) and abs(bands.x_mm[b]) <= half_width_mm:
        out.append(b)
        b += direction
    return out


@dataclass(frozen=True)
class Peaks:
    """The local peaks of each band of a band matrix — samples above the one before and not below the one
    after, the only samples where a tracking window's first maximum can lie inside the window — flat in the
    matrix's row-major order, with one entry more (index ``none``) for "no peak". NaN but at the peaks."""

    rows: F64      # sub-sample row of the peak (parabola through three samples)
    rises: F64     # rise over the mean of the levels beside it (gray levels)

    @property
    def none(self) -> int:
        """The index of the NaN entry that stands for "no peak"."""
        return len(self.rows) - 1


def band_peaks(vals: F32, gap_rows: int, context_rows: int) -> Peaks:
    """:class:`Peaks` of band matrix ``vals``: the rise over the mean of the windows of ``context_rows`` just
    above and below the peak, ``gap_rows`` kept out (a window cut off by the edge of the frame is replaced
    by the other one)."""
    n_rows, n_bands = vals.shape
    rows_out = np.full(n_rows * n_bands + 1, np.nan)
    rises_out = np.full(n_rows * n_bands + 1, np.nan)
    if n_rows < 3:
        return Peaks(rows_out, rises_out)
    inner = vals[1:-1]
    flat = np.flatnonzero((vals[:-2] < inner) & (inner >= vals[2:])) + n_bands  # inner starts at row 1
    rows = flat // n_bands
    # Cumulative sums with their first and last rows repeated ``pad`` times, so that a window clipped to the
    # frame needs no clipping of indices: csum[pad + i] (row-major, flat) sums the rows [0, clip(i, 0, n)).
    pad = gap_rows + context_rows + 1
    csum_2d = np.zeros((n_rows + 1 + 2 * pad, n_bands))
    np.cumsum(vals, axis=0, dtype=np.float64, out=csum_2d[pad + 1:pad + 1 + n_rows])
    csum_2d[pad + 1 + n_rows:] = csum_2d[pad + n_rows]
    csum = csum_2d.ravel()
    at = flat + pad * n_bands  # the peak's row in csum; ± k · n_bands: k rows away

    def window_sum(start: int, stop: int) -> F64:  # per peak, the sum of rows [r + start, r + stop) (clipped)
        out: F64 = csum[at + stop * n_bands] - csum[at + start * n_bands]
        return out

    n_above = np.minimum(np.maximum(rows - gap_rows, 0), context_rows)            # rows in the window above
    n_below = np.minimum(np.maximum(n_rows - 1 - gap_rows - rows, 0), context_rows)  # and below
    above = window_sum(-gap_rows - context_rows, -gap_rows) / np.maximum(n_above, 1)
    below = window_sum(gap_rows + 1, gap_rows + 1 + context_rows) / np.maximum(n_below, 1)
    below = np.where(n_below > 0, below, above)
    above = np.where(n_above > 0, above, below)
    flat_vals = vals.ravel()
    peak = flat_vals[flat].astype(np.float64)
    rises_out[flat] = peak - 0.5 * (above + below)
    lo_v = flat_vals[flat - n_bands].astype(np.float64)
    hi_v = flat_vals[flat + n_bands].astype(np.float64)
    den = lo_v - 2.0 * peak + hi_v
    concave = den < 0.0
    rows_out[flat] = rows + np.where(concave, 0.5 * (lo_v - hi_v) / np.where(concave, den, -1.0), 0.0)
    return Peaks(rows_out, rises_out)


class WindowPeaks:
    """Per (row, band) of a band matrix: the flat index (as in :class:`Peaks`) of the first maximum of the
    window of ±``half`` ≥ 1 rows centred there when it lies inside the window, else the index of "no peak"
    (also for windows cut off by the frame's edge). One more row and column of "no peak" stand for "no
    window" (centre outside the frame) and "no band". Filled in band by band as the tracking passes ask
    (the femur is followed over a few bands near the centre line only)."""

    def __init__(self, vals: F32, half: int) -> None:
        n_rows, n_bands = vals.shape
        self._vals, self._half = vals, half
        self._cells = np.full((n_rows + 1, n_bands + 1), n_rows * n_bands, dtype=np.intp)
        self._done = np.zeros(n_bands, dtype=bool)

    def covering(self, lo: int, hi: int) -> npt.NDArray[np.intp]:
        """The map, filled in at least for bands [lo, hi)."""
        todo = np.flatnonzero(~self._done[lo:hi])
        if todo.size:
            a, b = lo + int(todo[0]), lo + int(todo[-1]) + 1
            self._fill(a, b)
            self._done[a:b] = True
        return self._cells

    def _fill(self, a: int, b: int) -> None:
        vals, half = self._vals, self._half
        n_rows, n_bands = vals.shape
        width = 2 * half + 1
        if n_rows < width:
            return
        j = _first_argmax(np.ascontiguousarray(vals[:, a:b]), width)  # contiguous: twice as fast
        flat = (np.arange(n_rows - width + 1)[:, None] + j) * n_bands + np.arange(a, b)[None, :]
        self._cells[half:n_rows - half, a:b] = np.where((j > 0) & (j < width - 1), flat, n_rows * n_bands)


def _first_argmax(vals: F32, width: int) -> npt.NDArray[np.int16]:
    """Per band, the index of the first maximum in each window of ``width`` rows (windows starting at rows
    0 … n − width), as ``np.argmax`` over each window gives it — without building the windows (a strided
    argmax is several times slower). The first maximum's index is the count of leading samples below it."""
    n_win = vals.shape[0] - width + 1
    top = vals[:n_win]
    for o in range(1, width):
        top = np.maximum(top, vals[o:o + n_win])
    j = np.zeros(top.shape, dtype=np.int16)  # a narrow type: the sums below are the main cost
    leading = np.ones(top.shape, dtype=bool)
    for o in range(width - 1):
        leading &= vals[o:o + n_win] < top
        j += leading
    return j


def _clip_rows(idx: npt.NDArray[np.intp], n_rows: int) -> npt.NDArray[np.intp]:
    """``idx`` clipped to [0, n_rows] (``np.minimum``/``np.maximum``: ``np.clip`` costs more on small arrays)."""
    return np.minimum(np.maximum(idx, 0), n_rows)


def fit_track(bands: Bands, rows: F64, rises: F64, dz: float, *, min_rise: float, outlier_mm: float,
              fit_half_width_mm: float, min_fraction: float = 0.0) -> Track | None:
    """One followed ridge (its row of :class:`Followed`): bands where it rose ≥ ``min_rise`` count; the peak
    depth at the centre line comes from a fit (quadratic with ≥ 5 bands, else linear) of the bands within
    ±``fit_half_width_mm``, outliers beyond ``outlier_mm`` dropped. None when fewer than 3 bands hold, or
    when it was found in fewer than ``min_fraction`` of all bands."""
    n_bands = len(rows)
    valid = ~np.isnan(rows)
    found = valid & (rises >= min_rise)  # False where NaN
    fraction_found = np.count_nonzero(found) / n_bands
    if fraction_found < min_fraction:
        return None
    near = np.abs(bands.x_mm) <= fit_half_width_mm
    ok = found & near
    x, depth = bands.x_mm, np.where(valid, rows, 0.0) * dz
    coef = np.zeros(1)
    fitted = np.zeros_like(x)
    for _ in range(4):
        n_ok = np.count_nonzero(ok)
        if n_ok < 3:
            return None
        coef = _polyfit(x[ok], depth[ok], 2 if n_ok >= 5 else 1)
        fitted = _polyval(coef, x)
        keep = ok & (np.abs(fitted - depth) <= outlier_mm)
        if np.array_equal(keep, ok):
            break
        ok = keep
    n_ok = np.count_nonzero(ok)
    if n_ok < 3:
        return None
    # ``fitted`` is the last fit's, the one ``ok`` is judged against; the mean square as numpy's mean takes
    # it (its sum, divided), and the value at x = 0 by Horner's scheme as np.polyval does
    rms = math.sqrt(float(np.add.reduce((fitted[ok] - depth[ok]) ** 2)) / n_ok)
    kept_near = n_ok / max(1, int(np.count_nonzero(near)))
    at_centre = 0.0
    for c in coef.tolist():
        at_centre = at_centre * 0.0 + c
    return Track(depth_mm=at_centre, fraction=fraction_found, near_fraction=kept_near, rms_mm=rms,
                 rise=median(rises[found]))


def _polyfit(x: F64, y: F64, deg: int) -> F64:
    """Least-squares polynomial coefficients, highest power first (as ``np.polyval`` takes them)."""
    coef, *_ = np.linalg.lstsq(np.vander(x, deg + 1), y, rcond=None)
    return np.asarray(coef, dtype=np.float64)


def _polyval(coef: F64, x: F64) -> F64:
    """``np.polyval(coef, x)`` (Horner's scheme, the same operations) without its argument handling."""
    y = np.zeros_like(x)
    for c in coef:
        y = y * x + c
    return y


def _refine(col: F32, row: int) -> float:
    """Sub-sample peak position (rows) by a parabola through the three samples around ``row``."""
    if row <= 0 or row >= len(col) - 1:
        return float(row)
    a, b, c = float(col[row - 1]), float(col[row]), float(col[row + 1])
    denom = a - 2.0 * b + c
    if denom >= 0.0:
        return float(row)
    return row + 0.5 * (a - c) / denom
