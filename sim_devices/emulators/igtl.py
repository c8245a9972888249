"""The ultrasound probe as PlusServer shows it: OpenIGTLink IMAGE messages over TCP (docs/protocols.md §6).

Every connected client receives one IMAGE message per frame: uint8 B-mode, 2-D (rows = axial samples
from the probe face, columns = the 127 scan lines), device name ``Image_Reference`` as PlusServer
names its reference image, the pixel spacing (mm) in the IMAGE header's orientation matrix, and the
header timestamp = the acquisition time of the world snapshot the frame was rendered from.

pyigtl 0.3.4's ``OpenIGTLinkServer`` is not used for the server side: it serves one client at a time
(a plain ``TCPServer``), shares one send queue among clients, installs SIGINT/SIGTERM handlers in the
constructor and keeps a thread that never ends. This server is our own (one listening socket, one
sender thread per client) but every byte on the wire is packed by ``pyigtl.ImageMessage.pack`` —
genuine OpenIGTLink v1 header + IMAGE body with CRC-64, readable by pyigtl and PLUS/Slicer clients.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
import pyigtl

from shared_schema.endpoints import IgtlEndpoint
from shared_schema.robot import Robot
from shared_schema.threads import Service, Workers, background_realtime
from sim_devices.emulators.bmode import (
    DEFAULT_DEPTH_MM,
    DEFAULT_N_LINES,
    DEFAULT_N_SAMPLES,
    DEFAULT_PARAMS,
    BmodeParams,
)
from sim_devices.emulators.render_worker import FrameJob, RenderProcess
from sim_devices.emulators.scanner import ProbeSettings
from sim_devices.world.interfaces import BeamProfile, ImagedWorld, ScanScene, WorldSnapshot
from sim_devices.world.sensor_models import DelayLine, UsFrameTiming

log = logging.getLogger(__name__)

DEFAULT_PORT: Final = 18944              # OpenIGTLink / PlusServer default
DEFAULT_DEVICE_NAME: Final = "Image_Reference"
IDLE_POLL_S: Final = 0.05                # accept / client-read poll interval
SEND_TIMEOUT_S: Final = 5.0              # a client that takes longer to take one frame is dropped
CLIENT_QUEUE_FRAMES: Final = 2           # frames buffered per client before frames are skipped for it
SLICE_THICKNESS_MM: Final = 1.0          # k spacing of the single-slice IMAGE (elevation, nominal)
MAX_CATCHUP_PERIODS: Final = 2.0         # later than this → give up the missed slots instead of bursting
ACQUIRED_FRAMES: Final = 2               # acquired frames waiting for the renderer (67 ms at 30 frames/s)
_READ_CHUNK: Final = 65536
_STAMP_OFFSET: Final = 34                # header: version (2), type (12), device name (20), then the timestamp
_NS_PER_S: Final = 1_000_000_000
_FRAC_PER_S: Final = 1 << 32


@dataclass(frozen=True)
class FrameEvent:
    """One rendered frame, for the truth log: its number, its IMAGE stamp (ns) and what it was rendered from."""

    frame: int                           # the emulator's frame number (0, 1, … in render order)
    stamp_ns: int                        # the stamp in the IMAGE header, as a client decodes it
    snapshot: WorldSnapshot
    centre_line: BeamProfile | None      # the scan line on the probe axis (true depths; None: even line count)


FrameListener = Callable[[FrameEvent], None]


def message_stamp_ns(data: bytes) -> int:
    """The header timestamp of a packed OpenIGTLink message (32.32 fixed point) as integer ns."""
    seconds = int.from_bytes(data[_STAMP_OFFSET:_STAMP_OFFSET + 4], "big")
    fraction = int.from_bytes(data[_STAMP_OFFSET + 4:_STAMP_OFFSET + 8], "big")
    return seconds * _NS_PER_S + (fraction * _NS_PER_S + _FRAC_PER_S // 2) // _FRAC_PER_S


@dataclass(frozen=True)
class IgtlCounters:
    """What the emulator has done since start (counts; ``render_s_total`` in seconds)."""

    frames_rendered: int
    messages_sent: int        # IMAGE messages fully written to a client socket
    frames_skipped_slow: int  # frames not queued for a client whose queue was full
    frames_stalled: int       # frame slots not produced because of the ``igtl_stall`` fault
    slots_skipped: int        # frame slots given up: the loop ran late, or the renderer was a buffer behind
    clients_connected: int    # now
    clients_total: int        # since start
    client_errors: int        # clients dropped on a send error or timeout
    render_s_total: float     # time spent rendering + packing
    render_errors: int        # frames not sent because the world or the renderer raised (see ``last_error``)


class _Client:
    """One connected client: its socket, its frame queue and its sender thread."""

    def __init__(self, sock: socket.socket, addr: object, owner: IgtlEmulator) -> None:
        self.sock = sock
        self.addr = addr
        self.frames: queue.Queue[bytes] = queue.Queue(maxsize=CLIENT_QUEUE_FRAMES)
        self._owner = owner
        self.workers = Workers(f"igtl-client-{addr}")
        self.workers.on_stop(self._close_socket)

    def start(self) -> None:
        """Start the sender thread."""
        self.workers.start(self._run, "tx")

    def _run(self) -> None:
        try:
            while not self.workers.stopping:
                # Clients may send messages (GET_/STT_ queries, STATUS); read and ignore them, and notice EOF.
                readable, _, _ = select.select([self.sock], [], [], 0.0)
                if readable and not self.sock.recv(_READ_CHUNK):
                    break  # orderly close by the client
                try:
                    data = self.frames.get(timeout=IDLE_POLL_S)
                except queue.Empty:
                    continue
                self.sock.sendall(data)
                self._owner._count("messages_sent")
        except OSError as exc:
            if not self.workers.stopping:
                log.info("IGTL client %s dropped: %s", self.addr, exc)
                self._owner._count("client_errors")
        finally:
            self.close()
            self._owner._forget(self)

    def close(self) -> None:
        """Close the socket and end the sender thread (idempotent; from the sender itself, no wait)."""
        self.workers.stop()

    def _close_socket(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()


class IgtlEmulator(Service):
    """An OpenIGTLink IMAGE server streaming B-mode frames of the world at ``fps`` (Hz).

    ``depth_mm`` is the imaged (displayed) depth — the probe's setting, default 100 mm — and
    ``n_samples`` the axial samples per line (axial spacing ``depth_mm / n_samples``, written into
    every IMAGE message); the aperture and the 127 lines come from the robot description
    (lateral spacing ``aperture / 126``). Port 0 picks a free port; see :meth:`endpoint`.
    Frames are rendered only while at least one client is connected; ``on_frame`` hears of each
    (its number, stamp and centre scan line: the rig writes its truth line), on the frame thread.
    Scan lines, image and message are made in a child process (``render_worker``): rendering in
    the rig's own process starved its device threads of the GIL.
    """

    def __init__(self, world: ImagedWorld, robot: Robot, host: str = "127.0.0.1", port: int = 0,
                 fps: float = 30.0, depth_mm: float = DEFAULT_DEPTH_MM, *, n_samples: int = DEFAULT_N_SAMPLES,
                 n_lines: int = DEFAULT_N_LINES, device_name: str = DEFAULT_DEVICE_NAME,
                 params: BmodeParams = DEFAULT_PARAMS, seed: int | None = None,
                 timing: UsFrameTiming | None = None, on_frame: FrameListener | None = None) -> None:
        if not 0.0 < fps <= 200.0:
            raise ValueError(f"fps must be in (0, 200] Hz, got {fps}")
        if not depth_mm > 0.0:
            raise ValueError(f"depth must be > 0 mm, got {depth_mm}")
        if len(device_name.encode("utf-8")) > 20:
            raise ValueError("OpenIGTLink device names have at most 20 bytes")
        super().__init__("igtl")
        self._world = world
        self._host = host
        self._port_req = port
        self._period_s = 1.0 / fps
        self._probe = ProbeSettings(depth_mm=depth_mm, n_samples=n_samples, n_lines=n_lines,
                                    aperture_mm=robot.probe_aperture_mm)
        self._device_name = device_name
        self._renderer = RenderProcess(self._probe, params, device_name, seed)
        self._on_frame = on_frame
        self._lock = threading.Lock()
        self._counts: dict[str, float] = {f: 0 for f in IgtlCounters.__dataclass_fields__}
        self._clients: list[_Client] = []
        self._stalled = False
        self._last_error = ""
        self._listener: socket.socket | None = None
        # the probe PC: frames reach it late and carry its clock's stamp (None: on time, exact)
        self._timing = timing
        self._delivery: DelayLine[bytes] = DelayLine(self._fan_out)
        # frames acquired and not yet rendered (a probe PC's frame buffer): a renderer slowed by a loaded
        # machine catches up later, one slower than the frame rate for this long loses frames
        self._acquired: queue.Queue[tuple[WorldSnapshot, ScanScene, float]] = queue.Queue(maxsize=ACQUIRED_FRAMES)

    # ------------------------------------------------------------------ geometry

    @property
    def axial_spacing_mm(self) -> float:
        """Axial pixel spacing (mm) written into every IMAGE header."""
        return self._probe.axial_spacing_mm

    @property
    def lateral_spacing_mm(self) -> float:
        """Lateral pixel spacing (mm) written into every IMAGE header."""
        return self._probe.lateral_spacing_mm

    @property
    def device_name(self) -> str:
        """The IMAGE device name."""
        return self._device_name

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Bind and listen, start the accept and frame threads (returns at once)."""
        self._check_startable()
        family = socket.AF_INET6 if ":" in self._host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self._host, self._port_req))
            sock.listen(8)
        except OSError:
            sock.close()
            raise
        try:
            self._renderer.start()  # it builds its texture cache, so the first frame is no 100-ms gap
        except Exception:
            sock.close()
            raise
        self._listener = sock
        self._workers.start(self._accept_loop, "accept")
        self._workers.start(self._frame_loop, "frames")
        self._workers.start(self._render_loop, "render")
        self._workers.start(self._delivery.run, "latency", self._workers.stop_event)

    def _release(self) -> None:
        # Stop streaming, close every client and the listening socket.
        if self._listener is not None:
            self._listener.close()  # first, so clients reconnecting meanwhile are refused, not half-accepted
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.close()
        self._renderer.stop()

    @property
    def render_pid(self) -> int | None:
        """PID of the render process (None before start or after stop)."""
        return self._renderer.pid

    @property
    def port(self) -> int:
        """The TCP port it listens on (after start())."""
        if self._listener is None:
            raise RuntimeError("IgtlEmulator not started")
        return int(self._listener.getsockname()[1])

    def endpoint(self) -> IgtlEndpoint:
        """Where this server listens (for the endpoints file); only after start()."""
        return IgtlEndpoint(host=self._host, port=self.port)

    # ------------------------------------------------------------------ faults and counters

    def stall(self, on: bool) -> None:
        """``igtl_stall``: while ``on`` no frames are produced (connections stay open, as a hung PlusServer)."""
        with self._lock:
            self._stalled = on

    def counters(self) -> IgtlCounters:
        """A snapshot of the counters."""
        with self._lock:
            counts = dict(self._counts)
            counts["clients_connected"] = len(self._clients)
        return IgtlCounters(**{k: (v if k == "render_s_total" else int(v)) for k, v in counts.items()})  # type: ignore[arg-type]

    @property
    def last_error(self) -> str:
        """The last render error (empty if none)."""
        with self._lock:
            return self._last_error

    def _count(self, name: str, n: float = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def _forget(self, client: _Client) -> None:
        with self._lock:
            if client in self._clients:
                self._clients.remove(client)

    # ------------------------------------------------------------------ threads

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while not self._workers.stopping:
            readable, _, _ = select.select([self._listener], [], [], IDLE_POLL_S)
            if not readable:
                continue
            try:
                conn, addr = self._listener.accept()
            except OSError as exc:
                log.warning("IGTL accept failed: %s", exc)
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(SEND_TIMEOUT_S)
            client = _Client(conn, addr, self)
            with self._lock:
                self._clients.append(client)
                self._counts["clients_total"] += 1
            client.start()

    def _frame_loop(self) -> None:
        """Acquire on the frame grid: a snapshot of the world at every slot, handed to the render thread.

        A probe acquires on its own clock whatever its PC is doing, so the snapshot is taken at the slot
        and never waits for the last frame's rendering. A slot that comes while :data:`ACQUIRED_FRAMES`
        frames wait to be made is dropped, as a probe PC that cannot keep up drops frames.
        """
        background_realtime()   # rendering is the probe's bulk work, not a device's timing (threads.py)
        next_s = time.monotonic()
        while not self._workers.stopping:
            now = time.monotonic()
            if now < next_s:
                self._workers.stop_event.wait(next_s - now)
                continue
            late_periods = (now - next_s) / self._period_s
            if late_periods > MAX_CATCHUP_PERIODS:
                skipped = int(late_periods)
                self._count("slots_skipped", skipped)
                next_s += skipped * self._period_s
            next_s += self._period_s
            with self._lock:
                stalled = self._stalled
                clients = list(self._clients)
            if stalled:
                self._count("frames_stalled")
                continue
            if not clients:
                continue
            if self._acquired.full():
                self._count("slots_skipped")   # the renderer is a buffer behind: this one is not made
                continue
            try:
                snap, scene = self._world.scan_scene()
            except Exception as exc:  # a world bug must not end the stream silently: log, count, go on
                self._render_failed(exc)
                continue
            latency_s = 0.0 if self._timing is None else self._timing.next_latency_s()
            self._acquired.put_nowait((snap, scene, latency_s))

    def _render_loop(self) -> None:
        """Make and send the frames acquired, in order (the probe PC's processing)."""
        background_realtime()
        while not self._workers.stopping:
            try:
                snap, scene, latency_s = self._acquired.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                data = self._render_message(snap, scene, latency_s)
            except Exception as exc:  # a render bug must not end the stream silently: log, count, go on
                self._render_failed(exc)
                continue
            self._delivery.push(data, time.monotonic() + latency_s)

    def _render_failed(self, exc: Exception) -> None:
        text = f"{type(exc).__name__}: {exc}"
        with self._lock:
            self._counts["render_errors"] += 1
            repeated, self._last_error = text == self._last_error, text
        if not repeated:  # once per distinct error, not 30 tracebacks a second
            log.error("IGTL frame render failed", exc_info=exc)

    def _fan_out(self, data: bytes) -> None:
        """Queue one packed frame for every client connected now."""
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            try:
                c.frames.put_nowait(data)
            except queue.Full:
                self._count("frames_skipped_slow")

    def _render_message(self, snap: WorldSnapshot, scene: ScanScene, latency_s: float) -> bytes:
        """Render the world as acquired and pack one IMAGE message (header timestamp = snapshot time,
        or with a timing model the probe PC's stamp on arrival ``latency_s`` later)."""
        stamp_s = snap.t_s if self._timing is None else self._timing.stamp_s(snap.t_s, latency_s)
        done = self._renderer.render(FrameJob(scene=scene, incidence_deg=snap.normal_error_deg or 0.0,
                                              stamp_s=stamp_s))
        data = done.data
        with self._lock:
            number = int(self._counts["frames_rendered"])
            self._counts["frames_rendered"] += 1
            self._counts["render_s_total"] += done.render_s
        if self._on_frame is not None:  # the stamp as packed, so the truth joins whatever a client decodes
            try:
                self._on_frame(FrameEvent(number, message_stamp_ns(data), snap, done.centre_line))
            except Exception:  # a listener's bug must not cost the stream its frame
                log.exception("IGTL frame listener failed")
        return data


def image_message_bytes(image: npt.NDArray[np.uint8], axial_spacing_mm: float, lateral_spacing_mm: float,
                        timestamp_s: float, device_name: str = DEFAULT_DEVICE_NAME) -> bytes:
    """One packed OpenIGTLink IMAGE message of a 2-D uint8 B-mode image (rows axial, columns lateral).

    IMAGE axes: i = columns (lateral, spacing ``lateral_spacing_mm``), j = rows (axial,
    ``axial_spacing_mm``), k = the single slice. ``timestamp_s`` is Unix epoch seconds.
    """
    ijk_to_world = np.diag([lateral_spacing_mm, axial_spacing_mm, SLICE_THICKNESS_MM, 1.0])
    # pyigtl reads arrays as (k, j, i): a bare 2-D array would go out as i = 1, j = columns, k = rows,
    # a 1-pixel-wide volume to PLUS/Slicer. One slice in front makes i = columns, j = rows, k = 1.
    volume = np.ascontiguousarray(image, dtype=np.uint8)[np.newaxis, :, :]
    message = pyigtl.ImageMessage(volume, ijk_to_world_matrix=ijk_to_world,
                                  timestamp=timestamp_s, device_name=device_name)
    packed: bytes = message.pack()
    return packed
