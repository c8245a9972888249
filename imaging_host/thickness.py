"""Automatic thigh muscle thickness (TMT = rectus femoris + vastus intermedius) in one B-mode frame.

The convention (``docs/thickness.md``), the one of a hand measurement and of Hida's cut-off: TMT runs
along the beam under the probe's centre line from the **muscle-side (deep) edge of the superficial
fascia** to the **muscle-side (top) edge of the femur cortex**, in depths as displayed. Both edges are
tissue interfaces, and a specular echo is centred on its interface: each edge is found at the peak of its
echo (for the fascia, of the deepest line of its fascia/epimysium complex), sub-sample and fitted across
the bands.

Anatomy-aware: the deep boundary of a thigh is only ever the femur — a bright ridge with an acoustic
shadow below it and no bright echo inside that shadow; the superficial one is the fascia under the
subcutaneous fat — the brightest laterally continuous ridge between the skin and the bone (with its
double line, the RF epimysium, when there is one). No echo inside the muscle (the RF/VI septum, the
central aponeurosis, fibres) is a boundary: where a second ridge rivals the fascia the frame is
rejected (``ambiguous_fascia``) rather than guessed. Where the RF/VI septum is visible, RF and VI are
reported too. Every level is relative to the frame's own statistics (floor and span of its gray
levels), so another scanner's gain and dynamic range work. For the ham-in-gelatin phantom
(``target="phantom"``) the deep boundary is the ham's deep surface: a ridge with darker tissue below.

Input: rows = axial samples from the probe face (row ``i`` at depth ``i · axial_spacing_mm``), columns =
scan lines ``lateral_spacing_mm`` apart, the centre line at column ``(n − 1)/2``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

from imaging_host.thickness_profile import (
    Bands,
    Followed,
    Levels,
    Ridge,
    Track,
    candidates,
    fit_track,
    follow,
    levels_of,
    make_band_pair,
    median,
    percentile,
    row_means_f32,
    window_median,
)
from shared_schema.errors import InputError
from shared_schema.messages import Target

_MIN_ROWS: Final = 16
_MIN_COLS: Final = 3
_WIDE_FRACTION: Final = 0.9  # of the image width the septum is followed across


class Reject(enum.StrEnum):
    """Why a frame gave no thickness (``ThicknessEstimate.reason``; empty when accepted)."""

    NONE = ""
    NO_CONTACT = "no_contact"                  # most central lines carry no echo (air, no gel)
    OUT_OF_VIEW = "out_of_view"                # no bone, and tissue echo reaches the bottom: femur below the frame
    NO_BONE = "no_bone"                        # no bright ridge with an acoustic shadow below it
    NO_FASCIA = "no_fascia"                    # no continuous bright ridge between skin and bone
    AMBIGUOUS_FASCIA = "ambiguous_fascia"      # two ridges could each be the fascia
    NO_BOUNDARIES = "boundaries_not_found"     # phantom: no deep surface with darker tissue below
    TRACKING_FAILED = "boundary_not_continuous"  # a ridge is not followed across enough of the image
    IMPLAUSIBLE = "implausible_thickness"
    LOW_CONFIDENCE = "low_confidence"


@dataclass(frozen=True)
class ThicknessParams:
    """Settings of the measurement: lengths mm; levels as fractions of the frame's gray-level span."""

    central_fraction: float = 0.6      # part of the image width (centred) that is looked at
    max_half_width_mm: float = 10.0    # and at most this far from the centre line
    band_width_mm: float = 1.5         # lateral averaging width of one band
    seed_width_mm: float = 2.0         # central width whose mean profile gives the candidates and edges
    smooth_sigma_mm: float = 0.15      # axial Gaussian smoothing of the band profiles
    echo_floor: float = 8.0            # mean gray level below which a line is not coupled (air)
    min_coupled_fraction: float = 0.6  # of the central lines
    min_structure: float = 8.0         # echo structure of the central profile over its noise (air: ~3)
    prominence: float = 0.05           # of a candidate ridge (× span)
    gap_mm: float = 0.6                # kept out of the windows beside a ridge
    context_mm: float = 2.0            # window beside a ridge for its neighbour levels
    min_superficial_mm: float = 1.0    # the fascia lies below the skin entry echo
    min_thickness_mm: float = 6.0
    max_thickness_mm: float = 90.0
    # femur
    bone_min_rise: float = 0.05        # cortex peak over the muscle just above (× span): the shadow decides
    shadow_gap_mm: float = 1.5         # below the cortex peak, the cortex echo's own tail first
    shadow_mm: float = 6.0             # then a window that must be dark
    min_shadow_mm: float = 1.0         # rows needed below a ridge to judge its shadow
    shadow_ratio: float = 0.35         # (shadow − floor) / (muscle above − floor) at most
    phantom_ratio: float = 0.7         # phantom: (below − floor) / (above − floor) at most
    bone_fit_half_width_mm: float = 3.0  # the femur curves: fit its depth near the centre only
    bone_step_mm: float = 1.2          # tracking window: the femur surface slopes steeply off its apex
    # fascia and septum
    fascia_min_rise: float = 0.12      # over the muscle (× span)
    min_fraction: float = 0.7          # of the bands a fascia / septum must be followed across
    double_line_mm: float = 3.0        # a second line this close below the fascia is the RF epimysium
    double_line_ratio: float = 0.4     # … when it rises at least this fraction of the fascia
    # a thigh's fascia's muscle-side edge: where its echo has fallen to this fraction of its rise, below the
    # peak (chosen on subject seeds 0–149: frame SD 0.30 → 0.12 mm against the peak, bias +0.24 → −0.25 mm)
    fascia_edge_fraction: float = 0.75
    ambiguity_ratio: float = 0.65      # ridges rising this fraction of the brightest rival it (fascia: shallowest)
    septum_min_rise: float = 0.06      # (× span)
    septum_margin_mm: float = 3.0      # the septum lies this far inside the muscle at least
    septum_fraction: float = 0.85      # of the bands the septum must be followed across
    # tracking and confidence
    track_step_mm: float = 0.6
    outlier_mm: float = 0.5
    fit_half_width_mm: float = 6.0
    fit_scale_mm: float = 0.4          # fit RMS at which the fit factor of the confidence is 1/e
    min_confidence: float = 0.3


