"""Regenerate the synthetic example point sets in ``examples/`` (deterministic, fixed seed).

The data are SYNTHETIC: surface points of known circular arcs as the paper's depth camera would
see them — a pinhole at (0, 456) mm in robot X-Y looking down −Y (paper §2.1.2), one point per
chosen image column, only where the ray meets the surface at less than 70° from its normal,
unequal spacing, Gaussian noise along the ray (depth) and across it. Run from the repo root::

    python examples/make_examples.py [--out DIR]
"""

from __future__ import annotations

import argparse
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

CAMERA_X_MM = 0.0
CAMERA_Y_MM = 456.0
"""Camera centre in robot X-Y (paper §2.1.2), looking down −Y."""

MAX_INCIDENCE_DEG = 70.0
"""Depth cameras lose grazing surfaces; the paper's extracted points stop short of the sides."""

DEPTH_NOISE_MM = 0.3
LATERAL_NOISE_MM = 0.1
"""Camera-like noise (1σ): along the viewing ray, and across it."""

SPACING_JITTER = 0.35
"""Column positions jitter by ±35 % of their mean spacing: unequal spacing, as in Fig. 8c."""

DECIMALS = 2

SEED = 20200612


@dataclass(frozen=True)
class ArcPiece:
    """Part of a circle (mm) between two polar angles about its own centre (deg, ccw from +X)."""

    center_x_mm: float
    center_y_mm: float
    radius_mm: float
    from_deg: float
    to_deg: float

    def contains_deg(self, angle_deg: float) -> bool:
        """Whether polar angle ``angle_deg`` lies on this piece."""
        span = (self.to_deg - self.from_deg) % 360.0
        return (angle_deg - self.from_deg) % 360.0 <= span


def _ray_hit(piece: ArcPiece, alpha_rad: float) -> tuple[float, npt.NDArray[np.float64]] | None:
    """Nearest hit (distance mm, point) of the camera ray at column angle ``alpha_rad``, or None."""
    cam = np.array([CAMERA_X_MM, CAMERA_Y_MM])
    d = np.array([math.sin(alpha_rad), -math.cos(alpha_rad)])
    oc = cam - np.array([piece.center_x_mm, piece.center_y_mm])
    b = float(oc @ d)
    disc = b * b - float(oc @ oc) + piece.radius_mm**2
    if disc < 0.0:
        return None
    t = -b - math.sqrt(disc)  # the near side: the one the camera sees
    p = cam + t * d
    normal = (p - cam + oc) / piece.radius_mm
    incidence = math.degrees(math.acos(max(-1.0, min(1.0, float(-d @ normal)))))
    angle = math.degrees(math.atan2(normal[1], normal[0]))
    if t <= 0.0 or incidence > MAX_INCIDENCE_DEG or not piece.contains_deg(angle):
        return None
    return t, p


@functools.cache  # a fine scan of 24001 rays: computed once per piece
def _visible_alphas(piece: ArcPiece) -> tuple[float, float]:
    """Column-angle interval (rad) over which the camera sees ``piece``."""
    grid = np.radians(np.linspace(-60.0, 60.0, 24001))
    seen = [a for a in grid if _ray_hit(piece, float(a)) is not None]
    if not seen:
        raise ValueError(f"the camera does not see {piece}")
    return float(seen[0]), float(seen[-1])


