"""Arc fitting: the paper's Algorithms A1–A3, the fast fit, Eq. 1–2, clustering, degenerate input."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from examples.make_examples import PHANTOM, ArcPiece, camera_view_points, make_examples, pigdoll_pieces
from imaging_host import arc_clustering as ac
from imaging_host import arcfit as af
from shared_schema.errors import FitError, InputError

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
AGREE_MM = 1e-3


def arc_points(cx: float, cy: float, r: float, from_deg: float, to_deg: float, n: int,
               noise_mm: float = 0.0, seed: int = 0) -> np.ndarray:
    """n points from from_deg to to_deg (in that order) on a circle, unequal spacing, radial noise."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n)
    t[1:-1] += rng.uniform(-0.3, 0.3, n - 2) / (n - 1)
    ang = np.radians(from_deg + (to_deg - from_deg) * t)
    rad = r + rng.normal(0.0, noise_mm, n) if noise_mm else np.full(n, r)
    return np.column_stack((cx + rad * np.cos(ang), cy + rad * np.sin(ang)))


def phantom_view(seed: int) -> np.ndarray:
    points, _ = camera_view_points([PHANTOM], [29], np.random.default_rng(seed))
    return points


def pig_view(seed: int) -> np.ndarray:
    points, _ = camera_view_points(list(pigdoll_pieces()), [16, 16], np.random.default_rng(seed))
    return points


def load_example(name: str) -> np.ndarray:
    return np.loadtxt(EXAMPLES / name, delimiter=",", skiprows=1)


# --------------------------------------------------------------------------- fast vs paper


@pytest.mark.timeout(120)
@pytest.mark.parametrize("points", [phantom_view(1), pig_view(2)], ids=["phantom-29", "pigdoll-32-one-arc"])
def test_fast_and_paper_agree_within_1um_on_noisy_arcs(points: np.ndarray) -> None:
    fast = af.fit_circle(points, "fast")
    paper = af.fit_circle(points, "paper")
    assert paper.n_starts == 11**3
    assert abs(fast.center_x_mm - paper.center_x_mm) < AGREE_MM
    assert abs(fast.center_y_mm - paper.center_y_mm) < AGREE_MM
    assert abs(fast.radius_mm - paper.radius_mm) < AGREE_MM
    # the paper's grid keeps the best of its starts: never worse than the fast fit beyond rounding
    assert paper.sum_sq_error_mm2 <= fast.sum_sq_error_mm2 * (1 + 1e-9)


@pytest.mark.parametrize("method", ["fast", "paper"])
def test_recovers_a_known_arc_exactly_without_noise(method: str) -> None:
    pts = arc_points(4.37, -25.65, 58.75, 150.0, 30.0, 29)
    fit = af.fit_circle(pts, method)
    assert fit.center_x_mm == pytest.approx(4.37, abs=1e-6)
    assert fit.center_y_mm == pytest.approx(-25.65, abs=1e-6)
    assert fit.radius_mm == pytest.approx(58.75, abs=1e-6)
    assert fit.sum_sq_error_mm2 < 1e-12


def test_recovers_the_phantom_arc_from_camera_like_points() -> None:
    fit = af.fit_circle(load_example("phantom_z105.csv"), "fast")
    assert math.hypot(fit.center_x_mm - 4.37, fit.center_y_mm + 25.65) < 1.0
    assert fit.radius_mm == pytest.approx(58.75, abs=1.0)
    assert 0.1 < fit.rms_error_mm < 0.4  # the 0.3 mm depth noise, seen at up to 70° incidence


@pytest.mark.parametrize("method", ["fast", "paper"])
def test_either_point_direction_gives_the_same_circle(method: str) -> None:
    pts = arc_points(-8.0, -50.0, 67.0, 160.0, 20.0, 32, noise_mm=0.3, seed=3)
    fwd = af.fit_arcs(pts, method=method)
    rev = af.fit_arcs(pts[::-1], method=method)
    a, b = fwd.arcs[0], rev.arcs[0]
    assert (a.center_x_mm, a.center_y_mm, a.radius_mm) == pytest.approx(
        (b.center_x_mm, b.center_y_mm, b.radius_mm), abs=1e-6)
    assert a.from_deg == pytest.approx(b.to_deg, abs=1e-6)
    assert a.to_deg == pytest.approx(b.from_deg, abs=1e-6)
    assert (a.first_index, a.last_index) == (b.first_index, b.last_index) == (0, 31)


