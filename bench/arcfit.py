"""Arc fitting bench: speed and quality of ``fast`` vs ``paper`` on camera-like points.

``python -m bench.arcfit [--trials N] [--quick]`` prints a table and writes
``bench/results/arcfit.json``. Cases: the phantom arc of Table 3 (29 points, 1 arc), a
130 mm-diameter circle (32 points, 1 arc) and the two-arc pig doll (32 points, labelled
16 + 16), each seen by the paper's camera (see ``examples/make_examples.py``). Quality is
against the known truth; times are the median wall time of one :func:`fit_arcs` call.
Also: how often ``--arcs auto`` picks the right number of arcs.
"""

from __future__ import annotations

import argparse
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.common import median_ms, report
from examples.make_examples import PHANTOM, ArcPiece, camera_view_points, pigdoll_pieces
from imaging_host.arcfit import ArcFitResult, fit_arcs

FloatArray = npt.NDArray[np.float64]

DOLL_CIRCLE = ArcPiece(center_x_mm=-5.0, center_y_mm=-50.0, radius_mm=65.0, from_deg=0.0, to_deg=180.0)
"""A round 130 mm-diameter section, for a one-arc case with 32 points and a known truth."""


@dataclass(frozen=True)
class Case:
    """One bench case: the true pieces, points per piece, and whether the fit gets the labels."""

    name: str
    pieces: tuple[ArcPiece, ...]
    counts: tuple[int, ...]
    labelled: bool


CASES = (
    Case("phantom, 29 pts, 1 arc", (PHANTOM,), (29,), False),
    Case("circle, 32 pts, 1 arc", (DOLL_CIRCLE,), (32,), False),
    Case("pig doll, 32 pts, 2 arcs", pigdoll_pieces(), (16, 16), True),
)


def _sample(case: Case, seed: int) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    return camera_view_points(list(case.pieces), list(case.counts), np.random.default_rng(seed))


def _fit(case: Case, points: FloatArray, labels: npt.NDArray[np.int64], method: str) -> ArcFitResult:
    return fit_arcs(points, labels=labels if case.labelled else None, method=method)


def _quality(case: Case, res: ArcFitResult) -> tuple[float, float]:
    """Worst centre error and worst |radius error| (mm) over the arcs of one fit."""
    centre = max(math.hypot(a.center_x_mm - p.center_x_mm, a.center_y_mm - p.center_y_mm)
                 for a, p in zip(res.arcs, case.pieces, strict=True))
    radius = max(abs(a.radius_mm - p.radius_mm) for a, p in zip(res.arcs, case.pieces, strict=True))
    return centre, radius


def bench_case(case: Case, method: str, trials: int, reps: int) -> tuple[list[Any], list[ArcFitResult]]:
    """One table row (times in ms, errors in mm, means over ``trials`` noisy samples) and the fits."""
    samples = [_sample(case, seed) for seed in range(trials)]
    points, labels = samples[0]
    fit_ms = median_ms(lambda: _fit(case, points, labels, method), reps)
    fits = [_fit(case, p, lab, method) for p, lab in samples]
    quality = [_quality(case, r) for r in fits]
    row = [case.name, method, fit_ms,
           statistics.fmean(q[0] for q in quality), statistics.fmean(q[1] for q in quality),
           statistics.fmean(r.total_error_mm for r in fits), statistics.fmean(r.average_error_mm for r in fits)]
    return row, fits


def _max_disagreement_mm(a: Sequence[ArcFitResult], b: Sequence[ArcFitResult]) -> float:
    return max(max(abs(x.center_x_mm - y.center_x_mm), abs(x.center_y_mm - y.center_y_mm),
                   abs(x.radius_mm - y.radius_mm))
               for ra, rb in zip(a, b, strict=True) for x, y in zip(ra.arcs, rb.arcs, strict=True))


def auto_accuracy(trials: int) -> dict[str, float]:
    """Fraction of noisy samples for which ``arcs="auto"`` finds the true number of arcs."""
    out: dict[str, float] = {}
    for case in (CASES[0], CASES[1], CASES[2]):
        truth = len(case.pieces)
        hits = sum(len(fit_arcs(_sample(case, 10_000 + s)[0], arcs="auto").arcs) == truth for s in range(trials))
        out[f"{case.name} -> {truth}"] = hits / trials
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the bench; ``--quick`` for a smoke run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10, help="noisy samples per case for quality")
    parser.add_argument("--quick", action="store_true", help="few trials and repetitions")
    args = parser.parse_args(argv)
    trials = 2 if args.quick else args.trials
    fast_reps, paper_reps = (20, 1) if args.quick else (300, 5)
    rows: list[list[Any]] = []
    ratios: dict[str, float] = {}
    disagreement: dict[str, float] = {}
    for case in CASES:
        fast_row, fast_fits = bench_case(case, "fast", trials, fast_reps)
        paper_row, paper_fits = bench_case(case, "paper", trials, paper_reps)
        rows += [fast_row, paper_row]
        ratios[case.name] = paper_row[2] / fast_row[2]
        disagreement[case.name] = _max_disagreement_mm(fast_fits, paper_fits)
        rows.append([case.name, "paper/fast", ratios[case.name], None, None, None, None])
    auto = auto_accuracy(10 if args.quick else 60)
    path = report("arcfit", ["case", "method", "median_ms", "centre_err_mm", "radius_err_mm",
                             "eq1_total_mm", "eq2_average_mm"], rows,
                  extra={"trials": trials, "paper_over_fast": ratios,
                         "max_fast_paper_disagreement_mm": disagreement, "auto_accuracy": auto,
                         "noise": "camera-like: 0.3 mm along the ray, 0.1 mm across, 0.01 mm rounding"})
    print(f"max |fast - paper| (centre x, y, radius) per case, mm: {disagreement}")
    print(f"auto picks the true arc count: {auto}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
