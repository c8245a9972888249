"""Replay a recorded scan onto Zenoh at its recorded pace (or faster), never onto a live rig's keys.

The record's ControlState lines and ultrasound frames are published again, in stamp order, under
the rig id ``<rig>-replay`` (unless told otherwise), so a viewer bridge started for that rig id
shows the scan as it happened. The original stamps are kept.
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Iterator
from typing import Any

import zenoh

from imaging_host.record import ScanRecord
from shared_schema import messages as m
from shared_schema.keys import Keys
from shared_schema.node import TypedPublisher


def _pose(d: dict[str, Any] | None) -> m.JointPose | None:
    if not d:
        return None
    return m.JointPose(z_mm=d["z_mm"], theta_deg=d["theta_deg"], r_mm=d["r_mm"], psi_deg=d["psi_deg"])


def state_from_line(line: dict[str, Any], rig_id: str, scan_id: str) -> m.ControlState:
    """A control.jsonl line back into a ControlState."""
    measured = _pose(line["measured"])
    commanded = _pose(line["commanded"]) or measured
    if measured is None or commanded is None:
        raise ValueError("control line without a pose")
    return m.ControlState(
        rig_id=rig_id, sender="replay", stamp_ns=int(line["stamp_ns"]), scan_id=scan_id, cycle=int(line["cycle"]),
        phase=m.ScanPhase(line["phase"]), commanded=commanded, measured=measured, planned=_pose(line.get("planned")),
        psi_ahrs_deg=line.get("psi_ahrs_deg"), force_raw_n=line.get("force_raw_n"),
        force_comp_n=line.get("force_comp_n"), force_ref_n=line.get("force_ref_n"),
        loop_period_ms=float(line.get("loop_period_ms", 0.0)), overruns=int(line.get("overruns", 0)),
        safety=m.SafetyState(line.get("safety", "ok")), safety_reason=str(line.get("safety_reason", "")))


def _events(record: ScanRecord) -> Iterator[tuple[int, str, dict[str, Any]]]:
    controls = ((int(c["stamp_ns"]), "state", c) for c in record.control if "stamp_ns" in c)
    frames = ((int(f["stamp_ns"]), "frame", f) for f in record.frames if "stamp_ns" in f)
    return heapq.merge(controls, frames, key=lambda e: e[0])


def publish_record(session: zenoh.Session, record: ScanRecord, rig_id: str, speed: float = 1.0) -> dict[str, int]:
    """Publish the record under ``rig_id`` (``speed`` 0 = as fast as possible); returns counts."""
    keys = Keys(rig_id)
    scan_id = str(record.summary.get("scan_id", ""))
    pub_state = TypedPublisher(session, keys.state)
    pub_frame = TypedPublisher(session, keys.us_frame)
    pub_status = TypedPublisher(session, keys.scan_status)
    counts = {"states": 0, "frames": 0}
    pub_status.put(m.ScanStatus(rig_id=rig_id, sender="replay", scan_id=scan_id, phase=m.ScanPhase.SWEEP,
                                progress=0.0, slice_index=0, message="replay"))
    t_wall0 = time.monotonic()
    t_rec0: int | None = None
    for stamp, kind, line in _events(record):
        if t_rec0 is None:
            t_rec0 = stamp
        if speed > 0:
            delay = (stamp - t_rec0) / 1e9 / speed - (time.monotonic() - t_wall0)
            if delay > 0:
                time.sleep(delay)
        if kind == "state":
            pub_state.put(state_from_line(line, rig_id, scan_id))
            counts["states"] += 1
        else:
            pub_frame.put(m.UsFrame(rig_id=rig_id, sender="replay", stamp_ns=stamp, scan_id=scan_id,
                                    frame_seq=int(line["frame_seq"]), image=record.frame_image(line),
                                    axial_spacing_mm=float(line["axial_spacing_mm"]),
                                    lateral_spacing_mm=float(line["lateral_spacing_mm"]),
                                    pose=_pose(line.get("pose")), force_n=line.get("force_n"),
                                    frames_missed=int(line.get("frames_missed", 0))))
            counts["frames"] += 1
    final = m.ScanPhase.COMPLETE if record.status == "complete" else m.ScanPhase.ABORTED
    pub_status.put(m.ScanStatus(rig_id=rig_id, sender="replay", scan_id=scan_id, phase=final, progress=1.0,
                                slice_index=0, message=f"replay of a {record.status} scan"))
    for p in (pub_state, pub_frame, pub_status):
        p.undeclare()
    return counts