# --------------------------------------------------------------------------- A2, A3, A1 pieces


def test_a2_radius_is_path_length_over_turning_angle() -> None:
    # equal spacing α: chords 2R·sin(α/2), n−1 of them; turning (n−2)·α  →  R0 = (n−1)·2R·sin(α/2)/((n−2)·α)
    n, r, alpha = 29, 58.75, math.radians(4.0)
    pts = np.column_stack((r * np.cos(np.radians(146.0 - 4.0 * np.arange(n))),
                           r * np.sin(np.radians(146.0 - 4.0 * np.arange(n)))))
    r0, turn = af.paper_initial_radius(pts)
    assert turn == pytest.approx((n - 2) * alpha, rel=1e-12)
    assert r0 == pytest.approx((n - 1) * 2 * r * math.sin(alpha / 2) / ((n - 2) * alpha), rel=1e-12)
    # reversed (counter-clockwise) points: same magnitude, the sign flips
    r0_rev, turn_rev = af.paper_initial_radius(pts[::-1])
    assert (r0_rev, turn_rev) == pytest.approx((-r0, -turn), rel=1e-12)


def test_a2_survives_vertical_segments_and_the_90_degree_crossing() -> None:
    # clockwise from the top (heading 0°) down the right side to −40° (heading −130°): one segment is
    # exactly vertical (φ = 5° → −5°), and the heading crosses −90°, where the pseudo-code's
    # atan(dy/dx) jumps by π and would flip the sign of the turn
    phi = np.radians([90, 80, 70, 60, 50, 40, 30, 20, 10, 5, -5, -10, -20, -30, -40])
    pts = np.column_stack((50.0 * np.cos(phi), 50.0 * np.sin(phi)))
    assert pts[9, 0] == pts[10, 0]
    r0, turn = af.paper_initial_radius(pts)
    heading = np.degrees(np.arctan2(*np.diff(pts, axis=0)[:, ::-1].T))
    assert turn == pytest.approx(math.radians(heading[0] - heading[-1]), rel=1e-12)
    assert math.degrees(turn) == pytest.approx(120.0)  # first segment heads −5°, last −125°
    assert r0 == pytest.approx(50.0, rel=0.1)


@pytest.mark.parametrize("reverse", [False, True], ids=["clockwise", "counter-clockwise"])
def test_a3_puts_the_centre_on_the_concave_side_for_either_direction(reverse: bool) -> None:
    pts = arc_points(4.37, -25.65, 58.75, 150.0, 30.0, 29)
    if reverse:
        pts = pts[::-1]
    r0, _ = af.paper_initial_radius(pts)
    cx, cy = af.paper_initial_center(pts, r0)
    assert math.hypot(cx - 4.37, cy + 25.65) < 3.0  # within A1's ±5 mm grid
    cx_true_r, cy_true_r = af.paper_initial_center(pts, math.copysign(58.75, r0))
    assert math.hypot(cx_true_r - 4.37, cy_true_r + 25.65) < 0.2  # midpoint normals meet at the centre


def test_a1_grid_is_11_cubed_starts_within_5_mm() -> None:
    grid = af.paper_grid_offsets_mm()
    assert grid.shape == (1331, 3)
    assert grid.min() == -5.0 and grid.max() == 5.0
    assert len({tuple(row) for row in grid}) == 1331
    assert set(np.unique(grid)) == set(np.arange(-5.0, 6.0))


def test_paper_method_keeps_working_with_repeated_points() -> None:
    pts = arc_points(0.0, -40.0, 60.0, 140.0, 40.0, 20, noise_mm=0.2, seed=5)
    pts = np.insert(pts, [4, 9], pts[[4, 9]], axis=0)  # two exact duplicates: zero-length segments
    assert af.fit_circle(pts, "paper").radius_mm == pytest.approx(60.0, abs=1.5)


# --------------------------------------------------------------------------- Eq. 1, Eq. 2


def test_point_error_is_the_distance_to_the_nearest_point_of_the_circle() -> None:
    pts = np.array([[13.0, 0.0], [0.0, 7.0], [3.0, 4.0], [0.0, 0.0]])
    assert af.point_errors_mm(pts, 0.0, 0.0, 10.0).tolist() == [3.0, 3.0, 5.0, 10.0]


