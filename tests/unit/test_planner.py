"""The sweep planner: exact plans lie on the arcs, the paper's stepping is measured, limits are named."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control_host import kinematics as kin
from control_host.plan_track import PlanTrack
from control_host.planner import (
    PaperInverse,
    PaperOptions,
    Plan,
    PlanMethod,
    deviation,
    interpolate,
    plan_sweep,
    theta_grid_deg,
)
from shared_schema.errors import PlanningError
from shared_schema.messages import Arc
from shared_schema.robot import Robot, load_robot

ROBOT = load_robot()
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def arc(cx: float, cy: float, radius: float, from_deg: float = 0.0, to_deg: float = 180.0) -> Arc:
    """An arc as fit-arcs reports it (point counts irrelevant to the planner)."""
    return Arc(center_x_mm=cx, center_y_mm=cy, radius_mm=radius, n_points=10, first_index=0,
               last_index=9, from_deg=from_deg, to_deg=to_deg)


PAPER_ARC = arc(4.37, -25.65, 58.75, 10.0, 170.0)  # Table 3


def robot_h(h_mm: float) -> Robot:
    return ROBOT.with_probe_offset(h_mm)


# --------------------------------------------------------------------------- θ grid


def test_grid_includes_both_ends() -> None:
    g = theta_grid_deg(45.0, 127.0, 0.5)
    assert g.size == 165 and g[0] == 45.0 and g[-1] == 127.0
    assert np.allclose(np.diff(g), 0.5)


def test_grid_shorter_last_step_and_reverse() -> None:
    g = theta_grid_deg(50.0, 51.2, 0.5)
    assert list(g) == pytest.approx([50.0, 50.5, 51.0, 51.2])
    g = theta_grid_deg(127.0, 45.0, 0.5)
    assert g[0] == 127.0 and g[-1] == 45.0 and np.allclose(np.diff(g), -0.5)
    assert list(theta_grid_deg(90.0, 90.0, 0.5)) == [90.0]


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_grid_rejects_bad_steps(bad: float) -> None:
    with pytest.raises(PlanningError):
        theta_grid_deg(45.0, 127.0, bad)


# --------------------------------------------------------------------------- exact


@settings(max_examples=40, deadline=None)
@given(cx=st.floats(-7.0, 7.0), cy=st.floats(-7.0, 7.0), radius=st.floats(32.0, 45.0),
       h=st.floats(0.0, 60.0), a=st.floats(30.0, 90.0), span=st.floats(0.0, 60.0),
       dtheta=st.floats(0.1, 5.0))
def test_exact_plan_lies_on_the_arc_along_its_normal(cx: float, cy: float, radius: float, h: float,
                                                     a: float, span: float, dtheta: float) -> None:
    # r = d − H lies in [R − |C|, R + |C|] for any θ; |C| ≤ 9.9 mm and R 32–45 mm keep that inside the
    # 20–60 mm stroke and |ψ| ≤ asin(|C|/(R+H)) ≤ 18°: always plannable
    the_arc = arc(cx, cy, radius)
    plan = plan_sweep([the_arc], a, a + span, dtheta, robot=robot_h(h))
    dist, angle = deviation(plan, [the_arc])
    assert dist.max() < 0.01 and angle.max() < 0.01
    for p in plan.poses:  # x, y, φ are the forward kinematics of the joints
        x, y, phi = kin.forward(p.r_mm, math.radians(p.theta_deg), math.radians(p.psi_deg), h)
        assert (p.x_mm, p.y_mm, p.phi_deg) == pytest.approx((x, y, math.degrees(float(phi))), abs=1e-9)


def test_exact_plan_of_the_paper_sweep() -> None:
    plan = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, robot=ROBOT)
    assert plan.method is PlanMethod.EXACT and plan.probe_offset_mm == 30.0
    assert len(plan.poses) == 165
    psi = [p.psi_deg for p in plan.poses]
    # ψ needed for Table 3's arc at H = 30 mm: about +13.8° at 45° down to −7.7° at 127°
    assert max(psi) == pytest.approx(13.84, abs=0.01) and min(psi) == pytest.approx(-7.74, abs=0.01)
    # ψ changes sign where the ray points away from the arc's centre: θ = ∠(−C) ≈ 99.7°
    crossing = next(p.theta_deg for p in plan.poses if p.psi_deg < 0)
    assert 99.5 <= crossing <= 100.0


def _two_arcs() -> tuple[Arc, Arc]:
    # A tangent-continuous compound surface: arc 0 on the right (10°→80° about its centre),
    # arc 1 on the left, sharing arc 0's end point and normal there.
    c0, r0, r1 = np.array([6.0, -22.0]), 56.0, 44.0
    u = np.array([math.cos(math.radians(80.0)), math.sin(math.radians(80.0))])
    end = c0 + r0 * u
    c1 = end - r1 * u
    return arc(float(c0[0]), float(c0[1]), r0, 10.0, 80.0), arc(float(c1[0]), float(c1[1]), r1, 80.0, 170.0)


def test_exact_plan_hands_over_between_arcs() -> None:
    arcs = list(_two_arcs())
    plan = plan_sweep(arcs, 40.0, 140.0, 0.5, robot=ROBOT)
    dist, angle = deviation(plan, arcs)
    assert dist.max() < 0.01 and angle.max() < 0.01
    used = [p.arc for p in plan.poses]
    k = used.index(1)
    assert used[:k] == [0] * k and set(used[k:]) == {1}  # one hand-over, in sweep order
    # the surface is continuous, so the hand-over does not jump: neighbours stay δθ-close
    a, b = plan.poses[k - 1], plan.poses[k]
    assert math.hypot(b.x_mm - a.x_mm, b.y_mm - a.y_mm) < 1.0
    # the last pose on arc 0 is at (or just before) its end point
    end = (arcs[0].center_x_mm + arcs[0].radius_mm * math.cos(math.radians(80.0)),
           arcs[0].center_y_mm + arcs[0].radius_mm * math.sin(math.radians(80.0)))
    assert math.hypot(a.x_mm - end[0], a.y_mm - end[1]) < 0.6


def test_an_arc_at_the_thighs_left_edge_below_the_axis_is_ordered_last() -> None:
    """A tangent chain fitted on development subject 19 (15 frames, bench.arc_normals): a short arc at the
    thigh's left edge whose middle sits 0.2 mm below the X axis, then the long arc over the top. Seen from
    O through atan2, that middle was at −179.8°, so the edge arc sorted first, and the whole sweep was
    planned on its 53 mm circle (17° off the skin's normal by the truth). Ordered with the angle's cut
    straight down, the sweep is all on the long arc, on its circle, along its normal."""
    edge = Arc(center_x_mm=-12.981889314627736, center_y_mm=-29.143770867766996, radius_mm=52.76272822902871,
               n_points=6, first_index=0, last_index=5, from_deg=151.13950463630434, to_deg=142.50743414910033)
    top = Arc(center_x_mm=-0.028603573958882578, center_y_mm=-39.08050659481565, radius_mm=69.08836231743766,
              n_points=34, first_index=6, last_index=39, from_deg=142.5074341491003, to_deg=33.84434705229218)
    plan = plan_sweep([edge, top], 45.0, 127.0, 1.0, robot=ROBOT)
    assert {p.arc for p in plan.poses} == {1}
    dist, angle = deviation(plan, [edge, top])
    assert dist.max() < 0.01 and angle.max() < 0.01


def test_arc_order_and_point_direction_do_not_matter() -> None:
    a0, a1 = _two_arcs()
    plan = plan_sweep([a0, a1], 40.0, 140.0, 0.5, robot=ROBOT)
    # the same surface listed the other way round, points running clockwise (from > to)
    b1 = arc(a1.center_x_mm, a1.center_y_mm, a1.radius_mm, 170.0, 80.0)
    b0 = arc(a0.center_x_mm, a0.center_y_mm, a0.radius_mm, 80.0, 10.0)
    other = plan_sweep([b1, b0], 40.0, 140.0, 0.5, robot=ROBOT)
    for p, q in zip(plan.poses, other.poses, strict=True):
        assert (p.r_mm, p.psi_deg) == pytest.approx((q.r_mm, q.psi_deg), abs=1e-12)
        assert p.arc == 1 - q.arc


def test_plans_along_fit_arcs_output_of_the_pig_doll_example() -> None:
    """The contract with imaging_host.arcfit: its arcs (from/to as it writes them) plan as a
    surface. The doll's top is 16–20 mm from O, inside the r stroke, so r's lower limit is
    lifted here."""
    from imaging_host.arcfit import fit_arcs  # tests may import across packages
    rows = np.loadtxt(EXAMPLES / "pigdoll_z100.csv", delimiter=",", skiprows=1)
    fitted = list(fit_arcs(rows[:, :2], labels=rows[:, 2].astype(int)).arcs)
    joints = dict(ROBOT.joints)
    joints["r"] = dataclasses.replace(joints["r"], min=0.0)
    robot = dataclasses.replace(ROBOT, joints=joints)
    plan = plan_sweep(fitted, 45.0, 127.0, 0.5, robot=robot)
    dist, angle = deviation(plan, fitted)
    assert dist.max() < 0.01 and angle.max() < 0.01
    used = [p.arc for p in plan.poses]
    k = next(i for i in range(1, len(used)) if used[i] != used[i - 1])
    # rows run left to right, so arc 1 (right) comes first in θ; one hand-over, to arc 0
    assert used[:k] == [1] * k and used[k:] == [0] * (len(used) - k)
    a, b = plan.poses[k - 1], plan.poses[k]
    assert math.hypot(b.x_mm - a.x_mm, b.y_mm - a.y_mm) < 1.0  # near-tangent arcs: no big jump
    with pytest.raises(PlanningError) as err:  # and with the real stroke it is out of reach
        plan_sweep(fitted, 45.0, 127.0, 0.5, robot=ROBOT)
    assert err.value.joint == "r" and err.value.limit == 20.0


def test_reverse_sweep_gives_the_same_poses() -> None:
    fwd = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, robot=ROBOT)
    rev = plan_sweep([PAPER_ARC], 127.0, 45.0, 0.5, robot=ROBOT)
    assert [p.theta_deg for p in rev.poses] == [p.theta_deg for p in reversed(fwd.poses)]
    assert [p.r_mm for p in rev.poses] == pytest.approx([p.r_mm for p in reversed(fwd.poses)])


# --------------------------------------------------------------------------- paper


def test_paper_plan_is_exact_when_h_is_zero() -> None:
    # With H = 0 the contact point is O' itself, on the ray at θ: Eq. 6's assumption holds and
    # only the first-order stepping error is left.
    plan = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, method="paper", robot=robot_h(0.0))
    dist, angle = deviation(plan, [PAPER_ARC])
    assert dist.max() < 0.01 and angle.max() < 0.01


def test_paper_plan_hands_over_where_the_ray_meets_the_arc_end() -> None:
    # "arc i+1 starts where arc i ends": the state carries over, the circle of Eq. 6–14 changes
    # at the θ whose ray meets arc 0's end point (the ray model); exact hands over where O' does.
    arcs = list(_two_arcs())
    end_x = arcs[0].center_x_mm + arcs[0].radius_mm * math.cos(math.radians(80.0))
    end_y = arcs[0].center_y_mm + arcs[0].radius_mm * math.sin(math.radians(80.0))
    ray_theta = math.degrees(math.atan2(end_y, end_x))
    zero = plan_sweep(arcs, 40.0, 140.0, 0.5, method="paper", robot=robot_h(0.0))
    dist, angle = deviation(zero, arcs)
    assert dist.max() < 0.01 and angle.max() < 0.01  # H = 0: the ray model is the kinematics
    for plan in (zero, plan_sweep(arcs, 40.0, 140.0, 0.5, method="paper", robot=ROBOT)):
        first_on_1 = next(p.theta_deg for p in plan.poses if p.arc == 1)
        assert ray_theta < first_on_1 <= ray_theta + 0.5
    exact = plan_sweep(arcs, 40.0, 140.0, 0.5, robot=ROBOT)
    assert next(p.theta_deg for p in exact.poses if p.arc == 1) > ray_theta + 0.5


def test_paper_plan_deviation_at_h30_is_measured() -> None:
    """The measured cost of Eq. 6 (P on the ray at θ) at H = 30 mm on Table 3's arc (see notes)."""
    plan = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, method=PlanMethod.PAPER, robot=ROBOT)
    assert plan.method is PlanMethod.PAPER
    dist, angle = deviation(plan, [PAPER_ARC])
    assert 0.9 < dist.max() < 1.2 and 0.2 < dist.mean() < 0.4      # mm: measured 1.05 / 0.29
    assert 10.0 < angle.max() < 11.5 and 4.5 < angle.mean() < 5.5  # deg: measured 10.84 / 4.98
    # the paper's ψ is the angle at the ray's point (Eq. 14), ~1.5× what the exact pose needs
    exact = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, robot=ROBOT)
    assert plan.poses[0].psi_deg == pytest.approx(21.18, abs=0.01)
    assert exact.poses[0].psi_deg == pytest.approx(13.84, abs=0.01)