DEFAULT_PARAMS: Final = ThicknessParams()


@dataclass(frozen=True)
class ThicknessEstimate:
    """Result for one frame; depths are mm from the probe face along the centre line (as displayed)."""

    accepted: bool
    thickness_mm: float | None
    superficial_depth_mm: float | None     # deep edge of the superficial fascia
    deep_depth_mm: float | None            # top edge of the femur cortex (phantom: of the deep surface)
    confidence: float                      # in [0, 1]; 0 when nothing was found
    reason: str = ""                       # a :class:`Reject` value, "" when accepted
    rf_mm: float | None = None             # fascia → RF/VI septum (centre of its echo), when visible
    vi_mm: float | None = None             # septum → femur
    echo_intensity: float | None = None    # mean gray level (0–255) of the muscle between the boundaries

    @staticmethod
    def rejected(reason: Reject, confidence: float = 0.0, superficial_depth_mm: float | None = None,
                 deep_depth_mm: float | None = None) -> ThicknessEstimate:
        """A rejection with its reason (and whatever depths were found, mm)."""
        return ThicknessEstimate(False, None, superficial_depth_mm, deep_depth_mm, confidence, str(reason))


@dataclass(frozen=True)
class _Frame:
    """What the boundary finders share about one frame."""

    profile: npt.NDArray[np.float32]   # central mean profile (rows)
    ridges: list[Ridge]                # its candidate ridges, shallow to deep
    bands: Bands
    lv: Levels
    skin_row: int                      # first row below the skin's entry echo
    dz: float
    p: ThicknessParams
    soft: Followed                     # every ridge followed with the soft-tissue step
    wide: Bands                        # bands over nearly the whole width (the septum runs across the field)
    soft_wide: Followed | None         # the same following over ``wide`` (None: not computed)

    # fit_track() results by (ridge, bands found): the fascia and septum searches ask for the same ones
    _tracks: dict[tuple[int, bytes], Track | None] = field(default_factory=dict, compare=False, repr=False)

    def track(self, i: int, min_rise: float, min_fraction: float) -> Track | None:
        """The fitted track of ridge ``i`` (soft-tissue following), bands rising ≥ ``min_rise``; None
        when it holds in fewer than ``min_fraction`` of the bands."""
        rows, rises = self.soft.rows[i], self.soft.rises[i]
        # fit_track's own first test, here: the fit depends on the bands found only (not on min_rise itself)
        found = ~np.isnan(rows) & (rises >= min_rise)
        if np.count_nonzero(found) / len(rows) < min_fraction:
            return None
        key = (i, found.tobytes())
        if key not in self._tracks:
            self._tracks[key] = fit_track(self.bands, rows, rises, self.dz, min_rise=min_rise,
                                          outlier_mm=self.p.outlier_mm, fit_half_width_mm=self.p.fit_half_width_mm)
        return self._tracks[key]


