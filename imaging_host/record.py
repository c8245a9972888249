"""The scan record on disk (docs/record.md): one folder per scan id, written by one producer.

``scans/<scan_id>/``: ``scan.json`` (the :class:`~shared_schema.messages.RecordHeader` with
status ``running`` at start, replaced atomically at the end by the header joined with the
:class:`~shared_schema.messages.ScanSummary`), ``frames/NNNNNN.png`` (lossless), ``frames.jsonl``
(one :class:`~shared_schema.messages.FrameLine` per frame), ``control.jsonl`` (one
:class:`~shared_schema.messages.ControlState` per control cycle), ``report.html``. Every object
is the JSON form of its message type (:func:`shared_schema.codec.to_json_object`), and is read
back through the same types: report, replay and reanalysis see typed lines.

Writes happen on a background thread fed by a queue, so a Zenoh callback never waits on disk;
the files are flushed at least every ``flush_interval_s`` (0.25 s), so a crash of the process
loses at most that much (the OS keeps what was flushed).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import re
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import numpy.typing as npt

from shared_schema import messages as m
from shared_schema.atomic import write_json_atomic
from shared_schema.codec import from_json_object, to_json_object
from shared_schema.errors import InputError, SchemaError

log = logging.getLogger(__name__)

_SCAN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,80}$")
_HEADER_FIELDS = frozenset(f.name for f in dataclasses.fields(m.RecordHeader))
_SUMMARY_FIELDS = frozenset(f.name for f in dataclasses.fields(m.ScanSummary))

L = TypeVar("L")


def frame_file(frame_seq: int) -> str:
    """The PNG of frame ``frame_seq``, relative to the record folder."""
    return f"frames/{frame_seq:06d}.png"


def scan_json_object(header: m.RecordHeader, summary: m.ScanSummary | None) -> dict[str, Any]:
    """scan.json's object: the header, joined (the summary's values winning) with the summary if any."""
    obj = to_json_object(header)
    if summary is not None:
        obj.update(to_json_object(summary))
    return obj


@dataclass
class _Frame:
    image: npt.NDArray[np.uint8]
    line: m.FrameLine


class ScanRecordWriter:
    """Writes one scan record; thread-safe ``add_*``; ``close`` drains, ``write_summary`` finishes scan.json."""

    def __init__(self, records_dir: str | Path, header: m.RecordHeader, flush_interval_s: float = 0.25) -> None:
        if not _SCAN_ID.match(header.scan_id):
            raise InputError(f"scan id {header.scan_id!r} is not a safe folder name")
        self.scan_id = header.scan_id
        self.header = header
        self.path = Path(records_dir) / header.scan_id
        (self.path / "frames").mkdir(parents=True, exist_ok=True)
        self._flush_interval_s = flush_interval_s
        self._queue: queue.Queue[_Frame | m.ControlState | None] = queue.Queue()
        self._closed = False
        self.n_frames = 0
        self.n_control = 0
        write_json_atomic(self.path / "scan.json", scan_json_object(header, None))
        self._frames_fh = open(self.path / "frames.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._control_fh = open(self.path / "control.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._thread = threading.Thread(target=self._run, name=f"record-{header.scan_id}", daemon=True)
        self._thread.start()

    def add_frame(self, image: npt.NDArray[np.uint8], line: m.FrameLine) -> None:
        """Queue one ultrasound frame: its PNG (``line.file``) and its frames.jsonl line."""
        if not self._closed:
            self._queue.put(_Frame(image, line))

    def add_control(self, state: m.ControlState) -> None:
        """Queue one control.jsonl line."""
        if not self._closed:
            self._queue.put(state)

    def close(self) -> Path:
        """Drain the queue and close the line files (scan.json stays as it is until ``write_summary``)."""
        if not self._closed:
            self._closed = True
            self._queue.put(None)
            self._thread.join(timeout=30.0)
        return self.path

    def write_summary(self, summary: m.ScanSummary) -> Path:
        """Replace scan.json, atomically, with the header joined with ``summary`` (callable again)."""
        write_json_atomic(self.path / "scan.json", scan_json_object(self.header, summary))
        return self.path / "scan.json"

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item: _Frame | m.ControlState | str | None = self._queue.get(timeout=self._flush_interval_s)
            except queue.Empty:
                item = "idle"
            if item is None:
                break
            if isinstance(item, _Frame):
                self._write_frame(item)
            elif isinstance(item, m.ControlState):
                self._control_fh.write(json.dumps(to_json_object(item), allow_nan=False) + "\n")
                self.n_control += 1
            now = time.monotonic()
            if now - last_flush >= self._flush_interval_s:
                self._flush()
                last_flush = now
        self._flush()
        self._frames_fh.close()
        self._control_fh.close()

    def _write_frame(self, frame: _Frame) -> None:
        ok, png = cv2.imencode(".png", frame.image)
        if not ok:
            log.error("PNG encoding failed for frame %d", frame.line.frame_seq)
            return
        with open(self.path / frame.line.file, "wb") as fh:
            fh.write(png.tobytes())
        self._frames_fh.write(json.dumps(to_json_object(frame.line), allow_nan=False) + "\n")
        self.n_frames += 1

    def _flush(self) -> None:
        self._frames_fh.flush()
        self._control_fh.flush()


@dataclass
class ScanRecord:
    """A record read back from disk (for report, replay and reanalysis).

    ``summary`` is None while the record is ``running`` (or was left so by a crash).
    """

    path: Path
    header: m.RecordHeader
    summary: m.ScanSummary | None
    frames: list[m.FrameLine] = field(default_factory=list)
    control: list[m.ControlState] = field(default_factory=list)
    truncated_lines: int = 0

    @property
    def status(self) -> m.RecordStatus:
        """complete, aborted, or running (not finished)."""
        return self.summary.status if self.summary is not None else self.header.status

    @property
    def scan_id(self) -> str:
        """The scan id."""
        return self.header.scan_id

    def frame_image(self, line: m.FrameLine) -> npt.NDArray[np.uint8]:
        """The PNG of one frames.jsonl line, as uint8 (rows axial)."""
        img = cv2.imread(str(self.path / line.file), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{self.path / line.file}: missing or unreadable PNG")
        return np.asarray(img, dtype=np.uint8)


def _read_jsonl(path: Path, cls: type[L]) -> tuple[list[L], int]:
    rows: list[L] = []
    bad = 0
    if not path.exists():
        return rows, 0
    with open(path, encoding="utf-8") as fh:
        for number, text in enumerate(fh, start=1):
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                bad += 1  # a crash can leave the last line half-written
                continue
            try:
                rows.append(from_json_object(cls, value, f"{path.name} line {number}"))
            except SchemaError as exc:  # whole JSON, wrong content: not a line this version wrote
                raise InputError(f"{path}: {exc}") from exc
    return rows, bad


def parse_scan_json(obj: Any, where: str) -> tuple[m.RecordHeader, m.ScanSummary | None]:
    """scan.json's object → its header and (once the scan ended) its summary; InputError if unreadable.

    A record without ``schema_version`` (written before the record was versioned) or with a
    newer version than this code is refused: docs/record.md, "Compatibility".
    """
    if not isinstance(obj, Mapping):
        raise InputError(f"{where} is not a JSON object")
    version = obj.get("schema_version")
    if version is None:
        raise InputError(f"{where} was written before the record schema was versioned (no schema_version); "
                         f"this sarcoscan reads record schema {m.RECORD_SCHEMA_VERSION}: re-record the scan")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= m.RECORD_SCHEMA_VERSION:
        raise InputError(f"{where} has record schema {version!r}; this sarcoscan reads schema 1 to "
                         f"{m.RECORD_SCHEMA_VERSION}: use a newer sarcoscan")
    unknown = sorted(set(obj) - _HEADER_FIELDS - _SUMMARY_FIELDS)
    if unknown:
        raise InputError(f"{where}: unknown field(s) {', '.join(unknown)} for record schema {version}")
    try:
        header = from_json_object(m.RecordHeader, {k: v for k, v in obj.items() if k in _HEADER_FIELDS}, where)
        summary = None
        if header.status is not m.RecordStatus.RUNNING:
            summary = from_json_object(m.ScanSummary, {k: v for k, v in obj.items() if k in _SUMMARY_FIELDS}, where)
    except SchemaError as exc:
        raise InputError(str(exc)) from exc
    return header, summary


def read_record(path: str | Path) -> ScanRecord:
    """Load a scan record folder; InputError with one clear line if it is not one this version reads."""
    folder = Path(path)
    scan_json = folder / "scan.json"
    if not folder.is_dir():
        raise InputError(f"{folder} is not a scan record folder")
    try:
        obj = json.loads(scan_json.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{folder} has no scan.json: not a scan record") from None  # the message says it all
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{scan_json} cannot be read: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"{scan_json} is corrupt: {exc.msg}") from exc
    header, summary = parse_scan_json(obj, str(scan_json))
    frames, bad_f = _read_jsonl(folder / "frames.jsonl", m.FrameLine)
    control, bad_c = _read_jsonl(folder / "control.jsonl", m.ControlState)
    return ScanRecord(folder, header, summary, frames, control, bad_f + bad_c)


def amend_summary(record_dir: str | Path, changes: Mapping[str, Any]) -> m.ScanSummary:
    """Replace top-level summary fields of a finished record (JSON values, e.g. the demo's ``hosts``,
    ``files``, ``demo_timing_s``), checked against the types, atomically; returns the new summary."""
    folder = Path(record_dir)
    record = read_record(folder)
    if record.summary is None:
        raise InputError(f"{folder}: the scan has not ended; its summary cannot be amended")
    unknown = sorted(set(changes) - _SUMMARY_FIELDS)
    if unknown:
        raise InputError(f"unknown summary field(s) {', '.join(unknown)}")
    try:
        summary = from_json_object(m.ScanSummary, {**to_json_object(record.summary), **changes}, "summary")
    except SchemaError as exc:
        raise InputError(str(exc)) from exc
    write_json_atomic(folder / "scan.json", scan_json_object(record.header, summary))
    return summary