def test_paper_stepping_follows_eq14_and_keeps_r_on_the_ray() -> None:
    plan = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, method="paper", robot=ROBOT)
    for p in plan.poses[10:]:
        th = math.radians(p.theta_deg)
        t = float(kin.ray_circle_distance(PAPER_ARC.center_x_mm, PAPER_ARC.center_y_mm,
                                          PAPER_ARC.radius_mm, th))
        px, py = t * math.cos(th), t * math.sin(th)
        normal = math.atan2(py - PAPER_ARC.center_y_mm, px - PAPER_ARC.center_x_mm)
        psi_eq14 = math.degrees(float(kin.wrap_angle(normal - th)))
        assert p.r_mm == pytest.approx(t, abs=0.1)           # r_i = |OP_i| of the ray model
        # the stepping lags Eq. 14 by less than one step's change of ψ (≈ 0.45° per 0.5°)
        assert p.psi_deg == pytest.approx(psi_eq14, abs=0.45)


def test_paper_unsigned_acos_never_turns_the_probe_back() -> None:
    signed = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, method="paper", robot=ROBOT)
    unsigned = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, method="paper", robot=ROBOT,
                          paper_options=PaperOptions(signed_psi=False))
    assert min(p.psi_deg for p in signed.poses) < -10.0
    assert min(p.psi_deg for p in unsigned.poses) > -1.0  # Eq. 14 as printed: ψ ≥ 0 (up to stepping)
    assert deviation(unsigned, [PAPER_ARC])[1].max() > 25.0