def test_eq1_and_eq2_over_several_arcs() -> None:
    errors = [np.array([3.0, 4.0]), np.array([12.0])]
    assert af.total_error_mm(errors) == pytest.approx(13.0)  # sqrt(9 + 16 + 144)
    assert af.average_error_mm(errors) == pytest.approx(13.0 / math.sqrt(3))


def test_result_errors_are_eq1_and_eq2_of_its_point_errors() -> None:
    pts = load_example("pigdoll_z100.csv")
    res = af.fit_arcs(pts[:, :2], labels=pts[:, 2].astype(np.int64))
    e = res.point_errors_mm
    assert res.total_error_mm == pytest.approx(math.sqrt(np.sum(e**2)))
    assert res.average_error_mm == pytest.approx(math.sqrt(np.mean(e**2)))
    for k, arc in enumerate(res.arcs):
        assert set(np.flatnonzero(res.arc_of_point == k)) == set(range(arc.first_index, arc.last_index + 1))


# --------------------------------------------------------------------------- clustering


def test_labels_are_the_papers_manual_clustering() -> None:
    pts = load_example("pigdoll_z100.csv")
    res = af.fit_arcs(pts[:, :2], labels=pts[:, 2].astype(np.int64))
    assert [(a.first_index, a.last_index, a.n_points) for a in res.arcs] == [(0, 15, 16), (16, 31, 16)]
    left, right = pigdoll_pieces()
    for arc, truth in zip(res.arcs, (left, right), strict=True):
        assert math.hypot(arc.center_x_mm - truth.center_x_mm, arc.center_y_mm - truth.center_y_mm) < 3.0
        assert arc.radius_mm == pytest.approx(truth.radius_mm, abs=3.0)
    one = af.fit_arcs(pts[:, :2])
    assert res.average_error_mm < one.average_error_mm / 3  # two arcs fit the doll far better than one


def test_labels_must_be_contiguous_runs_one_per_row_and_agree_with_arcs() -> None:
    pts = arc_points(0.0, 0.0, 50.0, 150.0, 30.0, 12)
    with pytest.raises(InputError, match="contiguous"):
        af.fit_arcs(pts, labels=np.array([1] * 4 + [2] * 4 + [1] * 4))
    with pytest.raises(InputError, match="one arc label per point"):
        af.fit_arcs(pts, labels=np.array([1] * 11))
    with pytest.raises(InputError, match="define 2 arcs"):
        af.fit_arcs(pts, labels=np.array([1] * 6 + [2] * 6), arcs=3)
    with pytest.raises(InputError, match="define 2 arcs"):
        af.fit_arcs(pts, labels=np.array([1] * 6 + [2] * 6), arcs="auto")
    assert len(af.fit_arcs(pts, labels=np.array([7] * 6 + [3] * 6), arcs=2).arcs) == 2
    with pytest.raises(FitError, match="arc 2"):
        af.fit_arcs(pts, labels=np.array([1] * 10 + [2] * 2))


def kinked_two_arcs(noise_mm: float, seed: int) -> tuple[np.ndarray, int]:
    """Arc 1 (R 80) then arc 2 (R 45) meeting at a point with a 20° kink; returns points, first row of arc 2.

    Without noise the last row of arc 1 *is* the joint, which lies on both circles: a break
    before or after it fits both arcs exactly, so the break is defined only to ± 1 row.
    """
    a = arc_points(0.0, -60.0, 80.0, 150.0, 90.0, 15, noise_mm, seed)
    joint = a[-1] if noise_mm == 0 else np.array([0.0, 20.0])
    # arc 2 starts at the joint, centre chosen so its tangent there turns by 20°
    u = np.array([math.cos(math.radians(70.0)), math.sin(math.radians(70.0))])
    c2 = joint - 45.0 * u
    b = arc_points(c2[0], c2[1], 45.0, 70.0 - 5.0, 0.0, 14, noise_mm, seed + 1)
    return np.vstack((a, b)), len(a)


JOINT_SLACK_ROWS = 1
"""The joint row lies on both arcs (noise-free) or near both (noisy): either side of it is a fit."""


