"""What a rig built with tolerances does to an uncalibrated paper scan, by the truth log.

For each variation seed (≥ 1000: judging seeds, docs/world.md) the demo's processes run with
``sarcoscan rig --variation SEED`` — rig, imaging host, control host, the paper scan (θ 45°→127°,
δθ 0.5°, 2.5 N, Z 105.4 mm on the ham phantom) — and the truth log gives the true force (mean, SD
over the sweep, in contact), the |normal error| p95, and the fitted arc against the phantom.
Nothing is calibrated: the hosts use the robot description's nominal values.

Usage: ``python -m bench.variation [--seeds 1000,1001,…] [--out DIR]`` (prints one JSON line per
seed and a table; "nominal" runs the nominal build).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

import sarcoscan.demo as demo
from sarcoscan import procs
from shared_schema.jsonl import read_jsonl
from sim_devices.truth import read_truth
from sim_devices.world.phantom import load_phantom

DEFAULT_SEEDS = ("nominal", "1000", "1001", "1002")
HOSTS_START_S = 240.0
ATTEMPTS = 2


def _with_variation(seed: int | None) -> None:
    """Make the demo start its rig with ``--variation seed`` (None: the nominal build)."""
    original = _ORIGINAL_CHILD

    def child(name: str, args: list[str], run_dir: Path, **kw: Any) -> Any:
        if name == "rig" and seed is not None:
            args = [*args, "--variation", str(seed)]
        return original(name, args, run_dir, **kw)

    demo.__dict__["Child"] = child  # the demo builds its processes with this name


_ORIGINAL_CHILD = procs.Child


def quality(summary: dict[str, Any]) -> dict[str, Any]:
    """True force mean/SD (N), |normal error| p95 (deg) over the sweep in contact; the arc's error (mm)."""
    record = Path(summary["files"]["record"])
    truth_path = Path(summary["files"]["truth_log"])
    sweep = [c["stamp_ns"] for c in read_jsonl(record / "control.jsonl") if c["phase"] == "sweep"]
    truth = read_truth(truth_path)
    out: dict[str, Any] = {"status": summary.get("status"), "reason": summary.get("reason")}
    if sweep:
        t0, t1 = min(sweep) / 1e9, max(sweep) / 1e9
        rows = [r for r in truth.steps if t0 <= r["t_s"] <= t1 and r["contact"]]
        force = [r["force_n"] for r in rows]
        normal = [abs(r["normal_error_deg"]) for r in rows if r["normal_error_deg"] is not None]
        tmt = [r["muscle_thickness_mm"] for r in rows if r.get("muscle_thickness_mm") is not None]
        out["true_thickness_mean_mm"] = statistics.fmean(tmt) if tmt else None
        out.update(force_mean_n=statistics.fmean(force) if force else None,
                   force_sd_n=statistics.pstdev(force) if len(force) > 1 else None,
                   normal_p95_deg=float(np.percentile(normal, 95)) if normal else None, n_truth=len(rows))
    arcs = summary.get("slices", [{}])[0].get("arcs") or []
    if arcs:
        ham = load_phantom()
        a = arcs[0]
        out["arc_centre_error_mm"] = math.hypot(a["center_x_mm"] - ham.center_x_mm, a["center_y_mm"] - ham.center_y_mm)
        out["arc_radius_error_mm"] = a["radius_mm"] - ham.semi_x_mm
    build = truth.header.get("build", {})
    out["drawn"] = {k: build.get(k) for k in ("probe_offset_mm", "probe_mass_kg")}
    out["drawn"]["camera_rotation_deg"] = build.get("camera", {}).get("rotation_error_angle_deg")
    out["drawn"]["ahrs_roll_bias_deg"] = build.get("ahrs", {}).get("roll_bias_deg")
    out["thickness_mean_mm"] = summary.get("thickness", {}).get("mean_mm")
    return out


