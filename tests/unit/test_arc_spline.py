"""Tangent-continuous arc chains (imaging_host/arc_spline.py) and fit_arcs' ``join="tangent"``."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from control_host.planner import plan_sweep
from imaging_host import arcfit as af
from shared_schema.errors import InputError
from shared_schema.messages import Arc
from shared_schema.robot import load_robot
from sim_devices.world.subject import draw_subject
from sim_devices.world.tissue import contact_geometry


def _ellipse_points(semi_x_mm: float, semi_y_mm: float, noise_mm: float, seed: int, n: int = 90) -> np.ndarray:
    """The upper part of an ellipse centred at (0, −50) (15°…165° of its parameter), with seeded noise."""
    t = np.linspace(math.radians(15.0), math.radians(165.0), n)
    pts = np.c_[semi_x_mm * np.cos(t), -50.0 + semi_y_mm * np.sin(t)]
    return pts + np.random.default_rng(seed).normal(0.0, noise_mm, pts.shape)


def _end(arc: Arc, at_deg: float) -> tuple[np.ndarray, float]:
    """The point of ``arc``'s circle at polar angle ``at_deg`` and the angle (deg) of its outward normal."""
    a = math.radians(at_deg)
    point = np.array([arc.center_x_mm + arc.radius_mm * math.cos(a), arc.center_y_mm + arc.radius_mm * math.sin(a)])
    return point, at_deg


def _joint_gaps(arcs: tuple[Arc, ...]) -> list[tuple[float, float]]:
    """For each pair of consecutive arcs: the distance (mm) between one's end and the next's start, and the
    angle (deg) between their normals there."""
    out = []
    for a, b in itertools.pairwise(arcs):
        pa, na = _end(a, a.to_deg)
        pb, nb = _end(b, b.from_deg)
        out.append((float(np.hypot(*(pa - pb))), abs((na - nb + 180.0) % 360.0 - 180.0)))
    return out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_joined_arcs_meet_along_one_tangent(seed: int) -> None:
    """A thigh-like ellipse (1.1 : 1) with 0.3 mm noise in three arcs: the independent arcs' ends are apart
    and their normals differ; the chain's meet to 1 µm with one normal, and it fits the points about as
    well. (How much nearer the skin's normal the plan then stays is measured on drawn subjects by the
    truth log: docs/control.md, "Across subjects".)"""
    pts = _ellipse_points(88.0, 80.0, 0.3, seed)
    apart = af.fit_arcs(pts, arcs=3)
    chain = af.fit_arcs(pts, arcs=3, join="tangent")
    assert chain.joined and not apart.joined
    assert [(a.first_index, a.last_index) for a in chain.arcs] == [(a.first_index, a.last_index) for a in apart.arcs]
    assert all(gap < 1e-6 and turn < 1e-6 for gap, turn in _joint_gaps(chain.arcs))
    assert max(turn for _, turn in _joint_gaps(apart.arcs)) > 0.3
    # the chain fits the points about as well as arcs free to leave each other
    assert chain.average_error_mm <= 1.3 * apart.average_error_mm   # measured 1.05–1.26×


def test_a_chain_recovers_two_tangent_circles() -> None:
    """Points on two circles drawn tangent to each other at the top (radii 70 and 110 mm): the chain gives
    them back within 0.5 mm, the joint where it was drawn."""
    left = [(math.radians(a), 70.0) for a in np.linspace(150.0, 90.0, 40, endpoint=False)]
    pts = [(70.0 * math.cos(a), 70.0 * math.sin(a)) for a, _ in left]
    # the second circle: same tangent at (0, 70), centre (0, 70 − 110)
    pts += [(110.0 * math.cos(a), -40.0 + 110.0 * math.sin(a)) for a in np.radians(np.linspace(90.0, 60.0, 40))]
    fit = af.fit_arcs(np.array(pts), arcs=2, join="tangent")
    assert fit.joined
    a, b = fit.arcs
    assert (a.radius_mm, b.radius_mm) == pytest.approx((70.0, 110.0), abs=0.5)
    centres = (a.center_x_mm, a.center_y_mm, b.center_x_mm, b.center_y_mm)
    assert centres == pytest.approx((0.0, 0.0, 0.0, -40.0), abs=0.5)
    joint, _ = _end(a, a.to_deg)
    assert joint == pytest.approx((0.0, 70.0), abs=1.0)


def test_a_surface_with_a_corner_keeps_its_independent_arcs() -> None:
    """Two arcs meeting at a 40° corner cannot be one tangent-continuous chain: the chain's residual is far
    worse than the free arcs', so it is refused and the independent arcs stay (``joined`` false)."""
    pts = [(60.0 * math.cos(a), 60.0 * math.sin(a)) for a in np.radians(np.linspace(160.0, 90.0, 40))]
    # from (0, 60), a circle whose tangent there turns 40° downward
    turn = math.radians(40.0)
    cx, cy = 80.0 * math.sin(turn) * -1.0, 60.0 - 80.0 * math.cos(turn)
    start = math.atan2(60.0 - cy, 0.0 - cx)
    pts += [(cx + 80.0 * math.cos(a), cy + 80.0 * math.sin(a)) for a in np.linspace(start, start - 0.8, 40)][1:]
    fit = af.fit_arcs(np.array(pts), arcs=2, join="tangent")
    assert not fit.joined
    assert fit.average_error_mm < 0.01   # the free arcs fit exactly


