"""The calibration routines' estimates against what the build drew, per variation seed.

For each variation seed (≥ 1000: judging seeds, docs/world.md) a simulated rig is started with
``sarcoscan rig --variation SEED`` (drives at 5× profile speed, as the tests run them) with both
hosts as processes, and ``sarcoscan calibrate all`` runs through them exactly as an operator runs
it (CalibrateRequest over Zenoh; the control host drives the rig, the imaging host locates the
calibration sphere). The calibration file it writes is compared with the truth log's header:
probe mass (goal: within 2 %), centre of mass (sensor frame, mm), the AHRS roll bias (goal 0.1°),
H (goal 0.5 mm), the camera's pose (goal 1 mm and 0.3°) and focal length. The camera is fitted in
the frame the θ encoder reads, which is the true frame turned about robot Z by the drawn θ zero: it
is compared with the true camera in that frame (and, for the record, in the true frame). Also
checked: the identities the file is bound to (CANopen 0x1018, Net F/T ``cfgcalsn``) are the
serials the build drew. The temporal routine's frame delay is compared with the drawn latency plus the
probe PC's clock offset (goal 2 ms); what pose tagging makes of it is ``bench.pose_tags``'s to judge.

Usage: ``python -m bench.calibration [--seeds 1000,1001,…]`` (default: 10 seeds from 1000).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from bench.common import report, rig_and_hosts, seed_list, work_folder
from control_host.camera_calibration import workspace_error_mm
from shared_schema import messages as m
from shared_schema.node import call
from shared_schema.robot import load_robot
from sim_devices.truth import read_truth

DEFAULT_SEEDS = tuple(range(1000, 1010))
MASS_GOAL = 0.02
H_GOAL_MM = 0.5
CAMERA_GOAL_MM = 1.0
CAMERA_GOAL_DEG = 0.3
AHRS_GOAL_DEG = 0.1


def _camera_errors(fitted: list[float], true_4x4: list[list[float]], theta_zero_deg: float) -> dict[str, Any]:
    """Position (mm) and rotation (deg) error of the fitted camera against the true one, in the θ encoder's
    frame (the true frame turned by the θ zero about robot Z: encoder = true + zero) and in the true frame,
    and the workspace error (:func:`workspace_error_mm`) in the encoder's frame."""
    fit = np.array(fitted, dtype=np.float64).reshape(4, 4)
    true = np.array(true_4x4, dtype=np.float64)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", theta_zero_deg, degrees=True).as_matrix()
    out: dict[str, Any] = {"camera_workspace_err_mm": workspace_error_mm(fit, turn @ true)}
    for name, ref in (("enc", turn @ true), ("true", true)):
        out[f"camera_pos_err_{name}_mm"] = float(np.linalg.norm(fit[:3, 3] - ref[:3, 3]))
        err = Rotation.from_matrix(fit[:3, :3] @ ref[:3, :3].T)
        out[f"camera_rot_err_{name}_deg"] = float(np.degrees(err.magnitude()))
        out[f"camera_rotvec_err_{name}_deg"] = [float(v) for v in np.degrees(err.as_rotvec())]
        out[f"camera_pos_vec_err_{name}_mm"] = [float(v) for v in fit[:3, 3] - ref[:3, 3]]
    return out


def calibrate_on(seed: int) -> dict[str, Any]:
    """One seed: ``calibrate all`` on a fresh rig of that build with both hosts, against its truth header."""
    robot = load_robot()
    with work_folder(f"bench-cal-{seed}-") as tmp:
        config = tmp / "control-host.toml"
        cal_path = tmp / "calibration.json"
        config.write_text(f'[control]\ncalibration_file = "{cal_path}"\n', encoding="utf-8")
        with rig_and_hosts(tmp, f"benchcal{seed}", ("--variation", str(seed)), config) as (rig, session, conn):
            t0 = time.monotonic()
            ack = call(session, conn.keys.calibrate, m.CalibrateRequest(rig_id=conn.rig_id, sender="bench",
                                                                        routine=m.CalibrationRoutine.ALL), m.Ack, 300.0)
            took_s = time.monotonic() - t0
            assert rig.truth_log_path is not None
            build = read_truth(rig.truth_log_path).header["build"]
            cal = json.loads(cal_path.read_text(encoding="utf-8")) if ack.ok else None
    out: dict[str, Any] = {"seed": seed, "verdict": "stored" if ack.ok else f"refused: {ack.text}", "took_s": took_s,
                           "text": ack.text}
    if cal is None:
        return out
    sec = cal["sections"]
    grav, ahrs, camera, probe = sec["gravity"], sec["ahrs"], sec["camera"], sec["probe-offset"]
    temporal = sec["temporal"]
    drawn_delay_s = build["ultrasound"]["latency_s"] + build["ultrasound"]["clock_offset_s"]
    true_com = (build["com_lateral_mm"], 0.0, -(build["probe_offset_mm"] / 2 + build["com_axial_offset_mm"]))
    theta_zero = build["encoder_zero_deg"]["theta"]
    out.update({
        "mass_true_kg": build["probe_mass_kg"], "mass_kg": grav["probe_mass_kg"],
        "mass_err_pct": 100.0 * (grav["probe_mass_kg"] / build["probe_mass_kg"] - 1.0),
        "nominal_mass_err_pct": 100.0 * (robot.probe_mass_kg / build["probe_mass_kg"] - 1.0),
        "com_err_mm": math.dist(grav["com_mm"], true_com),
        "residual_mn": grav["residual_rms_n"] * 1e3,
        "ahrs_bias_true_deg": build["ahrs"]["roll_bias_deg"], "ahrs_bias_deg": ahrs["roll_bias_deg"],
        "ahrs_bias_err_deg": ahrs["roll_bias_deg"] - build["ahrs"]["roll_bias_deg"],
        "h_true_mm": build["probe_offset_mm"], "h_mm": probe["probe_offset_mm"],
        "h_err_mm": probe["probe_offset_mm"] - build["probe_offset_mm"],
        "h_nominal_err_mm": robot.probe_offset_mm - build["probe_offset_mm"],
        "theta_zero_deg": theta_zero, "psi_zero_deg": build["encoder_zero_deg"]["psi"],
        "encoder_axis_offset_deg": probe["encoder_axis_offset_deg"],
        "focal_true": build["camera"]["focal_scale"], "focal": camera["focal_scale"],
        "focal_err_pct": 100.0 * (camera["focal_scale"] / build["camera"]["focal_scale"] - 1.0),
        "camera_drawn_mm": float(np.linalg.norm(build["camera"]["position_error_mm"])),
        "camera_drawn_deg": build["camera"]["rotation_error_angle_deg"],
        "sphere_residual_mm": camera["residual_rms_mm"],
        "delay_drawn_ms": drawn_delay_s * 1e3, "delay_ms": temporal["frame_delay_s"] * 1e3,
        "delay_err_ms": (temporal["frame_delay_s"] - drawn_delay_s) * 1e3,
        "delay_sd_ms": temporal["frame_delay_sd_s"] * 1e3, "jitter_drawn_ms": build["ultrasound"]["jitter_s"] * 1e3,
        **_camera_errors(camera["robot_from_camera"], build["camera"]["true_robot_from_camera_mm"], theta_zero),
        "identity_matches": (cal["devices"]["drive_serials"] == build["serials"]["epos4"]
                             and cal["devices"]["netft_serial"] == build["serials"]["netft"]),
    })
    return out