def assert_two_arcs_at_the_joint(res: af.ArcFitResult, n_rows: int, joint: int, radius_tol_mm: float) -> None:
    """Two contiguous arcs cover every row, break within ± 1 row of the joint, radii 80 and 45 mm."""
    first, second = res.arcs
    assert abs(second.first_index - joint) <= JOINT_SLACK_ROWS
    assert first.first_index == 0 and second.last_index == n_rows - 1
    assert first.last_index + 1 == second.first_index
    assert first.radius_mm == pytest.approx(80.0, abs=radius_tol_mm)
    assert second.radius_mm == pytest.approx(45.0, abs=radius_tol_mm)


@pytest.mark.parametrize(("noise_mm", "radius_tol_mm"), [(0.0, 1e-6), (0.2, 2.0)])
def test_n_contiguous_arcs_finds_a_planted_break(noise_mm: float, radius_tol_mm: float) -> None:
    pts, joint = kinked_two_arcs(noise_mm, seed=11)
    res = af.fit_arcs(pts, arcs=2)
    assert_two_arcs_at_the_joint(res, len(pts), joint, radius_tol_mm)
    if noise_mm == 0.0:  # without noise both arcs fit exactly, whichever side takes the joint row
        assert float(np.max(res.point_errors_mm)) < 1e-6


def test_n_arcs_minimises_eq1_over_every_split() -> None:
    pts, _ = kinked_two_arcs(0.3, seed=4)
    res = af.fit_arcs(pts, arcs=2)
    chosen = res.arcs[1].first_index

    def taubin_ssr(seg: np.ndarray) -> float:
        cx, cy, r = af.taubin_circle(seg)
        return float(np.sum(af.point_errors_mm(seg, cx, cy, r) ** 2))

    costs = {k: taubin_ssr(pts[:k]) + taubin_ssr(pts[k:]) for k in range(3, len(pts) - 2)}
    assert min(costs, key=costs.__getitem__) == chosen


@pytest.mark.parametrize("seed", range(5))
def test_auto_picks_one_arc_for_a_circle_and_two_for_the_doll(seed: int) -> None:
    assert len(af.fit_arcs(phantom_view(100 + seed), arcs="auto").arcs) == 1
    assert len(af.fit_arcs(pig_view(200 + seed), arcs="auto").arcs) == 2


def test_auto_on_noise_free_data() -> None:
    one = af.fit_arcs(arc_points(0.0, 0.0, 60.0, 160.0, 20.0, 40), arcs="auto")
    assert len(one.arcs) == 1
    assert one.arcs[0].radius_mm == pytest.approx(60.0, abs=1e-6)
    pts, joint = kinked_two_arcs(0.0, seed=0)
    res = af.fit_arcs(pts, arcs="auto")
    assert len(res.arcs) == 2
    assert_two_arcs_at_the_joint(res, len(pts), joint, radius_tol_mm=1e-6)
    assert float(np.max(res.point_errors_mm)) < 1e-6


def brute_force_partition(cost: np.ndarray, k: int) -> float:
    n = cost.shape[0]
    best = math.inf
    for cuts in itertools.combinations(range(1, n), k - 1):
        bounds = (0, *cuts, n)
        best = min(best, sum(cost[bounds[i], bounds[i + 1] - 1] for i in range(k)))
    return best


@settings(max_examples=40, deadline=None)
@given(st.integers(4, 9).flatmap(lambda n: st.tuples(
    st.just(n), st.lists(st.floats(0.0, 100.0) | st.just(math.inf), min_size=n * n, max_size=n * n))))
def test_dynamic_programme_matches_exhaustive_search(case: tuple[int, list[float]]) -> None:
    n, flat = case
    cost = np.array(flat).reshape(n, n)
    parts = ac.best_partitions(cost, 3)
    for k, part in parts.items():
        expected = brute_force_partition(cost, k)
        assert part.cost == pytest.approx(expected) or (math.isinf(expected) and math.isinf(part.cost))
        if math.isfinite(part.cost):
            assert part.runs[0][0] == 0 and part.runs[-1][1] == n - 1
            assert all(a[1] + 1 == b[0] for a, b in itertools.pairwise(part.runs))
            assert sum(cost[i, j] for i, j in part.runs) == pytest.approx(part.cost)


# --------------------------------------------------------------------------- arcs, angles, JSON


