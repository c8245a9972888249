"""The screening step end to end: a scan records its indentation, and the zero-force TMT is the world's.

Judged by the rig's truth log, not by the host: the truth's muscle thickness along the probe's
centre line at the lowest contact force of the indentation (the tissue uncompressed; once the
anatomy lands, the truth's ``tmt_uncompressed_mm`` of those lines when they carry it).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from shared_schema.jsonl import read_jsonl
from shared_schema.messages import Leg, ScanPhase, Target
from tests.conftest import System
from tests.integration.record_views import screening_detail

pytestmark = pytest.mark.timeout(600)


def _uncompressed_truth_mm(rows: list[dict[str, Any]]) -> float:
    """The truth's thickness at the indentation site, uncompressed (see the module docstring)."""
    contact = [r for r in rows if r["contact"] and r["muscle_thickness_mm"] is not None]
    assert contact, "no truth step in contact at the indentation site"
    lightest = min(contact, key=lambda r: r["force_n"])
    value = lightest.get("tmt_uncompressed_mm", lightest["muscle_thickness_mm"])
    assert lightest["force_n"] < 0.3, lightest   # first contact: the tissue is all but uncompressed
    return float(value)


def test_scan_records_the_indentation_and_its_zero_force_tmt_is_the_truth_s(system: System) -> None:
    # a short sweep: what is checked is the indentation that follows it
    proc = system.cli("scan", "--z", "105.4", "--theta", "80:100", "--mid-thigh-z", "105.4", "--target", "phantom",
                      "--leg", "right", "--sex", "female", "--subject", "T010", "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads(proc.stdout)
    assert s["status"] == "complete", s["reason"]
    record = Path(s["files"]["record"])

    cycles = [c for c in read_jsonl(record / "control.jsonl") if c["phase"] == ScanPhase.INDENTATION]
    assert len(cycles) >= 50
    assert {round(c["measured"]["z_mm"], 1) for c in cycles} == {105.4}
    theta = cycles[0]["measured"]["theta_deg"]
    axis = theta + cycles[0]["measured"]["psi_deg"]
    assert abs(axis - 90.0) <= 0.5                       # the anterior site: the probe axis vertical
    forces = [c["force_comp_n"] for c in cycles]
    assert min(forces) < 0.5 and max(forces) >= 2.3        # first contact to F_ref

    frames = [f for f in read_jsonl(record / "frames.jsonl") if f["phase"] == ScanPhase.INDENTATION]
    sc = s["screening"]
    # every accepted frame in contact is either fitted or counted as an outlier (screening.py)
    assert sc["fit"]["n_frames"] + sc["fit"]["n_frames_outliers"] == sum(
        1 for f in frames if f["thickness"]["accepted"] and f["force_n"] > s["contact_force_n"])
    assert sc["fit"]["n_frames"] >= 20
    assert sc["target"] == Target.PHANTOM and sc["site"]["leg"] == Leg.RIGHT and sc["site"]["z_mm"] == 105.4
    assert sc["site"]["imaging_depth_mm"] > 0 and sc["software_version"]
    assert any(d.startswith("posture") for d in sc["protocol_differences"])

    t0, t1 = cycles[0]["stamp_ns"] / 1e9 - 3.0, cycles[-1]["stamp_ns"] / 1e9
    site = [r for r in system.truth(t0, t1) if abs(r["theta_deg"] - theta) <= 0.5 and abs(r["z_mm"] - 105.4) <= 0.5]
    truth_mm = _uncompressed_truth_mm(site)
    print(f"TMT at 0 N {sc['tmt_0n_mm']:.2f} mm (fit RMS {sc['fit']['rms_mm']:.3f} mm, {sc['fit']['n_frames']} "
          f"frames), truth {truth_mm:.2f} mm; at F_ref {sc['tmt_fref_mm']:.2f} mm; sweep mean "
          f"{s['thickness']['mean_mm']:.2f} mm; k {sc['fit']['stiffness_n_per_mm']:.3f} N/mm")
    assert abs(sc["tmt_0n_mm"] - truth_mm) <= 1.0
    assert sc["tmt_fref_mm"] < sc["tmt_0n_mm"]              # the sweep's force compresses the tissue
    # a woman with at most 26 mm of ham against the 34 mm cut-off, every rule met: a verdict
    assert sc["reasons"] == [] and sc["result"] == "below_cutoff" and sc["cutoff_mm"] == 34.0, screening_detail(s)
    assert "Anterior TMT against force" in (record / "report.html").read_text()
