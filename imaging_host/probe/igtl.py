"""The ultrasound probe source: B-mode frames from an OpenIGTLink IMAGE server (PlusServer or the rig).

The same client talks to PlusServer in front of the real Interson probe and to the simulated rig.
It keeps one TCP connection, reconnects by itself when the server goes away, and turns every IMAGE
message into a :class:`ProbeFrame` (uint8 image with rows = axial samples from the face, spacing from
the IMAGE header in mm, acquisition time from the message header in Unix ns). Frames missed by the
server or the network show as gaps in the header timestamps; they are counted per frame. The probe
PC's stamps scatter with its latency; each frame also gets a steady stamp, the stamps fitted by a
line over the frame index (frame_clock.py).

The socket loop is our own; message decoding is pyigtl's (``MessageBase.parse_header`` and
``ImageMessage.unpack``, CRC-64 checked with pyigtl's ``CRC64``). pyigtl 0.3.4's own
``OpenIGTLinkClient`` is not used because it never notices an orderly close by the server: its
thread then spins on ``recv() == b""`` at 100 % CPU and never reconnects. It also keeps only the
newest message per device name, which hides frames from a consumer that polls late.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
import pyigtl
from pyigtl.messages import CRC64

from imaging_host.probe.frame_clock import DEFAULT_FIT_FRAMES, FrameClock
from shared_schema.errors import DeviceConnectionError
from shared_schema.threads import Service

log = logging.getLogger(__name__)

DEFAULT_PORT: Final = 18944
HEADER_SIZE: Final = 58                 # OpenIGTLink v1/v2 header
MAX_BODY_BYTES: Final = 64 * 1024 * 1024  # larger = not OpenIGTLink (or garbage): drop the connection
POLL_S: Final = 0.01                    # socket read timeout: polls ~3× faster than a 30 fps stream
BODY_TIMEOUT_S: Final = 5.0             # a message body that stalls this long breaks the connection
DEFAULT_QUEUE_FRAMES: Final = 64
_HEADER: Final = struct.Struct(">H12s20sIIQQ")
_NS_PER_S: Final = 1_000_000_000
_FRAC_PER_S: Final = 2 ** 32


@dataclass(frozen=True)
class ProbeFrame:
    """One B-mode frame as received.

    ``image`` rows run along the beam (axial, from the transducer face), columns across the aperture.
    ``stamp_ns`` is the stamp in the OpenIGTLink header (Unix epoch ns; the frame's identity),
    ``steady_stamp_ns`` that stamp on the stream's fitted steady clock (frame_clock.py; the header's
    stamp while no line is fitted), ``received_ns`` the local arrival time. ``frames_missed`` counts
    frames lost just before this one.
    """

    image: npt.NDArray[np.uint8]
    axial_spacing_mm: float
    lateral_spacing_mm: float
    stamp_ns: int
    received_ns: int
    device_name: str
    seq: int
    frames_missed: int
    steady_stamp_ns: int


@dataclass(frozen=True)
class ProbeClientStats:
    """Counters since start (counts) and the connection state."""

    connected: bool
    frames_received: int
    frames_missed: int       # inferred from header-timestamp gaps
    frames_dropped: int      # received but pushed out of a full queue (consumer too slow)
    decode_errors: int       # bad CRC, unsupported IMAGE (not uint8 / several components), garbage
    other_messages: int      # valid messages of other types or device names, ignored
    callback_errors: int
    connects: int
    last_error: str


def _stamp_ns(seconds: int, fraction: int) -> int:
    """OpenIGTLink 32.32 fixed-point timestamp → integer ns."""
    return seconds * _NS_PER_S + (fraction * _NS_PER_S + _FRAC_PER_S // 2) // _FRAC_PER_S


class _ConnectionLost(Exception):
    """The TCP stream ended or carries something that is not OpenIGTLink; reconnect."""


class IgtlProbeClient(Service):
    """Receive B-mode frames from ``host:port`` (OpenIGTLink IMAGE).

    ``device_name`` filters IMAGE messages (None: accept any). ``expected_fps`` (Hz) is the nominal
    frame rate, for counting missed frames until the stamps' own line is fitted over ``stamp_fit_frames``
    frames (0: no line; steady stamps are the header's). Frames go to ``on_frame`` (called on the receiver thread: it
    must return quickly) and/or into a bounded queue read with :meth:`get` (the oldest frame is dropped
    when it is full, so the receiver never blocks). ``queue_size`` None means 64 without a callback and
    no queue with one; 0 means no queue. :meth:`start` raises ``DeviceConnectionError`` if nothing
    listens within ``connect_timeout_s``; later losses are retried every ``retry_s``.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 device_name: str | None = None, expected_fps: float = 30.0,
                 stamp_fit_frames: int = DEFAULT_FIT_FRAMES,
                 on_frame: Callable[[ProbeFrame], None] | None = None, queue_size: int | None = None,
                 connect_timeout_s: float = 3.0, retry_s: float = 0.2) -> None:
        if not expected_fps > 0.0:
            raise ValueError(f"expected_fps must be > 0 Hz, got {expected_fps}")
        super().__init__("igtl-probe")
        self._addr = (host, port)
        self._device_name = device_name
        self._clock = FrameClock(1.0 / expected_fps, stamp_fit_frames)
        self._on_frame = on_frame
        if queue_size is None:
            queue_size = 0 if on_frame is not None else DEFAULT_QUEUE_FRAMES
        self._queue: queue.Queue[ProbeFrame] | None = queue.Queue(maxsize=queue_size) if queue_size > 0 else None
        self._connect_timeout_s = connect_timeout_s
        self._retry_s = retry_s
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(("frames_received", "frames_missed", "frames_dropped", "decode_errors",
                                      "other_messages", "callback_errors", "connects"), 0)
        self._last_error = ""
        self._sock: socket.socket | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Connect (waiting up to ``connect_timeout_s``), start receiving; DeviceConnectionError if nobody listens."""
        self._check_startable()
        deadline = time.monotonic() + self._connect_timeout_s
        while True:
            try:
                self._sock = self._connect()
                break
            except OSError as exc:
                if time.monotonic() >= deadline:
                    host, port = self._addr
                    raise DeviceConnectionError(
                        f"no OpenIGTLink server at {host}:{port} ({exc.strerror or exc}); is PlusServer or "
                        f"the simulated rig running, and is the igtl endpoint right?") from exc
                time.sleep(self._retry_s)
        self._workers.start(self._run, "rx")

    def close(self) -> None:
        """Stop receiving and close the socket; safe to call twice or before start()."""
        self.stop()

    def _release(self) -> None:
        self._drop_socket()

    # ------------------------------------------------------------------ consumer side

    def get(self, timeout_s: float | None = None) -> ProbeFrame | None:
        """The oldest queued frame, waiting up to ``timeout_s`` (None: forever); None on timeout."""
        if self._queue is None:
            raise RuntimeError("this IgtlProbeClient has no frame queue (it delivers to its callback only)")
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    @property
    def connected(self) -> bool:
        """True while a TCP connection to the server is open."""
        with self._lock:
            return self._sock is not None

    def stats(self) -> ProbeClientStats:
        """A snapshot of the counters."""
        with self._lock:
            return ProbeClientStats(connected=self._sock is not None, last_error=self._last_error, **self._counts)

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    # ------------------------------------------------------------------ receiver thread

    def _connect(self) -> socket.socket:
        host, port = self._addr
        sock = socket.create_connection((host, port), timeout=max(self._connect_timeout_s, 0.5))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(POLL_S)
        with self._lock:
            self._counts["connects"] += 1
        return sock

    def _drop_socket(self) -> None:
        with self._lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()

    def _run(self) -> None:
        while not self._workers.stopping:
            with self._lock:
                sock = self._sock
            if sock is None:
                try:
                    sock = self._connect()
                except OSError as exc:
                    self._set_error(f"reconnect failed: {exc}")
                    self._workers.stop_event.wait(self._retry_s)
                    continue
                with self._lock:
                    self._sock = sock
                log.info("IGTL reconnected to %s:%d", *self._addr)
            try:
                self._receive_one(sock)
            except (_ConnectionLost, OSError) as exc:
                self._set_error(f"connection lost: {exc}")
                log.warning("IGTL connection to %s:%d lost (%s); reconnecting", *self._addr, exc)
                self._drop_socket()
                self._workers.stop_event.wait(self._retry_s)

    def _set_error(self, text: str) -> None:
        with self._lock:
            self._last_error = text

    def _recv_exact(self, sock: socket.socket, n: int, *, idle_ok: bool) -> bytes | None:
        """``n`` bytes; None if idle_ok and nothing at all arrived within one poll (no message pending)."""
        chunks = bytearray()
        last_progress = time.monotonic()
        while len(chunks) < n:
            if self._workers.stopping:
                return None
            try:
                chunk = sock.recv(n - len(chunks))
            except TimeoutError:
                if idle_ok and not chunks:
                    return None
                if time.monotonic() - last_progress > BODY_TIMEOUT_S:
                    raise _ConnectionLost(f"message stalled after {len(chunks)} of {n} bytes") from None
                continue
            if not chunk:
                raise _ConnectionLost("server closed the connection")
            chunks += chunk
            last_progress = time.monotonic()
        return bytes(chunks)

    def _receive_one(self, sock: socket.socket) -> None:
        header = self._recv_exact(sock, HEADER_SIZE, idle_ok=True)
        if header is None:
            return
        _version, _type, _name, seconds, fraction, body_size, crc = _HEADER.unpack(header)
        if body_size > MAX_BODY_BYTES:
            raise _ConnectionLost(f"body size {body_size} bytes is not plausible: not an OpenIGTLink stream")
        body = self._recv_exact(sock, body_size, idle_ok=False) if body_size else b""
        if body is None:
            return  # stopping
        received_ns = time.time_ns()
        if CRC64(body) != crc:
            self._count("decode_errors")
            self._set_error("CRC-64 mismatch in a message body")
            return
        try:
            fields = pyigtl.MessageBase.parse_header(header)
        except (UnicodeDecodeError, ValueError) as exc:
            self._count("decode_errors")
            self._set_error(f"bad header: {exc}")
            return
        if fields["message_type"] != "IMAGE" or (
                self._device_name is not None and fields["device_name"] != self._device_name):
            self._count("other_messages")
            return
        frame = self._decode_image(fields, body, _stamp_ns(seconds, fraction), received_ns)
        if frame is not None:
            self._deliver(frame)

    def _decode_image(self, fields: dict[str, object], body: bytes, stamp_ns: int,
                      received_ns: int) -> ProbeFrame | None:
        message = pyigtl.ImageMessage()
        try:
            message.unpack(fields, body)
        except (struct.error, ValueError, KeyError, NotImplementedError) as exc:
            self._count("decode_errors")
            self._set_error(f"bad IMAGE body: {exc}")
            return None
        volume = np.asarray(message.image)
        if volume.dtype != np.uint8 or volume.ndim != 3:
            # (k, j, i) scalar uint8 is what B-mode servers send; several components or other types are not B-mode
            self._count("decode_errors")
            self._set_error(f"unsupported IMAGE: dtype {volume.dtype}, shape {volume.shape} (need uint8, 1 component)")
            return None
        matrix = np.asarray(message.ijk_to_world_matrix, dtype=np.float64)
        lateral_mm = float(np.linalg.norm(matrix[:3, 0]))
        axial_mm = float(np.linalg.norm(matrix[:3, 1]))
        with self._lock:
            clocked = self._clock.add(stamp_ns)
            missed = clocked.missed
            seq = self._counts["frames_received"]
            self._counts["frames_received"] += 1
            self._counts["frames_missed"] += missed
        return ProbeFrame(image=np.ascontiguousarray(volume[0]), axial_spacing_mm=axial_mm,
                          lateral_spacing_mm=lateral_mm, stamp_ns=stamp_ns, received_ns=received_ns,
                          device_name=str(fields["device_name"]), seq=seq, frames_missed=missed,
                          steady_stamp_ns=clocked.steady_ns)

    def _deliver(self, frame: ProbeFrame) -> None:
        if self._on_frame is not None:
            try:
                self._on_frame(frame)
            except Exception:  # a consumer bug must not kill the receiver; it is logged and counted
                log.exception("IGTL frame callback failed")
                self._count("callback_errors")
        if self._queue is None:
            return
        while True:
            try:
                self._queue.put_nowait(frame)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._queue.get_nowait()
                    self._count("frames_dropped")