@dataclass(frozen=True)
class _Boundary:
    ridge: Ridge
    track: Track
    edge_mm: float     # the muscle-side edge at the centre line (mm from the face)
    rise: float        # peak over the neighbour level on the muscle side (gray levels)


def _structure(img: npt.NDArray[np.uint8], bands: Bands) -> float:
    """How far the central lines' mean profile rises above its own median, in units of the noise
    left after averaging those lines (scale-free: any gain). A frame of noise alone (probe in air:
    speckle or electronic noise, no interface) scores about 3; tissue with any interface tens."""
    used = img[:, bands.first_col:bands.last_col]
    cols = used.astype(np.float32)
    mean_line = row_means_f32(used)
    cols -= mean_line[:, None]   # in place: each line's deviation from the mean line
    noise = float(np.std(cols)) / math.sqrt(max(1, cols.shape[1]))
    rise = float(percentile(mean_line, 99.0) - np.float32(median(mean_line)))  # in float32, as it always was
    return rise / max(noise, 1e-3)


def measure_thickness(image_u8: npt.NDArray[np.uint8], axial_spacing_mm: float, lateral_spacing_mm: float, *,
                      target: Target | str = Target.THIGH,
                      params: ThicknessParams | None = None) -> ThicknessEstimate:
    """Measure TMT (mm) under the centre line of one B-mode frame; see the module docstring.

    ``image_u8``: rows axial (from the face), columns lateral; spacings in mm; ``target`` ``"thigh"``
    (deep boundary: femur only) or ``"phantom"``. Raises ``InputError`` for an image that is not 2-D uint8,
    for non-positive spacings or an unknown target; otherwise returns an estimate, accepted or rejected
    with a reason.
    """
    p = params or DEFAULT_PARAMS
    img = _validate(image_u8, axial_spacing_mm, lateral_spacing_mm)
    try:
        tgt = Target(target)
    except ValueError as exc:
        raise InputError(f"unknown thickness target {target!r} (thigh or phantom)") from exc
    dz, dx = float(axial_spacing_mm), float(lateral_spacing_mm)
    # the central bands and the septum's wide ones at once: the central ones are part of the wide ones
    bands, wide = make_band_pair(img, dz, dx, central_fraction=p.central_fraction,
                                 max_half_width_mm=p.max_half_width_mm, wide_fraction=_WIDE_FRACTION,
                                 wide_half_width_mm=math.inf, band_width_mm=p.band_width_mm,
                                 smooth_sigma_mm=p.smooth_sigma_mm, echo_floor=p.echo_floor)
    if bands.coupled_fraction < p.min_coupled_fraction or _structure(img, bands) < p.min_structure:
        return ThicknessEstimate.rejected(Reject.NO_CONTACT)
    lv = levels_of(bands.values)
    seed = np.abs(bands.x_mm) <= 0.5 * p.seed_width_mm
    seed[bands.centre] = True
    profile = bands.values[:, seed].mean(axis=1).astype(np.float32)
    ridges = candidates(profile, dz, p.prominence * lv.span, p.gap_mm, p.context_mm)
    skin_row = _skin_row(profile, lv, dz)

    soft, soft_wide = _follow_soft(bands, wide, ridges, lv, dz, p)
    fr = _Frame(profile, ridges, bands, lv, skin_row, dz, p, soft, wide, soft_wide)
    deep = _femur(fr) if tgt is Target.THIGH else _phantom_deep(fr)
    if deep is None:
        if tgt is Target.PHANTOM:
            return ThicknessEstimate.rejected(Reject.NO_BOUNDARIES)
        return ThicknessEstimate.rejected(_why_no_bone(profile, lv, skin_row, dz))

    # a thigh's fascia is a layer: measured from its muscle-side edge; a phantom's top is one interface
    fascia = _fascia(fr, deep, edge_fraction=p.fascia_edge_fraction if tgt is Target.THIGH else None)
    if isinstance(fascia, Reject):
        return ThicknessEstimate.rejected(fascia, 0.0, None, deep.edge_mm)
    thickness = deep.edge_mm - fascia.edge_mm

    shadow_factor = 1.0  # (kept simple: the shadow test is a hard gate)
    ridge_factor = min(1.0, min(fascia.rise, deep.rise) / (3.0 * p.fascia_min_rise * lv.span))
    fit_factor = math.exp(-math.hypot(fascia.track.rms_mm, deep.track.rms_mm) / p.fit_scale_mm)
    confidence = float(np.clip(ridge_factor * fascia.track.fraction * fit_factor * shadow_factor, 0.0, 1.0))
    if (not p.min_thickness_mm <= thickness <= p.max_thickness_mm) or fascia.edge_mm < p.min_superficial_mm:
        return ThicknessEstimate.rejected(Reject.IMPLAUSIBLE, confidence, fascia.edge_mm, deep.edge_mm)
    if confidence < p.min_confidence:
        return ThicknessEstimate.rejected(Reject.LOW_CONFIDENCE, confidence, fascia.edge_mm, deep.edge_mm)

    rf_mm, vi_mm = _septum(fr, fascia, deep)
    top, bottom = math.ceil(fascia.edge_mm / dz), math.floor(deep.edge_mm / dz)
    echo = float(img[top:bottom + 1, bands.first_col:bands.last_col].mean()) if bottom >= top else None
    return ThicknessEstimate(True, thickness, fascia.edge_mm, deep.edge_mm, confidence, "",
                             rf_mm=rf_mm, vi_mm=vi_mm, echo_intensity=echo)


