"""Circular arc fitting of thigh-surface points (paper §2.2.1, Eq. 1–2, Algorithms A1–A3).

Pure functions on numpy arrays of shape ``(n, 2)``: robot X-Y in mm, rows in surface order
(either direction along the surface). Two circle fitters:

- ``paper``: Algorithms A1–A3 — an initial radius from the turning angle and path length of
  the polyline (A2), an initial centre from the normals of its segments (A3), then an
  11 × 11 × 11 grid of starts ±5 mm about (centre x, centre y, radius), each refined by
  :func:`scipy.optimize.least_squares` (in place of the paper's MPFIT); the best is kept.
- ``fast``: Taubin's algebraic circle fit refined once by the same least squares.

The fitting error of a point is its distance to the nearest point of the circle,
``| |p − c| − R |``. ``total_error_mm`` is Eq. 1, ``average_error_mm`` Eq. 2 as printed
(see ``docs/paper-notes.md (arc fitting)`` for what the paper's tables actually compute).

Several arcs: :func:`fit_arcs` clusters the points by given labels, into N contiguous arcs
(split points chosen to minimise Eq. 1), or ``auto`` (N by an information criterion); the
partition search itself lives in :mod:`imaging_host.arc_clustering`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from imaging_host.arc_clustering import (
    AUTO_MAX_ARCS,
    AUTO_MIN_POINTS_PER_ARC,
    best_partitions,
    choose_arc_count,
)
from imaging_host.arc_spline import ChainArc, join_tangent
from shared_schema.errors import FitError, InputError
from shared_schema.messages import Arc

FloatArray = npt.NDArray[np.float64]

MIN_POINTS_PER_ARC = 3
"""A circle has three degrees of freedom: fewer points cannot define one."""

MAX_RADIUS_MM = 5000.0
"""A fitted radius above this (50× a thigh's) means the points are nearly collinear: a flat
surface has no arc, and the planner could do nothing useful with a 5 m circle."""

COLLINEAR_RATIO = 1e-9
"""Points whose spread across their principal axis is below this fraction of the spread along
it are collinear to rounding error."""

PAPER_GRID_HALF_WIDTH_MM = 5
PAPER_GRID_STEP_MM = 1
"""Algorithm A1: starts at the initial centre and radius ±5 mm in 1 mm steps (11 values each)."""

_LSQ_TOL = 1e-12
"""Tight tolerances so that two fitters started apart land on the same minimum to < 1 µm."""

_MIN_DISTANCE_MM = 1e-12
"""Guards the Jacobian's 1/|p − c| when a start puts the centre on a point."""


class FitMethod(enum.StrEnum):
    """How a circle is fitted to one arc's points."""

    FAST = "fast"
    PAPER = "paper"


class ArcJoin(enum.StrEnum):
    """How the arcs of a partition relate: each fitted on its own (the paper), or refitted as one
    tangent-continuous chain (:mod:`imaging_host.arc_spline`; the scans' fits)."""

    NONE = "none"
    TANGENT = "tangent"


@dataclass(frozen=True)
class CircleFit:
    """One fitted circle (mm) with its Eq. 1 error over the points it was fitted to."""

    center_x_mm: float
    center_y_mm: float
    radius_mm: float
    n_points: int
    sum_sq_error_mm2: float
    method: FitMethod
    n_starts: int = 1

    @property
    def rms_error_mm(self) -> float:
        """Root-mean-square point-to-circle distance (mm): Eq. 2 for this arc alone."""
        return math.sqrt(self.sum_sq_error_mm2 / self.n_points)


@dataclass(frozen=True)
class ArcFitResult:
    """Arcs fitted to a point sequence: the fit-arcs result (docs/cli.md)."""

    method: FitMethod
    arcs: tuple[Arc, ...]
    total_error_mm: float
    average_error_mm: float
    point_errors_mm: FloatArray = field(compare=False, repr=False)
    """Distance (mm) of every input row to its arc's circle, in input order."""
    arc_of_point: npt.NDArray[np.int64] = field(compare=False, repr=False)
    """Index into ``arcs`` of every input row."""
    joined: bool = False
    """True when the arcs were refitted as one tangent-continuous chain (``join="tangent"``)."""

    def to_json(self) -> dict[str, Any]:
        """The fit-arcs JSON object: method, arcs, Eq. 1 and Eq. 2 (mm, degrees)."""
        return {
            "method": str(self.method),
            "joined": self.joined,
            "arcs": [
                {
                    "center_x_mm": a.center_x_mm,
                    "center_y_mm": a.center_y_mm,
                    "radius_mm": a.radius_mm,
                    "n_points": a.n_points,
                    "first_index": a.first_index,
                    "last_index": a.last_index,
                    "from_deg": a.from_deg,
                    "to_deg": a.to_deg,
                }
                for a in self.arcs
            ],
            "total_error_mm": self.total_error_mm,
            "average_error_mm": self.average_error_mm,
        }


# --------------------------------------------------------------------------- validation


def as_points_mm(points_mm: npt.ArrayLike) -> FloatArray:
    """Return ``points_mm`` as a float64 ``(n, 2)`` array (mm); FitError if not finite."""
    try:
        pts = np.asarray(points_mm, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FitError(f"points must be numbers (mm): {exc}") from exc
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise FitError(f"points must be an (n, 2) array of x, y in mm, got shape {pts.shape}")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise FitError(f"point {int(np.argmax(bad))} is not finite ({pts[bad][0].tolist()}); "
                       "remove rows without depth data")
    return pts


def _check_arc_points(pts: FloatArray, what: str = "an arc") -> None:
    """FitError unless ``pts`` can define a circle: ≥ 3 points, not collinear."""
    n = len(pts)
    if n < MIN_POINTS_PER_ARC:
        raise FitError(f"{what} needs at least {MIN_POINTS_PER_ARC} points, got {n}")
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0.0 or sv[1] <= COLLINEAR_RATIO * sv[0]:
        raise FitError(f"the {n} points of {what} are collinear: a flat surface has no arc")


def _check_radius(radius_mm: float, what: str) -> None:
    if not math.isfinite(radius_mm) or radius_mm > MAX_RADIUS_MM:
        raise FitError(f"the points of {what} are nearly collinear (fitted radius {radius_mm:.4g} mm > "
                       f"{MAX_RADIUS_MM:.0f} mm): a flat surface has no arc")


# --------------------------------------------------------------------------- errors (Eq. 1, Eq. 2)


def point_errors_mm(points_mm: FloatArray, center_x_mm: float, center_y_mm: float,
                    radius_mm: float) -> FloatArray:
    """Distance (mm) of each point to the nearest point of the circle: ``| |p − c| − R |``."""
    d = np.hypot(points_mm[:, 0] - center_x_mm, points_mm[:, 1] - center_y_mm)
    return np.asarray(np.abs(d - radius_mm), dtype=np.float64)


def total_error_mm(errors_mm: Sequence[FloatArray] | FloatArray) -> float:
    """Eq. 1: ``sqrt(Σ_i Σ_j e_ij²)`` over the point errors of every arc (mm)."""
    return math.sqrt(_sum_sq(errors_mm))


def average_error_mm(errors_mm: Sequence[FloatArray] | FloatArray) -> float:
    """Eq. 2: ``sqrt(Σ_i Σ_j e_ij² / MN)`` (mm), MN = the number of points over all arcs.

    The paper writes MN for arcs of equal size N; with unequal arcs the only reading that
    keeps Eq. 2 an average is the total point count.
    """
    n = _count(errors_mm)
    if n == 0:
        raise FitError("no points: the average error is undefined")
    return math.sqrt(_sum_sq(errors_mm) / n)


def _sum_sq(errors_mm: Sequence[FloatArray] | FloatArray) -> float:
    if isinstance(errors_mm, np.ndarray):
        return float(np.sum(np.square(errors_mm)))
    return float(sum(np.sum(np.square(e)) for e in errors_mm))


def _count(errors_mm: Sequence[FloatArray] | FloatArray) -> int:
    if isinstance(errors_mm, np.ndarray):
        return int(errors_mm.size)
    return sum(int(np.size(e)) for e in errors_mm)


# --------------------------------------------------------------------------- least squares


def _refine(pts: FloatArray, start: tuple[float, float, float]) -> tuple[FloatArray, float]:
    """Geometric least squares from ``start`` = (cx, cy, R) mm; returns (params, Σ e²)."""
    x = pts[:, 0]
    y = pts[:, 1]

    def residuals(p: FloatArray) -> FloatArray:
        return np.asarray(np.hypot(x - p[0], y - p[1]) - p[2], dtype=np.float64)

    def jacobian(p: FloatArray) -> FloatArray:
        dx = x - p[0]
        dy = y - p[1]
        d = np.maximum(np.hypot(dx, dy), _MIN_DISTANCE_MM)
        return np.column_stack((-dx / d, -dy / d, -np.ones_like(d)))

    sol = least_squares(residuals, np.asarray(start, dtype=np.float64), jac=jacobian, method="lm",
                        ftol=_LSQ_TOL, xtol=_LSQ_TOL, gtol=_LSQ_TOL)
    params = np.asarray(sol.x, dtype=np.float64)
    # A negative radius is the same circle traversed the other way: report it positive.
    params[2] = abs(params[2])
    errors = point_errors_mm(pts, float(params[0]), float(params[1]), float(params[2]))
    return params, float(np.sum(errors**2))


# --------------------------------------------------------------------------- fast: Taubin + LSQ


def taubin_circle(points_mm: FloatArray) -> tuple[float, float, float]:
    """Taubin's algebraic circle fit (SVD form): ``(cx_mm, cy_mm, R_mm)``, R may be inf.

    Taubin rather than Kåsa because Kåsa pulls the radius small on the short, one-sided arcs a
    camera sees of a thigh; Taubin is nearly free of that bias, non-iterative and as cheap.
    """
    mean = points_mm.mean(axis=0)
    xc = points_mm[:, 0] - mean[0]
    yc = points_mm[:, 1] - mean[1]
    z = xc * xc + yc * yc
    z_mean = float(z.mean())
    if z_mean == 0.0:
        return float(mean[0]), float(mean[1]), math.inf
    scale = 2.0 * math.sqrt(z_mean)
    design = np.column_stack(((z - z_mean) / scale, xc, yc))
    _, _, vt = np.linalg.svd(design, full_matrices=False)
    a1, a2, a3 = vt[2]
    a0 = a1 / scale  # coefficient of (x² + y²) in a0·z + a2·x + a3·y + a4 = 0
    a4 = -z_mean * a0
    if abs(a0) < np.finfo(np.float64).tiny:
        return float(mean[0]), float(mean[1]), math.inf
    cx = -a2 / (2.0 * a0) + mean[0]
    cy = -a3 / (2.0 * a0) + mean[1]
    radius = math.sqrt(max(a2 * a2 + a3 * a3 - 4.0 * a0 * a4, 0.0)) / (2.0 * abs(a0))
    return float(cx), float(cy), float(radius)


def fit_circle_fast(points_mm: npt.ArrayLike) -> CircleFit:
    """Taubin initial guess refined once by geometric least squares (mm)."""
    pts = as_points_mm(points_mm)
    _check_arc_points(pts)
    start = taubin_circle(pts)
    _check_radius(start[2], "an arc")
    params, ssr = _refine(pts, start)
    _check_radius(float(params[2]), "an arc")
    return CircleFit(float(params[0]), float(params[1]), float(params[2]), len(pts), ssr, FitMethod.FAST)


# --------------------------------------------------------------------------- paper: A2, A3, A1


def _distinct_consecutive(pts: FloatArray) -> FloatArray:
    """Drop points equal to their predecessor: a zero-length segment has no direction (A2, A3)."""
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.any(np.diff(pts, axis=0) != 0.0, axis=1)
    return pts[keep]


def paper_initial_radius(points_mm: npt.ArrayLike) -> tuple[float, float]:
    """Algorithm A2: ``(signed_radius_mm, turning_angle_rad)`` of the polyline through the points.

    The radius is the path length over the total turning angle between successive segments
    (s = R·φ). Headings come from atan2 and each turn is wrapped into (−π, π] — the
    pseudo-code's atan(dy/dx) divides by zero on a vertical segment and jumps by π where the
    heading crosses ±90°. The sign keeps the pseudo-code's convention: positive when the
    points run clockwise (left to right over the top of a thigh), negative otherwise; A3 uses
    it to put the centre on the correct side.
    """
    pts = _distinct_consecutive(as_points_mm(points_mm))
    if len(pts) < MIN_POINTS_PER_ARC:
        raise FitError(f"an arc needs at least {MIN_POINTS_PER_ARC} distinct points, got {len(pts)}")
    seg = np.diff(pts, axis=0)
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.angle(np.exp(1j * np.diff(heading)))  # wrap each turn into (−π, π]
    turning_angle = -float(np.sum(turn))  # pseudo-code line 5: += −(current − previous)
    length = float(np.sum(np.hypot(seg[:, 0], seg[:, 1])))
    if abs(turning_angle) < 1e-12:
        return math.inf, turning_angle
    return length / turning_angle, turning_angle


def paper_initial_center(points_mm: npt.ArrayLike, signed_radius_mm: float) -> tuple[float, float]:
    """Algorithm A3: mean of the points one radius along each segment's normal (mm).

    The normal is erected at the segment's midpoint (its perpendicular bisector passes through
    the centre of any circle through both ends); the pseudo-code erects it at the segment's
    first point, which shifts every estimate by half a segment along the tangent. The sign
    of ``signed_radius_mm`` (from A2) chooses the side: the right-hand normal (dy, −dx) for
    clockwise points, as in the pseudo-code, the left-hand one otherwise.
    """
    pts = _distinct_consecutive(as_points_mm(points_mm))
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    mid = 0.5 * (pts[1:] + pts[:-1])
    scale = signed_radius_mm / length  # pseudo-code line 4: modified_r = initial_radius / distance
    centres = np.column_stack((mid[:, 0] + scale * seg[:, 1], mid[:, 1] - scale * seg[:, 0]))
    c = centres.mean(axis=0)
    return float(c[0]), float(c[1])


def _three_point_circle(pts: FloatArray) -> tuple[float, float, float]:
    """Circle through the first, middle and last point (mm): A2's fallback for a zero turn."""
    (ax, ay), (bx, by), (cx, cy) = pts[0], pts[len(pts) // 2], pts[-1]
    d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    if d == 0.0:
        return float(pts[:, 0].mean()), float(pts[:, 1].mean()), math.inf
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
    uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    return float(ux), float(uy), float(math.hypot(ax - ux, ay - uy))


def paper_initial_guess(points_mm: npt.ArrayLike) -> tuple[float, float, float]:
    """Algorithms A2 then A3: the initial ``(cx_mm, cy_mm, R_mm)`` of Algorithm A1, R > 0."""
    pts = as_points_mm(points_mm)
    signed_radius, _ = paper_initial_radius(pts)
    if not math.isfinite(signed_radius):
        # Zero net turn (an S-shaped run of points): A2 has no radius; start from three points.
        return _three_point_circle(_distinct_consecutive(pts))
    cx, cy = paper_initial_center(pts, signed_radius)
    return cx, cy, abs(signed_radius)


def paper_grid_offsets_mm() -> FloatArray:
    """The A1 grid of start offsets (Δcx, Δcy, ΔR) in mm: 11³ = 1331 rows."""
    steps = np.arange(-PAPER_GRID_HALF_WIDTH_MM, PAPER_GRID_HALF_WIDTH_MM + PAPER_GRID_STEP_MM,
                      PAPER_GRID_STEP_MM, dtype=np.float64)
    grid = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1)
    return np.asarray(grid.reshape(-1, 3), dtype=np.float64)


def fit_circle_paper(points_mm: npt.ArrayLike) -> CircleFit:
    """Algorithm A1 for one arc: A2/A3 start, ±5 mm grid of least-squares refinements, best kept."""
    pts = as_points_mm(points_mm)
    _check_arc_points(pts)
    cx0, cy0, r0 = paper_initial_guess(pts)
    _check_radius(r0, "an arc")
    init = np.array([cx0, cy0, r0])
    best_params = init
    best_ssr = float(np.sum(point_errors_mm(pts, cx0, cy0, r0) ** 2))  # A1 line 12
    n_starts = 0
    for offset in paper_grid_offsets_mm():
        start = init + offset
        if start[2] <= 0.0:
            continue  # a start with a non-positive radius is no circle
        params, ssr = _refine(pts, (float(start[0]), float(start[1]), float(start[2])))
        n_starts += 1
        if ssr < best_ssr:
            best_params, best_ssr = params, ssr
    _check_radius(float(best_params[2]), "an arc")
    return CircleFit(float(best_params[0]), float(best_params[1]), float(best_params[2]), len(pts),
                     best_ssr, FitMethod.PAPER, n_starts)


def fit_circle(points_mm: npt.ArrayLike, method: FitMethod | str = FitMethod.FAST) -> CircleFit:
    """Fit one circle to the points (mm) with ``method`` ``fast`` or ``paper``."""
    m = parse_method(method)
    return fit_circle_paper(points_mm) if m is FitMethod.PAPER else fit_circle_fast(points_mm)


def parse_method(method: FitMethod | str) -> FitMethod:
    """``"fast"``/``"paper"`` → :class:`FitMethod`; InputError otherwise."""
    try:
        return FitMethod(method)
    except ValueError:
        raise InputError(f"unknown fit method {method!r}: use 'fast' or 'paper'") from None


def parse_arc_count(text: str | int) -> int | Literal["auto"]:
    """``"auto"`` or a positive integer (the ``--arcs`` and ArcFitRequest.arcs value)."""
    if isinstance(text, str) and text.strip().lower() == "auto":
        return "auto"
    try:
        n = int(text)
    except ValueError:
        raise InputError(f"arcs must be a positive integer or 'auto', got {text!r}") from None
    if n < 1:
        raise InputError(f"arcs must be at least 1, got {n}")
    return n


# --------------------------------------------------------------------------- several arcs


def polar_span_deg(points_mm: FloatArray, center_x_mm: float, center_y_mm: float) -> tuple[float, float]:
    """Polar angles (deg, about the centre, from +X) of the first and last point.

    ``from_deg`` is in (−180, 180]; ``to_deg`` = ``from_deg`` + the signed angle swept through
    the points in order (counter-clockwise positive), so it may leave (−180, 180] and
    ``to_deg − from_deg`` always gives the arc's extent and direction without ambiguity.
    """
    ang = np.arctan2(points_mm[:, 1] - center_y_mm, points_mm[:, 0] - center_x_mm)
    sweep = float(np.sum(np.angle(np.exp(1j * np.diff(ang))))) if len(ang) > 1 else 0.0
    start = math.degrees(float(ang[0]))
    if start <= -180.0:
        start += 360.0
    return start, start + math.degrees(sweep)


def segment_cost_matrix(points_mm: FloatArray, min_points: int = MIN_POINTS_PER_ARC) -> FloatArray:
    """``cost[i, j]`` = Σ e² (mm²) of a Taubin circle through rows i..j; inf where no arc fits.

    Runs shorter than ``min_points`` and (near-)collinear runs cost inf.

    The partition search uses the algebraic fit (no refinement) so that all O(n²) candidate
    arcs cost microseconds each; Taubin's geometric error is within noise of the refined one.
    """
    n = len(points_mm)
    cost = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(i + max(min_points, MIN_POINTS_PER_ARC) - 1, n):
            seg = points_mm[i:j + 1]
            cx, cy, r = taubin_circle(seg)
            if math.isfinite(r) and r <= MAX_RADIUS_MM:
                cost[i, j] = float(np.sum(point_errors_mm(seg, cx, cy, r) ** 2))
    return cost


def _runs_from_labels(labels: npt.ArrayLike, n: int) -> list[tuple[int, int]]:
    lab = np.asarray(labels)
    if lab.shape != (n,):
        raise InputError(f"labels must give one arc label per point: {lab.shape[0] if lab.ndim else 0} "
                         f"labels for {n} points")
    if not np.issubdtype(lab.dtype, np.integer):
        raise InputError("arc labels must be integers")
    runs: list[tuple[int, int]] = []
    seen: set[int] = set()
    start = 0
    for k in range(1, n + 1):
        if k == n or lab[k] != lab[start]:
            label = int(lab[start])
            if label in seen:
                raise InputError(f"arc label {label} appears in two separate runs of rows (row {start}): "
                                 "each arc must be a contiguous run of points along the surface")
            seen.add(label)
            runs.append((start, k - 1))
            start = k
    return runs


def fit_arcs(points_mm: npt.ArrayLike, *, labels: npt.ArrayLike | None = None,
             arcs: int | Literal["auto"] | None = None,
             method: FitMethod | str = FitMethod.FAST, join: ArcJoin | str = ArcJoin.NONE) -> ArcFitResult:
    """Fit one or more circular arcs to surface points (mm) in surface order.

    ``labels`` (one integer per row, each arc a contiguous run): the paper's manual
    clustering. Otherwise ``arcs`` = N contiguous arcs whose split points minimise Eq. 1, or
    ``"auto"`` (N chosen by :func:`imaging_host.arc_clustering.choose_arc_count`). Default:
    the labels if given, else one arc. With labels, ``arcs`` may only repeat their count.
    ``join`` = ``tangent``: two or more arcs are then refitted as one tangent-continuous chain
    (:func:`imaging_host.arc_spline.join_tangent`). Where that chain is refused, ``auto`` takes the
    best partition into fewer arcs whose chain holds (one arc at the last); a count or labels keep
    their arcs, independent (``ArcFitResult.joined`` says which).
    """
    m = parse_method(method)
    try:
        join = ArcJoin(join)
    except ValueError:
        raise InputError(f"unknown arc join {join!r}; use none or tangent") from None
    pts = as_points_mm(points_mm)
    n = len(pts)
    if n == 0:
        raise FitError("no points to fit")
    if labels is not None:
        runs = _runs_from_labels(labels, n)
        if arcs is not None and arcs != len(runs):
            raise InputError(f"the labels define {len(runs)} arcs but {arcs} arcs were asked for: "
                             "drop the labels or the arc count")
    elif arcs == "auto" and join is ArcJoin.TANGENT:
        # a chain refused (its points are no tangent-continuous curve of these arcs) falls back on the best
        # partition into fewer arcs, chained, down to one arc; only then on the chosen arcs left free. On
        # development subjects 0–19 the free arcs of a refused chain were worse than one arc on 7 of 7
        # (docs/paper-notes.md, "Arc chain").
        candidates = _auto_candidates(pts)
        chosen = _fit_runs(pts, candidates[0], m, join)   # its FitError is the fit's
        if chosen.joined or len(candidates[0]) == 1:
            return chosen
        for candidate in candidates[1:]:
            try:
                result = _fit_runs(pts, candidate, m, join)
            except FitError:
                continue   # a fallback that cannot be fitted is no fallback
            if result.joined or len(candidate) == 1:
                return result
        return chosen
    else:
        runs = _partition(pts, 1 if arcs is None else arcs)
    return _fit_runs(pts, runs, m, join)


def _fit_runs(pts: FloatArray, runs: Sequence[tuple[int, int]], m: FitMethod, join: ArcJoin) -> ArcFitResult:
    """One circle per run (rows first..last), then with ``join`` = tangent the chain of them where it holds."""
    fits: list[tuple[int, int, CircleFit]] = []
    for k, (first, last) in enumerate(runs):
        seg = pts[first:last + 1]
        what = f"arc {k + 1} (rows {first}–{last})"
        try:
            fits.append((first, last, fit_circle(seg, m)))
        except FitError as exc:
            raise FitError(f"{what}: {exc}") from exc
    if join is ArcJoin.TANGENT and len(fits) > 1:
        chain = join_tangent(pts, runs, [(f.center_x_mm, f.center_y_mm, f.radius_mm) for _, _, f in fits],
                             MAX_RADIUS_MM)
        if chain is not None:
            return _result(pts, [_chain_arc(first, last, c) for (first, last), c in zip(runs, chain, strict=True)],
                           m, joined=True)
    return _result(pts, [_free_arc(pts, first, last, fit) for first, last, fit in fits], m)


def _partition(pts: FloatArray, arcs: int | Literal["auto"]) -> list[tuple[int, int]]:
    n = len(pts)
    if arcs != "auto" and (not isinstance(arcs, int) or arcs < 1):
        raise InputError(f"arcs must be a positive integer or 'auto', got {arcs!r}")
    if arcs == 1:
        return [(0, n - 1)]
    if arcs == "auto":
        return _partition_auto(pts)
    max_arcs = n // MIN_POINTS_PER_ARC
    if arcs > max_arcs:
        raise FitError(f"{arcs} arcs of at least {MIN_POINTS_PER_ARC} points each need at least "
                       f"{arcs * MIN_POINTS_PER_ARC} points, got {n}")
    best = best_partitions(segment_cost_matrix(pts), arcs).get(arcs)
    if best is None or not math.isfinite(best.cost):
        raise FitError(f"the {n} points cannot be split into {arcs} arcs that are not collinear")
    return list(best.runs)


def _partition_auto(pts: FloatArray) -> list[tuple[int, int]]:
    """Runs of the N (1..AUTO_MAX_ARCS, arcs ≥ AUTO_MIN_POINTS_PER_ARC points) with the lowest BIC."""
    return _auto_candidates(pts)[0]


def _auto_candidates(pts: FloatArray) -> list[list[tuple[int, int]]]:
    """The runs of the N :func:`choose_arc_count` chooses, then of each smaller feasible N down to one arc."""
    n = len(pts)
    limit = min(AUTO_MAX_ARCS, n // AUTO_MIN_POINTS_PER_ARC)
    if limit <= 1:
        return [[(0, n - 1)]]  # too few points to consider a split; fit_circle checks the rest
    partitions = best_partitions(segment_cost_matrix(pts, AUTO_MIN_POINTS_PER_ARC), limit)
    feasible = {k: p for k, p in partitions.items() if math.isfinite(p.cost)}
    if not feasible:
        return [[(0, n - 1)]]  # every candidate run is flat: let the one-arc fit say why
    chosen = choose_arc_count({k: p.cost for k, p in feasible.items()}, n)
    out = [list(feasible[k].runs) for k in sorted(feasible, reverse=True) if k <= chosen]
    if len(out[-1]) > 1:
        out.append([(0, n - 1)])
    return out


def _result(pts: FloatArray, arcs: Sequence[Arc], method: FitMethod, joined: bool = False) -> ArcFitResult:
    """The result of ``arcs`` (each with its rows): every row's distance to its arc's circle, and Eq. 1–2."""
    errors = np.zeros(len(pts))
    arc_of_point = np.zeros(len(pts), dtype=np.int64)
    for k, a in enumerate(arcs):
        rows = slice(a.first_index, a.last_index + 1)
        errors[rows] = point_errors_mm(pts[rows], a.center_x_mm, a.center_y_mm, a.radius_mm)
        arc_of_point[rows] = k
    return ArcFitResult(method=method, arcs=tuple(arcs), total_error_mm=total_error_mm(errors),
                        average_error_mm=average_error_mm(errors), point_errors_mm=errors,
                        arc_of_point=arc_of_point, joined=joined)


def _free_arc(pts: FloatArray, first: int, last: int, fit: CircleFit) -> Arc:
    """An arc fitted on its own: its ends are the polar angles of its first and last row."""
    from_deg, to_deg = polar_span_deg(pts[first:last + 1], fit.center_x_mm, fit.center_y_mm)
    return Arc(center_x_mm=fit.center_x_mm, center_y_mm=fit.center_y_mm, radius_mm=fit.radius_mm,
               n_points=last - first + 1, first_index=first, last_index=last, from_deg=from_deg, to_deg=to_deg)


def _chain_arc(first: int, last: int, c: ChainArc) -> Arc:
    """An arc of a tangent-continuous chain: its ends are the chain's joints."""
    return Arc(center_x_mm=c.center_x_mm, center_y_mm=c.center_y_mm, radius_mm=c.radius_mm,
               n_points=last - first + 1, first_index=first, last_index=last, from_deg=c.from_deg, to_deg=c.to_deg)