def camera_view_points(pieces: Sequence[ArcPiece], counts: Sequence[int], rng: np.random.Generator,
                       *, depth_noise_mm: float = DEPTH_NOISE_MM,
                       lateral_noise_mm: float = LATERAL_NOISE_MM) -> tuple[npt.NDArray[np.float64],
                                                                              npt.NDArray[np.int64]]:
    """``counts[k]`` camera-seen points on ``pieces[k]`` in +X order, with noise: (points mm, piece index)."""
    points: list[npt.NDArray[np.float64]] = []
    labels: list[int] = []
    for k, (piece, count) in enumerate(zip(pieces, counts, strict=True)):
        lo, hi = _visible_alphas(piece)
        step = (hi - lo) / count
        alphas = lo + step * (np.arange(count) + 0.5 + rng.uniform(-SPACING_JITTER, SPACING_JITTER, count))
        for a in np.sort(alphas):
            hit = _ray_hit(piece, float(a))
            if hit is None:
                raise ValueError(f"column at {math.degrees(a):.2f}° misses {piece}")
            _, p = hit
            d = np.array([math.sin(a), -math.cos(a)])
            across = np.array([-d[1], d[0]])
            points.append(p + rng.normal(0.0, depth_noise_mm) * d + rng.normal(0.0, lateral_noise_mm) * across)
            labels.append(k)
    rounded = np.asarray(np.round(np.array(points), DECIMALS), dtype=np.float64)
    return rounded, np.array(labels, dtype=np.int64)


PHANTOM = ArcPiece(center_x_mm=4.37, center_y_mm=-25.65, radius_mm=58.75, from_deg=0.0, to_deg=180.0)
"""The ham-gelatin phantom's arc at z = 105.4 mm (paper Table 3)."""

PIGDOLL_R1_MM = 73.62
PIGDOLL_R2_MM = 51.42
PIGDOLL_C1_MM = (-2.20, -56.89)
PIGDOLL_JOINT_DEG = 99.68
"""Two internally tangent arcs (a smooth surface) with the radii and first centre of the paper's
2-arc fit (Table 1); the joint lies where the paper's two centres line up (atan2(21.04, −3.59)),
so the second centre lands within 1 mm of the paper's (−5.79, −35.85)."""


def pigdoll_pieces() -> tuple[ArcPiece, ArcPiece]:
    """The two arcs of the synthetic pig doll's back at z = 100 mm: left (1st) and right (2nd)."""
    u = np.array([math.cos(math.radians(PIGDOLL_JOINT_DEG)), math.sin(math.radians(PIGDOLL_JOINT_DEG))])
    c2 = np.array(PIGDOLL_C1_MM) + (PIGDOLL_R1_MM - PIGDOLL_R2_MM) * u
    left = ArcPiece(PIGDOLL_C1_MM[0], PIGDOLL_C1_MM[1], PIGDOLL_R1_MM, PIGDOLL_JOINT_DEG, PIGDOLL_JOINT_DEG + 90.0)
    right = ArcPiece(float(c2[0]), float(c2[1]), PIGDOLL_R2_MM, PIGDOLL_JOINT_DEG - 90.0, PIGDOLL_JOINT_DEG)
    return left, right


def _write_csv(path: Path, points: npt.NDArray[np.float64], labels: npt.NDArray[np.int64] | None) -> None:
    lines = ["x,y" if labels is None else "x,y,arc"]
    for k, (x, y) in enumerate(points):
        row = f"{x:.{DECIMALS}f},{y:.{DECIMALS}f}"
        lines.append(row if labels is None else f"{row},{int(labels[k]) + 1}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def make_examples(out_dir: Path) -> list[Path]:
    """Write ``phantom_z105.csv`` (29 points, 1 arc) and ``pigdoll_z100.csv`` (32 points, labelled 1/2)."""
    rng = np.random.default_rng(SEED)
    out_dir.mkdir(parents=True, exist_ok=True)
    phantom, _ = camera_view_points([PHANTOM], [29], rng)
    pig, pig_labels = camera_view_points(pigdoll_pieces(), [16, 16], rng)
    paths = [out_dir / "phantom_z105.csv", out_dir / "pigdoll_z100.csv"]
    _write_csv(paths[0], phantom, None)
    _write_csv(paths[1], pig, pig_labels)
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: write the examples into ``--out`` (default: this folder)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    args = parser.parse_args(argv)
    for path in make_examples(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