def test_an_unknown_join_is_an_input_error() -> None:
    with pytest.raises(InputError, match="unknown arc join"):
        af.fit_arcs(_ellipse_points(88.0, 80.0, 0.0, 0), arcs=2, join="smooth")


def test_one_arc_is_never_joined() -> None:
    fit = af.fit_arcs(_ellipse_points(88.0, 80.0, 0.3, 0), arcs=1, join="tangent")
    assert not fit.joined and len(fit.arcs) == 1


def _surface(name: str) -> np.ndarray:
    """Surface points the project's simulated depth camera gave of a drawn subject (tests/data)."""
    data = json.loads((Path(__file__).parent.parent / "data" / f"surface_{name}.json").read_text())
    return np.asarray(data["points_mm"], dtype=np.float64)


def _distance_to_polyline_mm(point: np.ndarray, pts: np.ndarray) -> float:
    a, ab = pts[:-1], np.diff(pts, axis=0)
    t = np.clip(((point - a) * ab).sum(axis=1) / (ab * ab).sum(axis=1), 0.0, 1.0)
    return float(np.min(np.hypot(*(a + t[:, None] * ab - point).T)))


@pytest.mark.parametrize("name", ["subject1013", "subject1006"])
def test_each_arc_sweeps_its_own_points_way_within_half_a_turn(name: str) -> None:
    """The chain's residuals repeat when an arc grows by a whole turn, so its solve knows each sweep only
    modulo 360°: on subject 1013's points it once gave a first arc of −1 685° for 37° of points. On
    1006's it gave an arc running back 52° against its own. Whatever the chain, or the independent arcs
    that replace a refused one, ``to_deg − from_deg`` is within half a turn and has the sign of the way its
    points run (the planner's contract)."""
    pts = _surface(name)
    fit = af.fit_arcs(pts, arcs="auto", join="tangent")
    assert len(fit.arcs) >= 2
    for arc in fit.arcs:
        sweep = arc.to_deg - arc.from_deg
        own = pts[arc.first_index:arc.last_index + 1] - (arc.center_x_mm, arc.center_y_mm)
        points_way = math.atan2(own[0, 0] * own[-1, 1] - own[0, 1] * own[-1, 0], float(own[0] @ own[-1]))
        assert abs(sweep) < 180.0 and sweep * points_way > 0.0, (arc, math.degrees(points_way))


def test_the_plan_along_the_arcs_stays_on_the_surface_they_were_fitted_to() -> None:
    """On subject 1006's points the chain with an arc run backwards put the planned contact 6.8 mm off the
    surface, and the probe up to 8.5° off the skin's normal by the truth (bench.arc_normals); refused, the
    independent arcs keep every planned contact within 0.33 mm of the points' polyline (measured)."""
    pts = _surface("subject1006")
    plan = plan_sweep(af.fit_arcs(pts, arcs="auto", join="tangent").arcs, 45.0, 127.0, 1.0, robot=load_robot())
    assert max(_distance_to_polyline_mm(np.array([p.x_mm, p.y_mm]), pts) for p in plan.poses) < 1.0


def test_auto_falls_back_on_fewer_arcs_where_the_chain_is_refused() -> None:
    """On these points of development subject 7 the chain of the two `auto` arcs is refused (its RMS over
    1.5× the free arcs'). Left free, the two arcs' normals differ at their joint and the plan's probe axis
    jumps there: 1.32° between two poses 1° apart, where it turns 0.60° a step elsewhere, and the normal
    error p95 by the subject's true skin was 1.23°. `auto` now falls back on the best partition into
    fewer arcs whose chain holds, here one arc: no jump, p95 0.68° (measured)."""
    pts = _surface("subject7")
    fit = af.fit_arcs(pts, arcs="auto", join="tangent")
    assert fit.joined or len(fit.arcs) == 1
    plan = plan_sweep(fit.arcs, 45.0, 127.0, 1.0, robot=load_robot())
    axis = np.array([p.theta_deg + p.psi_deg for p in plan.poses])
    steps = np.abs(np.diff(axis))
    assert steps.max() - np.median(steps) < 0.25
    skin = draw_subject(7).phantom()
    errors = [contact_geometry(skin, skin.z_center_mm, p.x_mm, p.y_mm, a).normal_error_deg
              for a, p in zip(axis, plan.poses, strict=True)]
    assert float(np.percentile(errors, 95)) < 0.9
    # the control experiment: the same arcs left free
    free = af.fit_arcs(pts, arcs="auto", join="none")
    assert len(free.arcs) == 2
    free_axis = np.array([p.theta_deg + p.psi_deg for p in plan_sweep(free.arcs, 45.0, 127.0, 1.0,
                                                                       robot=load_robot()).poses])
    assert np.abs(np.diff(free_axis)).max() - np.median(np.abs(np.diff(free_axis))) > 0.5