def _validate(image: npt.NDArray[np.uint8], dz: float, dx: float) -> npt.NDArray[np.uint8]:
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 2:
        raise InputError(f"thickness needs a 2-D uint8 B-mode image, got {arr.dtype} with shape {arr.shape}")
    if arr.shape[0] < _MIN_ROWS or arr.shape[1] < _MIN_COLS:
        raise InputError(f"B-mode image {arr.shape} is too small (need ≥ {_MIN_ROWS} rows × {_MIN_COLS} lines)")
    for name, v in (("axial", dz), ("lateral", dx)):
        if not (math.isfinite(v) and v > 0.0):
            raise InputError(f"{name} spacing must be a positive length in mm, got {v}")
    return arr


def _follow_soft(bands: Bands, wide: Bands, ridges: list[Ridge], lv: Levels, dz: float,
                 p: ThicknessParams) -> tuple[Followed, Followed | None]:
    """Follow across the bands every ridge that could be a fascia or septum (rising ≥ the septum's minimum
    over its surroundings); the others stay unfollowed (NaN), which is most of the speckle peaks. Returns
    the following over ``bands`` and, when ``bands`` are part of ``wide``, over ``wide`` (else None)."""
    min_rise = p.septum_min_rise * lv.span
    keep = [i for i, r in enumerate(ridges)
            if r.peak - 0.5 * ((r.below if math.isnan(r.above) else r.above)
                               + (r.above if math.isnan(r.below) else r.below)) >= min_rise]
    seeds = [ridges[i].row for i in keep]
    kw = {"step_mm": p.track_step_mm, "gap_mm": p.gap_mm, "context_mm": p.context_mm, "min_rise": 0.5 * min_rise}
    on_wide: Followed | None = None
    if bands.outer is wide and wide.centre == bands.outer_band + bands.centre:
        # Following runs band by band outward from the centre line, so on the wide bands it gives the very
        # result of the central bands in their columns and goes on beyond them: the septum's test (the same
        # following over the wide bands) reads it from there instead of following again.
        sub_wide = follow(wide, seeds, dz, **kw)
        cols = slice(bands.outer_band, bands.outer_band + len(bands.x_mm))
        sub = Followed(sub_wide.rows[:, cols], sub_wide.rises[:, cols])
        on_wide = _all_ridges(len(ridges), keep, sub_wide)
    else:
        sub = follow(bands, seeds, dz, **kw)
    return _all_ridges(len(ridges), keep, sub), on_wide


