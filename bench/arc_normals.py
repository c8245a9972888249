"""Arc-normal bench: how far the fitted arcs' normal lies from the skin's over the sweep, per drawn subject.

The scan turns the probe along the normal of the arcs the imaging host fitted, so the arcs' normal
error is a floor under the scan's normal error. Per subject seed (``--seeds``; tune on development
seeds < 1000, judge on ≥ 1000): the subject's thigh on the rig as the simulated camera sees it
(nominal build: fresh axial noise and dropouts per frame, ``bench.imaging``'s frames), ``--trials`` fits
for each count of depth frames in ``--frames`` (``extract_surface`` then ``fit_arcs(arcs="auto",
join="tangent")``, what a scan runs; ``--join none`` for the arcs left apart), then the plan along them
(``control_host.planner.plan_sweep``, as the control host plans, θ 1° apart over the paper's sweep
45°…127°) and at each planned pose the angle between the probe axis and the skin's true normal under
the probe face. Per frame count: the p95 of that angle over a fit's poses, its median / p90 / max over the fits,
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
from control_host.planner import plan_sweep
from imaging_host.arcfit import ArcFitResult, fit_arcs
from imaging_host.camera.base import CameraModel
from imaging_host.surface import extract_surface
from shared_schema.errors import PlanningError
from shared_schema.robot import Robot, load_robot
from sim_devices.world.phantom import Phantom
from sim_devices.world.subject import draw_subject
from sim_devices.world.tissue import contact_geometry

SWEEP_DEG = (45.0, 127.0)
"""The paper's sweep, where the plan is judged (θ, deg)."""


def plan_p95_deg(result: ArcFitResult, p: Phantom, robot: Robot) -> float:
    """p95 (deg) over the sweep's planned poses (1° of θ apart) of the angle between the probe axis the
    planner gives along ``result``'s arcs and the skin's true normal under the probe face (the world's
    normal error at zero indentation); inf when the planner refuses the arcs."""
    try:
        plan = plan_sweep(result.arcs, SWEEP_DEG[0], SWEEP_DEG[1], 1.0, robot=robot)
    except PlanningError:
        return math.inf
    errors = [contact_geometry(p, p.z_center_mm, pose.x_mm, pose.y_mm, pose.theta_deg + pose.psi_deg).normal_error_deg
              for pose in plan.poses]
    return float(np.percentile(errors, 95))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the bench; print the table and write bench/results/arc_normals.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.arc_normals", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seed_list, default=list(range(20)), help="subject seeds (default 0–19)")
    ap.add_argument("--frames", type=seed_list, default=[5, 10, 15], help="depth frames per fit to compare")
    ap.add_argument("--trials", type=int, default=5, help="fits per subject and frame count")
    ap.add_argument("--join", choices=("tangent", "none"), default="tangent",
                    help="arcs joined as one tangent chain (what a scan runs) or left independent")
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
                result = fit_arcs(extract_surface(frames, p.z_center_mm).points_mm(), arcs="auto", join=args.join)
                per_count[n].append((seed, len(result.arcs), plan_p95_deg(result, p, robot)))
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
            "join": args.join,
            "notes": "nominal camera, the subject's skin ellipse as truth; auto arcs, planned by plan_sweep"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
