"""The imaging host's Zenoh node: arcs on request, ultrasound frames tagged and measured, the record.

Threads: Zenoh callbacks only decode and hand over; a frame worker tags, publishes, measures and
records each ultrasound frame; the arc-fit service runs on its own worker (it waits for depth
frames that arrive through Zenoh). The scan record follows the control host's ScanStatus: it
opens on the first status of a new scan id and closes on ``complete``/``aborted`` — or as
``aborted`` when the control host's liveliness token disappears mid-scan. The summary's arcs are
the ones the control host's statuses say it planned each slice with; its "in contact" threshold
is the one those statuses carry (the control config's ``force_contact_n``).

A record that cannot be written (disk full, I/O error, the write queue overflowing) publishes a
Fault (``source`` imaging, code ``record_write``) naming the scan: the control host aborts the
scan on it (lift off, home), and the record closes as ``incomplete`` with the reason. So does an
ultrasound stream that stops mid-scan (code ``probe_stale``: no frame for ``probe_stale_s``). At start
the node marks records a crash left ``running`` as ``interrupted``
(:func:`imaging_host.record.mark_interrupted`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from imaging_host.arcfit import ArcJoin, fit_arcs, parse_arc_count
from imaging_host.camera.base import DepthCamera, read_frames
from imaging_host.camera.rig_stream import RigDepthStream
from imaging_host.config import ImagingConfig
from imaging_host.frame_motion import MotionBuffer
from imaging_host.pose_tagger import PoseTagger
from imaging_host.probe.igtl import IgtlProbeClient, ProbeFrame
from imaging_host.record import ScanRecordWriter, frame_file, mark_interrupted
from imaging_host.scan_summary import (
    FrameThickness,
    IndentationFrame,
    frame_outcome,
    indentation_frame,
    thickness_stats,
)
from imaging_host.screening import load_criteria, screen_request
from imaging_host.surface import extract_surface
from imaging_host.target import locate_sphere
from imaging_host.thickness import measure_thickness
from shared_schema import messages as m
from shared_schema.errors import ConfigError, DeviceConnectionError, InputError
from shared_schema.keys import Keys, is_scan_id
from shared_schema.node import Declarations, DecodeCounter, TypedPublisher, now_ns, serve_in_thread, subscribe
from shared_schema.robot import Robot, load_robot
from shared_schema.threads import Workers
from shared_schema.transport import close_session

log = logging.getLogger(__name__)

SENDER = "imaging"
TERMINAL = (m.ScanPhase.COMPLETE, m.ScanPhase.ABORTED)
STALE_SCAN_S = 5.0
"""A scan not heard from (no status, no control state) for this long may be taken over by a new
scan id; before that, another scan's status is not the control host's (it publishes at ≥ 10 Hz)."""
PROBE_WATCH_PERIOD_S = 0.1
"""How often the probe stream's age is checked while a scan runs, s."""
FRAME_BACKLOG = 64
"""Ultrasound frames waiting for the frame worker (2 s at 30 fps, 4 MB); beyond it new frames are
dropped and counted: a thickness more than 2 s late is of no use to a live scan (the backlog was
256 frames: 8.5 s, 17 MB of images)."""
TAG_WAIT_S = 0.25
"""How long a frame waits for the control state after it (s): a few of its 50 Hz cycles late."""


@dataclass
class _Slice:
    """One slice as the control host's statuses describe it (arcs it is planned with, θ range deg)."""

    z_mm: float
    theta_range_deg: tuple[float, float] | None = None
    n_steps: int = 0
    arcs: tuple[m.Arc, ...] = ()


@dataclass
class _Scan:
    """What the node knows of the running scan."""

    scan_id: str
    request: m.ScanRequest | None
    writer: ScanRecordWriter
    started_ns: int
    contact_force_n: float
    calibration: m.CalibrationRef | None   # the control host's calibration at the scan's start
    frame_delay_ns: int | None = None      # its temporal section: frames are stamped this late (None: not known)
    slice_index: int = 0
    slices: dict[int, _Slice] = field(default_factory=dict)
    frames: list[tuple[int, FrameThickness]] = field(default_factory=list)  # (slice, outcome)
    indentation: list[IndentationFrame] = field(default_factory=list)       # the screening step's frames
    last_heard_s: float = field(default_factory=time.monotonic)  # its newest status or state (monotonic s)
    # the scan's first approach (monotonic s): from then to its end the probe stream is watched; before
    # it (homing, the moves in air) the probe client may still be reconnecting — after a network
    # outage the IGTL link came back a second into the next scan's Z move (two-host system test)
    probe_watch_since_s: float | None = None