def _all_ridges(n_ridges: int, keep: list[int], sub: Followed) -> Followed:
    """``sub`` (the ridges ``keep``, in order) spread over all ``n_ridges`` ridges, NaN for the others."""
    rows = np.full((n_ridges, sub.rows.shape[1]), np.nan)
    rises = np.full_like(rows, np.nan)
    rows[keep], rises[keep] = sub.rows, sub.rises
    return Followed(rows, rises)


def _skin_row(profile: npt.NDArray[np.float32], lv: Levels, dz: float) -> int:
    """The first row below the skin's entry echo (rows above: gel, or outside a screen capture's view,
    then the bright skin): where the profile has fallen half-way from the skin's peak to the darkest
    level of the next few mm (the fat), searching from that peak down."""
    above = np.flatnonzero(profile > lv.floor + 0.3 * lv.span)
    start = int(above[0]) if above.size else 0
    n = len(profile)
    skin_hi = min(n, start + max(2, round(3.0 / dz)))
    peak_row = start + int(np.argmax(profile[start:skin_hi]))
    trough_hi = min(n, peak_row + max(2, round(4.0 / dz)))
    trough = float(profile[peak_row:trough_hi].min())
    half = 0.5 * (float(profile[peak_row]) + trough)
    below = np.flatnonzero(profile[peak_row:trough_hi] < half)
    return peak_row + (int(below[0]) if below.size else 0)


def _femur(fr: _Frame) -> _Boundary | None:
    """The shallowest ridge that rises over the muscle above it, casts a shadow (dark below, relative to the
    frame's floor) and has no bright echo inside that shadow; tracked near the centre line."""
    p, lv, dz, profile, ridges = fr.p, fr.lv, fr.dz, fr.profile, fr.ridges
    n = len(profile)
    gap = round(p.shadow_gap_mm / dz)
    shadow_rows = max(2, round(p.shadow_mm / dz))
    min_below = max(2, round(p.min_shadow_mm / dz))
    min_row = fr.skin_row + round((p.min_superficial_mm + p.min_thickness_mm) / dz)
    passing: list[tuple[Ridge, float]] = []
    for i, r in enumerate(ridges):
        if r.row < min_row or n - (r.row + gap + 1) < min_below or not math.isfinite(r.above):
            continue
        rise = r.peak - r.above
        if rise < p.bone_min_rise * lv.span or r.above <= lv.floor:
            continue
        shadow = window_median(profile, r.row + gap + 1, r.row + gap + 1 + shadow_rows)
        if (shadow - lv.floor) > p.shadow_ratio * (r.above - lv.floor):
            continue
        # nothing bright inside the shadow (else this is a septum over darker muscle, and the bone is deeper)
        if any(d.peak - shadow >= 0.5 * (r.peak - shadow) for d in ridges[i + 1:]):
            continue
        passing.append((r, rise))
    if not passing:
        return None
    min_rise = 0.5 * p.bone_min_rise * lv.span
    followed = follow(fr.bands, [r.row for r, _ in passing], dz, step_mm=p.bone_step_mm, gap_mm=p.gap_mm,
                      context_mm=p.context_mm, min_rise=min_rise, half_width_mm=p.bone_fit_half_width_mm + 2.0)
    near = np.abs(fr.bands.x_mm) <= p.bone_fit_half_width_mm
    for j, (r, rise) in enumerate(passing):
        # the shadow is as wide as the bone: dark under most bands near the centre line (the cortex may
        # slope away from its apex, hence the extra margin below the ridge)
        lo_row = r.row + gap + round(1.0 / dz)
        under = fr.bands.values[lo_row:lo_row + shadow_rows][:, near]
        if under.shape[0] < min_below or \
                float(np.mean(np.median(under, axis=0) - lv.floor <= 0.5 * (r.above - lv.floor))) < 0.6:
            continue
        t = fit_track(fr.bands, followed.rows[j], followed.rises[j], dz, min_rise=min_rise,
                      outlier_mm=p.outlier_mm, fit_half_width_mm=p.bone_fit_half_width_mm)
        if t is None:  # a faint cortex not followed sideways: its peak under the centre line
            t = Track(depth_mm=_refined_row(profile, r.row) * dz, fraction=0.0, near_fraction=0.0, rms_mm=0.0,
                      rise=rise)
        return _Boundary(ridge=r, track=t, edge_mm=t.depth_mm, rise=rise)
    return None


