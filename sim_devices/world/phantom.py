"""The phantom (or thigh) under the arch: an extruded ellipse with nested tissue layers.

Geometry lives in the robot X-Y plane (mm); the body is extruded along Z over ``length_mm``
about ``z_center_mm``. Layers (skin, fat, muscle) are given as thicknesses along the normal;
bone fills the rest. The boundary below a cumulative depth ``d`` is *defined* as the ellipse with
semi-axes ``(semi_x − d, semi_y − d)``: for a cylinder that is the exact offset curve, for an
ellipse it is exact at the four vertices and a close approximation elsewhere (the offset curve
of an ellipse is not an ellipse). Truth, contact and the ultrasound beam profiles all use this
one definition, so they agree with each other by construction.

The phantom file format (TOML) is in docs/cli.md (phantom files); :func:`load_phantom` reads it.
Optional extras beyond those keys: ``table_y_mm`` (the table under it, default: touching its lowest point) and
``skin_modulus_rel``, ``fat_modulus_rel``, ``muscle_modulus_rel`` (how a push divides between
the layers, see ``tissue.py``).
"""

from __future__ import annotations

import enum
import math
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from shared_schema.errors import ConfigError
from sim_devices.world.interfaces import Tissue

DEFAULT_PHANTOM = "ham_gelatin"
"""The phantom the rig loads when none is named (the paper's in-vitro test)."""

DEFAULT_SKIN_MM = 1.5
DEFAULT_MODULUS_REL: dict[str, float] = {"skin": 4.0, "fat": 1.0, "muscle": 2.5}
"""Relative compressive moduli of the soft layers (illustrative: fat is softer than muscle, skin
stiffer). They only set how an indentation divides between the layers (see ``tissue.py``)."""

_BISECTION_STEPS = 64  # closest point on an ellipse: enough halvings for double precision
_PHANTOMS_PACKAGE = "sim_devices.world"
_PHANTOMS_DIR = "phantoms"

FloatArray = npt.NDArray[np.float64]


class Shape(enum.StrEnum):
    """Cross-section of the phantom."""

    CYLINDER = "cylinder"
    ELLIPSE = "ellipse"


class Level(enum.IntEnum):
    """Nested boundaries, outermost first: level k is the top of the k-th tissue."""

    SKIN = 0    # the skin surface itself
    FAT = 1     # skin / fat boundary
    MUSCLE = 2  # fat / muscle fascia
    BONE = 3    # muscle / bone (cortex)


LEVEL_TISSUE: dict[Level, Tissue] = {
    Level.SKIN: Tissue.SKIN, Level.FAT: Tissue.FAT, Level.MUSCLE: Tissue.MUSCLE, Level.BONE: Tissue.BONE,
}
"""The tissue that starts at each boundary (going inwards)."""


