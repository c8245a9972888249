"""Locate the calibration sphere in depth frames (the ``camera`` and ``probe-offset`` routines).

The sphere on the probe clip (robot description ``[calibration_target]``) is the nearest object in a
window around where the control host expects it. The frames are averaged per pixel (a pixel counts
where at least half the frames have data), the window's pixels back-projected with the frames'
**factory** intrinsics into the camera frame — no pose and no calibration: the routine fits those —
and a sphere of the known radius fitted to them by SciPy's robust least squares (``soft_l1``: the
flying pixels at its rim and the odd background point weigh little), twice, keeping the points
within ``INLIER_MM`` of the sphere of the first pass. A fit is a target only when it covers the disc a
sphere of that radius projects to and stands free: the data in a ring around the disc lie behind its
centre (a patch of the thigh or the table that a sphere happens to fit has its surface all round).

The centre of a sphere seen from one side is well determined with its radius known: the visible cap
fixes where the surface is, the radius how far behind it the centre lies. A focal length off by a
factor s scales the lateral coordinates by s; the routine's model takes that into account
(``control_host/camera_calibration.py``), so the fit here stays in the camera's own units.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from imaging_host.camera.base import DepthImage
from shared_schema.errors import InputError

MIN_POINTS = 40
"""Fewer sphere points than this is no fix (an 8 mm sphere at 0.4 m covers about 400 pixels)."""
INLIER_MM = 2.5
"""Points farther than this from the first pass's sphere are not the sphere (the background, a flying pixel)."""
MAX_RESIDUAL_MM = 1.5
"""The sphere points' RMS distance from the fitted sphere above this: not a sphere of this radius."""
SEED_NEAREST = 15
"""The seed is the median of this many nearest points of the window: the sphere's near cap."""
MIN_COVER = 0.5
"""The sphere points must cover at least this share of the disc the sphere projects to (π·ρ² px)."""
MIN_BACKGROUND = 0.8
"""At least this share of the data in a ring around the projected disc (1.4–2.2 ρ) must lie behind the
sphere's centre: the sphere stands free on its post. A patch of a surface (a thigh, the table) that a
sphere happens to fit has the surface all round it at its own depth."""


@dataclass(frozen=True)
class SphereFix:
    """The sphere's centre in the camera frame (mm, factory intrinsics), the fit's RMS residual (mm)
    and how many points it rests on."""

    centre_mm: tuple[float, float, float]
    residual_mm: float
    n_points: int


