"""`sarcoscan calibrate all` on a rig built with tolerances, then the paper scan, judged by the truth log.

One rig process of variation 1013 (a judging seed, ≥ 1000) and both hosts, as an operator runs them:
uncalibrated, the imaging host's arc (from the camera as drawn) misses the phantom by more than the
1.5 mm the scan needs — the variation is real. ``calibrate all`` then runs through the CLI; its file
is compared with the build the truth log's header says was drawn (H, mass, AHRS bias, camera, the
ultrasound frames' delay), and the paper scan on the calibrated rig is judged by the world: force,
normal alignment, the arc, the thickness (issue 13's acceptance), and the frames' pose tags against
each frame's own truth line.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from control_host.camera_calibration import workspace_error_mm
from imaging_host.record import read_record
from shared_schema import messages as m
from shared_schema.jsonl import read_jsonl
from shared_schema.keys import Keys
from shared_schema.node import call
from shared_schema.robot import load_robot
from sim_devices.launch import RigProcess
from sim_devices.truth import read_truth, tag_errors
from sim_devices.world.phantom import load_phantom
from tests.conftest import RIG_SPEED_SCALE, System

# `calibrate all` alone takes about 48 s: with the scan, over a minute, in a marked suite (make variation) so
# that make test stays within its 15 minutes on a 2-core machine whose speed varies by 10 % from run to run
pytestmark = [pytest.mark.variation, pytest.mark.timeout(600)]

VARIATION = 1013
Z_MM = 105.4
HAM = load_phantom("ham_gelatin")   # what this test put on the rig (the rig's default phantom)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Iterator[System]:
    tmp = tmp_path_factory.mktemp("calibrated")
    rig = RigProcess(tmp, rig_id="itest-calscan", speed_scale=RIG_SPEED_SCALE,
                     extra_args=("--variation", str(VARIATION)))
    rig.start()
    with System(tmp=tmp, rig=rig, records=tmp / "scans").running() as system:
        yield system


def built_robot_camera() -> list[list[float]]:
    """The camera pose of the robot description: the drawing the hosts start from."""
    return load_robot().camera.robot_from_camera()


def _build(system: System) -> dict[str, Any]:
    assert system.rig.truth_log_path is not None
    build: dict[str, Any] = read_truth(system.rig.truth_log_path).header["build"]
    assert build["variation"] == VARIATION
    return build


def _arc_error_mm(arc: dict[str, Any] | m.Arc) -> float:
    x, y = (arc["center_x_mm"], arc["center_y_mm"]) if isinstance(arc, dict) else (arc.center_x_mm, arc.center_y_mm)
    return math.hypot(x - HAM.center_x_mm, y - HAM.center_y_mm)


def test_calibrate_all_then_the_paper_scan_holds_force_normal_arc_and_thickness(built: System) -> None:
    build = _build(built)
    keys = Keys(built.rig.endpoints.rig_id)
    # uncalibrated, the arc the scan would follow is off the phantom by more than the scan's 1.5 mm
    fit = call(built.session, keys.arcfit, m.ArcFitRequest(rig_id=keys.rig, sender="test", z_mm=Z_MM), m.ArcFit, 60.0)
    assert _arc_error_mm(fit.arcs[0]) > 1.5, "this build's camera is close to its drawing: pick another seed"

    assert not built.calibration_file.exists()
    proc = built.cli("calibrate", "all", "--json", timeout_s=300.0)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]
    answer = json.loads(proc.stdout)
    assert answer["ok"] and "temporal: ultrasound frames stamped" in answer["text"], answer["text"]
    cal = json.loads(built.calibration_file.read_text(encoding="utf-8"))
    sections = cal["sections"]
    assert set(sections) == {"gravity", "ahrs", "camera", "probe-offset", "temporal"}
    # bound to the devices the wire named: the serials this build drew
    assert cal["devices"] == {"drive_serials": build["serials"]["epos4"], "netft_serial": build["serials"]["netft"]}
    # each estimate against the drawn build (issue 13's goals)
    assert sections["probe-offset"]["probe_offset_mm"] == pytest.approx(build["probe_offset_mm"], abs=0.5)
    assert abs(build["probe_mass_kg"] / load_robot().probe_mass_kg - 1.0) > 0.02   # a real mass error to find
    assert sections["gravity"]["probe_mass_kg"] == pytest.approx(build["probe_mass_kg"], rel=0.02)
    # the drawn centre of mass, in the sensor frame: across the axis, and H/2 + its offset below the sensor
    true_com = (build["com_lateral_mm"], 0.0, -(build["probe_offset_mm"] / 2 + build["com_axial_offset_mm"]))
    assert sections["gravity"]["com_mm"] == pytest.approx(true_com, abs=0.5)
    assert abs(build["ahrs"]["roll_bias_deg"]) >= 0.3
    assert sections["ahrs"]["roll_bias_deg"] == pytest.approx(build["ahrs"]["roll_bias_deg"], abs=0.1)
    assert sections["camera"]["focal_scale"] == pytest.approx(build["camera"]["focal_scale"], abs=0.005)
    # the camera in the frame the θ encoder reads: the true frame turned about Z by its zero (encoder = true + zero);
    # judged where the thigh is (the optical centre, 0.4 m away, takes the depth-error field's local tilt times
    # that lever: docs/calibration.md)
    fitted = np.array(sections["camera"]["robot_from_camera"]).reshape(4, 4)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", build["encoder_zero_deg"]["theta"], degrees=True).as_matrix()
    true = turn @ np.array(build["camera"]["true_robot_from_camera_mm"])
    drawn = np.array(built_robot_camera())
    assert workspace_error_mm(drawn, true) > 2.0          # the drawing is off where the thigh is …
    assert workspace_error_mm(fitted, true) < 0.5         # … the calibration is not
    assert np.degrees(Rotation.from_matrix(fitted[:3, :3] @ true[:3, :3].T).magnitude()) < 0.3

    # the frames' delay: the drawn latency and clock offset, give or take the few ms by which the control
    # host's TPDO stamps differ from the world (the calibration aligns the frames to those stamps: what the
    # tags need, judged below by the truth)
    drawn_delay_s = build["ultrasound"]["latency_s"] + build["ultrasound"]["clock_offset_s"]
    assert drawn_delay_s > 0.05          # this build's frames come late enough to matter (1.3° at 25°/s)
    # (measured on this build: 63.8–67.7 ms against the drawn 64.1 ms; over ten seeds −5.1 to +5.1 ms off)
    assert sections["temporal"]["frame_delay_s"] == pytest.approx(drawn_delay_s, abs=0.006), sections["temporal"]

    # the paper's scan: its sweep on one arc (Table 3; no screening indentation, which the paper has not)
    proc = built.cli("scan", "--z", str(Z_MM), "--target", "phantom", "--arcs", "1", "--no-screening", "--json",
                     timeout_s=400.0)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary: dict[str, Any] = json.loads(proc.stdout)
    assert summary["status"] == "complete", summary["reason"]
    ref = {"id": cal["id"], "date": cal["date"]}
    assert summary["calibration"] == ref     # taken at the scan, without a restart: summary, record, scan.json
    record = Path(summary["files"]["record"])
    assert json.loads((record / "scan.json").read_text(encoding="utf-8"))["calibration"] == ref
    header = read_record(str(record)).header.calibration
    assert header is not None and (header.id, header.date) == (ref["id"], ref["date"])
    stamps = [c["stamp_ns"] for c in read_jsonl(record / "control.jsonl")
              if c["phase"] == "sweep"]
    rows = [r for r in built.truth(min(stamps) / 1e9, max(stamps) / 1e9) if r["contact"]]
    assert len(rows) > 100
    force = [r["force_n"] for r in rows]
    normal = [abs(r["normal_error_deg"]) for r in rows if r["normal_error_deg"] is not None]
    figures = (f"force {statistics.fmean(force):.3f} ± {statistics.pstdev(force):.3f} N, normal p95 "
               f"{np.percentile(normal, 95):.2f}°, calibration: {answer['text']}")
    print(figures)
    assert statistics.fmean(force) == pytest.approx(2.5, abs=0.05), figures
    assert statistics.pstdev(force) <= 0.05, figures
    assert float(np.percentile(normal, 95)) <= 1.5, figures
    assert _arc_error_mm(summary["slices"][0]["arcs"][0]) <= 1.5
    assert abs(summary["slices"][0]["arcs"][0]["radius_mm"] - HAM.semi_x_mm) <= 1.5
    # every sweep frame tagged where the probe was when the frame was acquired, not when it was stamped
    frames = list(read_jsonl(record / "frames.jsonl"))
    delay_ns = round(sections["temporal"]["frame_delay_s"] * 1e9)
    assert all(f["acquired_ns"] == f["steady_stamp_ns"] - delay_ns for f in frames)
    # the steady stamps move the probe PC's ones by its scatter (σ 1–5 ms drawn), never by a frame period
    assert all(abs(f["steady_stamp_ns"] - f["stamp_ns"]) < 25_000_000 for f in frames)
    assert built.rig.truth_log_path is not None
    tags = tag_errors(read_truth(built.rig.truth_log_path), frames)
    # at least a second of sweep frames, and 20 while θ moved (51 and 32 on a loaded machine, ci39)
    assert tags.n >= 30 and tags.n_lag >= 20, tags
    # uncorrected, this build's tags lead by ~64 ms (1.6° at 25°/s); measured after: +0.7 ms, p99 0.26°
    # (bench.pose_tags), and −7.6 ms, p99 0.37° in ci36: the spread docs/calibration.md reports
    assert abs(tags.lag_median_ms) <= 12.0, tags
    assert tags.p99_deg <= 0.6, tags
    true_tmt = statistics.fmean(r["muscle_thickness_mm"] for r in rows if r["muscle_thickness_mm"] is not None)
    assert summary["thickness"]["mean_mm"] == pytest.approx(true_tmt, abs=1.0)
