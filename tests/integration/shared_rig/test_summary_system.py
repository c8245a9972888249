"""The typed summary end to end: the arcs a scan was planned with, and the one "in contact" threshold.

A request with ``given_arcs`` must record those arcs — not the imaging host's last fit at that Z —
and the thickness counts must use the control config's ``force_contact_n`` (the control host says
it in every ScanStatus; the record keeps it in its header).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import pytest

from control_host.calibration_file import store_section
from control_host.config import ControlConfig
from control_host.rig_io import RigIdentity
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
    """… and every status, the summary, the record's header and scan.json say the scan was uncalibrated
    (a calibration stored just before a scan, without a restart, named by all of them: test_calibrated_scan)."""
    assert not system.calibration_file.exists()
    ref = None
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
    assert on_disk["calibration"] is None

    # the counts follow that threshold, frame by frame
    sweep = [f for f in record.frames if f.phase is m.ScanPhase.SWEEP]
    out_of_contact = [f for f in sweep if f.force_n is None or f.force_n <= contact_n]
    assert s.thickness.n_frames_no_contact == len(out_of_contact)
    in_contact_rejected = [f for f in sweep if not f.thickness.accepted and f not in out_of_contact]
    assert s.thickness.n_frames_rejected == len(in_contact_rejected)
    # frames enough to count (a 40° sweep gave 25 measured frames; under load the rig's probe renders
    # fewer: its render process runs below the hosts)
    assert s.thickness.n_frames_measured == sum(1 for f in sweep if f.thickness.accepted) >= 15


def test_another_rigs_calibration_file_refuses_scans_with_the_reason_until_it_is_removed(system: System) -> None:
    """A file measured on other devices (here: those a variation build's serials would be) is never
    used: the running control host refuses scans and the stiffness routine with the reason, nothing
    moves, and the next scan after it is removed is accepted again — no restart either way."""
    theirs = RigIdentity(drive_serials={"z": 11, "theta": 12, "r": 13, "psi": 14}, netft_serial="FT00000")
    store_section(system.calibration_file, theirs, load_endpoints(system.endpoints).rig_id, "gravity",
                  {"probe_mass_kg": 0.3, "bias_n": 0.0})
    try:
        t0 = time.time()
        scan = system.cli("scan", "--z", "105.4", "--theta", "80:100", "--no-screening")
        stiff = system.cli("stiffness", "--z", "105.4")
        t1 = time.time()
    finally:
        system.calibration_file.unlink(missing_ok=True)
    for proc in (scan, stiff):
        assert proc.returncode == 1, proc.stderr
        assert "calibration refused" in proc.stderr and "other devices" in proc.stderr, proc.stderr
        assert "z drive serial" in proc.stderr and "Traceback" not in proc.stderr
    rows = system.truth(t0, t1)
    assert rows and all(not r["contact"] for r in rows)
    moved = {round(r["theta_deg"], 3) for r in rows}
    assert len(moved) == 1, "the rig moved although the request was refused"
