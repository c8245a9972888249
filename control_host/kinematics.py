"""Planar kinematics of the θ–r–ψ mechanism (paper §2.2.2, Eq. 3–5) and its exact inverse.

Pure functions; angles in radians, lengths in mm; scalars or numpy arrays (broadcast) alike.

Geometry (robot X-Y plane, origin O at the centre of the θ arch):

* θ is the joint angle: the ψ centre O' stands at (r + H)(cos θ, sin θ);
* the probe axis points from the contact point P to O' at the angle θ + ψ;
* P = O' − H (cos(θ + ψ), sin(θ + ψ))  and  φ = π/2 − (θ + ψ)   (Eq. 3).

So r = |OP| when ψ = 0, and H (``probe_offset_mm``) is the distance O'P.
"""

from __future__ import annotations

import math
from typing import TypeAlias

import numpy as np
import numpy.typing as npt

FloatArray: TypeAlias = npt.NDArray[np.float64]
Real: TypeAlias = float | FloatArray
"""A scalar or an array of them (the functions broadcast)."""


def _arr(value: Real) -> FloatArray:
    return np.asarray(value, dtype=np.float64)


def _out(value: FloatArray) -> Real:
    # 0-d results come back as plain floats so scalar callers get scalars.
    return float(value) if value.ndim == 0 else value


def wrap_angle(angle_rad: Real) -> Real:
    """``angle_rad`` wrapped into (−π, π] (radians)."""
    a = _arr(angle_rad)
    wrapped = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return _out(wrapped)


def forward(r_mm: Real, theta_rad: Real, psi_rad: Real,
            probe_offset_mm: float) -> tuple[Real, Real, Real]:
    """Eq. 3: joints (r mm, θ rad, ψ rad) → contact point P (x mm, y mm) and probe angle φ (rad)."""
    r, th, ps = _arr(r_mm), _arr(theta_rad), _arr(psi_rad)
    h = probe_offset_mm
    axis = th + ps
    x = -h * np.cos(axis) + (r + h) * np.cos(th)
    y = -h * np.sin(axis) + (r + h) * np.sin(th)
    phi = np.pi / 2.0 - axis
    x, y, phi = (np.array(a) for a in np.broadcast_arrays(x, y, phi))
    return _out(x), _out(y), _out(phi)


def jacobian(r_mm: float, theta_rad: float, psi_rad: float, probe_offset_mm: float) -> FloatArray:
    """Eq. 4: ∂(x mm, y mm, φ rad)/∂(r mm, θ rad, ψ rad), a 3×3 array (rows x, y, φ)."""
    h = probe_offset_mm
    d = r_mm + h
    s, c = math.sin(theta_rad), math.cos(theta_rad)
    sa, ca = math.sin(theta_rad + psi_rad), math.cos(theta_rad + psi_rad)
    return np.array([
        [c, -d * s + h * sa, h * sa],
        [s, d * c - h * ca, -h * ca],
        [0.0, -1.0, -1.0],
    ])


def jacobian_inverse(r_mm: float, theta_rad: float, psi_rad: float, probe_offset_mm: float) -> FloatArray:
    """The true inverse of Eq. 4 (3×3; maps δx mm, δy mm, δφ rad → δr mm, δθ rad, δψ rad).

    det J = −(r + H), so J is invertible whenever O' is off the origin. This differs from the
    paper's printed Eq. 5 in one entry: (3,3) is (r + H) − H cos ψ, not (r + H) − H sin(ψ + 2θ)
    (see :func:`jacobian_inverse_paper` and docs/paper-notes.md (kinematics)).
    """
    return _eq5(r_mm, theta_rad, psi_rad, probe_offset_mm, math.cos(psi_rad))


