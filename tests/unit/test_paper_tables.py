"""The code's results against the paper's tables (Kim, Kim & Choi 2020; docs/paper-notes.md).

Each test feeds the paper's numbers through the function production uses — the scan summary's
thickness statistics, the fitter's Eq. 1 and Eq. 2, the arc fitter on camera-like points of the
paper's arcs, the shipped phantoms — and compares with what the paper printed. Where the paper
and the code differ on purpose (Table 4's SD, Tables 1 and 3's "average error"), the test pins
both: the code's value and the paper's arithmetic, so a change on either side is seen.
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import numpy as np
import pytest

from imaging_host import arcfit as af
from imaging_host.scan_summary import FrameThickness, thickness_stats
from sim_devices.world.phantom import load_phantom

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

# Table 4: muscle thickness (mm) at θ = 70…120° (50° and 60° unreadable) by four operators.
TABLE4_THETA_DEG = [70.0, 80.0, 90.0, 100.0, 110.0, 120.0]
TABLE4 = {
    1: [27.54, 26.41, 24.52, 24.53, 26.41, 26.43],
    2: [27.47, 26.45, 24.90, 24.56, 26.11, 26.22],
    3: [27.73, 26.86, 24.56, 24.64, 25.84, 25.47],
    4: [27.73, 27.16, 24.90, 25.66, 25.84, 26.22],
}
TABLE4_PRINTED = {1: (25.97, 1.09), 2: (25.95, 0.97), 3: (25.85, 1.14), 4: (26.25, 0.94)}
TABLE4_AVERAGE_ROW = [27.62, 26.72, 24.72, 24.84, 26.05, 26.08]
TABLE4_OVERALL = (26.01, 1.00)

# Table 2: stiffness (N/mm) of seven subjects by Eq. 20, and its average; §3.1: the 3 % gelatin.
TABLE2 = [0.602, 0.902, 0.886, 0.269, 0.497, 0.848, 0.344]
TABLE2_AVERAGE = 0.621
GELATIN_3PCT_N_PER_MM = 0.676

# Tables 1 and 3: (what, points over all arcs, total error mm, "average error" mm) as printed.
ERROR_TABLES = [
    ("Table 1, 1 arc", 32, 6.34, 0.19),
    ("Table 1, 2 arcs", 32, 1.22, 0.04),
    ("Table 3, 1 arc", 29, 5.28, 0.18),
]
TABLE3_ARC = (58.75, 4.37, -25.65)                               # radius, centre x, centre y (mm)
TABLE1_TWO_ARCS = [(73.62, -2.20, -56.89), (51.42, -5.79, -35.85)]

PRINTED_MM = 0.01
"""One unit of the second decimal: the paper rounds some values and truncates others (24.8475 is
printed 24.84, 27.6175 is 27.62; 26.005 is 26.01), so a tighter bound would be a tie decided by
rounding."""


def _truncate(x: float, digits: int = 2) -> float:
    f = 10**digits
    return math.trunc(x * f) / f


def _frames(values_by_theta: list[tuple[float, float]]) -> list[FrameThickness]:
    """Accepted, in-contact frames as the imaging host counts them (θ deg, thickness mm)."""
    return [FrameThickness(theta_deg=t, z_mm=105.4, accepted=True, thickness_mm=v) for t, v in values_by_theta]


# --------------------------------------------------------------------------- Table 4


@pytest.mark.parametrize("op", sorted(TABLE4))
def test_scan_summary_mean_of_one_operator_is_table4s_and_its_sd_is_the_sample_sd(op: int) -> None:
    values = TABLE4[op]
    stats = thickness_stats(_frames(list(zip(TABLE4_THETA_DEG, values, strict=True))))
    mean_printed, sd_printed = TABLE4_PRINTED[op]
    assert stats.n_frames_measured == 6 and stats.n_frames_rejected == 0
    assert abs(stats.mean_mm - mean_printed) <= PRINTED_MM
    # sarcoscan reports the sample SD (÷ N−1); the paper printed the population SD truncated
    assert stats.std_mm == pytest.approx(statistics.stdev(values), rel=1e-12)
    assert _truncate(statistics.pstdev(values)) == pytest.approx(sd_printed, abs=1e-9)
    assert stats.std_mm - sd_printed > 0.05


def test_scan_summary_per_angle_bins_are_table4s_columns_and_average_row() -> None:
    frames = _frames([(t, v) for values in TABLE4.values() for t, v in zip(TABLE4_THETA_DEG, values, strict=True)])
    stats = thickness_stats(frames)
    rows = stats.per_angle
    assert [row.theta_deg for row in rows] == TABLE4_THETA_DEG
    assert [row.n for row in rows] == [4] * 6
    for row, printed in zip(rows, TABLE4_AVERAGE_ROW, strict=True):
        assert abs(row.thickness_mm - printed) <= PRINTED_MM, row
    # equal counts per angle: the mean over every frame is the mean of the average row (26.005)
    assert abs(stats.mean_mm - TABLE4_OVERALL[0]) <= PRINTED_MM
    column_means = [row.thickness_mm for row in rows]
    # the paper's ± 1.00 is the population SD of the average row, truncated (1.009)
    assert _truncate(statistics.pstdev(column_means)) == pytest.approx(TABLE4_OVERALL[1], abs=1e-9)


def test_scan_summary_bins_frames_around_table4s_angles() -> None:
    """Frames within ± 5° of 70° count in the 70° column, as an operator reading the image at 70° would."""
    stats = thickness_stats(_frames([(65.0, 27.0), (69.5, 27.5), (74.9, 28.0), (75.0, 26.0)]))
    assert [(row.theta_deg, row.n) for row in stats.per_angle] == [(70.0, 3), (80.0, 1)]
    assert stats.per_angle[0].thickness_mm == pytest.approx(27.5)


# --------------------------------------------------------------------------- Tables 1 and 3


@pytest.mark.parametrize(("what", "n", "total", "average"), ERROR_TABLES, ids=[t[0] for t in ERROR_TABLES])
def test_fitter_eq1_gives_the_tables_total_and_eq2_is_not_the_tables_average(
        what: str, n: int, total: float, average: float) -> None:
    """Errors with the table's total: the code's Eq. 1 is that total; its Eq. 2 (total/√N) is not the printed column."""
    errors = np.full(n, total / math.sqrt(n))
    assert af.total_error_mm([errors]) == pytest.approx(total, rel=1e-12)
    eq2 = af.average_error_mm([errors])
    assert eq2 == pytest.approx(total / math.sqrt(n), rel=1e-12)
    # the printed "average error" is total/N (docs/paper-notes.md, arc fitting); Table 1 truncates
    assert abs(total / n - average) <= PRINTED_MM
    assert abs(eq2 - average) > 0.1


def test_fitter_recovers_table3s_arc_from_camera_like_points_of_it() -> None:
    pts = np.loadtxt(EXAMPLES / "phantom_z105.csv", delimiter=",", skiprows=1)
    res = af.fit_arcs(pts[:, :2], arcs=1)
    (arc,) = res.arcs
    radius, cx, cy = TABLE3_ARC
    assert arc.n_points == 29
    assert arc.radius_mm == pytest.approx(radius, abs=1.0)
    assert math.hypot(arc.center_x_mm - cx, arc.center_y_mm - cy) < 1.0


def test_fitter_recovers_table1s_two_arcs_from_the_manual_clustering() -> None:
    pts = np.loadtxt(EXAMPLES / "pigdoll_z100.csv", delimiter=",", skiprows=1)
    res = af.fit_arcs(pts[:, :2], labels=pts[:, 2].astype(np.int64))
    assert [a.n_points for a in res.arcs] == [16, 16]   # "first half … 1st arc, the remaining … 2nd arc"
    for arc, (radius, cx, cy) in zip(res.arcs, TABLE1_TWO_ARCS, strict=True):
        assert arc.radius_mm == pytest.approx(radius, abs=3.0)
        assert math.hypot(arc.center_x_mm - cx, arc.center_y_mm - cy) < 3.0
    one = af.fit_arcs(pts[:, :2], arcs=1)
    # as in Table 1: two arcs fit the doll's back far better than one
    assert res.total_error_mm < one.total_error_mm / 3


# --------------------------------------------------------------------------- Tables 2 and 3: the phantoms


def test_table2_average() -> None:
    assert abs(statistics.mean(TABLE2) - TABLE2_AVERAGE) < 0.001  # 0.6211


def test_shipped_ham_gelatin_phantom_is_table3s_arc_at_the_3pct_gelatin_stiffness_with_table4s_muscle() -> None:
    p = load_phantom("ham_gelatin")
    radius, cx, cy = TABLE3_ARC
    assert (p.radius_mm, p.center_x_mm, p.center_y_mm) == (radius, cx, cy)
    assert p.stiffness_n_per_mm == GELATIN_3PCT_N_PER_MM
    assert abs(p.muscle_mm - TABLE4_OVERALL[0]) < 0.05
    assert p.covers_z(105.4)                                        # the paper's scan height


@pytest.mark.parametrize("name", ["thigh_healthy", "thigh_sarcopenic"])
def test_shipped_thighs_are_inside_table2s_stiffness_range(name: str) -> None:
    assert min(TABLE2) <= load_phantom(name).stiffness_n_per_mm <= max(TABLE2)
