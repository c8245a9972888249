"""The screening verdict: the anterior thigh muscle thickness at 0 N against a published, sex-specific cut-off.

This is a screening indication, not a diagnosis: sarcopenia is defined by muscle mass *and*
strength or performance (EWGSOP2, AWGS); a low thickness says "refer for assessment".
Criteria are data (``imaging_host/data/screening_criteria.toml``), each with its citation.

The default criterion (Hida et al. 2018: 36 mm men, 34 mm women) was made on TMT = rectus femoris
+ vastus intermedius at mid-thigh, sitting, under light contact. The sweep compresses the thigh
under F_ref, so the screening quantity is not the sweep's mean but the scan's indentation step
(:mod:`control_host.indentation`): frames at the anterior site of the mid-thigh slice from first
contact to F_ref, thickness fitted linearly against the tagged force and extrapolated to 0 N
(:func:`anterior_tmt`). A frame whose boundary jumped (the detector took another echo for a boundary
in that one frame) lies millimetres off the line every other frame follows: frames more than
:data:`OUTLIER_MM` off a robust line (repeated medians, which half the frames cannot pull) are left
out of the fit and counted. A verdict needs the sex, at least :data:`MIN_FRAMES` fitted frames, at
most :data:`MAX_OUTLIER_FRACTION` of them left out, and a fit residual of at most
:data:`MAX_FIT_RMS_MM`; otherwise it is indeterminate with the reasons (:func:`screen_anterior`).
"""

from __future__ import annotations

import math
import statistics
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from importlib import metadata, resources
from pathlib import Path

from scipy.stats import siegelslopes

from imaging_host.scan_summary import IndentationFrame
from shared_schema.errors import ConfigError
from shared_schema.messages import (
    CalibrationRef,
    Leg,
    ScanRequest,
    Screening,
    ScreeningResult,
    ScreeningSite,
    Sex,
    Target,
    TmtForceFit,
    mid_thigh_z,
)

DEFAULT_CRITERION = "hida2018_tmt"

MIN_FRAMES = 20
"""Accepted anterior indentation frames a verdict needs."""

MAX_FIT_RMS_MM = 0.3
"""RMS residual (mm) of the linear thickness–force fit (outliers left out) above which no verdict is
given: a thickness that does not follow the force smoothly is not a thickness to extrapolate."""

OUTLIER_MM = 1.0
"""A frame this far (mm) or more off the robust thickness–force line is a boundary jump, not tissue:
left out of the fit. Over 0.2–2.5 N the ham phantom's frames scatter by about 0.05 mm RMS about the
line, and a jump to another echo moves a frame by millimetres (measured on the shared test rig: 2 of
122 frames 3.4 and 2.8 mm thin, which alone put the plain fit's residual at 0.40 mm)."""

MAX_OUTLIER_FRACTION = 0.1
"""More outliers than this share of the accepted frames: the detector is unsure of the boundaries at
this site, and no verdict is given however well the rest agree."""

REASON_TEXT = {
    "not_requested": "the scan was run without its screening step (sweeps only)",
    "sex_unknown": "the subject's sex is needed for a sex-specific cut-off",
    "no_indentation": "the indentation step recorded no frame in contact",
    "too_few_frames": "fewer than {min_frames} anterior frames were accepted ({n})",
    "outliers": "{n_out} of {n_all} frames lie {outlier_mm:g} mm or more off the thickness–force line "
                "(more than {max_fraction:.0%}: the boundaries jumped between frames)",
    "fit_residual": "the thickness does not follow the force linearly (fit residual {rms:.2f} mm > {max_rms:.1f} mm)",
}
"""The reasons of an indeterminate screening (``Screening.reasons`` holds the keys)."""


@dataclass(frozen=True)
class Criterion:
    """One published cut-off pair (mm) with where it comes from."""

    key: str
    title: str
    citation: str
    male_cutoff_mm: float
    female_cutoff_mm: float
    population: str = ""

    def cutoff_mm(self, sex: Sex) -> float | None:
        """The cut-off for ``sex`` (mm), or None when the sex is unknown."""
        if sex is Sex.MALE:
            return self.male_cutoff_mm
        if sex is Sex.FEMALE:
            return self.female_cutoff_mm
        return None