def test_paper_printed_eq5_barely_changes_the_stepping() -> None:
    # δφ is recomputed from the current state each step, so the misprinted (3,3) entry of Eq. 5
    # acts like a gain error that the next step corrects.
    corrected = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, method="paper", robot=ROBOT)
    printed = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, method="paper", robot=ROBOT,
                         paper_options=PaperOptions(inverse=PaperInverse.PRINTED))
    dpsi = [abs(a.psi_deg - b.psi_deg) for a, b in zip(corrected.poses, printed.poses, strict=True)]
    assert 0.0 < max(dpsi) < 0.2


def _eq17(r: float, th: float, ps: float, dth: float, x_next: float, y_next: float, psi_next: float,
          h: float) -> kin.FloatArray:
    """Eq. 16–17 with the true J⁻¹ (second row nulled, δθ added)."""
    j_n = kin.jacobian_inverse(r, th, ps, h)
    j_n[1, :] = 0.0
    dphi = (math.pi / 2 - (th + dth + psi_next)) - (math.pi / 2 - (th + ps))
    delta = np.array([x_next - r * math.cos(th), y_next - r * math.sin(th), dphi])
    step: kin.FloatArray = j_n @ delta + np.array([0.0, dth, 0.0])
    return step


def _eq19_row1_printed(r: float, th: float, ps: float, dth: float, x_next: float, x_i: float,
                       big_x: float, h: float) -> float:
    """δr of Eq. 19 exactly as printed (φ_i = π/2 − θ_i − ψ_i)."""
    phi_i = math.pi / 2 - th - ps
    return (math.cos(th) * x_next + math.sin(th) * math.tan(th + dth) * x_i - r
            - math.pi / 2 * h * (th + dth) * math.sin(ps) - h * (th + dth) * math.sin(ps)
            - big_x * math.sin(ps) - h * phi_i * math.sin(ps))