@dataclass(frozen=True)
class Phantom:
    """One phantom: cross-section (mm), extent along Z (mm), stiffness (N/mm) and layers (mm)."""

    name: str
    shape: Shape
    center_x_mm: float
    center_y_mm: float
    semi_x_mm: float
    semi_y_mm: float
    length_mm: float
    z_center_mm: float
    stiffness_n_per_mm: float
    fat_mm: float
    muscle_mm: float
    skin_mm: float = DEFAULT_SKIN_MM
    table_y_mm: float | None = None   # the table it rests on; None = touching its lowest point
    skin_modulus_rel: float = DEFAULT_MODULUS_REL["skin"]
    fat_modulus_rel: float = DEFAULT_MODULUS_REL["fat"]
    muscle_modulus_rel: float = DEFAULT_MODULUS_REL["muscle"]
    source: str = ""

    def __post_init__(self) -> None:
        _validate(self)

    # ------------------------------------------------------------------ extent
    @property
    def radius_mm(self) -> float:
        """Radius of a cylinder (mm); for an ellipse the mean of the semi-axes."""
        return 0.5 * (self.semi_x_mm + self.semi_y_mm)

    @property
    def z_min_mm(self) -> float:
        """Lowest Z the body reaches (mm)."""
        return self.z_center_mm - 0.5 * self.length_mm

    @property
    def z_max_mm(self) -> float:
        """Highest Z the body reaches (mm)."""
        return self.z_center_mm + 0.5 * self.length_mm

    @property
    def floor_y_mm(self) -> float:
        """Y of the table plane under the phantom (mm)."""
        if self.table_y_mm is not None:
            return self.table_y_mm
        return self.center_y_mm - self.semi_y_mm

    def covers_z(self, z_mm: float) -> bool:
        """True if the cross-section at ``z_mm`` (mm) lies within the body's length."""
        return self.z_min_mm <= z_mm <= self.z_max_mm

    # ------------------------------------------------------------------ layers
    @property
    def soft_mm(self) -> float:
        """Total thickness of the soft layers, skin + fat + muscle (mm, uncompressed)."""
        return self.skin_mm + self.fat_mm + self.muscle_mm

    def level_depth_mm(self, level: Level) -> float:
        """Depth of boundary ``level`` below the skin surface, along the normal (mm)."""
        return (0.0, self.skin_mm, self.skin_mm + self.fat_mm, self.soft_mm)[level]

    def level_semi_axes_mm(self, level: Level) -> tuple[float, float]:
        """Semi-axes (mm) of the ellipse that is boundary ``level``."""
        d = self.level_depth_mm(level)
        return self.semi_x_mm - d, self.semi_y_mm - d

    def tissue_at_depth(self, depth_mm: float) -> Tissue:
        """Tissue found ``depth_mm`` below the skin along the normal (AIR if above the skin)."""
        if depth_mm < 0.0:
            return Tissue.AIR
        tissue = Tissue.SKIN
        for level in Level:
            if depth_mm >= self.level_depth_mm(level):
                tissue = LEVEL_TISSUE[level]
        return tissue

    def modulus_rel(self, tissue: Tissue) -> float:
        """Relative compressive modulus of a soft layer (skin, fat or muscle)."""
        return {Tissue.SKIN: self.skin_modulus_rel, Tissue.FAT: self.fat_modulus_rel,
                Tissue.MUSCLE: self.muscle_modulus_rel}[tissue]

    # ------------------------------------------------------------------ variants
    def moved(self, dx_mm: float, dy_mm: float) -> Phantom:
        """The same phantom translated by (dx, dy) mm in the X-Y plane."""
        return replace(self, center_x_mm=self.center_x_mm + dx_mm, center_y_mm=self.center_y_mm + dy_mm)

    def stiffened(self, factor: float) -> Phantom:
        """The same phantom with its stiffness multiplied by ``factor`` (> 0)."""
        return replace(self, stiffness_n_per_mm=self.stiffness_n_per_mm * factor)

    # ------------------------------------------------------------------ geometry
    def closest_surface_point_mm(self, x_mm: float, y_mm: float) -> tuple[float, float]:
        """The point of the skin surface (undeformed) closest to (x, y), robot X-Y mm."""
        px, py = _closest_on_ellipse(x_mm - self.center_x_mm, y_mm - self.center_y_mm,
                                     self.semi_x_mm, self.semi_y_mm)
        return px + self.center_x_mm, py + self.center_y_mm

    def signed_distance_mm(self, x_mm: float, y_mm: float) -> float:
        """Distance from (x, y) to the skin surface (mm): positive outside, negative inside."""
        sx, sy = self.closest_surface_point_mm(x_mm, y_mm)
        dist = math.hypot(x_mm - sx, y_mm - sy)
        return -dist if self.inside(x_mm, y_mm) else dist

    def inside(self, x_mm: float, y_mm: float) -> bool:
        """True if (x, y) (mm) lies inside the undeformed cross-section."""
        u = (x_mm - self.center_x_mm) / self.semi_x_mm
        v = (y_mm - self.center_y_mm) / self.semi_y_mm
        return u * u + v * v < 1.0

    def normal_at(self, x_mm: float, y_mm: float) -> tuple[float, float]:
        """Outward unit normal of the skin at its point closest to (x, y)."""
        sx, sy = self.closest_surface_point_mm(x_mm, y_mm)
        gx = (sx - self.center_x_mm) / self.semi_x_mm ** 2
        gy = (sy - self.center_y_mm) / self.semi_y_mm ** 2
        norm = math.hypot(gx, gy)
        return gx / norm, gy / norm

    def line_roots_mm(self, ox_mm: FloatArray | float, oy_mm: FloatArray | float,
                      dx: FloatArray | float, dy: FloatArray | float,
                      level: Level = Level.SKIN) -> tuple[FloatArray, FloatArray]:
        """Where lines o + t·d (d unit) cross boundary ``level``: (t_in, t_out) in mm, NaN if missed.

        Works on arrays (one line per element); ``t_in <= t_out``; t may be negative (behind o).
        """
        a, b = self.level_semi_axes_mm(level)
        return line_ellipse_roots(np.asarray(ox_mm, dtype=float) - self.center_x_mm,
                                  np.asarray(oy_mm, dtype=float) - self.center_y_mm,
                                  np.asarray(dx, dtype=float), np.asarray(dy, dtype=float), a, b)


