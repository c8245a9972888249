"""Splitting a point sequence into contiguous arcs (the paper clustered by hand; §2.2.1).

Pure functions on a segment cost matrix: ``cost[i, j]`` is the Eq. 1 error squared (mm²) of
one circle fitted to rows i..j inclusive, ``inf`` where no arc can be fitted. Dynamic
programming finds, for every N up to a limit, the N contiguous runs covering all rows whose
summed cost — Eq. 1 squared of the whole fit — is least. ``auto`` picks N by the Bayesian
information criterion with a noise floor.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

AUTO_MAX_ARCS = 6
"""``auto`` considers 1..6 arcs: a thigh cross-section seen from above needs two or three."""

AUTO_NOISE_FLOOR_MM = 0.05
"""RMS error below which a fit counts as perfect in the ``auto`` criterion (mm). Far below a
depth camera's noise (≈ 0.3–1 mm at 0.45 m), it keeps noise-free data — where the residual
of one circle is rounding error — from being split to chase ever smaller round-off."""

PARAMS_PER_ARC = 3
"""Centre x, centre y and radius."""

PARAMS_PER_BREAK = 3
"""Each split point is chosen from the data by a search over every row, which fits noise far
better than one continuous parameter would: plain BIC (1 per break) split a noisy circle in
10–33 % of trials. 3 per break was measured best (docs/paper-notes.md (arc fitting), "auto")."""

AUTO_MIN_POINTS_PER_ARC = 6
"""``auto`` considers only arcs of ≥ 6 points: any 3 points fit a circle exactly, so tiny arcs
swallow noise at no cost and the criterion would split a plain circle (measured)."""


@dataclass(frozen=True)
class Partition:
    """N contiguous runs ``(first_row, last_row)`` (inclusive) and their summed cost (mm²)."""

    runs: tuple[tuple[int, int], ...]
    cost: float


def best_partitions(cost: npt.NDArray[np.float64], max_arcs: int) -> dict[int, Partition]:
    """For N = 1..``max_arcs``: the N-run partition of all rows with the least total cost.

    O(N·n²) time over the (n, n) cost matrix. A count with no finite partition maps to a
    Partition of cost ``inf`` and no runs.
    """
    n = cost.shape[0]
    if cost.shape != (n, n) or max_arcs < 1:
        raise ValueError(f"need a square cost matrix and max_arcs ≥ 1, got {cost.shape}, {max_arcs}")
    # best[k, j]: least cost of k+1 runs covering rows 0..j; back[k, j]: first row of the last run.
    best = np.full((max_arcs, n), np.inf)
    back = np.zeros((max_arcs, n), dtype=np.int64)
    best[0] = cost[0]
    for k in range(1, max_arcs):
        for j in range(n):
            # last run = rows i..j, i ≥ 1; previous k runs cover rows 0..i-1
            candidates = best[k - 1, : j] + cost[1 : j + 1, j]
            if candidates.size == 0:
                continue
            i_minus_1 = int(np.argmin(candidates))
            best[k, j] = candidates[i_minus_1]
            back[k, j] = i_minus_1 + 1
    out: dict[int, Partition] = {}
    for k in range(max_arcs):
        total = float(best[k, n - 1])
        if not math.isfinite(total):
            out[k + 1] = Partition((), math.inf)
            continue
        runs: list[tuple[int, int]] = []
        j = n - 1
        for level in range(k, -1, -1):
            i = int(back[level, j]) if level > 0 else 0
            runs.append((i, j))
            j = i - 1
        out[k + 1] = Partition(tuple(reversed(runs)), total)
    return out


def information_criterion(sum_sq_mm2: float, n_points: int, n_arcs: int) -> float:
    """BIC of an N-arc fit with Gaussian errors: ``n·ln(RSS/n) + k·ln n``, k = 3N + 3(N − 1).

    RSS/n is floored at :data:`AUTO_NOISE_FLOOR_MM` squared (see there).
    """
    mean_sq = max(sum_sq_mm2 / n_points, AUTO_NOISE_FLOOR_MM**2)
    k = PARAMS_PER_ARC * n_arcs + PARAMS_PER_BREAK * (n_arcs - 1)
    return n_points * math.log(mean_sq) + k * math.log(n_points)


def choose_arc_count(costs: Mapping[int, float], n_points: int) -> int:
    """The N among ``costs`` (N → least Σ e², mm²) with the lowest BIC; ties go to fewer arcs."""
    finite = {k: c for k, c in costs.items() if math.isfinite(c)}
    if not finite:
        raise ValueError("no arc count has a finite cost")
    return min(sorted(finite), key=lambda k: information_criterion(finite[k], n_points, k))
