"""ATI Net F/T driver: configuration from ``netftapi2.xml``, samples over UDP RDT.

The same code talks to a real Net F/T box and to the rig's emulator (docs/protocols.md §1); the
packet layouts and the page's tag names are ``shared_schema.devices.netft``. A
receiver thread keeps only the newest sample; the control loop reads it with :meth:`latest`
without ever blocking, and asks :meth:`stale` whether the stream still lives.

Each sample says what is wrong with it (``FtSample.problem``): a status word other than 0, or
a load at the rated range (``cfgmr``) of any axis — saturated, so the true load is unknown. The
driver tracks the box's bias (``setbias`` at open, then every bias it sends) to see the untared
load a saturation limit applies to.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
import urllib.error
import urllib.request
import xml.etree.ElementTree as ET
from dataclasses import dataclass

from control_host.drivers.stream import Received, StreamDriver
from control_host.loop_timer import READER_PRIORITY_OFFSET, realtime_thread
from shared_schema.devices.netft import (
    CONFIG_PATH,
    FORCE_UNIT_N,
    HTTP_PORT,
    LIST_SEPARATOR,
    RDT_ENABLED_TEXT,
    RDT_PORT,
    REQUIRED_TAGS,
    SEQUENCE_MODULUS,
    STATUS_OK,
    TORQUE_UNIT_NM,
    ConfigTag,
    RdtCommand,
    counts_to_si,
    pack_request,
    unpack_records,
)
from shared_schema.endpoints import NetFtEndpoint
from shared_schema.errors import DeviceConnectionError

N_AXES = 6                  # Fx Fy Fz Tx Ty Tz
RECV_POLL_S = 0.05          # receiver wakes this often to notice close()
RECV_BUFFER_BYTES = 65536   # a buffered datagram of 40 records is 1440 bytes; be generous
GAP_LOG_S = 0.05
"""A pause between two datagrams longer than this is logged with what tells a late sender from a late
reader: the RDT sequence's jump, and whether more datagrams were already waiting in the socket."""

log = logging.getLogger(__name__)
CLOSE_JOIN_S = 2.0          # how long close() waits for the receiver to end (s)

@dataclass(frozen=True)
class NetFtConfig:
    """What ``netftapi2.xml`` says about the active configuration."""

    counts_per_force: float     # counts per N
    counts_per_torque: float    # counts per N·m
    force_unit: str
    torque_unit: str
    rdt_enabled: bool
    rdt_rate_hz: float | None
    rdt_buffer_size: int | None
    max_rated: tuple[float, ...]  # Fx Fy Fz (N) Tx Ty Tz (N·m); empty if not given
    bias_counts: tuple[int, ...] = ()   # the box's bias (setbias), counts; empty if not given
    calibration_serial: str = ""        # ``cfgcalsn``: the transducer calibration's serial ("FT12345"); "" if not given


@dataclass(frozen=True)
class FtSample(Received):
    """One RDT record in SI units, with the host's receive time."""

    fx_n: float
    fy_n: float
    fz_n: float
    tx_nm: float
    ty_nm: float
    tz_nm: float
    rdt_sequence: int
    ft_sequence: int
    status: int
    problem: str | None = None    # why the sample cannot be trusted (status word, saturation); None if fine

    @property
    def wrench(self) -> tuple[float, float, float, float, float, float]:
        """(fx, fy, fz) in N and (tx, ty, tz) in N·m."""
        return self.fx_n, self.fy_n, self.fz_n, self.tx_nm, self.ty_nm, self.tz_nm


@dataclass(frozen=True)
class NetFtStats:
    """Receiver counters since the driver opened."""

    records: int          # records accepted
    lost: int             # rdt_sequence gaps (records that never arrived)
    out_of_order: int     # records older than one already seen (discarded)
    malformed: int        # datagrams whose length is not a whole number of records
    recv_errors: int      # socket errors (e.g. ICMP port unreachable while the box is down)


class SequenceTracker:
    """Counts lost and out-of-order records from rdt_sequence (32-bit, wrapping).

    A record is new when it is ahead of the last one by less than half the sequence space;
    the records skipped in between are lost. Anything else is late or repeated.
    """

    def __init__(self) -> None:
        self.last: int | None = None
        self.lost = 0
        self.out_of_order = 0

    def accept(self, rdt_sequence: int) -> bool:
        """Record ``rdt_sequence``; True if it is newer than every record seen so far."""
        if self.last is None:
            self.last = rdt_sequence
            return True
        ahead = (rdt_sequence - self.last) % SEQUENCE_MODULUS
        if ahead == 0 or ahead >= SEQUENCE_MODULUS // 2:
            self.out_of_order += 1
            return False
        self.lost += ahead - 1
        self.last = rdt_sequence
        return True