def line_ellipse_roots(ox: FloatArray, oy: FloatArray, dx: FloatArray, dy: FloatArray,
                       a: float, b: float) -> tuple[FloatArray, FloatArray]:
    """Roots t of |(o + t d) / (a, b)| = 1 for an ellipse centred at 0; NaN where the line misses."""
    ia2, ib2 = 1.0 / (a * a), 1.0 / (b * b)
    qa = dx * dx * ia2 + dy * dy * ib2
    qb = 2.0 * (ox * dx * ia2 + oy * dy * ib2)
    qc = ox * ox * ia2 + oy * oy * ib2 - 1.0
    disc = qb * qb - 4.0 * qa * qc
    with np.errstate(invalid="ignore"):
        root = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
    t_in = (-qb - root) / (2.0 * qa)
    t_out = (-qb + root) / (2.0 * qa)
    return np.atleast_1d(t_in), np.atleast_1d(t_out)


def _closest_on_ellipse(x: float, y: float, a: float, b: float) -> tuple[float, float]:
    """Closest point of the ellipse (semi-axes a along x, b along y, centre 0) to (x, y).

    Robust bisection on the Lagrange parameter (D. Eberly, "Distance from a point to an
    ellipse"): works inside and outside, and in the degenerate cases on the axes.
    """
    if a == b:  # circle: exact and cheap
        norm = math.hypot(x, y)
        if norm == 0.0:
            return 0.0, b
        return a * x / norm, a * y / norm
    swap = b > a
    if swap:  # the algorithm wants e0 >= e1
        x, y, a, b = y, x, b, a
    sx, sy = math.copysign(1.0, x), math.copysign(1.0, y)
    y0, y1 = abs(x), abs(y)
    if y1 > 0.0:
        if y0 > 0.0:
            z0, z1 = y0 / a, y1 / b
            g = z0 * z0 + z1 * z1 - 1.0
            if g != 0.0:
                r0 = (a / b) ** 2
                s = _ellipse_root(r0, z0, z1, g)
                x0, x1 = r0 * y0 / (s + r0), y1 / (s + 1.0)
            else:
                x0, x1 = y0, y1
        else:
            x0, x1 = 0.0, b
    else:
        numer0, denom0 = a * y0, a * a - b * b
        if numer0 < denom0:
            xde0 = numer0 / denom0
            x0, x1 = a * xde0, b * math.sqrt(max(0.0, 1.0 - xde0 * xde0))
        else:
            x0, x1 = a, 0.0
    px, py = sx * x0, sy * x1
    return (py, px) if swap else (px, py)


def _ellipse_root(r0: float, z0: float, z1: float, g: float) -> float:
    n0 = r0 * z0
    s0 = z1 - 1.0
    s1 = 0.0 if g < 0.0 else math.hypot(n0, z1) - 1.0
    s = s0
    for _ in range(_BISECTION_STEPS):
        s = 0.5 * (s0 + s1)
        if s in (s0, s1):
            break
        ratio0, ratio1 = n0 / (s + r0), z1 / (s + 1.0)
        gs = ratio0 * ratio0 + ratio1 * ratio1 - 1.0
        if gs > 0.0:
            s0 = s
        elif gs < 0.0:
            s1 = s
        else:
            break
    return s


# ---------------------------------------------------------------------- validation and loading

_REQUIRED = ("name", "shape", "center_x_mm", "center_y_mm", "length_mm", "z_center_mm",
             "stiffness_n_per_mm", "fat_mm", "muscle_mm")
_MODULI = ("skin_modulus_rel", "fat_modulus_rel", "muscle_modulus_rel")
_OPTIONAL = ("radius_mm", "semi_x_mm", "semi_y_mm", "skin_mm", "table_y_mm", *_MODULI)


def _validate(p: Phantom) -> None:
    where = p.source or p.name
    if not isinstance(p.shape, Shape):
        raise ConfigError(f"phantom {where}: shape must be a Shape (cylinder or ellipse), got {p.shape!r}")
    for name in ("center_x_mm", "center_y_mm", "semi_x_mm", "semi_y_mm", "length_mm", "z_center_mm",
                 "stiffness_n_per_mm", "skin_mm", "fat_mm", "muscle_mm", *_MODULI):
        value = getattr(p, name)
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"phantom {where}: {name} must be a finite number, got {value!r}")
    if p.table_y_mm is not None and not math.isfinite(p.table_y_mm):
        raise ConfigError(f"phantom {where}: table_y_mm must be finite")
    for name in ("semi_x_mm", "semi_y_mm", "length_mm", "stiffness_n_per_mm", *_MODULI):
        if getattr(p, name) <= 0.0:
            raise ConfigError(f"phantom {where}: {name} must be > 0, got {getattr(p, name)}")
    for name in ("skin_mm", "fat_mm", "muscle_mm"):
        if getattr(p, name) < 0.0:
            raise ConfigError(f"phantom {where}: {name} must be >= 0, got {getattr(p, name)}")
    if p.shape is Shape.CYLINDER and p.semi_x_mm != p.semi_y_mm:
        raise ConfigError(f"phantom {where}: a cylinder has one radius (semi_x_mm == semi_y_mm)")
    if p.soft_mm >= min(p.semi_x_mm, p.semi_y_mm):
        raise ConfigError(f"phantom {where}: skin + fat + muscle = {p.soft_mm} mm leaves no bone inside "
                          f"semi-axes {p.semi_x_mm} x {p.semi_y_mm} mm")
    if p.table_y_mm is not None and p.table_y_mm > p.center_y_mm - p.semi_y_mm + 1e-9:
        raise ConfigError(f"phantom {where}: table_y_mm {p.table_y_mm} cuts through the phantom "
                          f"(lowest point y = {p.center_y_mm - p.semi_y_mm:.2f} mm)")
    if not p.name:
        raise ConfigError(f"phantom {where}: name must not be empty")