def test_from_and_to_are_polar_angles_of_first_and_last_point_about_the_fitted_centre() -> None:
    res = af.fit_arcs(arc_points(4.37, -25.65, 58.75, 150.0, 30.0, 29))
    arc = res.arcs[0]
    assert (arc.from_deg, arc.to_deg) == pytest.approx((150.0, 30.0), abs=1e-6)
    # an arc through 180°: to − from is the swept angle, never the long way round
    left = af.fit_arcs(arc_points(0.0, 0.0, 50.0, 160.0, 200.0, 10)).arcs[0]
    assert (left.from_deg, left.to_deg) == pytest.approx((160.0, 200.0), abs=1e-6)
    back = af.fit_arcs(arc_points(0.0, 0.0, 50.0, 200.0, 160.0, 10)).arcs[0]
    assert (back.from_deg, back.to_deg) == pytest.approx((-160.0, -200.0), abs=1e-6)


def test_to_json_is_the_fit_arcs_object() -> None:
    doc = af.fit_arcs(load_example("phantom_z105.csv")).to_json()
    assert set(doc) == {"method", "joined", "arcs", "total_error_mm", "average_error_mm"}
    assert doc["method"] == "fast"
    assert set(doc["arcs"][0]) == {"center_x_mm", "center_y_mm", "radius_mm", "n_points", "first_index",
                                   "last_index", "from_deg", "to_deg"}
    assert (doc["arcs"][0]["first_index"], doc["arcs"][0]["last_index"], doc["arcs"][0]["n_points"]) == (0, 28, 29)


# --------------------------------------------------------------------------- degenerate input


@pytest.mark.parametrize("method", ["fast", "paper"])
@pytest.mark.parametrize(("points", "match"), [
    (np.array([[0.0, 0.0], [1.0, 1.0]]), "at least 3 points"),
    (np.empty((0, 2)), "no points"),
    (np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0], [3.0, 6.0]]), "collinear"),
    (np.array([[5.0, 5.0]] * 5), "collinear"),
    (np.column_stack((np.linspace(-50, 50, 20), 1e-4 * np.sin(np.linspace(0, 9, 20)))), "collinear"),
    (np.array([[0.0, 0.0], [1.0, np.nan], [2.0, 0.5]]), "not finite"),
    (np.array([[0.0, 0.0], [np.inf, 1.0], [2.0, 0.5]]), "not finite"),
    (np.array([0.0, 1.0, 2.0]), r"\(n, 2\)"),
    (np.array([["a", "b"], ["c", "d"], ["e", "f"]]), "numbers"),
], ids=["two-points", "empty", "collinear", "one-point-repeated", "nearly-flat", "nan", "inf", "1-d", "text"])
def test_degenerate_input_raises_fit_error(points: np.ndarray, match: str, method: str) -> None:
    with pytest.raises(FitError, match=match):
        af.fit_arcs(points, method=method)


def test_impossible_arc_counts() -> None:
    pts = arc_points(0.0, 0.0, 50.0, 150.0, 30.0, 8)
    with pytest.raises(FitError, match="3 arcs of at least 3 points each need at least 9 points"):
        af.fit_arcs(pts, arcs=3)
    for bad in (0, -1):
        with pytest.raises(InputError, match="positive integer"):
            af.fit_arcs(pts, arcs=bad)
    with pytest.raises(InputError, match="unknown fit method"):
        af.fit_arcs(pts, method="mpfit")
    flat = np.column_stack((np.arange(12.0), np.zeros(12)))
    with pytest.raises(FitError, match="collinear"):
        af.fit_arcs(flat, arcs=2)
    with pytest.raises(FitError, match="collinear"):
        af.fit_arcs(flat, arcs="auto")


def test_parse_arc_count() -> None:
    assert af.parse_arc_count("auto") == "auto"
    assert af.parse_arc_count(" AUTO ") == "auto"
    assert af.parse_arc_count("3") == 3
    for bad in ("0", "-2", "two", "1.5"):
        with pytest.raises(InputError):
            af.parse_arc_count(bad)


# --------------------------------------------------------------------------- properties


finite_mm = st.floats(-200.0, 200.0, allow_nan=False)


@settings(max_examples=30, deadline=None)
@given(cx=finite_mm, cy=finite_mm, r=st.floats(20.0, 150.0), start=st.floats(-180.0, 180.0),
       span=st.floats(60.0, 200.0), rot=st.floats(-math.pi, math.pi), seed=st.integers(0, 2**16))
