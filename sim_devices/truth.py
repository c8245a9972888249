"""The truth log: one JSON line per world step, written off the world thread (docs/cli.md, ``rig``).

Fields: ``t_s`` (Unix epoch s, the clock of ``stamp_ns``), ``z_mm``, ``theta_deg``, ``r_mm``,
``psi_deg`` (true roll, after the cable), ``contact``, ``force_n`` (true normal force),
``indentation_mm``, ``contact_x_mm``, ``contact_y_mm`` (the undeformed skin point under the probe
centre), ``normal_error_deg``, ``muscle_thickness_mm`` (along the centre scan line, compressed),
``faults``. Values with no meaning out of contact are ``null``, never NaN.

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
from pathlib import Path
from typing import Any, TextIO

from shared_schema.errors import ConfigError
from sim_devices.world.interfaces import WorldSnapshot

log = logging.getLogger(__name__)

FLUSH_PERIOD_S = 0.25
"""Longest time a written line waits in the file buffer (s): a reader following the log sees each
step within half a second, and a crash loses at most that much."""

TRUTH_FIELDS: tuple[str, ...] = (
    "t_s", "z_mm", "theta_deg", "r_mm", "psi_deg", "contact", "force_n", "indentation_mm",
    "contact_x_mm", "contact_y_mm", "normal_error_deg", "muscle_thickness_mm", "faults",
)


def _finite_or_none(value: float | None) -> float | None:
    return value if value is not None and math.isfinite(value) else None


def truth_record(snap: WorldSnapshot) -> dict[str, Any]:
    """The truth-log object of one snapshot (JSON-ready: no NaN, no tuples)."""
    record: dict[str, Any] = {}
    for name in TRUTH_FIELDS:
        value = getattr(snap, name)
        if name == "faults":
            record[name] = list(value)
        elif isinstance(value, bool):
            record[name] = value
        else:
            record[name] = _finite_or_none(value)
    return record


class TruthLog:
    """Appends truth records to a JSONL file from a background thread."""

    def __init__(self, path: str | Path, flush_period_s: float = FLUSH_PERIOD_S) -> None:
        self.path = Path(path)
        self.flush_period_s = flush_period_s
        self._queue: queue.SimpleQueue[WorldSnapshot | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._fh: TextIO | None = None
        self.lines_written = 0
        self.write_errors = 0

    def start(self) -> None:
        """Open (truncate) the file and start the writer thread."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("w", encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot write truth log {self.path}: {exc.strerror}") from exc
        self._thread = threading.Thread(target=self._run, name="truth-log", daemon=True)
        self._thread.start()

    def push(self, snap: WorldSnapshot) -> None:
        """Queue one snapshot (never blocks: safe from the world thread)."""
        self._queue.put(snap)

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
                    fh.write(json.dumps(truth_record(item), allow_nan=False) + "\n")
                    self.lines_written += 1
                except OSError as exc:  # a full disk must not stop the world: log, keep draining
                    self.write_errors += 1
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
