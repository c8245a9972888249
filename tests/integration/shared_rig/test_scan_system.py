"""A full scan with real processes on loopback, judged by the rig's own truth log."""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from imaging_host.screening import load_criteria
from shared_schema import messages as m
from shared_schema.codec import encode
from shared_schema.jsonl import read_jsonl
from shared_schema.keys import Keys
from shared_schema.messages import ScreeningResult
from shared_schema.node import subscribe
from sim_devices.world.phantom import load_phantom
from tests.conftest import OWED_PEAK_N, System, wait_until
from tests.integration.record_views import screening_detail

pytestmark = pytest.mark.timeout(600)

CRITERION = load_criteria()["hida2018_tmt"]
"""The imaging host's default screening criterion (the paper's ref. 24)."""

PHANTOM_MUSCLE_MM = load_phantom("ham_gelatin").muscle_mm
"""The scanned phantom's ham (26 mm, Table 4), uncompressed: already below both of the criterion's
cut-offs (36 mm men, 34 mm women), so the setup determines the verdict — below the cut-off."""


def _sweep_window(record: Path) -> tuple[float, float]:
    stamps = [c["stamp_ns"] for c in read_jsonl(record / "control.jsonl") if c["phase"] == "sweep"]
    assert stamps, "no sweep cycles recorded"
    return min(stamps) / 1e9, max(stamps) / 1e9


