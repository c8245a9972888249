"""Contact physics between the flat probe face and the layered tissue, and what each scan line sees.

Indentation: the depth ``δ`` of the probe face centre P below the *undeformed* skin, measured
along the skin normal through P (the distance from P to its closest point on the undeformed
surface). Contact means δ > 0 while P's Z lies within the phantom's length.

Normal force: ``F = k·δ + c·dδ/dt`` (never negative), with ``k`` the phantom's stiffness — the
quantity the paper's Eq. 20 measures — and a small viscous term ``c = VISCOUS_N_S_PER_MM``. The
force acts on the probe along the outward skin normal; the face is gel-lubricated, so there is no
friction.

Compression (what the image and the truth thickness see): along each scan line the flat face
pushes the skin down by the *local* indentation (the depth of that point of the face below the
undeformed skin, along the line). The soft layers between the face and the bone (or the far side,
if the line misses the bone) act as springs in series: layer *i* of uncompressed length L_i along
the line shortens by δ·(L_i/E_i)/Σ(L_j/E_j), E being the phantom's relative modulus of that
layer (``*_modulus_rel``; by default fat softest, skin stiffest); bone does not move. Lines
whose face point is above the skin image through coupling gel if the gap is at most
``GEL_GAP_MM``, otherwise see only AIR; with the probe centre out of contact every line sees AIR.

The F/T sensor frame: z along the probe axis from P towards O' (so a push of the skin on the
probe reads +Fz), x = the in-plane direction of increasing θ+ψ, y = robot +Z. The sensor sits at
O' (``SENSOR_LEVER`` = H from the face, chosen) and feels the contact force plus the probe's
weight (``robot.probe_mass_kg``, centre of mass half-way between O' and P, gravity −Y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared_schema.robot import Robot
from sim_devices.world.interfaces import BeamProfile, Segment, Tissue
from sim_devices.world.mechanism import GRAVITY_M_S2, MM_PER_M
from sim_devices.world.phantom import LEVEL_TISSUE, Level, Phantom

VISCOUS_N_S_PER_MM = 0.01
"""Damping of the tissue (N per mm/s): 0.1 N at a 10 mm/s push — small next to k·δ."""

GEL_GAP_MM = 1.0
"""A gap between face and skin up to this size is bridged by coupling gel (the line still images)."""

FACE_ROUNDING_MM = 1e-9
"""A gap between face and skin shorter than this is rounding, not gel: the contact test (closest
skin point) and the scan line (boundary roots) compute the same point two ways, and near the
skin they disagree by ~1e-14 mm — which would otherwise put a 1e-14 mm gel layer first."""

MIN_LAYER_FRACTION = 0.05
"""A layer never compresses below this fraction of its length (the model's floor, far beyond 2.5 N)."""


@dataclass(frozen=True)
class Contact:
    """Where the probe face centre is relative to the undeformed skin."""

    in_contact: bool
    indentation_mm: float                 # δ ≥ 0 (0 when out of contact)
    surface_x_mm: float                   # closest undeformed skin point to P
    surface_y_mm: float
    normal: tuple[float, float]           # outward skin normal there (unit)
    normal_error_deg: float               # angle between the probe axis (P→O') and that normal


def contact_geometry(phantom: Phantom, z_mm: float, px_mm: float, py_mm: float, axis_deg: float) -> Contact:
    """Indentation (mm) and normal of the face centre P = (px, py) at Z ``z_mm`` against ``phantom``."""
    sx, sy = phantom.closest_surface_point_mm(px_mm, py_mm)
    nx, ny = phantom.normal_at(px_mm, py_mm)
    depth = math.hypot(px_mm - sx, py_mm - sy) if phantom.inside(px_mm, py_mm) else 0.0
    in_contact = depth > 0.0 and phantom.covers_z(z_mm)
    a = math.radians(axis_deg)
    cos_err = max(-1.0, min(1.0, math.cos(a) * nx + math.sin(a) * ny))
    return Contact(in_contact=in_contact, indentation_mm=depth if in_contact else 0.0,
                   surface_x_mm=sx, surface_y_mm=sy, normal=(nx, ny),
                   normal_error_deg=math.degrees(math.acos(cos_err)))


def normal_force_n(stiffness_n_per_mm: float, indentation_mm: float, rate_mm_s: float) -> float:
    """Normal contact force (N) for an indentation (mm) growing at ``rate_mm_s``; 0 out of contact."""
    if indentation_mm <= 0.0:
        return 0.0
    return max(0.0, stiffness_n_per_mm * indentation_mm + VISCOUS_N_S_PER_MM * rate_mm_s)


def sensor_axes(axis_deg: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """The F/T sensor's in-plane x and z axes (robot X-Y unit vectors) for the probe axis angle."""
    a = math.radians(axis_deg)
    return (-math.sin(a), math.cos(a)), (math.cos(a), math.sin(a))


def sensor_wrench(robot: Robot, axis_deg: float, force_n: float, normal: tuple[float, float],
                  ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """What the F/T sensor feels (N, N·m, sensor frame): contact force along ``normal`` plus the weight."""
    (xx, xy), (zx, zy) = sensor_axes(axis_deg)
    weight_n = robot.probe_mass_kg * GRAVITY_M_S2
    # world-frame in-plane forces on the probe: contact F·n and weight (0, −m g)
    cfx, cfy = force_n * normal[0], force_n * normal[1]
    gfx, gfy = 0.0, -weight_n
    contact_x, contact_z = cfx * xx + cfy * xy, cfx * zx + cfy * zy
    gravity_x, gravity_z = gfx * xx + gfy * xy, gfx * zx + gfy * zy
    h_m = robot.probe_offset_mm / MM_PER_M
    # levers from the sensor (at O') along −z: H to the face, H/2 to the centre of mass
    torque_y = -h_m * contact_x - 0.5 * h_m * gravity_x
    return (contact_x + gravity_x, 0.0, contact_z + gravity_z), (0.0, torque_y, 0.0)


# ---------------------------------------------------------------------- scan lines

def _raw_segments(t_in: list[float], t_out: list[float]) -> list[tuple[Tissue, float, float]]:
    """Uncompressed segments along one line from the nested boundary crossings (NaN = missed)."""
    if math.isnan(t_in[Level.SKIN]):
        return []
    deepest = max(level for level in Level if not math.isnan(t_in[level]))
    segs: list[tuple[Tissue, float, float]] = []
    for level in range(deepest):
        segs.append((LEVEL_TISSUE[Level(level)], t_in[level], t_in[level + 1]))
    if deepest == Level.BONE:
        segs.append((Tissue.BONE, t_in[Level.BONE], math.inf))
        return segs
    segs.append((LEVEL_TISSUE[Level(deepest)], t_in[deepest], t_out[deepest]))
    for level in range(deepest - 1, -1, -1):
        segs.append((LEVEL_TISSUE[Level(level)], t_out[level + 1], t_out[level]))
    return segs


def _compress(phantom: Phantom, segs: list[tuple[Tissue, float, float]]) -> list[tuple[Tissue, float, float]]:
    """Shift/compress uncompressed segments so the face sits at 0 (see the module doc)."""
    surface = segs[0][1]
    if 0.0 <= surface <= FACE_ROUNDING_MM:  # face on the skin: the skin starts at the face
        return [(segs[0][0], 0.0, segs[0][2]), *segs[1:]]
    if surface > 0.0:  # face above the skin: nothing compressed; the gap is gel
        return [(Tissue.GEL, 0.0, surface), *segs]
    indent = -surface
    soft = [s for s in segs if s[0] is not Tissue.BONE]
    compliance = [(end - start) / phantom.modulus_rel(tissue) for tissue, start, end in soft]
    total = sum(compliance)
    out: list[tuple[Tissue, float, float]] = []
    pos = 0.0
    for (tissue, start, end), comp in zip(soft, compliance, strict=True):
        length = end - start
        squeezed = max(MIN_LAYER_FRACTION * length, length - indent * comp / total) if total > 0 else length
        out.append((tissue, pos, pos + squeezed))
        pos += squeezed
    if segs[-1][0] is Tissue.BONE:
        out.append((Tissue.BONE, pos, math.inf))
    return out


def _finish(segs: list[tuple[Tissue, float, float]], depth_mm: float) -> BeamProfile:
    """Clip to [0, depth_mm], AIR after the far side, drop empty stretches."""
    out: list[Segment] = []
    pos = 0.0
    for tissue, start, end in segs:
        start, end = max(start, 0.0), min(end, depth_mm)
        if end > start:
            out.append(Segment(tissue, start, end))
            pos = end
    if pos < depth_mm:
        out.append(Segment(Tissue.AIR, pos, depth_mm))
    return tuple(out)


def air_profile(depth_mm: float) -> BeamProfile:
    """A scan line that couples into nothing."""
    return (Segment(Tissue.AIR, 0.0, depth_mm),)


def beam_profiles(phantom: Phantom, z_mm: float, px_mm: float, py_mm: float, axis_deg: float,
                  n_lines: int, aperture_mm: float, depth_mm: float) -> tuple[BeamProfile, ...]:
    """Segments (mm below the face) along ``n_lines`` parallel scan lines across the aperture.

    The face centre is P = (px, py) (mm), the beam runs along −(cos a, sin a) with a = ``axis_deg``
    (into the tissue); line 0 sits at −aperture/2 along the sensor x axis (increasing θ+ψ), the
    last at +aperture/2. ``depth_mm`` may be ``math.inf`` (the truth does this).
    """
    if n_lines < 1 or not aperture_mm >= 0.0 or not depth_mm > 0.0:
        raise ValueError(f"beam_profiles: need n_lines >= 1, aperture >= 0, depth > 0 "
                         f"(got {n_lines}, {aperture_mm}, {depth_mm})")
    centre = contact_geometry(phantom, z_mm, px_mm, py_mm, axis_deg)
    if not centre.in_contact:
        return tuple(air_profile(depth_mm) for _ in range(n_lines))
    (xx, xy), (zx, zy) = sensor_axes(axis_deg)
    offsets = np.linspace(-0.5 * aperture_mm, 0.5 * aperture_mm, n_lines) if n_lines > 1 else np.zeros(1)
    ox, oy = px_mm + offsets * xx, py_mm + offsets * xy
    dx, dy = np.full(n_lines, -zx), np.full(n_lines, -zy)
    roots = [phantom.line_roots_mm(ox, oy, dx, dy, level) for level in Level]
    t_in = np.stack([r[0] for r in roots], axis=1).tolist()
    t_out = np.stack([r[1] for r in roots], axis=1).tolist()
    profiles: list[BeamProfile] = []
    for j in range(n_lines):
        segs = _raw_segments(t_in[j], t_out[j])
        if not segs or segs[-1][2] <= 0.0 or segs[0][1] > GEL_GAP_MM:
            profiles.append(air_profile(depth_mm))
            continue
        profiles.append(_finish(_compress(phantom, segs), depth_mm))
    return tuple(profiles)


def muscle_thickness_mm(profile: BeamProfile) -> float | None:
    """Length (mm) of the first muscle stretch of a scan line, if it is bounded on both sides."""
    for i, seg in enumerate(profile):
        if seg.tissue is Tissue.MUSCLE:
            bounded = i + 1 < len(profile) and profile[i + 1].tissue in (Tissue.BONE, Tissue.FAT)
            return seg.end_mm - seg.start_mm if bounded else None
    return None


def _scalar_roots(phantom: Phantom, ox: float, oy: float, dx: float, dy: float,
                  level: Level) -> tuple[float, float]:
    """Scalar twin of :meth:`Phantom.line_roots_mm` (the world step calls it every cycle)."""
    a, b = phantom.level_semi_axes_mm(level)
    x, y = ox - phantom.center_x_mm, oy - phantom.center_y_mm
    ia2, ib2 = 1.0 / (a * a), 1.0 / (b * b)
    qa = dx * dx * ia2 + dy * dy * ib2
    qb = 2.0 * (x * dx * ia2 + y * dy * ib2)
    qc = x * x * ia2 + y * y * ib2 - 1.0
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0:
        return math.nan, math.nan
    root = math.sqrt(disc)
    return (-qb - root) / (2.0 * qa), (-qb + root) / (2.0 * qa)


def true_muscle_thickness_mm(phantom: Phantom, z_mm: float, px_mm: float, py_mm: float,
                             axis_deg: float) -> float | None:
    """Muscle thickness (mm) along the probe's centre scan line as compressed; None out of contact.

    The same model as :func:`beam_profiles` (its centre line), so the truth and the image agree.
    """
    if not (phantom.covers_z(z_mm) and phantom.inside(px_mm, py_mm)):
        return None
    _, (zx, zy) = sensor_axes(axis_deg)
    roots = [_scalar_roots(phantom, px_mm, py_mm, -zx, -zy, level) for level in Level]
    segs = _raw_segments([r[0] for r in roots], [r[1] for r in roots])
    if not segs:
        return None
    return muscle_thickness_mm(_finish(_compress(phantom, segs), math.inf))