def test_eq19_as_printed_is_not_eq17() -> None:
    r, th, ps, dth, h = 39.0, math.radians(60.0), math.radians(15.0), math.radians(0.5), 30.0
    t = float(kin.ray_circle_distance(PAPER_ARC.center_x_mm, PAPER_ARC.center_y_mm, PAPER_ARC.radius_mm,
                                      th + dth))
    x_next, y_next = t * math.cos(th + dth), t * math.sin(th + dth)
    ux, uy = x_next - PAPER_ARC.center_x_mm, y_next - PAPER_ARC.center_y_mm
    big_x = math.acos((ux * x_next + uy * y_next) / (math.hypot(ux, uy) * t))  # Eq. 18
    step = _eq17(r, th, ps, dth, x_next, y_next, big_x, h)
    # with x_i := x_{i+1} (Eq. 16) the printed δr still differs by tens of mm
    printed = _eq19_row1_printed(r, th, ps, dth, x_next, x_next, big_x, h)
    assert abs(printed - step[0]) > 10.0
    # the δr row written out correctly (c δx + s δy + H sin ψ δφ) does agree with Eq. 17
    phi_i = math.pi / 2 - th - ps
    right = (math.cos(th) * x_next + math.sin(th) * y_next - r
             + h * math.sin(ps) * (math.pi / 2 - th - dth - big_x - phi_i))
    assert right == pytest.approx(step[0], abs=1e-12)


