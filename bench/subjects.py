"""Force, normal alignment and the screening TMT across drawn subjects, by the truth log.

For each subject seed (≥ 1000: judging seeds, docs/world.md) a rig with ``--subject-seed SEED``
(nominal build) and both hosts run on loopback, and one thigh scan with the defaults (θ 45°→127°,
2.5 N, arcs auto, the mid-thigh screening indentation) and the subject's sex. The truth log gives, over
the sweep in contact: the true force mean and SD, and the |normal error| p95; and the screening's
zero-force TMT against the header's ``tmt_uncompressed_mm``. Goals (issue "honest rig", item 4): force
mean within 0.02 N of F_ref, SD ≤ 0.03 N, normal p95 ≤ 1°.

Usage: ``python -m bench.subjects [--seeds 1000,1001,…]`` (default: 20 seeds from 1000).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from bench.common import report, rig_and_hosts, rounded, seed_list, work_folder
from sarcoscan.output import summary_json
from sarcoscan.scanning import execute_scan
from shared_schema import messages as m
from sim_devices.truth import read_truth, sweep_quality

DEFAULT_SEEDS = tuple(range(1000, 1020))
F_REF_N = 2.5


def run_seed(seed: int, arcs: str = "auto", keep: bool = False) -> dict[str, Any]:
    """One thigh scan of subject ``seed`` on a fresh rig (``arcs`` per slice: "N" or "auto"); its quality
    by the truth log. ``keep``: the work folder (the scan's record, the truth log, the processes' logs)
    stays, its path on stderr."""
    with (work_folder(f"bench-subject-{seed}-", keep=keep) as tmp,
          rig_and_hosts(tmp, f"subject{seed}", ("--subject-seed", str(seed))) as (rig, session, conn)):
        assert rig.truth_log_path is not None
        drawn = read_truth(rig.truth_log_path).header["subject"]
        req = m.ScanRequest(rig_id=conn.rig_id, sender="bench", z_mm=(105.4,), target=m.Target.THIGH,
                            sex=m.Sex(drawn["sex"]), arcs=arcs)
        result = execute_scan(session, conn, req)
        if result is None:
            return {"seed": seed, "status": "no result"}
        s = summary_json(result.summary)
        out = {"seed": seed, "status": s["status"], "sex": drawn["sex"],
               "stiffness_n_per_mm": drawn["stiffness_n_per_mm"], "fat_mm": drawn["fat_mm"],
               "truth_tmt_mm": drawn["tmt_uncompressed_mm"],
               "tmt_0n_mm": (s.get("screening") or {}).get("tmt_0n_mm"),
               "verdict": (s.get("screening") or {}).get("result")}
        out.update(sweep_quality(Path(result.record_dir), rig.truth_log_path))
    return out


def main(argv: list[str] | None = None) -> int:
    """Run each subject; print the table, write bench/results/subjects.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.subjects", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seed_list, default=list(DEFAULT_SEEDS), help="comma-separated subject seeds")
    ap.add_argument("--arcs", default="auto", help='arcs per slice: "N" or "auto" (default auto, the scan\'s default)')
    ap.add_argument("--keep", action="store_true",
                    help="keep each subject's work folder (record, truth log, logs) to look at an odd scan")
    args = ap.parse_args(argv)
    results, rows = [], []
    for seed in args.seeds:
        print(f"bench.subjects: subject {seed}", file=sys.stderr, flush=True)
        r = run_seed(seed, args.arcs, args.keep)
        results.append(r)
        tmt_err = (r["tmt_0n_mm"] - r["truth_tmt_mm"]) if r.get("tmt_0n_mm") is not None else None
        rows.append([seed, r.get("status"), rounded(r, "stiffness_n_per_mm", 2), rounded(r, "fat_mm", 1),
                     rounded(r, "force_mean_n", 3), rounded(r, "force_sd_n", 3), rounded(r, "normal_p95_deg", 2),
                     round(tmt_err, 2) if tmt_err is not None else None, r.get("verdict")])
    done = [r for r in results if r.get("force_mean_n") is not None]
    summary = {
        "n": len(done),
        "force_mean_within_0_02": sum(abs(r["force_mean_n"] - F_REF_N) <= 0.02 for r in done),
        "force_sd_within_0_03": sum(r["force_sd_n"] is not None and r["force_sd_n"] <= 0.03 for r in done),
        "normal_p95_within_1": sum(r["normal_p95_deg"] is not None and r["normal_p95_deg"] <= 1.0 for r in done),
    }
    report("subjects", ["subject", "status", "stiffness N/mm", "fat mm", "true force mean N", "true force SD N",
                        "|normal err| p95 °", "TMT 0 N − truth mm", "verdict"], rows,
           {"results": results, "summary": summary})
    print(f"of {summary['n']} subjects: force mean within 0.02 N {summary['force_mean_within_0_02']}, SD ≤ 0.03 N "
          f"{summary['force_sd_within_0_03']}, normal p95 ≤ 1° {summary['normal_p95_within_1']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