def _refined_row(profile: npt.NDArray[np.float32], row: int) -> float:
    """Sub-sample peak row of ``profile`` near ``row`` (parabola through three samples)."""
    if row <= 0 or row >= len(profile) - 1:
        return float(row)
    a, b, c = float(profile[row - 1]), float(profile[row]), float(profile[row + 1])
    den = a - 2.0 * b + c
    return row + 0.5 * (a - c) / den if den < 0.0 else float(row)


def _phantom_deep(fr: _Frame) -> _Boundary | None:
    """The ham's deep surface: the shallowest continuous ridge (below a plausible muscle) with darker below."""
    p, lv, dz, profile = fr.p, fr.lv, fr.dz, fr.profile
    n = len(profile)
    gap = round(p.shadow_gap_mm / dz)
    shadow_rows = max(2, round(p.shadow_mm / dz))
    min_below = max(2, round(p.min_shadow_mm / dz))
    min_row = fr.skin_row + round((p.min_superficial_mm + p.min_thickness_mm) / dz)
    for i, r in enumerate(fr.ridges):
        if r.row < min_row or n - (r.row + gap + 1) < min_below or not math.isfinite(r.above):
            continue
        rise = r.peak - r.above
        below = window_median(profile, r.row + gap + 1, r.row + gap + 1 + shadow_rows)
        if rise < p.bone_min_rise * lv.span or r.above <= lv.floor:
            continue
        if (below - lv.floor) > p.phantom_ratio * (r.above - lv.floor):
            continue
        t = fr.track(i, 0.5 * p.bone_min_rise * lv.span, p.min_fraction)
        if t is None:
            continue
        return _Boundary(ridge=r, track=t, edge_mm=t.depth_mm, rise=rise)
    return None


def _why_no_bone(profile: npt.NDArray[np.float32], lv: Levels, skin_row: int, dz: float) -> Reject:
    """``out_of_view`` when tissue echo reaches the bottom of the frame (the femur is below it), else
    ``no_bone``."""
    n = len(profile)
    tail = max(2, round(3.0 / dz))
    bottom = float(np.median(profile[max(skin_row, n - tail):]))
    tissue = float(np.median(profile[skin_row:]))
    return Reject.OUT_OF_VIEW if bottom - lv.floor >= 0.5 * (tissue - lv.floor) else Reject.NO_BONE