def test_eq19_dpsi_rows_are_eq17_with_three_sign_errors() -> None:
    """Rows 2 and 3 of the printed Eq. 19 together are δψ of Eq. 17 (with the printed Eq. 5, whose
    sin(ψ+2θ) they carry); the δθ row is missing and three signs are flipped."""
    r, th, ps, dth, h = 39.0, math.radians(60.0), math.radians(15.0), math.radians(0.5), 30.0
    d = r + h
    sn = math.sin(ps + 2 * th)
    x_next, x_i, big_x = 27.0, 26.5, math.radians(20.0)  # any values: the identity is algebraic
    phi_i = math.pi / 2 - th - ps
    tan_next = math.tan(th + dth)
    j_n = kin.jacobian_inverse_paper(r, th, ps, h)
    delta = np.array([x_next - r * math.cos(th), tan_next * x_i - r * math.sin(th),
                      math.pi / 2 - (th + dth + big_x) - phi_i])  # Eq. 17's vector, as printed
    dpsi_eq17 = float(j_n[2] @ delta)
    row2 = (math.sin(th) / d * x_next - math.cos(th) * tan_next / d * x_i
            + h * math.pi * sn / (2 * d) + h * sn * (th + dth) / d)
    row3 = -h * sn * big_x / d + h * sn * phi_i / d - math.pi / 2 + th + dth - big_x + phi_i
    assert abs((row2 + row3) - dpsi_eq17) > 0.05  # rad: as printed, off by 6° in one 0.5° step
    fixed2 = (math.sin(th) / d * x_next - math.cos(th) * tan_next / d * x_i
              + h * math.pi * sn / (2 * d) - h * sn * (th + dth) / d)
    fixed3 = -h * sn * big_x / d - h * sn * phi_i / d - math.pi / 2 + th + dth + big_x + phi_i
    assert fixed2 + fixed3 == pytest.approx(dpsi_eq17, abs=1e-12)


