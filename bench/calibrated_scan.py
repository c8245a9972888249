"""The paper scan on a rig built with tolerances, before and after the calibrations that exist.

For each variation seed (≥ 1000) one rig process (``--variation SEED``, truth log on), an imaging
host and a control host (with a calibration file of its own) run on loopback. The paper scan
(θ 45°→127°, 2.5 N, Z 105.4 mm, ham phantom) runs uncalibrated; then ``calibrate gravity`` and
``calibrate all`` (gravity, ahrs, camera, probe-offset) runs on the same rig and the same scan runs
again. Both scans are judged by the truth log (``bench.variation.quality``): true force mean and SD
over the sweep in contact, |normal error| p95, the fitted arc against the phantom, the thickness.

Usage: ``python -m bench.calibrated_scan [--seeds 1000,1001,1002]``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from bench.common import report, rig_and_hosts, rounded, seed_list, work_folder
from bench.variation import quality
from sarcoscan.client import Connection
from sarcoscan.output import summary_json
from sarcoscan.scanning import execute_scan
from shared_schema import messages as m
from shared_schema.node import call
from sim_devices.launch import RigProcess

DEFAULT_SEEDS = (1000, 1001, 1002)
Z_MM = 105.4


def _scan(session: Any, conn: Connection, rig: RigProcess) -> dict[str, Any]:
    req = m.ScanRequest(rig_id=conn.rig_id, sender="bench", z_mm=(Z_MM,), target=m.Target.PHANTOM, arcs="1")
    result = execute_scan(session, conn, req)
    if result is None:
        return {"status": "no result"}
    summary = summary_json(result.summary)
    files = {"record": result.record_dir, "truth_log": str(rig.truth_log_path)}
    return {**quality({**summary, "files": files}), "calibration": summary.get("calibration")}


def run_seed(seed: int) -> dict[str, Any]:
    """Scan, calibrate gravity and ahrs, scan again on a fresh rig of build ``seed``."""
    with work_folder(f"bench-calscan-{seed}-") as tmp:
        config = tmp / "control-host.toml"
        config.write_text(f'[control]\ncalibration_file = "{tmp / "calibration.json"}"\n', encoding="utf-8")
        with rig_and_hosts(tmp, f"calscan{seed}", ("--variation", str(seed)), config) as (rig, session, conn):
            before = _scan(session, conn, rig)
            texts = []
            for routine in (m.CalibrationRoutine.ALL,):
                ack = call(session, conn.keys.calibrate,
                           m.CalibrateRequest(rig_id=conn.rig_id, sender="bench", routine=routine), m.Ack, 180.0)
                texts.append(ack.text)
                if not ack.ok:
                    return {"seed": seed, "before": before, "calibration": texts}
            after = _scan(session, conn, rig)
    return {"seed": seed, "before": before, "after": after, "calibration": texts}


def _row(seed: int, when: str, q: dict[str, Any]) -> list[Any]:
    return [seed, when, q.get("status"), rounded(q, "force_mean_n", 3), rounded(q, "force_sd_n", 3),
            rounded(q, "normal_p95_deg", 2), rounded(q, "arc_centre_error_mm", 2), rounded(q, "arc_radius_error_mm", 2),
            rounded(q, "thickness_mean_mm", 2), rounded(q, "true_thickness_mean_mm", 2)]


def main(argv: list[str] | None = None) -> int:
    """Run each seed; print the table, write bench/results/calibrated_scan.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.calibrated_scan", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seed_list, default=list(DEFAULT_SEEDS), help="comma-separated variation seeds")
    args = ap.parse_args(argv)
    results, rows = [], []
    for seed in args.seeds:
        print(f"bench.calibrated_scan: variation {seed}", file=sys.stderr, flush=True)
        res = run_seed(seed)
        results.append(res)
        rows.append(_row(seed, "uncalibrated", res["before"]))
        if "after" in res:
            rows.append(_row(seed, "calibrate all", res["after"]))
        else:
            rows.append([seed, "calibration refused", "; ".join(res["calibration"]), *([None] * 7)])
    report("calibrated_scan", ["variation", "calibration", "status", "true force mean N", "true force SD N",
                               "|normal err| p95 °", "arc centre err mm", "arc radius err mm", "thickness mean mm",
                               "true thickness mean mm"], rows,
           {"results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