@pytest.fixture(scope="module")
def paper_scan(system: System) -> dict[str, Any]:
    """One scan with the paper's settings (θ 45→127°, δθ 0.5°, 2.5 N) on the ham-gelatin phantom."""
    proc = system.cli("scan", "--z", "105.4", "--sex", "male", "--subject", "T001", "--target", "phantom", "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary: dict[str, Any] = json.loads(proc.stdout)
    return summary


def test_scan_completes_with_a_record(paper_scan: dict[str, Any]) -> None:
    s = paper_scan
    assert s["status"] == "complete", s["reason"]
    record = Path(s["files"]["record"])
    on_disk = json.loads((record / "scan.json").read_text())
    assert on_disk["status"] == "complete" and on_disk["scan_id"] == s["scan_id"]
    assert (record / "report.html").stat().st_size > 10_000
    assert len(list((record / "frames").glob("*.png"))) >= 50
    assert s["slices"][0]["arcs"], "the arcs used must be in the summary"
    assert s["slices"][0]["n_steps"] == 165           # 45 → 127 by 0.5, both ends
    # a man (cut-off 36 mm) with at most 26 mm of muscle under the probe: below the cut-off
    assert CRITERION.male_cutoff_mm > PHANTOM_MUSCLE_MM
    assert s["sex"] == "male" and s["subject_id"] == "T001"
    assert s["screening"]["criterion"] == CRITERION.key
    assert s["screening"]["cutoff_mm"] == CRITERION.male_cutoff_mm
    assert s["thickness"]["mean_mm"] < PHANTOM_MUSCLE_MM
    assert s["screening"]["result"] == ScreeningResult.BELOW_CUTOFF, screening_detail(s)
    assert len({s["hosts"][h]["pid"] for h in ("rig", "imaging", "control")}) == 3
    # no calibration file stored yet on this rig: said, not hidden (the report says it too)
    assert "calibration" in s and s["calibration"] is None and s["screening"]["calibration"] is None
    assert "uncalibrated" in (record / "report.html").read_text(encoding="utf-8")


def test_force_normal_and_theta_from_the_truth(system: System, paper_scan: dict[str, Any]) -> None:
    t0, t1 = _sweep_window(Path(paper_scan["files"]["record"]))
    rows = [r for r in system.truth(t0, t1) if r["contact"]]
    assert len(rows) > 100
    force = [r["force_n"] for r in rows]
    normal = [r["normal_error_deg"] for r in rows if r["normal_error_deg"] is not None]
    theta = [r["theta_deg"] for r in system.truth(t0 - 0.5, t1 + 0.5)]
    mean_f, sd_f = statistics.fmean(force), statistics.pstdev(force)
    print(f"true force {mean_f:.3f} ± {sd_f:.3f} N, normal p95 {np.percentile(normal, 95):.2f}°, "
          f"θ {min(theta):.2f}…{max(theta):.2f}°")
    assert abs(mean_f - 2.5) <= 0.05
    assert sd_f <= 0.1
    assert float(np.percentile(normal, 95)) <= 1.5
    assert min(theta) <= 45.5 and max(theta) >= 126.5
    assert paper_scan["psi_tracking_error_deg"]["mean"] is not None


def test_thickness_against_the_truth(system: System, paper_scan: dict[str, Any]) -> None:
    record = Path(paper_scan["files"]["record"])
    frames = [f for f in read_jsonl(record / "frames.jsonl") if f["phase"] == "sweep"]
    truth = [r for r in system.truth(*_sweep_window(record)) if r["contact"]]
    t_truth = np.array([r["t_s"] for r in truth])
    true_mm = np.array([r["muscle_thickness_mm"] for r in truth])
    contact_n = json.loads((record / "scan.json").read_text())["contact_force_n"]  # the control host's threshold
    in_contact = [f for f in frames if f["force_n"] is not None and f["force_n"] > contact_n]
    measured = [f for f in in_contact if f["thickness"]["accepted"]]
    # a second of frames at the probe's 30 fps at least; under load the simulated probe renders fewer
    # (its render process runs below the hosts), and the statistic needs a sample, not every frame
    assert len(in_contact) >= 30
    assert len(measured) >= 0.9 * len(in_contact), f"{len(measured)} of {len(in_contact)} measured"
    errors = [f["thickness"]["thickness_mm"] - float(np.interp(f["stamp_ns"] / 1e9, t_truth, true_mm))
              for f in measured]
    bias, sd = statistics.fmean(errors), statistics.pstdev(errors)
    print(f"thickness error {bias:+.3f} ± {sd:.3f} mm over {len(errors)} frames")
    assert abs(bias) <= 0.3
    assert sd <= 0.5


def test_report_of_a_complete_scan(paper_scan: dict[str, Any]) -> None:
    html = (Path(paper_scan["files"]["record"]) / "report.html").read_text()
    assert "Complete" in html and "T001" in html
    assert html.count("<img src='data:image/png;base64,") >= 3
    assert "paper Table 4" in html and "Hida" in html


def test_replay_reproduces_the_thickness_table(system: System, paper_scan: dict[str, Any]) -> None:
    record = paper_scan["files"]["record"]
    proc = system.cli("replay", record, "--speed", "0", "--json")
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert out["published_as"] == "rig0-replay" and out["published"]["frames"] > 50
    live, again = paper_scan["thickness"], out["replayed_thickness"]
    assert again["n_frames_measured"] == live["n_frames_measured"]
    assert abs(again["mean_mm"] - live["mean_mm"]) <= 0.1
    live_bins = {a["theta_deg"]: a["thickness_mm"] for a in live["per_angle"]}
    again_bins = {a["theta_deg"]: a["thickness_mm"] for a in again["per_angle"]}
    assert live_bins.keys() == again_bins.keys()
    assert all(abs(live_bins[k] - again_bins[k]) <= 0.1 for k in live_bins)
    refused = system.cli("replay", record, "--as-rig", "rig0", "--no-publish")
    assert refused.returncode == 2 and "live rig" in refused.stderr


def test_stiffness_routine_measures_the_phantom(system: System) -> None:
    """Judged on the rig's truth, not the host's own figures (issue 11 finding: the test checked the
    host's ``force_final_n``): the stiffness the world was built with, the true force of the push."""
    t0 = time.time()
    proc = system.cli("stiffness", "--z", "105.4", "--json")
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    print(f"stiffness {out['stiffness_n_per_mm']:.3f} N/mm over {out['push_mm']:.2f} mm")
    assert system.rig.truth_log_path is not None
    with system.rig.truth_log_path.open(encoding="utf-8") as fh:   # the header only: the log is long by now
        true_k = float(json.loads(fh.readline())["subject"]["stiffness_n_per_mm"])
    assert abs(out["stiffness_n_per_mm"] - true_k) <= 0.1 * true_k
    rows = system.truth(t0, time.time())
    pressed = [r for r in rows if r["indentation_mm"] is not None and r["force_n"] > 0.2]
    assert len(pressed) > 20, "the truth log shows no push"
    assert max(r["force_n"] for r in rows) <= OWED_PEAK_N
    # the push the host reports is the one the world felt
    true_push_mm = max(r["indentation_mm"] for r in pressed) - min(r["indentation_mm"] for r in pressed)
    assert abs(out["push_mm"] - true_push_mm) <= 1.0, (out["push_mm"], true_push_mm)


@pytest.mark.parametrize("args, reason", [
    (("--theta", "10:127"), "θ from"),
    (("--dtheta", "6"), "δθ"),
    (("--force", "7"), "F_ref"),
    (("--z", "250"), "Z 250"),
])
def test_out_of_range_requests_are_rejected_before_anything_moves(system: System, args: tuple[str, ...],
                                                                   reason: str) -> None:
    proc = system.cli("scan", *args)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("sarcoscan scan: scan rejected")
    assert reason in proc.stderr and "Traceback" not in proc.stderr


def test_no_contact_frames_are_rejected(system: System, paper_scan: dict[str, Any]) -> None:
    record = Path(paper_scan["files"]["record"])
    frames = read_jsonl(record / "frames.jsonl")
    t0, t1 = frames[0]["stamp_ns"] / 1e9, frames[-1]["stamp_ns"] / 1e9
    truth = system.truth(t0 - 1.0, t1 + 1.0)
    t_truth = np.array([r["t_s"] for r in truth])
    contact = np.array([1.0 if r["contact"] else 0.0 for r in truth])
    # frames whose whole ±0.1 s neighbourhood is out of contact: the probe was in the air
    in_air = [f for f in frames
              if np.all(contact[np.abs(t_truth - f["stamp_ns"] / 1e9) <= 0.1] == 0.0)
              and np.any(np.abs(t_truth - f["stamp_ns"] / 1e9) <= 0.1)]
    assert len(in_air) >= 10, "the record should hold frames taken in the air (positioning, lift-off)"
    accepted = [f for f in in_air if f["thickness"]["accepted"]]
    assert not accepted, f"{len(accepted)} of {len(in_air)} frames taken in the air were measured"


def test_several_slices_in_one_scan(system: System) -> None:
    # 40° sweeps (81 steps each): the slices, their order and the screening of the mid-thigh one are checked
    # (a 30° sweep measured 27 frames in a slice on a loaded machine: too few to count, ci29)
    proc = system.cli("scan", "--z", "95,115", "--theta", "65:105", "--sex", "female", "--subject", "T002",
                      "--target", "phantom", "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads(proc.stdout)
    assert s["status"] == "complete"
    assert [sl["z_mm"] for sl in s["slices"]] == [95.0, 115.0]
    for sl in s["slices"]:
        assert sl["arcs"] and sl["n_steps"] == 81
        # frames to count on: 25 in a slice on a slow run (ci40: the unit stage 136 s against 101 s), of ~48 at best
        assert sl["thickness"]["n_frames_measured"] >= 20
    measured = sum(sl["thickness"]["n_frames_measured"] for sl in s["slices"])
    assert s["thickness"]["n_frames_measured"] == measured
    # at most 26 mm of ham against the women's 34 mm cut-off
    assert CRITERION.female_cutoff_mm > PHANTOM_MUSCLE_MM
    assert s["sex"] == "female" and s["thickness"]["mean_mm"] < PHANTOM_MUSCLE_MM
    assert s["screening"]["cutoff_mm"] == CRITERION.female_cutoff_mm
    assert s["screening"]["result"] == ScreeningResult.BELOW_CUTOFF, screening_detail(s)


def test_a_status_naming_an_unsafe_scan_id_is_refused_with_a_fault_and_writes_nothing(system: System) -> None:
    """Issue 11: a scan id that is no safe folder name (``..``) is never a record folder; the imaging
    host says so on the fault key (``bad_scan_id``)."""
    keys = Keys(system.rig.endpoints.rig_id)
    faults: list[m.Fault] = []
    sub = subscribe(system.session, keys.fault, m.Fault, faults.append)
    outside = system.records.parent
    before = sorted(p.name for p in outside.iterdir())
    bad = "../escape"
    status = m.ScanStatus(rig_id=keys.rig, sender="control", scan_id=bad, phase=m.ScanPhase.APPROACH, progress=0.1,
                          slice_index=0, contact_force_n=0.2)
    try:
        def refused() -> bool:
            system.session.put(keys.scan_status, encode(status))
            return any(f.code == m.ImagingFault.BAD_SCAN_ID for f in faults)

        wait_until(refused, 10.0, "the imaging host's bad_scan_id fault")
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
    fault = next(f for f in faults if f.code == m.ImagingFault.BAD_SCAN_ID)
    assert fault.source == "imaging" and bad in fault.text and fault.scan_id == bad
    assert sorted(p.name for p in outside.iterdir()) == before and not (outside / "escape").exists()
