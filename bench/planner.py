"""Planner bench: time to plan the paper's sweep per method, and how far the paper's stepping strays.

Run: ``python -m bench.planner``. The sweep is the paper's (§3.2): Table 3's arc (R 58.75 mm about
(4.37, −25.65) mm), θ 45° → 127°, δθ 0.5°. Writes ``bench/results/planner.json`` and
``bench/results/planner_paper_deviation.json``.
"""

from __future__ import annotations

from bench.common import median_ms, report
from control_host.planner import PaperInverse, PaperOptions, Plan, deviation, plan_sweep
from shared_schema.messages import Arc
from shared_schema.robot import load_robot

TABLE3_ARC = Arc(center_x_mm=4.37, center_y_mm=-25.65, radius_mm=58.75, n_points=29,
                 first_index=0, last_index=28, from_deg=10.0, to_deg=170.0)
THETA_FROM_DEG, THETA_TO_DEG, DTHETA_DEG = 45.0, 127.0, 0.5
OFFSETS_MM = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0)
REPEATS = 30

VARIANTS: dict[str, PaperOptions] = {
    "paper (true J⁻¹, signed ψ)": PaperOptions(),
    "paper (Eq. 5 as printed)": PaperOptions(inverse=PaperInverse.PRINTED),
    "paper (Eq. 14 unsigned)": PaperOptions(signed_psi=False),
}


def bench_timing() -> None:
    """Median wall time (ms) to plan the paper's sweep with each method."""
    robot = load_robot()
    rows = []
    for method in ("exact", "paper"):
        def run(method: str = method) -> Plan:
            return plan_sweep([TABLE3_ARC], THETA_FROM_DEG, THETA_TO_DEG, DTHETA_DEG, method=method, robot=robot)
        n = len(run().poses)
        ms = median_ms(run, REPEATS, warm_up=False)
        rows.append([method, n, round(ms, 3), round(1e3 * ms / n, 2)])
    report("planner", ["method", "poses", "median_ms", "us_per_pose"], rows,
           extra={"repeats": REPEATS, "sweep": {"theta_deg": [THETA_FROM_DEG, THETA_TO_DEG],
                                                "dtheta_deg": DTHETA_DEG}})


def bench_deviation() -> None:
    """Contact-point distance from the arc (mm) and probe-axis angle from its normal (deg) of each
    paper-method variant (and of exact, for reference) for several H."""
    rows = []
    for h in OFFSETS_MM:
        robot = load_robot().with_probe_offset(h)
        variants: list[tuple[str, PaperOptions | None]] = [("exact", None), *VARIANTS.items()]
        for name, options in variants:
            plan = plan_sweep([TABLE3_ARC], THETA_FROM_DEG, THETA_TO_DEG, DTHETA_DEG,
                              method="exact" if options is None else "paper", robot=robot,
                              paper_options=options)
            dist, angle = deviation(plan, [TABLE3_ARC])
            psi = [p.psi_deg for p in plan.poses]
            rows.append([h, name, round(float(dist.max()), 4), round(float(dist.mean()), 4),
                         round(float(angle.max()), 4), round(float(angle.mean()), 4),
                         round(min(psi), 2), round(max(psi), 2)])
    report("planner_paper_deviation",
           ["H_mm", "method", "dist_max_mm", "dist_mean_mm", "normal_max_deg", "normal_mean_deg",
            "psi_min_deg", "psi_max_deg"], rows)


def main() -> None:
    """Run both benches."""
    bench_timing()
    print()
    bench_deviation()


if __name__ == "__main__":
    main()
