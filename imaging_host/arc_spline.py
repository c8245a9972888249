"""Joining fitted arcs into one tangent-continuous curve (an arc spline), beyond the paper.

The paper fits each arc of a partition on its own (Algorithm A1). Arcs fitted that way do not meet
(docs/paper-notes.md, Table 1), and at their ends, where each is fitted worst, their normals differ
by 1–2° on an elliptical thigh. The planner hands over from one to the next there, so the probe
jumps in r and ψ. This module refits the same partition as one chain of circular arcs. Each arc
starts where the previous one ends, along its tangent. It is the least-squares fit of

    start point (x₀, y₀), start tangent angle α₀, and for each arc its signed curvature κᵢ and length Lᵢ

to the points, each point's residual its distance to its own arc's circle. Arc i's centre is
Sᵢ + (1/κᵢ)·(−sin αᵢ, cos αᵢ), and it ends at the angle αᵢ₊₁ = αᵢ + κᵢ·Lᵢ, on the same circle. So
consecutive arcs share their end point and their normal there: the plan along them is continuous in
r and ψ. What is left at a joint is the step in curvature.

SciPy's ``least_squares`` does the solve, started from the independent fits. A chain that does not
converge, or fits the points clearly worse than the independent arcs, is not used (None).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

FloatArray = npt.NDArray[np.float64]

MAX_RMS_RATIO = 1.5
"""A chain whose RMS residual is more than this times the independent arcs' is refused: the points
do not lie on a tangent-continuous curve of these arcs (a kink in the surface, or a bad partition)."""


@dataclass(frozen=True)
class ChainArc:
    """One arc of a tangent-continuous chain: its circle (centre, radius mm) and the polar angles
    (deg, about its own centre) of its start and end, ``to_deg − from_deg`` the signed sweep."""

    center_x_mm: float
    center_y_mm: float
    radius_mm: float
    from_deg: float
    to_deg: float


def _chain(params: FloatArray, n_arcs: int) -> list[tuple[float, float, float, float, float]]:
    """(cx, cy, signed radius, start tangent angle, end tangent angle) of each arc of the chain (mm, rad)."""
    sx, sy, alpha = float(params[0]), float(params[1]), float(params[2])
    out = []
    for k, length in zip(params[3:3 + n_arcs], params[3 + n_arcs:3 + 2 * n_arcs], strict=True):
        radius = 1.0 / float(k)
        cx, cy = sx - radius * math.sin(alpha), sy + radius * math.cos(alpha)
        end = alpha + float(k) * float(length)
        out.append((cx, cy, radius, alpha, end))
        sx, sy, alpha = cx + radius * math.sin(end), cy - radius * math.cos(end), end
    return out


def _start(points_mm: FloatArray, runs: Sequence[tuple[int, int]],
           circles: Sequence[tuple[float, float, float]]) -> FloatArray | None:
    """The chain's parameters from independent circles (cx, cy, R mm) of each run: the first point
    projected on the first circle, each arc's curvature signed by its sweep, and its length."""
    curvatures, lengths = [], []
    for (first, last), (cx, cy, radius) in zip(runs, circles, strict=True):
        sweep = _points_sweep_rad(points_mm[first], points_mm[last], cx, cy)
        if sweep == 0.0 or radius <= 0.0:
            return None
        curvatures.append(math.copysign(1.0 / radius, sweep))
        lengths.append(abs(sweep) * radius)
    cx, cy, radius = circles[0]
    u = points_mm[0] - (cx, cy)
    norm = float(np.hypot(*u))
    if norm == 0.0:
        return None
    sx, sy = cx + radius * u[0] / norm, cy + radius * u[1] / norm
    signed = 1.0 / curvatures[0]
    alpha = math.atan2((sx - cx) / signed, -(sy - cy) / signed)   # S − C = R·(sin α, −cos α)
    return np.array([sx, sy, alpha, *curvatures, *lengths], dtype=np.float64)


def join_tangent(points_mm: FloatArray, runs: Sequence[tuple[int, int]],
                 circles: Sequence[tuple[float, float, float]], max_radius_mm: float) -> list[ChainArc] | None:
    """Refit the runs (first, last row, inclusive; in surface order) of ``points_mm`` (n × 2, mm) as one
    tangent-continuous chain of arcs, started from their independent circles (cx, cy, R mm).

    None when the chain cannot be used: the solve fails, an arc's radius exceeds ``max_radius_mm``, an
    arc runs against its own points, or the RMS residual is more than :data:`MAX_RMS_RATIO` times the
    independent circles'. Each arc's ``to_deg − from_deg`` is within half a turn."""
    n = len(runs)
    if n < 2:
        return None
    x0 = _start(points_mm, runs, circles)
    if x0 is None:
        return None

    def residuals(params: FloatArray) -> FloatArray:
        parts = []
        for (first, last), (cx, cy, radius, _, _) in zip(runs, _chain(params, n), strict=True):
            seg = points_mm[first:last + 1]
            parts.append(np.hypot(seg[:, 0] - cx, seg[:, 1] - cy) - abs(radius))
        return np.concatenate(parts)

    try:
        sol = least_squares(residuals, x0, method="lm", x_scale="jac")
    except (ValueError, FloatingPointError, ZeroDivisionError):
        return None
    if not (sol.success and np.all(np.isfinite(sol.x))):
        return None
    independent = np.concatenate([
        np.hypot(points_mm[first:last + 1, 0] - cx, points_mm[first:last + 1, 1] - cy) - r
        for (first, last), (cx, cy, r) in zip(runs, circles, strict=True)])
    rms_chain = float(np.sqrt(np.mean(sol.fun ** 2)))
    rms_independent = float(np.sqrt(np.mean(independent ** 2)))
    if rms_chain > MAX_RMS_RATIO * max(rms_independent, 1e-9):
        return None
    out = []
    for (first, last), (cx, cy, radius, start, end) in zip(runs, _chain(sol.x, n), strict=True):
        if abs(radius) > max_radius_mm:
            return None
        # The residuals are periodic in each arc's length: a whole turn more brings its end, and the rest
        # of the chain, back where it was. So the solve knows each sweep only modulo a turn, and on about
        # one fit in twenty of the simulated camera's views of drawn subjects it came back some turns long
        # (−15 871° for a 61° arc), which the planner, ordering arcs by their middles and handing over at
        # their ends, took for another arc. The arc through the points is the one under half a turn.
        sweep = math.remainder(end - start, 2.0 * math.pi)
        if sweep * _points_sweep_rad(points_mm[first], points_mm[last], cx, cy) <= 0.0:
            # the chain runs against its own points there (seen once: an arc turning back 52° through
            # the thigh's top): not a curve of these arcs
            return None
        # polar angle about the centre of the point at tangent angle α: S − C = R·(sin α, −cos α)
        from_deg = math.degrees(math.atan2(-radius * math.cos(start), radius * math.sin(start)))
        out.append(ChainArc(cx, cy, abs(radius), from_deg, from_deg + math.degrees(sweep)))
    return out


def _points_sweep_rad(first_mm: FloatArray, last_mm: FloatArray, cx_mm: float, cy_mm: float) -> float:
    """The signed angle (rad, counter-clockwise positive, within half a turn) from a run's first point to
    its last about the centre (cx, cy) (mm)."""
    v0 = first_mm - (cx_mm, cy_mm)
    v1 = last_mm - (cx_mm, cy_mm)
    return math.atan2(float(v0[0] * v1[1] - v0[1] * v1[0]), float(v0 @ v1))