def test_eq18_expansion_equals_eq14() -> None:
    alpha, beta = PAPER_ARC.center_x_mm, PAPER_ARC.center_y_mm
    for x, y in [(30.0, 25.0), (-20.0, 31.0), (5.0, 33.0)]:
        eq14 = ((x - alpha) * x + (y - beta) * y) / (math.hypot(x - alpha, y - beta) * math.hypot(x, y))
        den = (x ** 4 + y ** 4 + 2 * x ** 2 * y ** 2 - 2 * alpha * x ** 3 - 2 * beta * y ** 3
               - 2 * alpha * x * y ** 2 - 2 * beta * x ** 2 * y + (alpha ** 2 + beta ** 2) * (x ** 2 + y ** 2))
        eq18 = (x ** 2 + y ** 2 - alpha * x - beta * y) / math.sqrt(den)
        assert eq18 == pytest.approx(eq14, abs=1e-14)


# --------------------------------------------------------------------------- limits


def test_theta_outside_its_joint_limits_is_named() -> None:
    with pytest.raises(PlanningError) as err:
        plan_sweep([PAPER_ARC], 10.0, 90.0, 0.5, robot=ROBOT)
    assert err.value.joint == "theta" and err.value.limit == 20.0 and err.value.theta_deg == 10.0


def test_r_beyond_its_stroke_is_named() -> None:
    big = arc(0.0, 0.0, 75.0)  # r = R: 75 mm > 60 mm everywhere
    with pytest.raises(PlanningError) as err:
        plan_sweep([big], 60.0, 120.0, 0.5, robot=ROBOT)
    assert err.value.joint == "r" and err.value.limit == 60.0 and err.value.theta_deg == 60.0
    assert "r" in str(err.value) and "60" in str(err.value)


@pytest.mark.parametrize(("method", "cx_mm", "theta_from_deg"), [("exact", 36.0, 60.0), ("paper", 24.0, 40.0)])
def test_psi_beyond_its_limit_is_named_at_the_first_theta(method: str, cx_mm: float,
                                                          theta_from_deg: float) -> None:
    # centre off O along +X: at θ = 90° the ray is ⊥ OC and the normal turns from it by
    # asin(36/70) = 31° (exact, R + H = 70 mm), asin(24/40) = 37° (the paper's ray model, R);
    # r stays within 20–60 mm up to there.
    off = arc(cx_mm, 0.0, 40.0, 0.0, 180.0)
    with pytest.raises(PlanningError) as err:
        plan_sweep([off], theta_from_deg, 120.0, 0.5, method=method, robot=ROBOT)
    e = err.value
    assert e.joint == "psi" and e.limit == 30.0
    assert e.theta_deg is not None and theta_from_deg < e.theta_deg <= 90.0
    # and it is the first such θ: the sweep up to just before it plans
    plan_sweep([off], theta_from_deg, e.theta_deg - 0.5, 0.5, method=method, robot=ROBOT)
    assert "ψ" in str(e) and "30" in str(e)


@pytest.mark.parametrize("method", ["exact", "paper"])
def test_unreachable_arc_is_named(method: str) -> None:
    far = arc(200.0, 0.0, 10.0, 90.0, 270.0)  # the rays at 60–120° pass it by
    with pytest.raises(PlanningError) as err:
        plan_sweep([far], 60.0, 120.0, 0.5, method=method, robot=ROBOT)
    assert err.value.theta_deg == 60.0 and "unreachable" in str(err.value)


def test_unknown_method_and_no_arcs() -> None:
    with pytest.raises(PlanningError):
        plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, method="magic", robot=ROBOT)
    with pytest.raises(PlanningError):
        plan_sweep([], 45.0, 127.0, 0.5, robot=ROBOT)


# --------------------------------------------------------------------------- interpolate, JSON


def _plan() -> Plan:
    return plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, robot=ROBOT)


def test_interpolate_hits_planned_poses_and_stays_on_the_arc() -> None:
    plan = _plan()
    for p in (plan.poses[0], plan.poses[80], plan.poses[-1]):
        q = interpolate(plan, p.theta_deg)
        assert (q.r_mm, q.psi_deg, q.x_mm, q.y_mm, q.arc) == pytest.approx(
            (p.r_mm, p.psi_deg, p.x_mm, p.y_mm, p.arc), abs=1e-9)
    mid = interpolate(plan, 60.25)  # halfway between two poses
    a, b = plan.poses[30], plan.poses[31]
    assert mid.r_mm == pytest.approx((a.r_mm + b.r_mm) / 2)
    assert mid.psi_deg == pytest.approx((a.psi_deg + b.psi_deg) / 2)
    samples = [interpolate(plan, t) for t in np.arange(45.0, 127.0, 0.05)]
    dist, angle = deviation(Plan(plan.method, plan.probe_offset_mm, tuple(samples)), [PAPER_ARC])
    assert dist.max() < 0.01 and angle.max() < 0.01  # linear in r, ψ between 0.5° poses