def jacobian_inverse_paper(r_mm: float, theta_rad: float, psi_rad: float,
                           probe_offset_mm: float) -> FloatArray:
    """The paper's Eq. 5 exactly as printed (3×3). NOT the inverse of Eq. 4 in general: kept to
    reproduce the paper's stepping and to document the misprint."""
    return _eq5(r_mm, theta_rad, psi_rad, probe_offset_mm, math.sin(psi_rad + 2.0 * theta_rad))


def _eq5(r_mm: float, theta_rad: float, psi_rad: float, probe_offset_mm: float, last_factor: float) -> FloatArray:
    # −adj(J)/(r + H); the two forms differ only in the factor of H in the (3,3) entry
    h = probe_offset_mm
    d = r_mm + h
    s, c = math.sin(theta_rad), math.cos(theta_rad)
    adj = np.array([
        [-d * c, -d * s, -d * h * math.sin(psi_rad)],
        [s, -c, h * math.cos(psi_rad)],
        [-s, c, d - h * last_factor],
    ])
    return -adj / d


def inverse_exact(x_mm: Real, y_mm: Real, normal_rad: Real,
                  probe_offset_mm: float) -> tuple[Real, Real, Real]:
    """Joints (r mm, θ rad, ψ rad) that put the contact point at (x, y) mm with the probe axis
    along the outward surface normal at angle ``normal_rad`` (rad, from +X).

    O' = P + H n; θ = ∠O'; r = |O'| − H; ψ = n − θ wrapped to (−π, π]. NaN where O' = O.
    """
    h = probe_offset_mm
    n = _arr(normal_rad)
    ox = _arr(x_mm) + h * np.cos(n)
    oy = _arr(y_mm) + h * np.sin(n)
    dist = np.hypot(ox, oy)
    theta = np.where(dist > 0.0, np.arctan2(oy, ox), np.nan)
    r = np.where(dist > 0.0, dist - h, np.nan)
    psi = _arr(wrap_angle(n - theta))
    return _out(r), _out(theta), _out(psi)


def ray_circle_distance(cx_mm: float, cy_mm: float, radius_mm: float, theta_rad: Real) -> Real:
    """Distance t (mm) from O along the ray at ``theta_rad`` to the circle (centre (cx, cy), radius),
    taking the outer intersection (the larger root); NaN where the ray misses the circle or meets
    it only behind O (t ≤ 0).

    This is Eq. 6–11 of the paper in parametric form: P = t (cos θ, sin θ) is the line
    y = tan θ · x of Eq. 6, but stays well defined at θ = 90°, where tan θ is infinite.
    """
    th = _arr(theta_rad)
    along = cx_mm * np.cos(th) + cy_mm * np.sin(th)
    disc = along * along - (cx_mm * cx_mm + cy_mm * cy_mm - radius_mm * radius_mm)
    with np.errstate(invalid="ignore"):
        t = along + np.sqrt(disc)
    t = np.where((disc >= 0.0) & (t > 0.0), t, np.nan)
    return _out(t)


def pose_on_arc(cx_mm: float, cy_mm: float, radius_mm: float, theta_rad: Real,
                probe_offset_mm: float) -> tuple[Real, Real]:
    """Closed-form pose for joint angle θ (rad) that puts P on the circle (centre (cx, cy) mm,
    radius mm) with the probe axis along its outward normal: returns (r mm, ψ rad).

    O' lies on the ray at θ at distance d with |d e_θ − C| = R + H; u = (O' − C)/(R + H) is the
    normal at P = C + R u; ψ = ∠u − θ; r = d − H. NaN where the ray misses the offset circle.
    """
    h = probe_offset_mm
    th = _arr(theta_rad)
    d = _arr(ray_circle_distance(cx_mm, cy_mm, radius_mm + h, th))
    ux = d * np.cos(th) - cx_mm
    uy = d * np.sin(th) - cy_mm
    psi = _arr(wrap_angle(np.arctan2(uy, ux) - th))
    psi = np.where(np.isnan(d), np.nan, psi)
    return _out(d - h), _out(psi)
