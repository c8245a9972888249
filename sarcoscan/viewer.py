"""The viewer bridge: subscribes to ``sarco/<rig>/**`` and logs to Rerun.

Zenoh callbacks only decode and enqueue; one logger thread talks to Rerun, so a slow viewer or
disk never stalls Zenoh (and no host ever waits on Rerun). Images are throttled (ultrasound
≤ 10 Hz, depth ≤ 2 Hz). Each scan gets its own recording, whose id is the scan id; before the
first scan, data go to a recording ``<rig>-live``.

Sinks: ``save`` — a path, where ``{scan_id}`` is replaced by the recording id (a path without it
is rewritten on each new recording); ``connect`` — a running viewer's gRPC URL; ``serve`` — serve
gRPC on 127.0.0.1 for viewers to connect to; ``spawn`` — start a local viewer.
"""

from __future__ import annotations

import logging
import queue
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rerun as rr
import zenoh

from sarcoscan import telemetry as tel
from shared_schema import messages as m
from shared_schema.keys import Keys
from shared_schema.node import Declarations, DecodeCounter, subscribe
from shared_schema.robot import Robot, load_robot
from shared_schema.threads import Workers

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ViewerSinks:
    """Where the recordings go."""

    save: str = ""
    connect: str = ""
    serve_port: int | None = None
    spawn: bool = False


class ViewerBridge:
    """Zenoh → Rerun for one rig."""

    US_PERIOD_S = 0.1
    DEPTH_PERIOD_S = 0.5

    def __init__(self, session: zenoh.Session, rig_id: str, sinks: ViewerSinks, robot: Robot | None = None) -> None:
        self.robot = robot or load_robot()
        self.keys = Keys(rig_id)
        self.sinks = sinks
        self.decode_errors = DecodeCounter()
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=2000)
        self._rec: rr.RecordingStream | None = None
        self.recording_id = ""
        self.saved: list[str] = []
        self._last_us = 0.0
        self._last_depth = 0.0
        self._axial_mm = 0.0
        self._width_px = 0
        # the logger drains the queue before it ends, which may take a while on a slow disk
        self._workers = Workers("viewer", join_timeout_s=30.0)
        self._stop = self._workers.stop_event
        k = self.keys
        self._decls = Declarations(session, owner="viewer")
        add, errors = self._decls.add, self.decode_errors
        add(subscribe(session, k.state, m.ControlState, self._enqueue, errors))
        add(subscribe(session, k.scan_status, m.ScanStatus, self._enqueue, errors))
        add(subscribe(session, k.surface, m.SurfaceSlice, self._enqueue, errors))
        add(subscribe(session, k.depth, m.DepthFrame, self._on_depth, errors))
        add(subscribe(session, k.us_frame, m.UsFrame, self._on_us, errors))
        add(subscribe(session, k.thickness, m.ThicknessMeasurement, self._enqueue, errors))
        add(subscribe(session, k.scan_result, m.ScanResult, self._enqueue, errors))
        self._workers.start(self._run, "rerun-logger")

    # Zenoh side: quick
    def _enqueue(self, msg: Any) -> None:
        try:
            self._queue.put_nowait(msg)
        except queue.Full:
            log.debug("viewer queue full; dropped %s", type(msg).__name__)

    def _on_us(self, msg: m.UsFrame) -> None:
        now = time.monotonic()
        if now - self._last_us >= self.US_PERIOD_S:
            self._last_us = now
            self._enqueue(msg)

    def _on_depth(self, msg: m.DepthFrame) -> None:
        now = time.monotonic()
        if now - self._last_depth >= self.DEPTH_PERIOD_S:
            self._last_depth = now
            self._enqueue(msg)

    # Rerun side
    def _open(self, recording_id: str) -> rr.RecordingStream:
        self._close_recording()
        rec = rr.RecordingStream("sarcoscan", recording_id=recording_id)
        sinks: list[Any] = []
        if self.sinks.save:
            path = Path(self.sinks.save.replace("{scan_id}", recording_id))
            path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(path)))
            self.saved.append(str(path))
        if self.sinks.serve_port is not None:
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=self.sinks.serve_port))
        if self.sinks.connect:
            sinks.append(rr.GrpcSink(self.sinks.connect))
        if sinks:
            rec.set_sinks(*sinks, default_blueprint=tel.blueprint())
        if self.sinks.spawn:
            rec.spawn(default_blueprint=tel.blueprint())
        tel.log_static(rec, self.robot)
        self._rec = rec
        self.recording_id = recording_id
        log.info("viewer: recording %s", recording_id)
        return rec

    def _close_recording(self) -> None:
        if self._rec is not None:
            self._rec.disconnect()
            self._rec = None

    def _recording_for(self, scan_id: str) -> rr.RecordingStream:
        if scan_id and scan_id != self.recording_id:
            return self._open(scan_id)
        if self._rec is None:
            return self._open(f"{self.keys.rig}-live")
        return self._rec

    def _run(self) -> None:
        while not self._stop.is_set() or not self._queue.empty():
            try:
                msg = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._log(msg)
            except Exception:
                log.exception("viewer: logging %s failed", type(msg).__name__)

    def _log(self, msg: Any) -> None:
        scan_id = getattr(msg, "scan_id", "")
        if isinstance(msg, m.ScanStatus):
            rec = self._recording_for(msg.scan_id)
            tel.log_status(rec, msg)
        elif isinstance(msg, m.ControlState):
            tel.log_state(self._recording_for(scan_id), msg, self.robot.probe_offset_mm)
        elif isinstance(msg, m.SurfaceSlice):
            tel.log_surface(self._recording_for(""), msg)
        elif isinstance(msg, m.DepthFrame):
            tel.log_depth(self._recording_for(""), msg)
        elif isinstance(msg, m.UsFrame):
            self._axial_mm, self._width_px = msg.axial_spacing_mm, int(msg.image.shape[1])
            tel.log_us_frame(self._recording_for(scan_id), msg)
        elif isinstance(msg, m.ThicknessMeasurement):
            tel.log_thickness(self._recording_for(scan_id), msg, self._axial_mm, self._width_px)
        elif isinstance(msg, m.ScanResult):
            rec = self._recording_for(msg.scan_id)
            for sl in msg.summary.slices:
                tel.log_arcs(rec, sl.arcs, sl.z_mm, msg.stamp_ns)

    def close(self) -> None:
        """Undeclare, drain the queue, flush and close the recording (safe twice)."""
        if self._stop.is_set():
            return
        self._decls.close()
        self._workers.stop()
        self._close_recording()
