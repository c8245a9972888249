"""The paper's tables checked against their own arithmetic (docs/paper-notes.md, Tables 2 and 4)."""

from __future__ import annotations

import math
import statistics

import pytest

# Table 4 (Kim, Kim & Choi 2020): muscle thickness (mm) at θ = 70…120° by four operators.
TABLE4 = {
    1: [27.54, 26.41, 24.52, 24.53, 26.41, 26.43],
    2: [27.47, 26.45, 24.90, 24.56, 26.11, 26.22],
    3: [27.73, 26.86, 24.56, 24.64, 25.84, 25.47],
    4: [27.73, 27.16, 24.90, 25.66, 25.84, 26.22],
}
TABLE4_PRINTED = {1: (25.97, 1.09), 2: (25.95, 0.97), 3: (25.85, 1.14), 4: (26.25, 0.94)}
TABLE4_AVERAGE_ROW = [27.62, 26.72, 24.72, 24.84, 26.05, 26.08]
TABLE2 = [0.602, 0.902, 0.886, 0.269, 0.497, 0.848, 0.344]


def _truncate(x: float, digits: int = 2) -> float:
    f = 10**digits
    return math.trunc(x * f) / f


@pytest.mark.parametrize("op", sorted(TABLE4))
def test_table4_operator_sd_is_the_population_sd_truncated(op: int) -> None:
    values = TABLE4[op]
    mean, sd_printed = TABLE4_PRINTED[op]
    assert round(statistics.mean(values), 2) == pytest.approx(mean, abs=0.005)
    # the sample SD (÷ N−1) does not match; the population SD (÷ N) truncated to 2 decimals does
    assert _truncate(statistics.pstdev(values)) == pytest.approx(sd_printed, abs=1e-9)
    assert abs(statistics.stdev(values) - sd_printed) > 0.05


def test_table4_average_row_and_overall() -> None:
    columns = [statistics.mean(c) for c in zip(*TABLE4.values(), strict=True)]
    assert [round(c, 2) for c in columns] == pytest.approx(TABLE4_AVERAGE_ROW, abs=0.011)
    assert round(statistics.mean(columns), 2) == pytest.approx(26.01, abs=0.005)   # abstract: 26.01
    assert _truncate(statistics.pstdev(columns)) == pytest.approx(1.00, abs=1e-9)  # abstract: ± 1.00


def test_table2_average() -> None:
    assert round(statistics.mean(TABLE2), 3) == 0.621


def test_table1_and_3_average_error_is_total_over_n_not_eq2() -> None:
    # Eq. 2 gives total/sqrt(MN); the tables print total/(MN).
    for total, n, printed in ((6.34, 32, 0.19), (1.22, 32, 0.04), (5.28, 29, 0.18)):
        assert round(total / n, 2) == pytest.approx(printed, abs=0.011)
        assert abs(total / math.sqrt(n) - printed) > 0.1