def load_criteria(path: str | Path | None = None) -> dict[str, Criterion]:
    """All criteria of a TOML file (default: the shipped one), by key."""
    try:
        if path is None:
            text = resources.files("imaging_host").joinpath("data/screening_criteria.toml").read_text("utf-8")
        else:
            text = Path(path).read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read screening criteria {path or '(shipped)'}: {exc}") from exc
    out: dict[str, Criterion] = {}
    for key, table in data.items():
        try:
            out[key] = Criterion(key=key, title=str(table["title"]), citation=str(table["citation"]),
                                 male_cutoff_mm=float(table["male_cutoff_mm"]),
                                 female_cutoff_mm=float(table["female_cutoff_mm"]),
                                 population=str(table.get("population", "")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"screening criterion [{key}] is incomplete: {exc}") from exc
    return out


@dataclass(frozen=True)
class LineFit:
    """y = intercept + slope·x by least squares over ``n`` points, with the RMS residual."""

    intercept: float
    slope: float
    rms: float
    n: int

    def at(self, x: float) -> float:
        """The fitted y at ``x``."""
        return self.intercept + self.slope * x


def robust_inliers(x: Sequence[float], y: Sequence[float], max_off: float) -> list[bool]:
    """Which points lie less than ``max_off`` (y's unit) off the repeated-medians line through (x, y)
    (Siegel's estimator: up to half the points may be anywhere without moving it); all of them for
    fewer than 3 points or no spread in x."""
    n = len(x)
    if n < 3 or n != len(y) or max(x) <= min(x):
        return [True] * n
    slope, intercept = siegelslopes(y, x)
    return [abs(b - (intercept + slope * a)) < max_off for a, b in zip(x, y, strict=True)]


def linear_fit(x: Sequence[float], y: Sequence[float]) -> LineFit | None:
    """The least-squares line through (x, y); None for fewer than 2 points or no spread in x."""
    n = len(x)
    if n < 2 or n != len(y):
        return None
    mx, my = math.fsum(x) / n, math.fsum(y) / n
    sxx = math.fsum((a - mx) ** 2 for a in x)
    if not sxx > 0.0:
        return None
    slope = math.fsum((a - mx) * (b - my) for a, b in zip(x, y, strict=True)) / sxx
    intercept = my - slope * mx
    rms = math.sqrt(math.fsum((b - intercept - slope * a) ** 2 for a, b in zip(x, y, strict=True)) / n)
    return LineFit(intercept, slope, rms, n)


@dataclass(frozen=True)
class AnteriorTmt:
    """The anterior thickness of an indentation: the thickness–force ``fit`` summary, TMT at 0 N and
    at F_ref (mm), RF and VI at 0 N (mm), the mean echo intensity, and the site (θ deg, Z mm, depth mm)."""

    fit: TmtForceFit
    tmt_0n_mm: float | None
    tmt_fref_mm: float | None
    rf_mm: float | None
    vi_mm: float | None
    echo_intensity: float | None
    theta_deg: float | None
    z_mm: float | None
    imaging_depth_mm: float | None


def _finite(v: float | None) -> float | None:
    return v if v is not None and math.isfinite(v) else None


def _zero_force(pairs: Sequence[tuple[float, float]]) -> float | None:
    fit = linear_fit([f for f, _ in pairs], [v for _, v in pairs])
    return _finite(fit.intercept) if fit is not None else None


def anterior_tmt(frames: Iterable[IndentationFrame], force_ref_n: float) -> AnteriorTmt:
    """Thickness (mm) against tagged force (N) over the accepted in-contact indentation frames, fitted
    linearly: its value at 0 N and at ``force_ref_n`` (N); RF and VI extrapolated the same way where
    the detector reports them; and Eq. 20's stiffness — force against indentation (−r) over every
    in-contact frame — with the thickness at the r where that force line reaches 0 N, a cross-check
    of the extrapolation along the other axis."""
    rows = [f for f in frames if f.in_contact and f.force_n is not None]
    measured = [f for f in rows if f.accepted and f.thickness_mm is not None]
    keep = robust_inliers([f.force_n for f in measured if f.force_n is not None],
                          [f.thickness_mm for f in measured if f.thickness_mm is not None], OUTLIER_MM)
    used = [f for f, k in zip(measured, keep, strict=True) if k]
    forces = [f.force_n for f in used if f.force_n is not None]
    thick = [f.thickness_mm for f in used if f.thickness_mm is not None]
    fit = linear_fit(forces, thick)
    stiffness = by_indentation = None
    with_r = [(f.r_mm, f.force_n) for f in rows if f.r_mm is not None and f.force_n is not None]
    force_on_r = linear_fit([r for r, _ in with_r], [f for _, f in with_r])
    if force_on_r is not None and force_on_r.slope < 0.0:  # pushing is decreasing r
        stiffness = -force_on_r.slope
        r_zero = -force_on_r.intercept / force_on_r.slope
        thick_on_r = linear_fit([f.r_mm for f in used if f.r_mm is not None],
                                [f.thickness_mm for f in used if f.r_mm is not None and f.thickness_mm is not None])
        by_indentation = thick_on_r.at(r_zero) if thick_on_r is not None else None
    summary = TmtForceFit(
        n_frames=len(used), n_frames_rejected=sum(1 for f in rows if not f.accepted),
        n_frames_outliers=len(measured) - len(used),
        slope_mm_per_n=_finite(fit.slope) if fit else None, rms_mm=_finite(fit.rms) if fit else None,
        force_min_n=min(forces) if forces else None, force_max_n=max(forces) if forces else None,
        stiffness_n_per_mm=_finite(stiffness), tmt_0n_by_indentation_mm=_finite(by_indentation))
    rf = [(f.force_n, f.rf_mm) for f in used if f.force_n is not None and f.rf_mm is not None]
    vi = [(f.force_n, f.vi_mm) for f in used if f.force_n is not None and f.vi_mm is not None]
    echo = [f.echo_intensity for f in used if f.echo_intensity is not None]
    depths = [f.depth_mm for f in rows if f.depth_mm is not None]
    thetas = [f.theta_deg for f in used if f.theta_deg is not None]
    zs = [f.z_mm for f in used if f.z_mm is not None]
    return AnteriorTmt(
        fit=summary, tmt_0n_mm=_finite(fit.intercept) if fit else None,
        tmt_fref_mm=_finite(fit.at(force_ref_n)) if fit else None, rf_mm=_zero_force(rf), vi_mm=_zero_force(vi),
        echo_intensity=statistics.fmean(echo) if echo else None,
        theta_deg=statistics.fmean(thetas) if thetas else None, z_mm=statistics.fmean(zs) if zs else None,
        imaging_depth_mm=statistics.median(depths) if depths else None)


def verdict_reasons(sex: Sex, tmt: AnteriorTmt) -> tuple[str, ...]:
    """Why no verdict may be given (keys of :data:`REASON_TEXT`, in that order; empty: a verdict)."""
    reasons: list[str] = []
    if sex is Sex.UNKNOWN:
        reasons.append("sex_unknown")
    if tmt.fit.n_frames == 0 and tmt.fit.n_frames_rejected == 0:
        reasons.append("no_indentation")
    elif tmt.fit.n_frames < MIN_FRAMES or tmt.tmt_0n_mm is None:
        reasons.append("too_few_frames")
    elif not _outlier_fraction(tmt) <= MAX_OUTLIER_FRACTION:
        reasons.append("outliers")
    elif not (tmt.fit.rms_mm is not None and tmt.fit.rms_mm <= MAX_FIT_RMS_MM):   # NaN or None: no verdict
        reasons.append("fit_residual")
    return tuple(reasons)


def _outlier_fraction(tmt: AnteriorTmt) -> float:
    """The share of the accepted frames left out of the fit as outliers (0 without frames)."""
    n_all = tmt.fit.n_frames + tmt.fit.n_frames_outliers
    return tmt.fit.n_frames_outliers / n_all if n_all else 0.0


def _reason_text(reason: str, tmt: AnteriorTmt) -> str:
    return REASON_TEXT[reason].format(min_frames=MIN_FRAMES, n=tmt.fit.n_frames, rms=tmt.fit.rms_mm or math.nan,
                                      max_rms=MAX_FIT_RMS_MM, n_out=tmt.fit.n_frames_outliers,
                                      n_all=tmt.fit.n_frames + tmt.fit.n_frames_outliers, outlier_mm=OUTLIER_MM,
                                      max_fraction=MAX_OUTLIER_FRACTION)


def protocol_differences(target: Target, force_ref_n: float) -> tuple[str, ...]:
    """Where this scan's protocol differs from the one the default cut-off was made with (Hida 2018)."""
    out = ["posture: supine on the rig (Hida et al. 2018: sitting)",
           f"contact: TMT extrapolated to 0 N from a slow indentation to {force_ref_n:g} N "
           "(Hida et al.: light contact, hand-held probe)",
           "site: the rig's mid-thigh slice as requested and the θ where the probe axis is vertical "
           "(the rig locates no anatomical landmark)"]
    if target is Target.PHANTOM:
        out.append("target: a phantom, not a thigh (the cut-off was made on human thighs)")
    return tuple(out)


def software_version() -> str:
    """The installed sarcoscan's version ("0.0.0+source" when run from an uninstalled tree)."""
    try:
        return metadata.version("sarcoscan")
    except metadata.PackageNotFoundError:
        return "0.0.0+source"


def screen_anterior(frames: Iterable[IndentationFrame], sex: Sex, criterion: Criterion, *, force_ref_n: float,
                    target: Target = Target.THIGH, leg: Leg = Leg.UNKNOWN,
                    mid_thigh_z_mm: float | None = None, requested: bool = True,
                    calibration: CalibrationRef | None = None) -> Screening:
    """The screening line of a scan from its indentation frames (see the module docstring).

    ``force_ref_n``: the scan's F_ref (N); ``mid_thigh_z_mm``: the slice the indentation ran on;
    ``requested`` False: a sweep-only scan (no indentation asked for), indentation frames or not;
    ``calibration``: the rig calibration the scan used (None: uncalibrated).
    """
    tmt = anterior_tmt(frames, force_ref_n)
    cutoff = criterion.cutoff_mm(sex)
    reasons = verdict_reasons(sex, tmt) if requested else ("not_requested",)
    if reasons:
        result = ScreeningResult.INDETERMINATE
        text = "Screening indeterminate: " + "; ".join(_reason_text(r, tmt) for r in reasons) + "."
    else:
        assert tmt.tmt_0n_mm is not None and cutoff is not None  # verdict_reasons says so
        below = tmt.tmt_0n_mm < cutoff
        result = ScreeningResult.BELOW_CUTOFF if below else ScreeningResult.ABOVE_CUTOFF
        text = (f"Anterior thigh muscle thickness at 0 N {tmt.tmt_0n_mm:.1f} mm is "
                f"{'below' if below else 'at or above'} the {cutoff:.0f} mm cut-off ({criterion.title}). "
                "Screening indication only, not a diagnosis" + (": refer for assessment of muscle strength and "
                                                                "performance." if below else "."))
    site = ScreeningSite(leg=leg, z_mm=mid_thigh_z_mm if mid_thigh_z_mm is not None else tmt.z_mm,
                         theta_deg=tmt.theta_deg, imaging_depth_mm=tmt.imaging_depth_mm)
    return Screening(criterion=criterion.key, cutoff_mm=cutoff, result=result, text=text, citation=criterion.citation,
                     reasons=reasons, tmt_0n_mm=tmt.tmt_0n_mm, tmt_fref_mm=tmt.tmt_fref_mm, force_ref_n=force_ref_n,
                     rf_mm=tmt.rf_mm, vi_mm=tmt.vi_mm, echo_intensity=tmt.echo_intensity, fit=tmt.fit, site=site,
                     target=target, calibration=calibration, software_version=software_version(),
                     protocol_differences=protocol_differences(target, force_ref_n))


def screen_request(frames: Iterable[IndentationFrame], request: ScanRequest | None, criterion: Criterion,
                   calibration: CalibrationRef | None = None) -> Screening:
    """:func:`screen_anterior` with the sex, F_ref, target, leg and mid-thigh Z of the scan's ``request``
    (None: the request's defaults, sex unknown) and the scan's ``calibration``."""
    if request is None:
        request = ScanRequest(rig_id="", sender="", z_mm=())
    return screen_anterior(frames, request.sex, criterion, force_ref_n=request.force_ref_n, target=request.target,
                           leg=request.leg, mid_thigh_z_mm=mid_thigh_z(request.z_mm, request.mid_thigh_z_mm),
                           requested=request.screening, calibration=calibration)