def test_fast_fit_is_equivariant_under_rigid_motion(cx: float, cy: float, r: float, start: float, span: float,
                                                    rot: float, seed: int) -> None:
    pts = arc_points(cx, cy, r, start, start - span, 24, noise_mm=0.3, seed=seed)
    fit = af.fit_circle(pts)
    rm = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]])
    shift = np.array([17.0, -31.0])
    moved = af.fit_circle(pts @ rm.T + shift)
    expected_centre = rm @ np.array([fit.center_x_mm, fit.center_y_mm]) + shift
    # 10 nm: the least-squares tolerance along the flat valley of a short, noisy arc
    assert moved.center_x_mm == pytest.approx(expected_centre[0], abs=1e-5)
    assert moved.center_y_mm == pytest.approx(expected_centre[1], abs=1e-5)
    assert moved.radius_mm == pytest.approx(fit.radius_mm, abs=1e-5)
    assert moved.sum_sq_error_mm2 == pytest.approx(fit.sum_sq_error_mm2, rel=1e-6, abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(cx=finite_mm, cy=finite_mm, r=st.floats(20.0, 150.0), start=st.floats(-180.0, 180.0),
       span=st.floats(40.0, 200.0), seed=st.integers(0, 2**16))
def test_fast_fit_is_a_least_squares_minimum(cx: float, cy: float, r: float, start: float, span: float,
                                             seed: int) -> None:
    pts = arc_points(cx, cy, r, start, start + span, 20, noise_mm=0.4, seed=seed)
    fit = af.fit_circle(pts)
    ssr = fit.sum_sq_error_mm2
    # moving any parameter by 10 µm never lowers Σ e²
    for d in np.vstack((np.eye(3), -np.eye(3))) * 0.01:
        p = np.array([fit.center_x_mm, fit.center_y_mm, fit.radius_mm]) + d
        assert float(np.sum(af.point_errors_mm(pts, p[0], p[1], p[2]) ** 2)) >= ssr - 1e-9


# --------------------------------------------------------------------------- examples


def test_examples_regenerate_byte_for_byte(tmp_path: Path) -> None:
    for path in make_examples(tmp_path):
        assert path.read_bytes() == (EXAMPLES / path.name).read_bytes(), path.name


def test_examples_look_like_the_paper() -> None:
    phantom = load_example("phantom_z105.csv")
    pig = load_example("pigdoll_z100.csv")
    assert phantom.shape == (29, 2) and pig.shape == (32, 3)
    assert pig[:, 2].tolist() == [1.0] * 16 + [2.0] * 16
    spacing = np.hypot(*np.diff(phantom, axis=0).T)
    assert spacing.max() > 1.5 * spacing.min()  # unequal spacing
    # a single piece only, never the far side: every point faces the camera at (0, 456)
    piece = ArcPiece(PHANTOM.center_x_mm, PHANTOM.center_y_mm, PHANTOM.radius_mm, 0.0, 180.0)
    normals = (phantom - [piece.center_x_mm, piece.center_y_mm]) / piece.radius_mm
    to_camera = np.array([0.0, 456.0]) - phantom
    to_camera /= np.hypot(*to_camera.T)[:, None]
    assert np.all(np.sum(normals * to_camera, axis=1) > math.cos(math.radians(71.0)))


@settings(max_examples=15, deadline=None, derandomize=True)   # the same examples on every machine
@given(seed=st.integers(0, 2**16), arcs=st.sampled_from([1, 2, 3]))
def test_reversing_the_rows_mirrors_the_fit(seed: int, arcs: int) -> None:
    pts = pig_view(seed)
    fwd = af.fit_arcs(pts, arcs=arcs)
    rev = af.fit_arcs(pts[::-1], arcs=arcs)
    n = len(pts)
    assert fwd.total_error_mm == pytest.approx(rev.total_error_mm, rel=1e-6)
    for a, b in zip(fwd.arcs, reversed(rev.arcs), strict=True):
        assert (a.first_index, a.last_index) == (n - 1 - b.last_index, n - 1 - b.first_index)
        # 1 µm: an 8-point arc of 30° leaves the least squares a flat valley where the summation order moves
        # the optimum (seen: 1.6e-6 mm, and 1.4e-4 mm on a 3-arc pig view, seed 201)
        assert (a.center_x_mm, a.center_y_mm, a.radius_mm) == pytest.approx(
            (b.center_x_mm, b.center_y_mm, b.radius_mm), abs=1e-3)
        assert (a.from_deg, a.to_deg) == pytest.approx((b.to_deg, b.from_deg), abs=1e-4)
