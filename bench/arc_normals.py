"""Arc-normal bench: how far the fitted arcs' normal lies from the skin's over the sweep, per drawn subject.

The scan turns the probe along the normal of the arcs the imaging host fitted, so the arcs' normal
error is a floor under the scan's normal error. Per subject seed (``--seeds``; tune on development
seeds < 1000, judge on ≥ 1000): the subject's thigh on the rig as the simulated camera sees it
(nominal build: fresh axial noise and dropouts per frame, ``bench.imaging``'s frames), ``--trials`` fits
for each count of depth frames in ``--frames`` (``extract_surface`` then ``fit_arcs(arcs="auto",
join="tangent")``, what a scan runs), and along each ray from the θ axis at 1° steps over the paper's
sweep (45°…127°) the angle between the chain's normal and the true ellipse's normal where the ray meets
each. Per frame count: the p95 of that angle over a fit's rays, its median / p90 / max over the fits,
and how many fits have p95 > 1°.

    python -m bench.arc_normals [--seeds 0,1,…] [--frames 5,10,15] [--trials 5]
"""

from __future__ import annotations

import argparse
import math
import statistics
from collections.abc import Sequence
from typing import Any

import numpy as np

from bench.common import report, seed_list
from bench.imaging import _frames
from imaging_host.arcfit import ArcFitResult, fit_arcs
from imaging_host.camera.base import CameraModel
from imaging_host.surface import extract_surface
from shared_schema.robot import load_robot
from sim_devices.world.phantom import Phantom
from sim_devices.world.subject import draw_subject

SWEEP_DEG = (45.0, 127.0)
"""The paper's sweep: the rays the normal is judged along (deg, about the θ axis)."""


def _wrap_deg(angle_rad: float) -> float:
    return abs(math.degrees((angle_rad + math.pi) % (2.0 * math.pi) - math.pi))


def true_normal_rad(p: Phantom, theta_rad: float) -> float:
    """The outward normal's angle (rad) of the subject's skin ellipse where the ray from the θ axis at
    ``theta_rad`` leaves it."""
    a, b = p.semi_x_mm, p.semi_y_mm
    d = (math.cos(theta_rad), math.sin(theta_rad))
    o = (-p.center_x_mm, -p.center_y_mm)          # the θ axis in the ellipse's own frame
    qa = (d[0] / a) ** 2 + (d[1] / b) ** 2
    qb = 2.0 * (o[0] * d[0] / a ** 2 + o[1] * d[1] / b ** 2)
    qc = (o[0] / a) ** 2 + (o[1] / b) ** 2 - 1.0
    t = (-qb + math.sqrt(qb * qb - 4.0 * qa * qc)) / (2.0 * qa)
    x, y = o[0] + t * d[0], o[1] + t * d[1]
    return math.atan2(y / b ** 2, x / a ** 2)


def chain_normal_rad(result: ArcFitResult, theta_rad: float) -> float | None:
    """The normal's angle (rad) of the arc the ray at ``theta_rad`` meets within its span (else the arc it
    meets nearest its span's middle); None if it meets none."""
    d = np.array([math.cos(theta_rad), math.sin(theta_rad)])
    best: tuple[bool, float, float] | None = None
    for arc in result.arcs:
        c = np.array([arc.center_x_mm, arc.center_y_mm])
        qb = -2.0 * float(d @ c)
        disc = qb * qb - 4.0 * (float(c @ c) - arc.radius_mm ** 2)
        if disc < 0.0:
            continue
        pt = 0.5 * (-qb + math.sqrt(disc)) * d
        normal = math.atan2(pt[1] - c[1], pt[0] - c[0])
        lo, hi = sorted((arc.from_deg, arc.to_deg))
        at_deg = math.degrees(normal)
        candidate = (not lo - 1e-6 <= at_deg <= hi + 1e-6, abs(at_deg - 0.5 * (lo + hi)), normal)
        if best is None or candidate[:2] < best[:2]:
            best = candidate
    return None if best is None else best[2]


def fit_p95_deg(result: ArcFitResult, p: Phantom) -> float:
    """p95 over the sweep's rays (1° apart) of the chain's normal against the skin's (deg)."""
    errors = []
    for theta_deg in np.arange(SWEEP_DEG[0], SWEEP_DEG[1] + 1e-9, 1.0):
        th = math.radians(float(theta_deg))
        fitted = chain_normal_rad(result, th)
        errors.append(math.inf if fitted is None else _wrap_deg(fitted - true_normal_rad(p, th)))
    return float(np.percentile(errors, 95))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the bench; print the table and write bench/results/arc_normals.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.arc_normals", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seed_list, default=list(range(20)), help="subject seeds (default 0–19)")
    ap.add_argument("--frames", type=seed_list, default=[5, 10, 15], help="depth frames per fit to compare")
    ap.add_argument("--trials", type=int, default=5, help="fits per subject and frame count")
    args = ap.parse_args(argv)
    if args.trials < 1 or not args.frames or min(args.frames) < 1 or not args.seeds:
        ap.error("need seeds, frame counts ≥ 1 and trials ≥ 1")
    robot = load_robot()
    model = CameraModel.from_spec(robot.camera)
    per_count: dict[int, list[tuple[int, int, float]]] = {n: [] for n in args.frames}
    for seed in args.seeds:
        p = draw_subject(seed).phantom()
        for trial in range(args.trials):
            for n in args.frames:
                frames = _frames(robot, model, p, n, seed=100_000 * seed + 100 * trial + n)
                result = fit_arcs(extract_surface(frames, p.z_center_mm).points_mm(), arcs="auto", join="tangent")
                per_count[n].append((seed, len(result.arcs), fit_p95_deg(result, p)))
    rows: list[list[Any]] = []
    for n, fits in per_count.items():
        p95 = [f[2] for f in fits]
        worst = max(fits, key=lambda f: f[2])
        rows.append([n, len(fits), round(statistics.fmean(f[1] for f in fits), 2), round(statistics.median(p95), 3),
                     round(float(np.percentile(p95, 90)), 3), round(max(p95), 3), worst[0],
                     sum(v > 1.0 for v in p95)])
    report("arc_normals", ["frames per fit", "fits", "arcs mean", "p95 median °", "p95 p90 °", "p95 max °",
                           "worst seed", "fits p95 > 1°"], rows,
           {"seeds": args.seeds, "trials": args.trials, "sweep_deg": SWEEP_DEG,
            "fits": {str(n): fits for n, fits in per_count.items()},
            "notes": "nominal camera, the subject's skin ellipse as truth; auto arcs joined tangentially"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