def test_interpolate_reverse_plan_and_out_of_range() -> None:
    rev = plan_sweep([PAPER_ARC], 127.0, 45.0, 0.5, robot=ROBOT)
    fwd = _plan()
    assert interpolate(rev, 70.3).r_mm == pytest.approx(interpolate(fwd, 70.3).r_mm)
    with pytest.raises(PlanningError) as err:
        interpolate(fwd, 127.5)
    assert err.value.joint == "theta" and err.value.limit == 127.0


def test_plan_json_shape() -> None:
    doc = json.loads(json.dumps(_plan().to_json(), allow_nan=False))
    assert set(doc) == {"method", "probe_offset_mm", "poses"}
    assert doc["method"] == "exact" and doc["probe_offset_mm"] == 30.0
    assert set(doc["poses"][0]) == {"theta_deg", "r_mm", "psi_deg", "arc", "x_mm", "y_mm", "phi_deg"}


def test_plan_rejects_empty_and_non_monotone_poses() -> None:
    poses = _plan().poses
    with pytest.raises(PlanningError):
        Plan(PlanMethod.EXACT, 30.0, ())
    with pytest.raises(PlanningError):
        Plan(PlanMethod.EXACT, 30.0, (poses[0], poses[2], poses[1]))



# --------------------------------------------------------------------------- pressed past the plan


@pytest.mark.parametrize("correction_mm", [0.5, 4.0, 9.0, 15.0])
def test_a_track_pressed_along_r_turns_the_probe_to_the_normal_through_the_contact(correction_mm: float) -> None:
    """PlanTrack.pressed: r is the plan's less the correction; the probe axis runs along the arc's normal
    through the contact point (by forward kinematics), on both arcs of a hand-over and at any depth."""
    arcs = list(_two_arcs())
    plan = plan_sweep(arcs, 40.0, 140.0, 0.5, robot=ROBOT)
    track = PlanTrack.from_plan(plan, ROBOT.probe_offset_mm)
    h = ROBOT.probe_offset_mm
    for pose in plan.poses[::7]:
        r, psi = track.pressed(pose.theta_deg, correction_mm)
        assert r == pytest.approx(pose.r_mm - correction_mm)
        a = arcs[pose.arc]
        x, y, phi = kin.forward(r, math.radians(pose.theta_deg), math.radians(psi), h)
        normal = math.atan2(float(y) - a.center_y_mm, float(x) - a.center_x_mm)
        assert abs(math.degrees(float(kin.wrap_angle(math.pi / 2 - float(phi) - normal)))) < 1e-6
    # lifted (in air): along r, ψ as planned; without arcs: ψ as planned too
    r0, psi0 = track.at(90.0)
    assert track.pressed(90.0, -4.0) == pytest.approx((r0 + 4.0, psi0))
    bare = PlanTrack(track.theta_deg, track.r_mm, track.psi_deg)
    assert bare.pressed(90.0, correction_mm) == pytest.approx((r0 - correction_mm, psi0))


def test_the_turn_is_what_pressing_along_r_would_otherwise_cost() -> None:
    """On the paper's arc, 9 mm pressed (2.5 N on the softest thigh of Table 2) at the ends of the sweep:
    ψ as planned would be more than 1° off the normal; the turn is that angle."""
    plan = plan_sweep([PAPER_ARC], 45.0, 127.0, 0.5, robot=ROBOT)
    track = PlanTrack.from_plan(plan, ROBOT.probe_offset_mm)
    _, psi_plan = track.at(45.0)
    _, psi = track.pressed(45.0, 9.0)
    assert abs(psi - psi_plan) > 1.0