def mean_depth_mm(frames: Sequence[DepthImage]) -> npt.NDArray[np.float64]:
    """Per-pixel mean depth (mm) of the frames' valid pixels; NaN where fewer than half have data."""
    if not frames:
        raise InputError("no depth frames to locate the target in")
    stack = np.stack([f.depth_mm for f in frames]).astype(np.float64)
    valid = stack > 0
    count = valid.sum(axis=0)
    total = np.where(valid, stack, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
    return np.where(count * 2 >= len(frames), mean, np.nan)


def locate_sphere(frames: Sequence[DepthImage], predicted_camera_mm: Sequence[float], radius_mm: float,
                  search_mm: float) -> SphereFix:
    """The sphere of ``radius_mm`` nearest the camera within ``search_mm`` of ``predicted_camera_mm``
    (camera frame, mm) in these frames; InputError (the reason) when none is found."""
    cam = frames[0].camera
    px, py, pz = (float(v) for v in predicted_camera_mm)
    if not pz > radius_mm:
        raise InputError(f"the target is expected behind the camera or at it (z {pz:.0f} mm)")
    depth = mean_depth_mm(frames)
    reach_px = max(cam.fx_px, cam.fy_px) * (search_mm + radius_mm) / max(pz - search_mm, radius_mm)
    u0, v0 = cam.fx_px * px / pz + cam.cx_px, cam.fy_px * py / pz + cam.cy_px
    cols = slice(max(0, int(u0 - reach_px)), min(cam.width_px, int(u0 + reach_px) + 1))
    rows = slice(max(0, int(v0 - reach_px)), min(cam.height_px, int(v0 + reach_px) + 1))
    if cols.start >= cols.stop or rows.start >= rows.stop:
        raise InputError(f"the target is expected outside the image (pixel {u0:.0f}, {v0:.0f})")
    d = depth[rows, cols]
    uu, vv = np.meshgrid((np.arange(cols.start, cols.stop) - cam.cx_px) / cam.fx_px,
                         (np.arange(rows.start, rows.stop) - cam.cy_px) / cam.fy_px)
    ok = np.isfinite(d)
    pts = np.column_stack([uu[ok] * d[ok], vv[ok] * d[ok], d[ok]])
    near = pts[np.linalg.norm(pts - np.array([px, py, pz]), axis=1) <= search_mm + radius_mm]
    if len(near) < MIN_POINTS:
        raise InputError(f"no target: {len(near)} depth points within {search_mm:.0f} mm of where it is expected")
    # the sphere is the nearest object there: seed its centre one radius behind its near cap
    cap = near[np.argsort(near[:, 2])[:SEED_NEAREST]]
    seed = np.median(cap, axis=0)
    seed = seed + radius_mm * seed / np.linalg.norm(seed)
    centre = seed
    selected = near[np.linalg.norm(near - seed, axis=1) <= radius_mm + INLIER_MM]
    for _ in range(2):
        if len(selected) < MIN_POINTS:
            raise InputError(f"no target: only {len(selected)} points on a sphere of {radius_mm:g} mm there")
        sel = selected

        def residual(c: npt.NDArray[np.float64], sel: npt.NDArray[np.float64] = sel) -> npt.NDArray[np.float64]:
            return np.asarray(np.linalg.norm(sel - c, axis=1) - radius_mm, dtype=np.float64)

        centre = least_squares(residual, centre, loss="soft_l1", f_scale=0.5).x
        selected = near[np.abs(np.linalg.norm(near - centre, axis=1) - radius_mm) <= INLIER_MM]
    if len(selected) < MIN_POINTS:
        raise InputError(f"no target: only {len(selected)} points on a sphere of {radius_mm:g} mm there")
    rms = float(np.sqrt(np.mean((np.linalg.norm(selected - centre, axis=1) - radius_mm) ** 2)))
    if not rms <= MAX_RESIDUAL_MM or not all(math.isfinite(float(v)) for v in centre) or not centre[2] > radius_mm:
        raise InputError(f"no target: the points there are {rms:.2f} mm RMS off a sphere of {radius_mm:g} mm")
    _check_free_standing(depth, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, centre, radius_mm, len(selected))
    return SphereFix(centre_mm=(float(centre[0]), float(centre[1]), float(centre[2])), residual_mm=rms,
                     n_points=len(selected))


def _check_free_standing(depth: npt.NDArray[np.float64], fx: float, fy: float, cx: float, cy: float,
                         centre: npt.NDArray[np.float64], radius_mm: float, n_points: int) -> None:
    """InputError unless the fitted sphere covers its projected disc and stands clear of what is behind it
    (:data:`MIN_COVER`, :data:`MIN_BACKGROUND`): a sphere fitted to a patch of a surface is no target."""
    rho_px = fx * radius_mm / centre[2]
    disc_px = math.pi * rho_px * (fy / fx) * rho_px
    if not n_points >= MIN_COVER * disc_px:
        raise InputError(f"no target: {n_points} sphere points where a sphere of {radius_mm:g} mm shows "
                         f"{disc_px:.0f} px")
    u0, v0 = fx * centre[0] / centre[2] + cx, fy * centre[1] / centre[2] + cy
    reach = int(2.2 * rho_px) + 2
    rows = slice(max(0, int(v0) - reach), min(depth.shape[0], int(v0) + reach + 1))
    cols = slice(max(0, int(u0) - reach), min(depth.shape[1], int(u0) + reach + 1))
    vv, uu = np.mgrid[rows, cols]
    dist = np.hypot((uu - u0), (vv - v0) * fx / fy)
    ring = depth[rows, cols][(dist >= 1.4 * rho_px) & (dist <= 2.2 * rho_px)]
    ring = ring[np.isfinite(ring)]
    behind = float(np.mean(ring > centre[2])) if ring.size else 1.0   # nothing seen around it: it stands free
    if not behind >= MIN_BACKGROUND:
        raise InputError(f"no target: {100 * (1 - behind):.0f} % of the surface around it is at its depth "
                         "(a surface that a sphere fits, not the sphere on its post)")