def parse_config_xml(text: str) -> NetFtConfig:
    """Parse the ``netftapi2.xml`` body; DeviceConnectionError if required tags are missing."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise DeviceConnectionError(f"Net F/T {CONFIG_PATH} is not XML ({exc})") from exc
    tags = {el.tag: (el.text or "").strip() for el in root.iter()}
    missing = [t.value for t in REQUIRED_TAGS if t not in tags]
    if missing:
        raise DeviceConnectionError(f"Net F/T {CONFIG_PATH} lacks {', '.join(missing)}; is this a Net F/T box?")
    try:
        cpf, cpt = float(tags[ConfigTag.COUNTS_PER_FORCE]), float(tags[ConfigTag.COUNTS_PER_TORQUE])
        rate = float(tags[ConfigTag.RDT_RATE]) if tags.get(ConfigTag.RDT_RATE) else None
        bsiz = int(tags[ConfigTag.RDT_BUFFER_SIZE]) if tags.get(ConfigTag.RDT_BUFFER_SIZE) else None
        rated = tuple(float(v) for v in tags.get(ConfigTag.MAX_RATED, "").split(LIST_SEPARATOR) if v.strip())
        bias = tuple(int(v) for v in tags.get(ConfigTag.BIAS, "").split(LIST_SEPARATOR) if v.strip())
    except ValueError as exc:
        raise DeviceConnectionError(f"Net F/T {CONFIG_PATH} has a bad number ({exc})") from exc
    if not (cpf > 0 and cpt > 0):
        raise DeviceConnectionError(f"Net F/T counts per unit must be positive, got cfgcpf={cpf} cfgcpt={cpt}")
    return NetFtConfig(counts_per_force=cpf, counts_per_torque=cpt, force_unit=tags[ConfigTag.FORCE_UNIT],
                       torque_unit=tags[ConfigTag.TORQUE_UNIT],
                       rdt_enabled=tags[ConfigTag.RDT_ENABLED] == RDT_ENABLED_TEXT,
                       rdt_rate_hz=rate, rdt_buffer_size=bsiz, max_rated=rated,
                       bias_counts=bias if len(bias) == N_AXES else (),
                       calibration_serial=tags.get(ConfigTag.CALIBRATION_SERIAL, ""))


def fetch_config(host: str, http_port: int = HTTP_PORT, timeout_s: float = 2.0) -> NetFtConfig:
    """GET ``http://host:port/netftapi2.xml`` and parse it; DeviceConnectionError if unreachable."""
    netloc = f"[{host}]:{http_port}" if ":" in host else f"{host}:{http_port}"
    url = f"http://{netloc}{CONFIG_PATH}"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as resp:
            text = resp.read().decode("utf-8", errors="replace")
    except (urllib.error.URLError, OSError) as exc:
        raise DeviceConnectionError(f"cannot read Net F/T configuration at {url}: {exc}; "
                                    "check the box's address and that it is powered") from exc
    return parse_config_xml(text)


