"""The typed summary end to end: the arcs a scan was planned with, and the one "in contact" threshold.

A request with ``given_arcs`` must record those arcs — not the imaging host's last fit at that Z —
and the thickness counts must use the control config's ``force_contact_n`` (the control host says
it in every ScanStatus; the record keeps it in its header).
"""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path

import pytest

from control_host.config import ControlConfig
from imaging_host.record import read_record
from sarcoscan.client import Connection, require_hosts, session_for
from sarcoscan.commands.scan import execute_scan
from shared_schema import messages as m
from shared_schema.endpoints import load_endpoints
from shared_schema.node import call, subscribe
from tests.conftest import System

pytestmark = pytest.mark.timeout(600)

Z_MM = 105.4


def test_given_arcs_are_the_arcs_recorded_and_the_contact_threshold_is_the_control_config_s(system: System) -> None:
    """… and the calibration: one stored just before the scan (no restart) is the one the summary,
    the record's header and scan.json name; removed afterwards, so the package's other scans run
    uncalibrated (test_scan_system: ``calibration: null``)."""
    try:
        _scan_calibrated_on_given_arcs(system)
    finally:
        system.calibration_file.unlink(missing_ok=True)


def _scan_calibrated_on_given_arcs(system: System) -> None:
    calibrated = system.cli("calibrate", "gravity", "--json")
    assert calibrated.returncode == 0, calibrated.stderr
    answer = json.loads(calibrated.stdout)
    assert answer["ok"] and answer["text"].startswith("gravity: probe mass ")
    stored = json.loads(system.calibration_file.read_text(encoding="utf-8"))
    assert stored["id"] in answer["text"]
    ref = m.CalibrationRef(id=stored["id"], date=stored["date"])
    ep = load_endpoints(system.endpoints)
    conn = Connection(ep.rig_id, ep.zenoh_listen, None, ep)
    statuses: list[m.ScanStatus] = []
    lock = threading.Lock()

    def on_status(st: m.ScanStatus) -> None:
        with lock:
            statuses.append(st)

    with session_for(conn) as session:
        # as a CLI does: a query sent before a new session has learnt the hosts' declarations goes nowhere
        require_hosts(session, conn, ("control", "imaging"), 60.0)
        # the imaging host's own fit at this Z: what the summary used to report whatever arcs were planned
        fit = call(session, conn.keys.arcfit, m.ArcFitRequest(rig_id=ep.rig_id, sender="test", z_mm=Z_MM),
                   m.ArcFit, 60.0)
        assert fit.arcs
        given = tuple(dataclasses.replace(a, radius_mm=a.radius_mm + 0.4) for a in fit.arcs)
        sub = subscribe(session, conn.keys.scan_status, m.ScanStatus, on_status)
        try:
            # a 60° sweep without the screening indentation: what is checked is the arcs and the threshold
            req = m.ScanRequest(rig_id=ep.rig_id, sender="test", z_mm=(Z_MM,), given_arcs=given, subject_id="T003",
                                sex=m.Sex.MALE, target=m.Target.PHANTOM, theta_from_deg=60.0, theta_to_deg=120.0,
                                screening=False)
            result = execute_scan(session, conn, req)
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]
    assert result is not None
    assert result.status is m.RecordStatus.COMPLETE, result.reason
    contact_n = ControlConfig().force_contact_n
    assert contact_n == 0.2

    # every status of the scan carries the planned arcs and the threshold; the last one the control summary
    mine = [st for st in statuses if st.scan_id == result.scan_id]
    assert mine and all(st.contact_force_n == contact_n for st in mine)
    assert all(st.calibration == ref for st in mine)
    assert all(st.arcs == given for st in mine if st.slice_z_mm is not None)
    final = mine[-1]
    assert final.phase is m.ScanPhase.COMPLETE and final.control is not None
    assert [s.status for s in final.control.slices] == [m.SliceStatus.COMPLETE]
    assert final.control.force.n > 50 and final.control.end_state == "home"   # 85 force samples in a 40° sweep

    s = result.summary
    assert s.slices[0].arcs == given and s.slices[0].arcs != fit.arcs
    assert s.slices[0].status is m.SliceStatus.COMPLETE
    assert s.contact_force_n == contact_n and s.schema_version == m.RECORD_SCHEMA_VERSION
    assert s.calibration == ref

    record = read_record(result.record_dir)
    assert record.header.contact_force_n == contact_n and record.header.calibration == ref
    assert record.summary == s
    on_disk = json.loads((Path(result.record_dir) / "scan.json").read_text())
    assert on_disk["slices"][0]["arcs"] == [dataclasses.asdict(a) for a in given]
    assert on_disk["calibration"] == {"id": ref.id, "date": ref.date}

    # the counts follow that threshold, frame by frame
    sweep = [f for f in record.frames if f.phase is m.ScanPhase.SWEEP]
    out_of_contact = [f for f in sweep if f.force_n is None or f.force_n <= contact_n]
    assert s.thickness.n_frames_no_contact == len(out_of_contact)
    in_contact_rejected = [f for f in sweep if not f.thickness.accepted and f not in out_of_contact]
    assert s.thickness.n_frames_rejected == len(in_contact_rejected)
    # frames enough to count (a 40° sweep gave 25 measured frames; under load the rig's probe renders
    # fewer: its render process runs below the hosts)
    assert s.thickness.n_frames_measured == sum(1 for f in sweep if f.thickness.accepted) >= 15
