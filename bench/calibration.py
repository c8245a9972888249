"""The calibration routines' estimates against what the build drew, per variation seed.

For each variation seed (≥ 1000: judging seeds, docs/world.md) a simulated rig is started with
``sarcoscan rig --variation SEED`` (drives at 5× profile speed, as the tests run them) and the
gravity routine runs on it through the production drivers — the same code the control host runs
for ``sarcoscan calibrate gravity`` and ``calibrate ahrs`` — and its estimates are compared with
the truth log's header: probe mass (goal: within 2 %), centre of mass (sensor frame, mm), the AHRS
roll bias (goal: within 0.1°), the fit's residuals, the wall time. Also checked: the identities
read over the wire (CANopen 0x1018, Net F/T ``cfgcalsn``) are the serials the build drew.

The camera, probe-offset and temporal routines of docs/calibration.md are not built, so this bench
has no columns for them.

Usage: ``python -m bench.calibration [--seeds 1000,1001,…]`` (default: 10 seeds from 1000).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from typing import Any

from bench.common import report, seed_list, work_folder
from control_host.calibration import ahrs_from_gravity_fit, check_gravity_calibration, run_gravity_calibration
from control_host.clock import MonotonicClock
from control_host.hardware import open_hardware_rig
from control_host.host_config import ControlHostConfig
from shared_schema.errors import SarcoscanError
from shared_schema.robot import load_robot
from sim_devices.launch import RigProcess
from sim_devices.truth import read_truth

DEFAULT_SEEDS = tuple(range(1000, 1010))
MASS_GOAL = 0.02


def gravity_on(seed: int) -> dict[str, Any]:
    """One seed: the gravity routine on a fresh rig of that build, against its truth header."""
    robot = load_robot()
    with work_folder(f"bench-cal-{seed}-") as tmp:
        rig = RigProcess(tmp, rig_id=f"benchcal{seed}", speed_scale=5.0, extra_args=("--variation", str(seed)))
        with rig:
            config = ControlHostConfig().with_endpoints(rig.endpoints)
            t0 = time.monotonic()
            with open_hardware_rig(config, robot) as hw:
                identity = hw.identity()
                cal = run_gravity_calibration(hw, MonotonicClock(), config.control, robot)
            took_s = time.monotonic() - t0
            assert rig.truth_log_path is not None
            build = read_truth(rig.truth_log_path).header["build"]
    try:
        check_gravity_calibration(cal, robot)
        verdict = "stored"
    except SarcoscanError as exc:
        verdict = f"refused: {exc}"
    true_com = (build["com_lateral_mm"], 0.0, -(build["probe_offset_mm"] / 2 + build["com_axial_offset_mm"]))
    com = cal.com_mm or (math.nan,) * 3
    ahrs_bias_deg = ahrs_from_gravity_fit(cal).roll_bias_deg
    return {
        "seed": seed, "verdict": verdict, "took_s": took_s,
        "mass_true_kg": build["probe_mass_kg"], "mass_kg": cal.probe_mass_kg,
        "mass_err_pct": 100.0 * (cal.probe_mass_kg / build["probe_mass_kg"] - 1.0),
        "nominal_mass_err_pct": 100.0 * (robot.probe_mass_kg / build["probe_mass_kg"] - 1.0),
        "com_err_mm": math.dist(com, true_com), "com_mm": list(com), "com_true_mm": list(true_com),
        "residual_mn": cal.residual_rms_n * 1e3, "torque_residual_nmm": cal.torque_residual_rms_nm * 1e3,
        "drift_fit_n_per_min": cal.drift_n_per_min,
        "drift_true_n_per_min": max(abs(v) for v in build["ft"]["drift_force_n_per_min"]),
        "ahrs_bias_true_deg": build["ahrs"]["roll_bias_deg"],
        "ahrs_bias_deg": ahrs_bias_deg,
        "ahrs_bias_err_deg": ahrs_bias_deg - build["ahrs"]["roll_bias_deg"],
        "identity_matches": (dict(identity.drive_serials) == build["serials"]["epos4"]
                             and identity.netft_serial == build["serials"]["netft"]),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the gravity routine on each seed's rig; print the table, write bench/results/calibration.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.calibration", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seed_list, default=list(DEFAULT_SEEDS),
                    help="comma-separated variation seeds (≥ 1000 to judge)")
    args = ap.parse_args(argv)
    rows, results = [], []
    for seed in args.seeds:
        print(f"bench.calibration: variation {seed}", file=sys.stderr, flush=True)
        r = gravity_on(seed)
        results.append(r)
        rows.append([seed, r["verdict"][:8], round(r["mass_true_kg"], 4), round(r["mass_err_pct"], 2),
                     round(r["nominal_mass_err_pct"], 1), round(r["com_err_mm"], 2), round(r["residual_mn"], 2),
                     round(r["torque_residual_nmm"], 3), round(r["drift_true_n_per_min"], 3),
                     round(r["ahrs_bias_true_deg"], 2), round(r["ahrs_bias_err_deg"], 3),
                     r["identity_matches"], round(r["took_s"], 1)])
    errs = [abs(r["mass_err_pct"]) for r in results]
    summary = {"mass_err_abs_max_pct": max(errs), "mass_err_abs_median_pct": statistics.median(errs),
               "within_goal": sum(e <= 100 * MASS_GOAL for e in errs), "n": len(errs),
               "com_err_max_mm": max(r["com_err_mm"] for r in results),
               "ahrs_err_abs_max_deg": max(abs(r["ahrs_bias_err_deg"]) for r in results)}
    report("calibration", ["variation", "verdict", "true mass kg", "mass err %", "nominal err %", "CoM err mm",
                           "force rms mN", "torque rms N·mm", "true drift N/min", "AHRS bias °",
                           "AHRS bias err °", "ids match", "s"], rows,
           {"results": results, "summary": summary})
    print(f"mass within {MASS_GOAL:.0%}: {summary['within_goal']} of {summary['n']}; |error| max "
          f"{summary['mass_err_abs_max_pct']:.2f} %, median {summary['mass_err_abs_median_pct']:.2f} %; "
          f"centre of mass within {summary['com_err_max_mm']:.2f} mm; AHRS roll bias within "
          f"{summary['ahrs_err_abs_max_deg']:.3f}° (goal 0.1°)")
    return 0 if summary["within_goal"] == summary["n"] and summary["ahrs_err_abs_max_deg"] <= 0.1 else 1


if __name__ == "__main__":
    sys.exit(main())