class NetFtDriver(StreamDriver[FtSample]):
    """A connection to one Net F/T box: reads its configuration, then streams in real time.

    Raises DeviceConnectionError when the box cannot be reached, its units are not N / N-m,
    or RDT output is disabled.
    """

    def __init__(self, host: str, rdt_port: int = RDT_PORT, http_port: int = HTTP_PORT,
                 timeout_s: float = 2.0) -> None:
        super().__init__("netft", f"Net F/T record from {host}:{rdt_port}", CLOSE_JOIN_S)
        self.config = fetch_config(host, http_port, timeout_s)
        if self.config.force_unit != FORCE_UNIT_N or self.config.torque_unit != TORQUE_UNIT_NM:
            raise DeviceConnectionError(
                f"Net F/T at {host} reports units {self.config.force_unit!r} / {self.config.torque_unit!r}; "
                f"set the active configuration to {FORCE_UNIT_N} / {TORQUE_UNIT_NM} in its web page")
        if not self.config.rdt_enabled:
            raise DeviceConnectionError(f"Net F/T at {host} has RDT output disabled; enable it (comrdte)")
        self.host = host
        self.rdt_port = rdt_port
        self._lock = threading.Lock()
        self._tracker = SequenceTracker()
        self._records = 0
        self._last_recv_ns = 0
        self._last_rdt_sequence: int | None = None
        self._malformed = 0
        self._recv_errors = 0
        self._bias_counts: tuple[int, ...] = self.config.bias_counts or (0,) * N_AXES
        self._last_counts: tuple[int, ...] | None = None
        cpf, cpt = self.config.counts_per_force, self.config.counts_per_torque
        rated = self.config.max_rated
        self._rated_counts: tuple[float, ...] = (
            tuple(r * (cpf if i < 3 else cpt) for i, r in enumerate(rated)) if len(rated) == N_AXES else ())
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            # connect(): the kernel then delivers only the box's datagrams to us.
            self._sock.connect((host, rdt_port))
            self._sock.settimeout(RECV_POLL_S)
            self._send(RdtCommand.START_REALTIME, 0)
        except OSError as exc:
            self._sock.close()
            raise DeviceConnectionError(f"cannot start RDT streaming from {host}:{rdt_port}: {exc}") from exc
        self._workers.start(self._receive_loop, "rx")

    @classmethod
    def from_endpoint(cls, endpoint: NetFtEndpoint, timeout_s: float = 2.0) -> NetFtDriver:
        """Open the box named by a rig endpoints entry."""
        return cls(endpoint.host, endpoint.rdt_port, endpoint.http_port, timeout_s)

    # ------------------------------------------------------------------ commands

    def _send(self, command: RdtCommand, count: int) -> None:
        self._sock.send(pack_request(command, count))

    def bias(self) -> tuple[float, float, float, float, float, float] | None:
        """Tare the sensor (RDT 0x0042): the box subtracts its current load from what follows.

        Returns the untared load it tared away (N, N·m), from the newest sample and the box's
        bias so far; None before the first sample.
        """
        # the load tared away is the one before the command: a record the box sends after it is
        # already tared (≈ 0) and may arrive before this thread looks again
        with self._lock:
            last, bias = self._last_counts, self._bias_counts
        try:
            self._send(RdtCommand.SET_BIAS, 0)
        except OSError as exc:
            raise DeviceConnectionError(f"cannot send bias to Net F/T {self.host}: {exc}") from exc
        if last is None:
            return None
        raw = tuple(c + b for c, b in zip(last, bias, strict=True))
        with self._lock:
            self._bias_counts = raw
        return counts_to_si(raw, self.config.counts_per_force, self.config.counts_per_torque)

    def _problem(self, status: int, counts: tuple[int, ...]) -> str | None:
        """Why a record cannot be trusted: its status word, or a saturated axis (untared load at the rated range)."""
        if status != STATUS_OK:
            return f"RDT status word 0x{status:08X}"
        for name, c, b, rated in zip(("fx", "fy", "fz", "tx", "ty", "tz"), counts, self._bias_counts,
                                     self._rated_counts, strict=False):
            if abs(c + b) >= rated:
                return f"saturated ({name} at the rated {rated / self._counts_per(name):g})"
        return None

    def _counts_per(self, name: str) -> float:
        return self.config.counts_per_force if name.startswith("f") else self.config.counts_per_torque

    def _release(self) -> None:
        """Stop streaming and close the socket (``close()`` calls it once the receiver ended)."""
        with contextlib.suppress(OSError):  # the box is gone: nothing left to stop
            self._send(RdtCommand.STOP, 0)
        self._sock.close()

    # ------------------------------------------------------------------ readings

    @property
    def stats(self) -> NetFtStats:
        """Receiver counters."""
        with self._lock:
            return NetFtStats(records=self._records, lost=self._tracker.lost,
                              out_of_order=self._tracker.out_of_order, malformed=self._malformed,
                              recv_errors=self._recv_errors)

    # ------------------------------------------------------------------ receiver

    def _log_gap(self, mono_ns: int, first_sequence: int) -> None:
        """Log a pause in the stream (receiver thread): a late sender shows no datagram waiting and a
        sequence +1; a late reader datagrams waiting; lost datagrams a larger jump."""
        if not self._last_recv_ns or self._last_rdt_sequence is None:
            return
        gap_s = (mono_ns - self._last_recv_ns) / 1e9
        if gap_s <= GAP_LOG_S:
            return
        try:
            waiting = bool(self._sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT))
        except OSError:
            waiting = False
        jump = (first_sequence - self._last_rdt_sequence) % (1 << 32)
        log.warning("F/T stream paused %.0f ms: RDT sequence +%d; %s", gap_s * 1e3, jump,
                    "more datagrams were waiting (the reader was late)" if waiting
                    else "none waiting (the sender was late, or datagrams were lost)")

    def _receive_loop(self) -> None:
        realtime_thread(READER_PRIORITY_OFFSET)
        cpf, cpt = self.config.counts_per_force, self.config.counts_per_torque
        while not self._workers.stopping:
            try:
                data = self._sock.recv(RECV_BUFFER_BYTES)
            except TimeoutError:
                continue
            except OSError:
                # ICMP "port unreachable" from a box that is not (yet) listening; keep waiting.
                with self._lock:
                    self._recv_errors += 1
                if self._workers.stop_event.wait(RECV_POLL_S):
                    return
                continue
            mono_ns, epoch_ns = time.monotonic_ns(), time.time_ns()
            try:
                records = list(unpack_records(data))
            except ValueError:
                with self._lock:
                    self._malformed += 1
                continue
            if records:
                self._log_gap(mono_ns, records[0].rdt_sequence)
                self._last_rdt_sequence = records[-1].rdt_sequence
            self._last_recv_ns = mono_ns
            newest: FtSample | None = None
            with self._lock:
                for rec in records:
                    if not self._tracker.accept(rec.rdt_sequence):
                        continue
                    self._records += 1
                    self._last_counts = rec.counts
                    newest = FtSample(*counts_to_si(rec.counts, cpf, cpt), rec.rdt_sequence, rec.ft_sequence,
                                      rec.status, self._problem(rec.status, rec.counts),
                                      recv_monotonic_ns=mono_ns, recv_epoch_ns=epoch_ns)
                if newest is not None:
                    self._slot.put(newest)
