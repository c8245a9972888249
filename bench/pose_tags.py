"""Pose-tag error: how far the pose an ultrasound frame is tagged with lies from the truth.

Starts a rig and both hosts (real processes on loopback), runs one paper scan, then compares each
recorded sweep frame's tag (θ interpolated from ControlState at the frame's stamp, less the temporal
calibration's frame delay when there is one) with the rig's truth line *of that frame* (joined by
the IMAGE stamp; its ``t_s`` is when the frame was acquired). On a variation build the frames are
stamped 20–80 ms after acquisition on a probe PC whose clock is a few ms off; the θ encoder's
drawn zero is taken off the difference (a constant, not a tagging error). The lag is the median of
(tag − truth) / θ̇, θ̇ from the truth's steps: positive, the tag shows where the probe was earlier.

Per run: uncalibrated, and (with ``--calibrate``) after ``sarcoscan calibrate temporal`` on the same
rig. Usage::

    python -m bench.pose_tags [--variation SEED] [--calibrate] [--runs N]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from bench.common import report, rig_and_hosts, work_folder
from sarcoscan.output import summary_json
from sarcoscan.scanning import execute_scan
from shared_schema import messages as m
from shared_schema.jsonl import read_jsonl
from shared_schema.node import call
from sim_devices.truth import read_truth, state_errors, tag_errors

Z_MM = 105.4


def one_run(work: Path, variation: int | None, calibrate: bool) -> list[dict[str, Any]]:
    """One rig: the paper scan, then (``calibrate``) calibrate temporal and the scan again."""
    config = work / "control-host.toml"
    cal_path = work / "calibration.json"
    config.write_text(f'[control]\ncalibration_file = "{cal_path}"\n', encoding="utf-8")
    args = ("--variation", str(variation)) if variation is not None else ()
    out: list[dict[str, Any]] = []
    with rig_and_hosts(work, f"posetags{variation or 0}", args, config) as (rig, session, conn):
        assert rig.truth_log_path is not None
        for step in ("uncalibrated", "calibrate temporal") if calibrate else ("uncalibrated",):
            row: dict[str, Any] = {"when": step}
            if step != "uncalibrated":
                ack = call(session, conn.keys.calibrate, m.CalibrateRequest(
                    rig_id=conn.rig_id, sender="bench", routine=m.CalibrationRoutine.TEMPORAL), m.Ack, 180.0)
                row["calibration"] = ack.text
                if not ack.ok:
                    out.append(row)
                    break
                row["frame_delay_s"] = json.loads(cal_path.read_text(encoding="utf-8"))["sections"]["temporal"][
                    "frame_delay_s"]
            result = execute_scan(session, conn, m.ScanRequest(rig_id=conn.rig_id, sender="bench", z_mm=(Z_MM,),
                                                               target=m.Target.PHANTOM))
            if result is None:
                raise RuntimeError("the scan gave no result")
            summary = summary_json(result.summary)
            frames = list(read_jsonl(Path(result.record_dir) / "frames.jsonl"))
            truth = read_truth(rig.truth_log_path)
            e = tag_errors(truth, frames)
            states = state_errors(truth, read_jsonl(Path(result.record_dir) / "control.jsonl"))
            row.update({"frames": e.n, "theta_p50_deg": e.p50_deg, "theta_p99_deg": e.p99_deg,
                        "theta_max_deg": e.max_deg, "lag_median_ms": e.lag_median_ms,
                        "acq_median_ms": e.acq_median_ms, "acq_p99_ms": e.acq_p99_ms,
                        "state_p99_deg": e.state_p99_deg, "states_own_p99_deg": states.p99_deg,
                        "states_own_rms_deg": states.rms_deg,
                        "theta_rate_deg_s": [states.rate_p1_deg_s, states.rate_p50_deg_s, states.rate_p99_deg_s],
                        "frames_missed": sum(int(f.get("frames_missed", 0)) for f in frames)})
            row["status"] = summary.get("status")
            out.append(row)
        build = read_truth(rig.truth_log_path).header.get("build", {})
    us = build.get("ultrasound", {})
    for row in out:
        row["drawn_delay_s"] = us.get("latency_s", 0.0) + us.get("clock_offset_s", 0.0)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the bench; print the table and write bench/results/pose_tags.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.pose_tags", description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--variation", type=int, default=None, help="variation seed of the rig (default: nominal)")
    ap.add_argument("--calibrate", action="store_true", help="also scan after calibrate temporal")
    args = ap.parse_args(argv)
    rows, results = [], []
    with work_folder("bench-pose-") as work_root:
        for i in range(args.runs):
            run = work_root / f"run{i}"
            run.mkdir()
            for r in one_run(run, args.variation, args.calibrate):
                results.append({"run": i, **r})
                delay = r.get("frame_delay_s")
                rows.append([i, r["when"], round(r["drawn_delay_s"] * 1e3, 1),
                             None if delay is None else round(delay * 1e3, 1), int(r.get("frames", 0)),
                             *(round(r[k], 3) if k in r else None
                               for k in ("theta_p50_deg", "theta_p99_deg", "theta_max_deg", "lag_median_ms",
                                         "acq_median_ms", "acq_p99_ms", "state_p99_deg", "states_own_p99_deg")),
                             "/".join(f"{v:.1f}" for v in r["theta_rate_deg_s"]) if "theta_rate_deg_s" in r else None,
                             r.get("frames_missed")])
    report("pose_tags", ["run", "tags", "drawn delay ms", "calibrated delay ms", "frames", "θ p50°", "θ p99°",
                         "θ max°", "lag median ms", "frame time median ms", "|frame time| p99 ms",
                         "state θ p99°", "states at their stamps p99°", "world θ rate p1/p50/p99 °/s",
                         "frames missed"], rows,
           {"variation": args.variation, "results": results,
            "notes": "tag = ControlState (encoders) interpolated at the frame's stamp less the calibrated delay; "
                     "truth = the frame's own truth line (acquisition); θ encoder zero taken off"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