class ImagingNode:
    """The imaging host. ``start()`` opens everything; ``stop()`` closes it (safe twice)."""

    def __init__(self, config: ImagingConfig, robot: Robot | None = None,
                 camera_factory: Callable[[zenoh.Session], DepthCamera] | None = None) -> None:
        self.config = config
        self.robot = robot or load_robot()
        self.keys = Keys(config.rig_id)
        self.decode_errors = DecodeCounter()
        self.foreign_statuses = 0   # statuses of another scan while one was live (not the control host's)
        self._camera_factory = camera_factory
        criteria = load_criteria(config.screening_file or None)
        if config.screening_criterion not in criteria:
            raise ConfigError(f"unknown screening criterion {config.screening_criterion!r}; "
                              f"known: {', '.join(sorted(criteria))}")
        self.criterion = criteria[config.screening_criterion]
        self.tagger = PoseTagger(max_gap_s=config.frame_pose_max_gap_s)
        self.motion = MotionBuffer()
        self._lock = threading.RLock()
        self._scan: _Scan | None = None
        self._frames: queue.Queue[ProbeFrame] = queue.Queue(maxsize=FRAME_BACKLOG)
        self._workers = Workers("imaging")
        self._stop = self._workers.stop_event
        self._stopped = False
        self._closers: list[threading.Thread] = []
        self._session: zenoh.Session | None = None
        self._decls = Declarations(owner="imaging")
        self._probe: IgtlProbeClient | None = None
        self.camera: DepthCamera | None = None
        self.frames_received = 0
        self._last_frame_s = time.monotonic()   # the newest ultrasound frame's arrival (monotonic s)
        self.frames_dropped = 0
        self._refused_ids: list[str] = []

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Open the Zenoh session, the camera, the probe client and every declaration."""
        for path in mark_interrupted(self.config.records_dir):
            log.warning("record %s was left running by a crash: marked interrupted", path)
        self._session = self._decls.session = self.config.zenoh.open()
        s, k, d = self._session, self.keys, self._decls
        self.camera = self._open_camera(s)
        self._pub_surface = d.add(TypedPublisher(s, k.surface))
        self._pub_depth = d.add(TypedPublisher(s, k.depth))
        self._pub_frame = d.add(TypedPublisher(s, k.us_frame))
        self._pub_thickness = d.add(TypedPublisher(s, k.thickness))
        self._pub_result = d.add(TypedPublisher(s, k.scan_result))
        self._pub_fault = d.add(TypedPublisher(s, k.fault))
        d.extend([
            serve_in_thread(s, k.arcfit, m.ArcFitRequest, self._on_arcfit, self.decode_errors, name="arcfit"),
            serve_in_thread(s, k.target, m.TargetRequest, self._on_target, self.decode_errors, name="target"),
            serve_in_thread(s, k.frame_motion, m.FrameMotionRequest, self._on_frame_motion, self.decode_errors,
                            name="motion"),
            subscribe(s, k.state, m.ControlState, self._on_state, self.decode_errors),
            subscribe(s, k.scan_status, m.ScanStatus, self._on_status, self.decode_errors),
            s.liveliness().declare_subscriber(k.alive("control"), self._on_control_alive),
            s.liveliness().declare_token(k.alive("imaging")),
        ])
        self._workers.start(self._frame_worker, "us-frames")
        self._workers.start(self._preview_worker, "depth-preview")
        self._workers.start(self._probe_watch, "probe-watch")
        self._probe = self._open_probe()

    def _open_camera(self, session: zenoh.Session) -> DepthCamera:
        if self._camera_factory is not None:
            return self._camera_factory(session)
        if self.config.camera_source == "astra":
            from imaging_host.camera.astra_openni2 import AstraOpenNI2  # optional extra, imported on use

            return AstraOpenNI2(self.config.camera_model(self.robot))
        return RigDepthStream(session, self.config.rig_id, fallback=self.config.camera_model(self.robot))

    def _open_probe(self) -> IgtlProbeClient:
        client = IgtlProbeClient(self.config.probe_host, self.config.probe_port, on_frame=self._on_probe_frame,
                                 stamp_fit_frames=self.config.probe_stamp_fit_frames)

        def connect() -> None:
            # The probe server (PlusServer, or the rig) may come up after us: keep trying.
            while not self._stop.is_set():
                try:
                    client.start()
                    return
                except DeviceConnectionError as exc:
                    log.warning("ultrasound probe: %s; retrying", exc)
                    self._stop.wait(1.0)

        self._workers.start(connect, "probe-connect")
        return client

    def stop(self) -> None:
        """Close the record (aborted if a scan runs), the probe, the camera and the session."""
        if self._stopped:
            return
        self._stopped = True
        self._stop.set()   # the workers' loops end; they are joined below, after the record is out
        with self._lock:
            if self._scan is not None:
                self._finish(m.ScanPhase.ABORTED, "imaging host stopped", None)
        for closer in self._closers:
            closer.join(timeout=60.0)      # records being closed are written out before we go
        if self._probe is not None:
            self._probe.close()
        self._workers.stop()
        if self.camera is not None:
            self.camera.close()
        self._decls.close()
        if self._session is not None:
            close_session(self._session)

    # ------------------------------------------------------------------ arcs

    def _on_arcfit(self, req: m.ArcFitRequest) -> m.ArcFit:
        if self.camera is None:
            raise InputError("the camera is not open")
        arcs = parse_arc_count(req.arcs)
        frames = read_frames(self.camera, max(1, req.n_frames or self.config.camera_frames_per_fit))
        if req.camera_robot_from_camera or req.camera_focal_scale != 1.0:
            # the rig's camera calibration, sent with the request by the control host that owns the file
            model = frames[0].camera.calibrated(req.camera_robot_from_camera, req.camera_focal_scale)
            frames = [dataclasses.replace(f, camera=model) for f in frames]
        surface = extract_surface(frames, req.z_mm, band_mm=req.band_mm or self.config.band_mm)
        # several arcs are joined into one tangent-continuous chain: the plan along them then has no step in
        # r or ψ at a hand-over (imaging_host/arc_spline.py)
        result = fit_arcs(surface.points_mm(), arcs=arcs, method=req.method or self.config.fit_method,
                          join=ArcJoin.TANGENT)
        fit = m.ArcFit(rig_id=self.config.rig_id, sender=SENDER, z_mm=req.z_mm, method=str(result.method),
                       arcs=result.arcs, total_error_mm=result.total_error_mm,
                       average_error_mm=result.average_error_mm, points_x_mm=surface.x_mm,
                       points_y_mm=surface.y_mm, n_frames=len(frames))
        self._pub_surface.put(m.SurfaceSlice(rig_id=self.config.rig_id, sender=SENDER, z_mm=req.z_mm,
                                             x_mm=surface.x_mm, y_mm=surface.y_mm))
        return fit

    def _on_target(self, req: m.TargetRequest) -> m.TargetFix:
        """Where the calibration sphere is, in the camera frame with the factory intrinsics (mm)."""
        if self.camera is None:
            raise InputError("the camera is not open")
        frames = read_frames(self.camera, max(1, req.n_frames or self.config.camera_frames_per_fit))
        cam = frames[0].camera
        predicted = np.linalg.solve(cam.matrix(), np.array([req.predicted_x_mm, req.predicted_y_mm,
                                                             req.predicted_z_mm, 1.0]))[:3]
        fix = locate_sphere(frames, tuple(float(v) for v in predicted), req.radius_mm, req.search_mm)
        x, y, z = fix.centre_mm
        return m.TargetFix(rig_id=self.config.rig_id, sender=SENDER, x_mm=x, y_mm=y, z_mm=z,
                           residual_mm=fix.residual_mm, n_points=fix.n_points, n_frames=len(frames),
                           fx_px=cam.fx_px, fy_px=cam.fy_px, cx_px=cam.cx_px, cy_px=cam.cy_px)

    def _on_frame_motion(self, req: m.FrameMotionRequest) -> m.FrameMotion:
        """How the ultrasound image moved along its depth over the window (frame_motion.py)."""
        stamps, shift, corr, spacing = self.motion.shifts(req.from_ns, req.to_ns)
        return m.FrameMotion(rig_id=self.config.rig_id, sender=SENDER, stamps_ns=np.array(stamps, dtype=np.int64),
                             shift_mm=np.array(shift, dtype=np.float64), correlation=np.array(corr, dtype=np.float64),
                             axial_spacing_mm=spacing)

    def _preview_worker(self) -> None:
        period = 1.0 / self.config.depth_preview_hz
        while not self._stop.wait(period):
            cam = self.camera
            if cam is None:
                continue
            try:
                frame = cam.read(timeout_s=1.0)
            except Exception as exc:  # a camera timeout is not fatal for the preview
                log.debug("depth preview: %s", exc)
                continue
            small = np.ascontiguousarray(frame.depth_mm[::2, ::2])
            c = frame.camera
            self._pub_depth.put(m.DepthFrame(rig_id=self.config.rig_id, sender=SENDER, frame_seq=frame.frame_seq,
                                             depth_mm=small, fx_px=c.fx_px / 2, fy_px=c.fy_px / 2,
                                             cx_px=c.cx_px / 2, cy_px=c.cy_px / 2, stamp_ns=frame.stamp_ns))

    # ------------------------------------------------------------------ control host

    def _on_state(self, state: m.ControlState) -> None:
        self.tagger.add(state)
        with self._lock:
            scan = self._scan
            if scan is not None and state.scan_id == scan.scan_id:
                scan.last_heard_s = time.monotonic()
                scan.writer.add_control(state)

    def _on_status(self, status: m.ScanStatus) -> None:
        with self._lock:
            scan = self._scan
            if scan is not None and status.scan_id != scan.scan_id:
                # the control host ends a scan (a terminal status) before it starts another: a status of
                # another scan while this one is still heard from is not the control host's — ignore it;
                # nor is another scan's end ever this one's (only a new scan takes a silent one over)
                if status.phase in TERMINAL or time.monotonic() - scan.last_heard_s < STALE_SCAN_S:
                    self.foreign_statuses += 1
                    return
                self._finish(m.ScanPhase.ABORTED, "a new scan started before this one ended", None)
                scan = None
            if scan is None:
                if status.phase in TERMINAL or not status.scan_id:
                    return
                if not is_scan_id(status.scan_id):  # it names a folder: never one outside records_dir
                    self._refuse_scan_id(status.scan_id)
                    return
                scan = self._open_scan(status)
            if status.slice_z_mm is not None:
                sl = scan.slices.setdefault(status.slice_index, _Slice(status.slice_z_mm))
                if status.theta_range_deg is not None:
                    sl.theta_range_deg = status.theta_range_deg
                if status.n_steps:
                    sl.n_steps = status.n_steps
                if status.arcs:
                    sl.arcs = status.arcs
            scan.slice_index = status.slice_index
            scan.last_heard_s = time.monotonic()
            if status.phase is m.ScanPhase.APPROACH and scan.probe_watch_since_s is None:
                scan.probe_watch_since_s = scan.last_heard_s   # from the first touch to the scan's end
            if status.phase in TERMINAL:
                self._finish(status.phase, status.message, status.control)

    def _open_scan(self, status: m.ScanStatus) -> _Scan:
        req = status.request
        header = m.RecordHeader(
            scan_id=status.scan_id, started_ns=now_ns(), phantom=self.config.phantom or None,
            subject_id=req.subject_id if req else "", sex=req.sex if req else m.Sex.UNKNOWN,
            settings=_settings(req) if req else None, hosts=m.Hosts(imaging=m.HostInfo(pid=os.getpid())),
            contact_force_n=status.contact_force_n, calibration=status.calibration)
        scan_id = status.scan_id
        writer = ScanRecordWriter(self.config.records_dir, header,
                                  on_error=lambda reason: self._on_record_error(scan_id, reason))
        delay_ns = None if status.frame_delay_s is None else round(status.frame_delay_s * 1e9)
        self._scan = _Scan(status.scan_id, req, writer, header.started_ns, status.contact_force_n,
                           status.calibration, delay_ns)
        log.info("scan %s: recording to %s", status.scan_id, writer.path)
        return self._scan

    def _on_record_error(self, scan_id: str, reason: str) -> None:
        """The record cannot be written: say so on the fault key (the control host aborts the scan)."""
        self._publish_fault(m.ImagingFault.RECORD_WRITE, f"scan record {scan_id} cannot be written ({reason}): "
                            "the scan is aborted and its record closed as incomplete", scan_id)

    def _refuse_scan_id(self, scan_id: str) -> None:
        if self._refused_ids.count(scan_id) == 0:
            self._refused_ids.append(scan_id)
            del self._refused_ids[:-16]
            log.error("scan id %r is not a safe folder name: not recorded", scan_id)
            self._publish_fault(m.ImagingFault.BAD_SCAN_ID, f"scan id {scan_id!r} is not a safe folder name "
                                "(letters, digits, '_', '-'; no '.'): the scan is not recorded", scan_id)

    def _publish_fault(self, code: m.ImagingFault, text: str, scan_id: str) -> None:
        pub = getattr(self, "_pub_fault", None)
        if pub is not None:
            pub.put(m.Fault(rig_id=self.config.rig_id, sender=SENDER, source="imaging", code=str(code),
                            text=text, scan_id=scan_id))

    def _on_control_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            with self._lock:
                if self._scan is not None:
                    log.warning("control host gone mid-scan %s", self._scan.scan_id)
                    self._finish(m.ScanPhase.ABORTED, "control host lost (liveliness token gone)", None)

    def _finish(self, phase: m.ScanPhase, reason: str, control: m.ControlSummary | None) -> None:
        """Detach the running scan (lock held) and close its record on a worker thread.

        Closing writes the summary and renders the report (a second or two): never on a Zenoh
        callback's thread, never with the lock held. ``control`` is the control side of the
        summary (None: the control host sent no final status).
        """
        scan = self._scan
        if scan is None:
            return
        self._scan = None
        closer = threading.Thread(target=self._close_record, args=(scan, phase, reason, control),
                                  name=f"close-{scan.scan_id}", daemon=True)
        closer.start()
        self._closers.append(closer)

    def _close_record(self, scan: _Scan, phase: m.ScanPhase, reason: str, control: m.ControlSummary | None) -> None:
        """Close the record with the summary, write the report, publish ScanResult.

        A record whose writing failed is ``incomplete`` whatever the control host says, with the
        write error as its reason; if even scan.json cannot be written, ScanResult still says so.
        """
        t0_s = time.monotonic()
        status = m.RecordStatus.COMPLETE if phase is m.ScanPhase.COMPLETE else m.RecordStatus.ABORTED
        path = scan.writer.close()
        t_drained_s = time.monotonic()
        if scan.writer.error is not None:
            status = m.RecordStatus.INCOMPLETE
            reason = f"record incomplete: {scan.writer.error}"
        files = m.RecordFiles(record=str(path), scan_json=str(path / "scan.json"),
                              frames=str(path / "frames.jsonl"), control=str(path / "control.jsonl"))
        summary = self._summary(scan, status, reason, control, files)
        try:
            scan.writer.write_summary(summary)  # the report reads the finished record
        except OSError as exc:
            log.error("scan %s: the final scan.json cannot be written: %s", scan.scan_id, exc)
        else:
            try:
                from imaging_host.report import write_report

                report = write_report(path)
                summary = dataclasses.replace(summary, files=dataclasses.replace(files, report=str(report)))
                scan.writer.write_summary(summary)
            except Exception as exc:  # the record is complete without its report; say why
                log.error("report for %s failed: %s", scan.scan_id, exc)
        # the CLI waits for this result while this host lives (sarcoscan/scanning.py): how long it took
        log.info("scan %s: record %s closed in %.1f s (queue drained and synced in %.1f s)", scan.scan_id, status,
                 time.monotonic() - t0_s, t_drained_s - t0_s)
        self._pub_result.put(m.ScanResult(rig_id=self.config.rig_id, sender=SENDER, scan_id=scan.scan_id,
                                          status=status, reason=reason, record_dir=str(path), summary=summary))

    def _summary(self, scan: _Scan, status: m.RecordStatus, reason: str, control: m.ControlSummary | None,
                 files: m.RecordFiles) -> m.ScanSummary:
        sex = scan.request.sex if scan.request else m.Sex.UNKNOWN
        control_slices = control.slices if control else ()
        slices = []
        for idx in sorted(scan.slices):
            info = scan.slices[idx]
            slices.append(m.SliceSummary(
                z_mm=info.z_mm, arcs=info.arcs, theta_range_deg=info.theta_range_deg, n_steps=info.n_steps,
                thickness=thickness_stats(f for i, f in scan.frames if i == idx),
                status=control_slices[idx].status if idx < len(control_slices) else None))
        overall = thickness_stats(f for _, f in scan.frames)
        control_hosts = control.hosts if control else m.Hosts()
        hosts = dataclasses.replace(control_hosts, imaging=m.HostInfo(pid=os.getpid()))
        return m.ScanSummary(
            scan_id=scan.scan_id, status=status, reason=reason, phantom=self.config.phantom or None,
            subject_id=scan.request.subject_id if scan.request else "", sex=sex, slices=tuple(slices),
            force=control.force if control else None,
            psi_tracking_error_deg=control.psi_tracking_error_deg if control else None,
            thickness=overall,
            screening=screen_request(scan.indentation, scan.request, self.criterion, scan.calibration),
            loop=control.loop if control else None, hosts=hosts, duration_s=(now_ns() - scan.started_ns) / 1e9,
            contact_force_n=scan.contact_force_n, calibration=scan.calibration,
            end_state=control.end_state if control else None,
            fault_code=control.fault_code if control else None, files=files)

    # ------------------------------------------------------------------ ultrasound

    def _on_probe_frame(self, frame: ProbeFrame) -> None:
        """Called by the probe client's thread for each new IMAGE: hand over, never block."""
        self.frames_received += 1
        self._last_frame_s = time.monotonic()
        try:
            self._frames.put_nowait(frame)
        except queue.Full:
            self.frames_dropped += 1

    def _probe_watch(self) -> None:
        """A scan whose ultrasound stream stops (no frame for ``probe_stale_s`` after its first
        approach) is worthless: say so once per scan on the fault key, and the control host aborts
        it (lift off, home)."""
        stale_s = self.config.probe_stale_s
        told: str | None = None
        while not self._stop.wait(PROBE_WATCH_PERIOD_S):
            with self._lock:
                scan = self._scan
                watch_since_s = scan.probe_watch_since_s if scan is not None else None
            if scan is None or scan.scan_id == told or watch_since_s is None:
                continue
            # a phase that has just begun gets the full interval from its start
            since_s = time.monotonic() - max(self._last_frame_s, watch_since_s)
            if not since_s <= stale_s:
                told = scan.scan_id
                log.error("scan %s: no ultrasound frame for %.1f s", scan.scan_id, since_s)
                self._publish_fault(m.ImagingFault.PROBE_STALE,
                                    f"no ultrasound frame for {since_s:.1f} s (limit {stale_s:g} s): the probe "
                                    "stream stopped; the scan is aborted", scan.scan_id)

    def _frame_worker(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self._frames.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._process_frame(frame)
            except Exception:
                log.exception("ultrasound frame processing failed")

    def _process_frame(self, frame: ProbeFrame) -> None:
        image = np.ascontiguousarray(frame.image, dtype=np.uint8)
        try:
            self.motion.add(frame.steady_stamp_ns, image, frame.axial_spacing_mm)
        except InputError as exc:   # an image too small to profile: no motion kept, the frame goes on
            log.debug("frame %d: no axial profile: %s", frame.seq, exc)
        with self._lock:
            scan = self._scan
            slice_index = scan.slice_index if scan else 0
        scan_id = scan.scan_id if scan else ""
        # the pose when the frame was acquired: its steady stamp (the probe PC's scatter fitted out,
        # frame_clock.py) less the scan's calibrated frame delay, which was measured on steady stamps too
        delay_ns = scan.frame_delay_ns if scan is not None else None
        acquired_ns = frame.steady_stamp_ns - (delay_ns or 0)
        # the state after the frame, so its force is interpolated, not held (pose_tagger.py)
        self.tagger.wait_for_bracket(acquired_ns, TAG_WAIT_S)
        tag = self.tagger.tag(acquired_ns)
        us = m.UsFrame(rig_id=self.config.rig_id, sender=SENDER, stamp_ns=frame.stamp_ns, scan_id=scan_id,
                       frame_seq=frame.seq, image=image, axial_spacing_mm=frame.axial_spacing_mm,
                       lateral_spacing_mm=frame.lateral_spacing_mm, pose=tag.pose if tag else None,
                       force_n=tag.force_n if tag else None, frames_missed=frame.frames_missed)
        self._pub_frame.put(us)
        target = scan.request.target if scan is not None and scan.request is not None else m.Target.THIGH
        est = measure_thickness(image, frame.axial_spacing_mm, frame.lateral_spacing_mm, target=target)
        theta = tag.pose.theta_deg if tag else None
        z = tag.pose.z_mm if tag else None
        self._pub_thickness.put(m.ThicknessMeasurement(
            rig_id=self.config.rig_id, sender=SENDER, stamp_ns=frame.stamp_ns, scan_id=scan_id,
            frame_seq=frame.seq, theta_deg=theta, z_mm=z, accepted=est.accepted,
            thickness_mm=est.thickness_mm, superficial_depth_mm=est.superficial_depth_mm,
            deep_depth_mm=est.deep_depth_mm, confidence=est.confidence, reason=est.reason,
            rf_mm=est.rf_mm, vi_mm=est.vi_mm, echo_intensity=est.echo_intensity))
        if scan is None:
            return
        line = m.FrameLine(
            stamp_ns=frame.stamp_ns, frame_seq=frame.seq, slice_index=slice_index, phase=tag.phase if tag else None,
            pose=tag.pose if tag else None, force_n=tag.force_n if tag else None,
            axial_spacing_mm=frame.axial_spacing_mm, lateral_spacing_mm=frame.lateral_spacing_mm,
            frames_missed=frame.frames_missed, acquired_ns=acquired_ns, steady_stamp_ns=frame.steady_stamp_ns,
            thickness=m.FrameThicknessLine(accepted=est.accepted, thickness_mm=est.thickness_mm,
                                           superficial_depth_mm=est.superficial_depth_mm,
                                           deep_depth_mm=est.deep_depth_mm, confidence=est.confidence,
                                           reason=str(est.reason), rf_mm=est.rf_mm, vi_mm=est.vi_mm,
                                           echo_intensity=est.echo_intensity),
            file=frame_file(frame.seq))
        scan.writer.add_frame(image, line)
        outcome = indent = None
        if tag is not None and tag.scan_id == scan_id:
            outcome = frame_outcome(tag.phase, tag.force_n, theta, z, est.accepted, est.thickness_mm,
                                    scan.contact_force_n)
            # the screening step's frames, with RF, VI and echo intensity where the detector saw them
            indent = indentation_frame(tag.phase, tag.force_n, tag.pose, est.accepted, est.thickness_mm,
                                       scan.contact_force_n, image.shape[0] * frame.axial_spacing_mm,
                                       rf_mm=est.rf_mm, vi_mm=est.vi_mm, echo_intensity=est.echo_intensity)
        if outcome is not None or indent is not None:
            with self._lock:
                if self._scan is scan and outcome is not None:
                    scan.frames.append((slice_index, outcome))
                if self._scan is scan and indent is not None:
                    scan.indentation.append(indent)

def _settings(r: m.ScanRequest) -> m.ScanSettings:
    return m.ScanSettings(z_mm=r.z_mm, theta_from_deg=r.theta_from_deg, theta_to_deg=r.theta_to_deg,
                          dtheta_deg=r.dtheta_deg, force_ref_n=r.force_ref_n, theta_speed_deg_s=r.theta_speed_deg_s,
                          arcs=r.arcs, fit_method=r.fit_method, plan_method=r.plan_method,
                          mid_thigh_z_mm=m.mid_thigh_z(r.z_mm, r.mid_thigh_z_mm) if r.screening else None,
                          target=r.target, leg=r.leg, screening=r.screening)