def offline(seed: int | None, n_frames: int = 5) -> dict[str, Any]:
    """In process, no hosts: what the build does to the arc fit and to the force, without calibration.

    The arc: ``n_frames`` depth frames of the camera as built, read with the description's
    (nominal) camera model as the imaging host does, one arc fitted at the paper's Z; its centre
    and radius against the ham phantom (mm). The force: what the drawn mass, drift and centre of
    mass leave in the control host's gravity-compensated axial force over the paper sweep when it
    tares once in air at θ 90° and assumes the nominal mass (N; computed from the draws).
    """
    from dataclasses import replace

    from imaging_host.arcfit import fit_arcs
    from imaging_host.camera.base import CameraModel, DepthImage
    from imaging_host.surface import extract_surface
    from shared_schema.robot import load_robot
    from sim_devices.emulators.astra import DepthNoise, render_clean
    from sim_devices.world.build import build_for
    from sim_devices.world.sensor_models import StructuredLightError

    robot = load_robot()
    ham = load_phantom()
    bd = build_for(seed, robot)
    seen = replace(robot, camera=bd.true_camera(robot))
    error = StructuredLightError(bd.depth, robot.camera.width_px, robot.camera.height_px)
    model = DepthNoise(seen, render_clean(seen, ham), error)
    rng = np.random.default_rng(0 if seed is None else seed)
    host_cam = CameraModel.from_spec(robot.camera)
    frames = [DepthImage(depth_mm=model.frame(rng), camera=host_cam) for _ in range(n_frames)]
    arc = fit_arcs(extract_surface(frames, 105.4).points_mm(), arcs=1).arcs[0]
    # axial weight error: (m_true − m_nominal)·g·(sin a − sin 90°) over the sweep's axis angles
    dm_g = (bd.probe_mass_kg - robot.probe_mass_kg) * 9.80665
    axial = [dm_g * (math.sin(math.radians(a)) - 1.0) for a in np.linspace(45.0, 127.0, 165)]
    drift_2min = abs(bd.ft.drift_force_n_per_min[2]) * 2.0
    return {"variation": "nominal" if seed is None else seed,
            "arc_centre_error_mm": math.hypot(arc.center_x_mm - ham.center_x_mm, arc.center_y_mm - ham.center_y_mm),
            "arc_radius_error_mm": arc.radius_mm - ham.semi_x_mm,
            "h_error_mm": bd.probe_offset_mm - robot.probe_offset_mm,
            "mass_error_pct": 100.0 * (bd.probe_mass_kg / robot.probe_mass_kg - 1.0),
            "gravity_residual_n": [min(axial), max(axial)],
            "drift_over_2_min_n": drift_2min,
            "ahrs_roll_bias_deg": bd.ahrs.roll_bias_deg, "psi_zero_deg": bd.encoder_zero("psi"),
            "ultrasound_latency_ms": 1e3 * bd.ultrasound.latency_s}


def main(argv: list[str] | None = None) -> int:
    """Run the paper scan once per seed; print one JSON line each. Exit 0."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", default=",".join(DEFAULT_SEEDS), help="comma-separated; 'nominal' = no --variation")
    p.add_argument("--out", default="/tmp/sarcoscan-bench-variation")
    p.add_argument("--offline", action="store_true", help="in process, no hosts: arc and force budget only")
    args = p.parse_args(argv)
    if args.offline:
        for text in args.seeds.split(","):
            print(json.dumps(offline(None if text == "nominal" else int(text))), flush=True)
        return 0
    # on a loaded machine the hosts' imports alone can take a minute: wait longer than the demo
    demo.__dict__["HOSTS_START_S"] = HOSTS_START_S
    demo.__dict__["RIG_START_S"] = HOSTS_START_S
    for text in args.seeds.split(","):
        seed = None if text == "nominal" else int(text)
        _with_variation(seed)
        row: dict[str, Any] = {}
        for attempt in range(ATTEMPTS):
            opts = demo.DemoOptions(out_dir=Path(args.out) / f"{text}-{attempt}", headless=True, rig_id=f"var-{text}")
            try:
                summary, _ = demo.run_demo(opts)
                row = {"variation": text, **quality(summary)}
                break
            except Exception as exc:  # a host that did not start: try again, then report it
                row = {"variation": text, "error": str(exc)}
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
