"""The truth log: what really happened in the world, one JSON object a line (docs/world.md).

The first line is the header, ``{"kind": "header", "truth_log_version", "subject", "build"}``: what
the two seeds drew (and the seeds), so a test or bench compares a host's estimate with the drawn
value. Then one ``"kind": "step"`` line per world step and, interleaved, ``"kind": "frame"`` lines
(one per rendered ultrasound frame, keyed by its frame number and stamp). Readers skip kinds they
do not know; :func:`read_truth` is the one reader.

Step fields: ``t_s`` (Unix epoch s, the clock of ``stamp_ns``), ``z_mm``, ``theta_deg``, ``r_mm``,
``psi_deg`` (true roll, after the cable), ``contact``, ``force_n`` (true normal force),
``indentation_mm``, ``contact_x_mm``, ``contact_y_mm`` (the undeformed skin point under the probe
centre), ``normal_error_deg``, ``muscle_thickness_mm`` (TMT along the centre scan line, compressed,
as displayed at 1540 m/s: fascia's deep edge to the femur cortex's top), ``faults``. Values with
no meaning out of contact are ``null``, never NaN.

Frame fields (``FRAME_FIELDS``; written by ``sim_devices.emulators.scanner.frame_truth_line``):
``frame`` (the emulator's frame number), ``stamp_ns`` (the IMAGE header's stamp, as a client
decodes it: the join key), ``t_s``, ``contact``, ``force_n``, ``z_mm``, ``theta_deg``, ``psi_deg``,
``normal_error_deg``; on the centre line: ``muscle_thickness_mm`` (displayed, compressed TMT),
``tmt_true_mm`` (true length), ``tmt_uncompressed_mm`` (displayed, at 0 N), ``rf_mm``, ``vi_mm``,
``fat_mm`` (true lengths, compressed; RF/VI null where the line is not over the RF),
``rf_displayed_mm``, ``vi_displayed_mm``, ``superficial_depth_mm`` and ``deep_depth_mm``
(displayed depths in the image of the two boundaries: what a detector should find),
``femur_in_view``, ``imaging_depth_mm``.

The world thread only appends a snapshot to a queue; a writer thread formats and writes, and
flushes at least every ``FLUSH_PERIOD_S`` so a reader (or a crash) loses little.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from shared_schema.errors import ConfigError
from shared_schema.jsonl import read_jsonl
from sim_devices.world.interfaces import WorldSnapshot

log = logging.getLogger(__name__)

FLUSH_PERIOD_S = 0.25
"""Longest time a written line waits in the file buffer (s): a reader following the log sees each
step within half a second, and a crash loses at most that much."""

TRUTH_LOG_VERSION = 2
"""Version of the truth log's layout (2: header line and ``kind`` field; 1 had step lines only)."""

TRUTH_FIELDS: tuple[str, ...] = (
    "kind", "t_s", "z_mm", "theta_deg", "r_mm", "psi_deg", "contact", "force_n", "indentation_mm",
    "contact_x_mm", "contact_y_mm", "normal_error_deg", "muscle_thickness_mm", "faults",
)


FRAME_FIELDS: tuple[str, ...] = (
    "kind", "frame", "stamp_ns", "t_s", "contact", "force_n", "z_mm", "theta_deg", "psi_deg", "normal_error_deg",
    "muscle_thickness_mm", "tmt_true_mm", "tmt_uncompressed_mm", "rf_mm", "vi_mm", "rf_displayed_mm",
    "vi_displayed_mm", "fat_mm", "superficial_depth_mm", "deep_depth_mm", "femur_in_view", "imaging_depth_mm",
)
"""The fields of a ``"kind": "frame"`` line, in order."""