def main(argv: list[str] | None = None) -> int:
    """Run ``calibrate all`` on each seed's rig; print the table, write bench/results/calibration.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.calibration", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seed_list, default=list(DEFAULT_SEEDS),
                    help="comma-separated variation seeds (≥ 1000 to judge)")
    args = ap.parse_args(argv)
    rows, results = [], []
    for seed in args.seeds:
        print(f"bench.calibration: variation {seed}", file=sys.stderr, flush=True)
        r = calibrate_on(seed)
        results.append(r)
        if "mass_err_pct" not in r:
            rows.append([seed, r["verdict"][:60]] + [None] * 18)
            continue
        rows.append([seed, r["verdict"][:8], round(r["mass_err_pct"], 2), round(r["com_err_mm"], 2),
                     round(r["ahrs_bias_err_deg"], 3), round(r["h_nominal_err_mm"], 2), round(r["h_err_mm"], 3),
                     round(r["camera_drawn_mm"], 1), round(r["camera_drawn_deg"], 2),
                     round(r["camera_pos_err_enc_mm"], 2), round(r["camera_rot_err_enc_deg"], 3),
                     round(r["camera_workspace_err_mm"], 2),
                     round(r["theta_zero_deg"], 2), round(r["focal_err_pct"], 3), round(r["sphere_residual_mm"], 3),
                     round(r["delay_drawn_ms"], 1), round(r["delay_err_ms"], 2), round(r["delay_sd_ms"], 2),
                     r["identity_matches"], round(r["took_s"], 1)])
    done = [r for r in results if "mass_err_pct" in r]
    summary: dict[str, float] = {"n": len(results), "stored": len(done)}
    if done:
        summary.update({
            "mass_err_abs_max_pct": max(abs(r["mass_err_pct"]) for r in done),
            "com_err_max_mm": max(r["com_err_mm"] for r in done),
            "ahrs_err_abs_max_deg": max(abs(r["ahrs_bias_err_deg"]) for r in done),
            "h_err_abs_max_mm": max(abs(r["h_err_mm"]) for r in done),
            "camera_pos_err_max_mm": max(r["camera_pos_err_enc_mm"] for r in done),
            "camera_rot_err_max_deg": max(r["camera_rot_err_enc_deg"] for r in done),
            "camera_workspace_err_max_mm": max(r["camera_workspace_err_mm"] for r in done),
            "focal_err_abs_max_pct": max(abs(r["focal_err_pct"]) for r in done),
            "delay_err_abs_max_ms": max(abs(r["delay_err_ms"]) for r in done),
            "delay_err_mean_ms": statistics.fmean(r["delay_err_ms"] for r in done),
            "took_s_median": statistics.median(r["took_s"] for r in done)})
    report("calibration", ["variation", "verdict", "mass err %", "CoM err mm", "AHRS bias err °", "H nominal err mm",
                           "H err mm", "camera drawn mm", "camera drawn °", "camera err mm", "camera err °",
                           "workspace err mm",
                           "θ zero °", "focal err %", "sphere rms mm", "delay drawn ms", "delay err ms",
                           "delay sd ms", "ids match", "s"], rows,
           {"results": results, "summary": summary})
    print(json.dumps(summary))
    ok = (len(done) == len(results) and summary["mass_err_abs_max_pct"] <= 100 * MASS_GOAL
          and summary["ahrs_err_abs_max_deg"] <= AHRS_GOAL_DEG and summary["h_err_abs_max_mm"] <= H_GOAL_MM
          and summary["camera_pos_err_max_mm"] <= CAMERA_GOAL_MM
          and summary["camera_rot_err_max_deg"] <= CAMERA_GOAL_DEG)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