def _fascia(fr: _Frame, deep: _Boundary, edge_fraction: float | None) -> _Boundary | Reject:
    """The shallowest of the laterally continuous ridges between the skin and the bone (a muscle's worth
    above it) that rival the brightest, with the deeper line of a fascia/epimysium double line;
    ``ambiguous_fascia`` when a bright (even broken) echo above it could be the fascia instead. The edge is
    where the echo has fallen to ``edge_fraction`` of its rise below the peak (a layer's muscle side), or the
    peak itself (None: a single interface, a phantom's top)."""
    p, lv, dz, profile = fr.p, fr.lv, fr.dz, fr.profile
    deep_row = deep.ridge.row
    lo = fr.skin_row + max(1, round(0.3 / dz))  # fat squeezed under the probe can be a fraction of a mm
    hi = deep_row - round(p.min_thickness_mm / dz)
    gap = round(p.gap_mm / dz)
    muscle = window_median(profile, lo, deep_row - gap)
    min_rise = p.fascia_min_rise * lv.span
    found: list[tuple[Ridge, Track, float]] = []
    for i, r in enumerate(fr.ridges):
        if not lo <= r.row <= hi:
            continue
        rise = r.peak - muscle
        if rise < min_rise:
            continue
        t = fr.track(i, 0.5 * min_rise, p.min_fraction)
        if t is not None:
            found.append((r, t, rise))
    if not found:
        return Reject.NO_FASCIA
    # The fascia is the shallowest of the ridges that rival the brightest one: the RF/VI septum (−4 to −14 dB
    # against the fascia) can come close to it on a display, but it always lies deeper.
    top_rise = max(f[2] for f in found)
    best = min((f for f in found if f[2] >= p.ambiguity_ratio * top_rise), key=lambda f: f[0].row)
    double = round(p.double_line_mm / dz)
    partner = [f for f in found if 0 < f[0].row - best[0].row <= double and f[2] >= p.double_line_ratio * best[2]]
    line = max(partner, key=lambda f: f[0].row) if partner else best
    # A bright echo above it, even a broken one, may be the real fascia (and this one the septum).
    for r in fr.ridges:
        if lo <= r.row < best[0].row - double and r.peak - muscle >= p.ambiguity_ratio * best[2]:
            return Reject.AMBIGUOUS_FASCIA
    r, t, rise = line
    edge_mm = t.depth_mm + (_fall_below_mm(profile, r.row, muscle, edge_fraction, dz) if edge_fraction else 0.0)
    return _Boundary(ridge=r, track=t, edge_mm=edge_mm, rise=rise)


def _fall_below_mm(profile: npt.NDArray[np.float32], row: int, base: float, fraction: float, dz: float) -> float:
    """How far below the peak at ``row`` the echo has fallen to ``fraction`` of its rise over ``base``
    (mm, interpolated between samples): the muscle-side edge of a layer of finite thickness (the fascia,
    often a double line), which the convention measures from — its peak lies inside the layer."""
    peak = float(profile[row])
    half = base + fraction * (peak - base)
    for k in range(row + 1, len(profile)):
        v = float(profile[k])
        if v <= half:
            prev = float(profile[k - 1])
            frac = (prev - half) / (prev - v) if prev > v else 0.0
            return (k - 1 + frac - row) * dz
    return 0.0


def _septum(fr: _Frame, fascia: _Boundary, deep: _Boundary) -> tuple[float | None, float | None]:
    """RF and VI (mm) split at the RF/VI septum — the deepest ridge well inside the muscle that runs across
    nearly the whole field — when there is one; else (None, None)."""
    p, lv, dz, profile = fr.p, fr.lv, fr.dz, fr.profile
    lo = (fascia.edge_mm + p.septum_margin_mm) / dz
    hi = (deep.edge_mm - p.septum_margin_mm) / dz
    gap = round(p.gap_mm / dz)
    muscle = window_median(profile, round(fascia.edge_mm / dz) + gap, round(deep.edge_mm / dz) - gap)
    min_rise = p.septum_min_rise * lv.span
    found: list[tuple[Ridge, Track, float]] = []
    found_index: list[int] = []
    for i, r in enumerate(fr.ridges):
        if not lo <= r.row <= hi or r.peak - muscle < min_rise:
            continue
        t = fr.track(i, 0.5 * min_rise, p.septum_fraction)
        if t is not None:
            found.append((r, t, r.peak - muscle))
            found_index.append(i)
    if not found:
        return None, None
    # The septum runs across the whole field; the RF's central aponeurosis is a shorter sheet inside the RF:
    # follow the candidates over nearly the full width (done already with the soft-tissue following when
    # the central bands are part of the wide ones), and take the deepest that holds.
    if fr.soft_wide is not None:
        wide_rows = fr.soft_wide.rows[found_index]
    else:
        wide_rows = follow(fr.wide, [f[0].row for f in found], dz, step_mm=p.track_step_mm, gap_mm=p.gap_mm,
                           context_mm=p.context_mm, min_rise=0.5 * min_rise).rows
    held = [f for j, f in enumerate(found)
            if float(np.mean(~np.isnan(wide_rows[j]))) >= p.septum_fraction]
    if not held:
        return None, None
    found = sorted(held, key=lambda f: -f[0].row)
    septum_mm = found[0][1].depth_mm
    return septum_mm - fascia.edge_mm, deep.edge_mm - septum_mm