def _finite_or_none(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


def truth_record(snap: WorldSnapshot) -> dict[str, Any]:
    """The truth-log object of one snapshot (JSON-ready: no NaN, no tuples)."""
    record: dict[str, Any] = {"kind": "step"}
    for name in TRUTH_FIELDS[1:]:
        value = getattr(snap, name)
        if name == "faults":
            record[name] = list(value)
        elif isinstance(value, bool):
            record[name] = value
        else:
            record[name] = _finite_or_none(value)
    return record


def truth_header(subject: Mapping[str, Any], build: Mapping[str, Any]) -> dict[str, Any]:
    """The header line: what was drawn for the subject and the build (JSON-ready mappings)."""
    return {"kind": "header", "truth_log_version": TRUTH_LOG_VERSION, "subject": dict(subject),
            "build": dict(build)}


@dataclass(frozen=True)
class Truth:
    """A truth log as read: its header (``{}`` if none yet), step lines and frame lines, in order."""

    header: dict[str, Any]
    steps: list[dict[str, Any]]
    frames: list[dict[str, Any]]


def read_truth(path: str | Path) -> Truth:
    """Read a truth log (also while it is written: a half-written last line is skipped).

    Lines of an unknown ``kind`` are skipped, so a newer log still reads.
    """
    header: dict[str, Any] = {}
    steps: list[dict[str, Any]] = []
    frames: list[dict[str, Any]] = []
    for row in read_jsonl(path):
        kind = row.get("kind")
        if kind == "step":
            steps.append(row)
        elif kind == "frame":
            frames.append(row)
        elif kind == "header":
            header = row
    return Truth(header=header, steps=steps, frames=frames)


@dataclass(frozen=True)
class TagErrors:
    """How far recorded frames' θ tags lie from their own truth lines: |error| p50, p99, max (deg), the
    median lag (ms; positive: the tag shows where the probe was *earlier* than the frame's acquisition),
    over ``n`` frames (``n_lag`` where θ moved faster than 1°/s, so a lag is defined). The tag's error has
    two parts, told apart: the frame's time (``acq_*_ms``: the record's ``acquired_ns``, the instant the
    frame is tagged for, against its true acquisition; |error| p50 and p99, median signed) and the
    control states' own (``state_*_deg``: the tag against the world's θ at that same instant — the drives'
    stamps and the interpolation between states)."""

    n: int
    p50_deg: float
    p99_deg: float
    max_deg: float
    lag_median_ms: float
    n_lag: int
    acq_median_ms: float = math.nan
    acq_p50_ms: float = math.nan
    acq_p99_ms: float = math.nan
    state_p50_deg: float = math.nan
    state_p99_deg: float = math.nan


def _theta_track(truth: Truth) -> tuple[float, npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(the θ encoder's drawn zero deg, the steps' times s, the world's θ deg at them) of a truth log."""
    zero = float(truth.header.get("build", {}).get("encoder_zero_deg", {}).get("theta", 0.0))
    t = np.array([s["t_s"] for s in truth.steps], dtype=np.float64)
    theta = np.array([s["theta_deg"] for s in truth.steps], dtype=np.float64)
    return zero, t, theta


def tag_errors(truth: Truth, frames: Iterable[Mapping[str, Any]], phase: str = "sweep") -> TagErrors:
    """θ tag error of a record's ``frames`` (frames.jsonl lines of ``phase``, with a pose) against the frame
    truth lines they join by their IMAGE stamp (``t_s``: the acquisition). The θ encoder's drawn zero (header
    ``build.encoder_zero_deg``) is taken off: a constant offset, not a tagging error. ValueError if none joins."""
    zero, t, theta = _theta_track(truth)
    by_stamp = {int(f["stamp_ns"]): f for f in truth.frames}
    rate = np.gradient(theta, t)
    err: list[float] = []
    lag: list[float] = []
    acq_ms: list[float] = []
    state: list[float] = []
    for f in frames:
        line = by_stamp.get(int(f["stamp_ns"]))
        if f.get("phase") != phase or not f.get("pose") or line is None:
            continue
        tagged = float(f["pose"]["theta_deg"]) - zero
        e = tagged - float(line["theta_deg"])
        err.append(abs(e))
        w = float(np.interp(line["t_s"], t, rate))
        if abs(w) > 1.0:
            lag.append(-e / w * 1e3)
        if f.get("acquired_ns") is not None:
            at_s = int(f["acquired_ns"]) / 1e9
            acq_ms.append((at_s - float(line["t_s"])) * 1e3)
            state.append(abs(tagged - float(np.interp(at_s, t, theta))))
    if not err:
        raise ValueError(f"no {phase} frame joined its truth line")
    a = np.array(err)
    acq = np.abs(np.array(acq_ms))
    return TagErrors(n=len(a), p50_deg=float(np.percentile(a, 50)), p99_deg=float(np.percentile(a, 99)),
                     max_deg=float(a.max()), lag_median_ms=float(np.median(lag)) if lag else math.nan,
                     n_lag=len(lag),
                     acq_median_ms=float(np.median(acq_ms)) if acq_ms else math.nan,
                     acq_p50_ms=float(np.percentile(acq, 50)) if acq_ms else math.nan,
                     acq_p99_ms=float(np.percentile(acq, 99)) if acq_ms else math.nan,
                     state_p50_deg=float(np.percentile(state, 50)) if state else math.nan,
                     state_p99_deg=float(np.percentile(state, 99)) if state else math.nan)


@dataclass(frozen=True)
class StateErrors:
    """How far the control states' measured θ lies from the world's θ at their own stamps: RMS and p99 of
    |error| (deg) over ``n`` states of a phase, and the shift of the world's time (ms) that fits best. Beside
    it, how smoothly the world's θ moved in the middle 80 % of the phase: its |rate| at p1, p50 and p99
    (deg/s, between the world's steps) — a joint moving in bursts shows a p1 near 0 and a p99 far above
    the p50."""

    n: int
    rms_deg: float
    p99_deg: float
    best_shift_ms: float
    rate_p1_deg_s: float = math.nan
    rate_p50_deg_s: float = math.nan
    rate_p99_deg_s: float = math.nan


def state_errors(truth: Truth, states: Iterable[Mapping[str, Any]], phase: str = "sweep") -> StateErrors:
    """The control states' own θ error (control.jsonl lines of ``phase``): each state's measured θ, the
    encoder's drawn zero taken off, against the world's θ at the state's stamp — the drives' positions
    and their stamps, without the interpolation between states a pose tag adds. ValueError if none."""
    zero, t, theta = _theta_track(truth)
    picked = [(int(c["stamp_ns"]) / 1e9, float(c["measured"]["theta_deg"]) - zero) for c in states
              if c.get("phase") == phase and c.get("measured")]
    if not picked or len(t) < 2:
        raise ValueError(f"no {phase} control state to judge")
    at = np.array([p[0] for p in picked])
    measured = np.array([p[1] for p in picked])
    err = np.abs(measured - np.interp(at, t, theta))
    shifts = np.arange(-10.0, 10.25, 0.5)
    rms = [float(np.sqrt(np.mean((measured - np.interp(at + sh / 1e3, t, theta)) ** 2))) for sh in shifts]
    span = at.max() - at.min()
    middle = (t >= at.min() + 0.1 * span) & (t <= at.max() - 0.1 * span)
    tm, thm = t[middle], theta[middle]
    moving = np.diff(tm) > 0.0
    rates = np.abs(np.diff(thm)[moving] / np.diff(tm)[moving]) if len(tm) > 1 else np.array([])
    pct = [float(np.percentile(rates, q)) for q in (1, 50, 99)] if len(rates) else [math.nan] * 3
    return StateErrors(n=len(err), rms_deg=float(np.sqrt(np.mean(err ** 2))), p99_deg=float(np.percentile(err, 99)),
                       best_shift_ms=float(shifts[int(np.argmin(rms))]), rate_p1_deg_s=pct[0], rate_p50_deg_s=pct[1],
                       rate_p99_deg_s=pct[2])


class TruthLog:
    """Appends truth records to a JSONL file from a background thread.

    ``header`` is written as the first line when the log starts; :meth:`push` queues a world step
    (from the world thread), :meth:`push_line` any other JSON-ready line (e.g. a frame's truth).
    """

    def __init__(self, path: str | Path, flush_period_s: float = FLUSH_PERIOD_S,
                 header: Mapping[str, Any] | None = None, append: bool = False) -> None:
        self.path = Path(path)
        self.append = append
        """Append to an existing log (a rig restarted in place: one truth log, a header line per start)."""
        self.flush_period_s = flush_period_s
        self.header = dict(header) if header is not None else truth_header({}, {})
        self._queue: queue.SimpleQueue[WorldSnapshot | dict[str, Any] | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._fh: TextIO | None = None
        self.lines_written = 0
        self.write_errors = 0

    def start(self) -> None:
        """Open (truncate, or append to) the file, write the header line and start the writer thread."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("a" if self.append else "w", encoding="utf-8")
            self._fh.write(json.dumps(self.header, allow_nan=False) + "\n")
            self._fh.flush()
        except OSError as exc:
            raise ConfigError(f"cannot write truth log {self.path}: {exc.strerror}") from exc
        self._thread = threading.Thread(target=self._run, name="truth-log", daemon=True)
        self._thread.start()

    def push(self, snap: WorldSnapshot) -> None:
        """Queue one snapshot (never blocks: safe from the world thread)."""
        self._queue.put(snap)

    def push_line(self, line: Mapping[str, Any]) -> None:
        """Queue one other line (must carry a ``kind``; JSON-ready, no NaN). Never blocks."""
        if "kind" not in line:
            raise ValueError("a truth line needs a kind")
        self._queue.put(dict(line))

    def close(self) -> None:
        """Write what is queued, flush and close (safe to call twice)."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout=10.0)
            self._thread = None
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def _run(self) -> None:
        fh = self._fh
        assert fh is not None
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=self.flush_period_s)
            except queue.Empty:  # nothing for a flush period: just flush below
                pass
            else:
                if item is None:
                    break
                try:
                    record = item if isinstance(item, dict) else truth_record(item)
                    fh.write(json.dumps(record, allow_nan=False) + "\n")
                    self.lines_written += 1
                except (OSError, ValueError) as exc:  # a full disk (or a NaN a caller pushed) must not
                    self.write_errors += 1               # stop the world: log, keep draining
                    if self.write_errors == 1:
                        log.error("truth log %s: %s", self.path, exc)
            now = time.monotonic()
            if now - last_flush >= self.flush_period_s:
                self._flush(fh)
                last_flush = now
        self._flush(fh)

    def _flush(self, fh: TextIO) -> None:
        try:
            fh.flush()
        except OSError as exc:
            self.write_errors += 1
            log.error("truth log %s: %s", self.path, exc)


def sweep_quality(record: Path, truth_log: Path) -> dict[str, Any]:
    """The true force mean and SD (N) and the |normal error| p95 (deg) over the sweep's steps in contact,
    from the truth log, within the sweep of a scan record (its control.jsonl says when it swept)."""
    sweep = [c["stamp_ns"] for c in read_jsonl(record / "control.jsonl") if c["phase"] == "sweep"]
    if not sweep:
        return {}
    t0, t1 = min(sweep) / 1e9, max(sweep) / 1e9
    rows = [r for r in read_truth(truth_log).steps if t0 <= r["t_s"] <= t1 and r["contact"]]
    force = [float(r["force_n"]) for r in rows]
    normal = [abs(float(r["normal_error_deg"])) for r in rows if r["normal_error_deg"] is not None]
    return {"force_mean_n": float(np.mean(force)) if force else None,
            "force_sd_n": float(np.std(force)) if len(force) > 1 else None,
            "normal_p95_deg": float(np.percentile(normal, 95)) if normal else None}