def _number(table: dict[str, Any], key: str, where: str) -> float:
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"phantom {where}: {key} must be a number, got {value!r}")
    return float(value)


def phantom_from_mapping(table: dict[str, Any], source: str = "<mapping>") -> Phantom:
    """Build a :class:`Phantom` from parsed TOML (the keys of docs/cli.md); ConfigError names what is wrong."""
    unknown = sorted(set(table) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise ConfigError(f"phantom {source}: unknown key(s) {', '.join(unknown)}")
    missing = [k for k in _REQUIRED if k not in table]
    if missing:
        raise ConfigError(f"phantom {source}: missing {', '.join(missing)}")
    try:
        shape = Shape(table["shape"])
    except ValueError:
        raise ConfigError(f"phantom {source}: shape must be 'cylinder' or 'ellipse', "
                          f"got {table['shape']!r}") from None
    if shape is Shape.CYLINDER:
        if "radius_mm" not in table or "semi_x_mm" in table or "semi_y_mm" in table:
            raise ConfigError(f"phantom {source}: a cylinder takes radius_mm (and no semi_x_mm/semi_y_mm)")
        semi_x = semi_y = _number(table, "radius_mm", source)
    else:
        if "semi_x_mm" not in table or "semi_y_mm" not in table or "radius_mm" in table:
            raise ConfigError(f"phantom {source}: an ellipse takes semi_x_mm and semi_y_mm (and no radius_mm)")
        semi_x, semi_y = _number(table, "semi_x_mm", source), _number(table, "semi_y_mm", source)
    if not isinstance(table["name"], str):
        raise ConfigError(f"phantom {source}: name must be a string")
    return Phantom(
        name=table["name"], shape=shape,
        center_x_mm=_number(table, "center_x_mm", source), center_y_mm=_number(table, "center_y_mm", source),
        semi_x_mm=semi_x, semi_y_mm=semi_y,
        length_mm=_number(table, "length_mm", source), z_center_mm=_number(table, "z_center_mm", source),
        stiffness_n_per_mm=_number(table, "stiffness_n_per_mm", source),
        skin_mm=_number(table, "skin_mm", source) if "skin_mm" in table else DEFAULT_SKIN_MM,
        fat_mm=_number(table, "fat_mm", source), muscle_mm=_number(table, "muscle_mm", source),
        table_y_mm=_number(table, "table_y_mm", source) if "table_y_mm" in table else None,
        **{k: _number(table, k, source) for k in _MODULI if k in table},
        source=source,
    )


def shipped_phantoms() -> tuple[str, ...]:
    """Names of the phantoms shipped in ``sim_devices/world/phantoms/``."""
    folder = resources.files(_PHANTOMS_PACKAGE).joinpath(_PHANTOMS_DIR)
    return tuple(sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")))


def load_phantom(name_or_path: str | Path | None = None) -> Phantom:
    """Load a phantom: ``None`` → the default, a shipped name (``pig_doll``) or a path to a TOML file."""
    name = DEFAULT_PHANTOM if name_or_path is None else str(name_or_path)
    if name in shipped_phantoms():
        text = (resources.files(_PHANTOMS_PACKAGE).joinpath(_PHANTOMS_DIR, f"{name}.toml")
                .read_text(encoding="utf-8"))
        source = f"{_PHANTOMS_DIR}/{name}.toml"
    else:
        path = Path(name)
        if not path.suffix and not path.exists():
            raise ConfigError(f"no phantom {name!r}: shipped are {', '.join(shipped_phantoms())}, "
                              "or give a path to a .toml file")
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read phantom file {path}: {exc.strerror}") from None
        source = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"phantom {source}: not valid TOML ({exc})") from None
    return phantom_from_mapping(data, source)
