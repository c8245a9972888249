"""Planar kinematics (paper Eq. 3–5, 6–11) against finite differences, known poses and the printed paper."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control_host import kinematics as kin

H_MM = 30.0

r_mm = st.floats(20.0, 60.0)
theta_rad = st.floats(math.radians(20.0), math.radians(160.0))
psi_rad = st.floats(math.radians(-30.0), math.radians(30.0))
offset_mm = st.floats(0.0, 80.0)


def test_forward_known_poses() -> None:
    # ψ = 0: P on the ray at θ at distance r, probe axis along the ray (φ = 90° − θ).
    x, y, phi = kin.forward(40.0, math.radians(90.0), 0.0, H_MM)
    assert (x, y, phi) == pytest.approx((0.0, 40.0, 0.0), abs=1e-12)
    x, y, phi = kin.forward(25.0, 0.0, 0.0, H_MM)
    assert (x, y, phi) == pytest.approx((25.0, 0.0, math.pi / 2), abs=1e-12)
    # θ = 90°, ψ = 90°: O' = (0, r + H); the axis (P → O') points along −X, so P = O' + H·(1, 0).
    x, y, phi = kin.forward(40.0, math.pi / 2, math.pi / 2, H_MM)
    assert (x, y, phi) == pytest.approx((H_MM, 70.0, -math.pi / 2), abs=1e-12)


def test_forward_broadcasts_over_arrays() -> None:
    thetas = np.radians([30.0, 90.0, 150.0])
    x, y, phi = kin.forward(40.0, thetas, 0.1, H_MM)
    assert isinstance(x, np.ndarray) and x.shape == (3,)
    for i, th in enumerate(thetas):
        assert (x[i], y[i], phi[i]) == pytest.approx(kin.forward(40.0, float(th), 0.1, H_MM))  # type: ignore[index]


@settings(max_examples=60, deadline=None)
@given(r_mm, theta_rad, psi_rad, offset_mm)
def test_jacobian_matches_finite_differences(r: float, th: float, ps: float, h: float) -> None:
    step = (1e-5, 1e-7, 1e-7)  # mm, rad, rad
    jac = kin.jacobian(r, th, ps, h)
    for col in range(3):
        dq = [0.0, 0.0, 0.0]
        dq[col] = step[col]
        plus = np.array(kin.forward(r + dq[0], th + dq[1], ps + dq[2], h), dtype=np.float64)
        minus = np.array(kin.forward(r - dq[0], th - dq[1], ps - dq[2], h), dtype=np.float64)
        numeric = (plus - minus) / (2 * step[col])
        assert jac[:, col] == pytest.approx(numeric, abs=1e-5)


@settings(max_examples=60, deadline=None)
@given(r_mm, theta_rad, psi_rad, offset_mm)
def test_jacobian_inverse_is_the_inverse(r: float, th: float, ps: float, h: float) -> None:
    jac = kin.jacobian(r, th, ps, h)
    inv = kin.jacobian_inverse(r, th, ps, h)
    assert jac @ inv == pytest.approx(np.eye(3), abs=1e-12)
    assert inv @ jac == pytest.approx(np.eye(3), abs=1e-12)
    assert np.linalg.det(jac) == pytest.approx(-(r + h), rel=1e-9)


def test_paper_eq5_differs_from_the_true_inverse_in_entry_3_3() -> None:
    """The printed Eq. 5 has (r+H) − H sin(ψ+2θ) where the inverse of Eq. 4 has (r+H) − H cos ψ."""
    r, th, ps = 40.0, math.radians(90.0), 0.0  # counter-example: θ = 90°, ψ = 0
    printed = kin.jacobian_inverse_paper(r, th, ps, H_MM)
    true = kin.jacobian_inverse(r, th, ps, H_MM)
    diff = printed - true
    assert diff[2, 2] == pytest.approx(-H_MM / (r + H_MM))  # = H (sin(ψ+2θ) − cos ψ)/(r+H) = −3/7
    diff[2, 2] = 0.0
    assert diff == pytest.approx(np.zeros((3, 3)), abs=1e-15)  # every other entry is right
    # so J · J⁻¹(printed) = I + J[:, 2] · δ e₃ᵀ: the x row is off by H sin(θ+ψ) · δ = 90/7
    product = kin.jacobian(r, th, ps, H_MM) @ printed
    assert abs(product - np.eye(3)).max() == pytest.approx(H_MM * H_MM / (r + H_MM))
    # the two agree where sin(ψ + 2θ) = cos ψ, e.g. θ = 45°, ψ = 0
    assert kin.jacobian_inverse_paper(r, math.radians(45.0), 0.0, H_MM) == pytest.approx(
        kin.jacobian_inverse(r, math.radians(45.0), 0.0, H_MM), abs=1e-15)


@settings(max_examples=60, deadline=None)
@given(r_mm, theta_rad, psi_rad, offset_mm)
def test_inverse_exact_undoes_forward(r: float, th: float, ps: float, h: float) -> None:
    x, y, phi = kin.forward(r, th, ps, h)
    normal = math.pi / 2 - float(phi)  # the probe axis angle θ + ψ
    r2, th2, ps2 = kin.inverse_exact(x, y, normal, h)
    assert (r2, th2, ps2) == pytest.approx((r, th, ps), abs=1e-9)


def test_inverse_exact_vectorised() -> None:
    rs, ths, pss = np.array([25.0, 40.0, 55.0]), np.radians([30.0, 80.0, 140.0]), np.radians([-20.0, 0.0, 25.0])
    x, y, phi = kin.forward(rs, ths, pss, H_MM)
    r2, th2, ps2 = kin.inverse_exact(x, y, np.pi / 2 - np.asarray(phi), H_MM)
    assert np.allclose(r2, rs) and np.allclose(th2, ths) and np.allclose(ps2, pss)


@settings(max_examples=60, deadline=None)
@given(st.floats(-20.0, 20.0), st.floats(-40.0, 0.0), st.floats(50.0, 80.0), theta_rad, offset_mm)
def test_pose_on_arc_touches_the_circle_along_its_normal(cx: float, cy: float, radius: float,
                                                          th: float, h: float) -> None:
    # |C| ≤ 45 mm < R: O inside the thigh's circle, so every ray meets it (as on the rig)
    r, ps = kin.pose_on_arc(cx, cy, radius, th, h)
    x, y, _ = kin.forward(r, th, ps, h)
    assert math.hypot(x - cx, y - cy) == pytest.approx(radius, abs=1e-9)
    normal = math.atan2(y - cy, x - cx)
    assert float(kin.wrap_angle(th + ps - normal)) == pytest.approx(0.0, abs=1e-12)


def test_pose_on_arc_is_nan_where_the_ray_misses() -> None:
    r, ps = kin.pose_on_arc(200.0, 0.0, 10.0, np.radians([0.0, 90.0]), H_MM)
    assert np.isfinite(r[0]) and np.isnan(r[1]) and np.isnan(ps[1])  # type: ignore[index]


def _eq10_x(alpha: float, beta: float, radius: float, theta: float, sign: float) -> float:
    """Eq. 10 exactly as printed (tan form)."""
    t = math.tan(theta)
    b = alpha + beta * t
    return (b + sign * math.sqrt(b * b - (1 + t * t) * (alpha ** 2 + beta ** 2 - radius ** 2))) / (1 + t * t)


@pytest.mark.parametrize("theta_deg", [20.0, 45.0, 70.0, 89.0, 91.0, 127.0, 160.0])
def test_ray_circle_distance_is_eq10_and_11(theta_deg: float) -> None:
    alpha, beta, radius = 4.37, -25.65, 58.75  # the paper's Table 3 arc
    th = math.radians(theta_deg)
    t = kin.ray_circle_distance(alpha, beta, radius, th)
    # the feasible root of Eq. 10 is the one on the ray's side of O: x has the sign of cos θ
    roots = [_eq10_x(alpha, beta, radius, th, s) for s in (1.0, -1.0)]
    x = next(v for v in roots if v * math.cos(th) > 0)
    assert t * math.cos(th) == pytest.approx(x, abs=1e-9)
    assert t * math.sin(th) == pytest.approx(math.tan(th) * x, abs=1e-7)  # Eq. 11


def test_ray_circle_distance_defined_where_eq10_is_not() -> None:
    # θ = 90° lies inside the paper's sweep; tan θ is infinite there and Eq. 10 degenerates.
    alpha, beta, radius = 4.37, -25.65, 58.75
    t = kin.ray_circle_distance(alpha, beta, radius, math.pi / 2)
    assert t == pytest.approx(beta + math.sqrt(radius ** 2 - alpha ** 2))


def test_wrap_angle() -> None:
    assert kin.wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert kin.wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert kin.wrap_angle(-0.5) == pytest.approx(-0.5)
    assert np.allclose(kin.wrap_angle(np.array([2 * math.pi + 0.1, -2 * math.pi - 0.1])), [0.1, -0.1])
