"""The scan record on disk (DESIGN §7): one folder per scan id.

``scans/<scan_id>/``: ``scan.json`` (written at start with status ``running``, replaced
atomically at the end with ``complete`` or ``aborted``), ``frames/NNNNNN.png`` (lossless),
``frames.jsonl`` (one line per frame), ``control.jsonl`` (ControlState), ``report.html``.

Writes happen on a background thread fed by a queue, so a Zenoh callback never waits on disk;
the files are flushed at least every ``flush_interval_s`` (0.25 s), so a crash of the process
loses at most that much (the OS keeps what was flushed).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import tempfile
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from shared_schema.errors import InputError

log = logging.getLogger(__name__)

_SCAN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,80}$")
STATUS_RUNNING = "running"
STATUS_COMPLETE = "complete"
STATUS_ABORTED = "aborted"


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` so that readers see the old or the new file, never half."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=2, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass
class _Frame:
    seq: int
    image: npt.NDArray[np.uint8]
    line: dict[str, Any]


class ScanRecordWriter:
    """Writes one scan record; thread-safe ``add_*``; ``close`` finishes it."""

    def __init__(self, records_dir: str | Path, scan_id: str, header: Mapping[str, Any],
                 flush_interval_s: float = 0.25) -> None:
        if not _SCAN_ID.match(scan_id):
            raise InputError(f"scan id {scan_id!r} is not a safe folder name")
        self.scan_id = scan_id
        self.path = Path(records_dir) / scan_id
        (self.path / "frames").mkdir(parents=True, exist_ok=True)
        self._header = dict(header)
        self._flush_interval_s = flush_interval_s
        self._queue: queue.Queue[_Frame | tuple[str, dict[str, Any]] | None] = queue.Queue()
        self._closed = False
        self.n_frames = 0
        self.n_control = 0
        write_json_atomic(self.path / "scan.json",
                          {**self._header, "scan_id": scan_id, "status": STATUS_RUNNING, "reason": ""})
        self._frames_fh = open(self.path / "frames.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._control_fh = open(self.path / "control.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._thread = threading.Thread(target=self._run, name=f"record-{scan_id}", daemon=True)
        self._thread.start()

    def add_frame(self, seq: int, image: npt.NDArray[np.uint8], line: Mapping[str, Any]) -> None:
        """Queue one ultrasound frame (PNG) and its frames.jsonl line (must hold JSON values)."""
        if not self._closed:
            self._queue.put(_Frame(seq, image, {"seq": seq, **line}))

    def add_control(self, line: Mapping[str, Any]) -> None:
        """Queue one control.jsonl line."""
        if not self._closed:
            self._queue.put(("control", dict(line)))

    def close(self, status: str, reason: str, summary: Mapping[str, Any]) -> Path:
        """Drain the queue, close the files and replace scan.json with the final summary."""
        if self._closed:
            return self.path
        self._closed = True
        self._queue.put(None)
        self._thread.join(timeout=30.0)
        final = {**self._header, **summary, "scan_id": self.scan_id, "status": status, "reason": reason}
        write_json_atomic(self.path / "scan.json", final)
        return self.path

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=self._flush_interval_s)
            except queue.Empty:
                item = ("idle", {})
            if item is None:
                break
            if isinstance(item, _Frame):
                self._write_frame(item)
            elif item[0] == "control":
                self._control_fh.write(json.dumps(item[1], allow_nan=False) + "\n")
                self.n_control += 1
            now = time.monotonic()
            if now - last_flush >= self._flush_interval_s:
                self._flush()
                last_flush = now
        self._flush()
        self._frames_fh.close()
        self._control_fh.close()

    def _write_frame(self, frame: _Frame) -> None:
        name = f"frames/{frame.seq:06d}.png"
        ok, png = cv2.imencode(".png", frame.image)
        if not ok:
            log.error("PNG encoding failed for frame %d", frame.seq)
            return
        with open(self.path / name, "wb") as fh:
            fh.write(png.tobytes())
        self._frames_fh.write(json.dumps({**frame.line, "file": name}, allow_nan=False) + "\n")
        self.n_frames += 1

    def _flush(self) -> None:
        self._frames_fh.flush()
        self._control_fh.flush()


@dataclass
class ScanRecord:
    """A record read back from disk (for report and replay)."""

    path: Path
    summary: dict[str, Any]
    frames: list[dict[str, Any]] = field(default_factory=list)
    control: list[dict[str, Any]] = field(default_factory=list)
    truncated_lines: int = 0

    @property
    def status(self) -> str:
        return str(self.summary.get("status", "unknown"))

    def frame_image(self, line: Mapping[str, Any]) -> npt.NDArray[np.uint8]:
        """The PNG of one frames.jsonl line, as uint8 (rows axial)."""
        img = cv2.imread(str(self.path / str(line["file"])), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{self.path / str(line['file'])}: missing or unreadable PNG")
        return np.asarray(img, dtype=np.uint8)


def _read_jsonl(path: Path) -> tuple[list[dict[str, Any]], int]:
    rows: list[dict[str, Any]] = []
    bad = 0
    if not path.exists():
        return rows, 0
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                value = json.loads(line)
            except json.JSONDecodeError:
                bad += 1  # a crash can leave the last line half-written
                continue
            if isinstance(value, dict):
                rows.append(value)
    return rows, bad


def read_record(path: str | Path) -> ScanRecord:
    """Load a scan record folder; InputError with one clear line if it is not one."""
    folder = Path(path)
    scan_json = folder / "scan.json"
    if not folder.is_dir():
        raise InputError(f"{folder} is not a scan record folder")
    try:
        summary = json.loads(scan_json.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{folder} has no scan.json: not a scan record") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{scan_json} is corrupt: {exc.msg}") from None
    if not isinstance(summary, dict):
        raise InputError(f"{scan_json} is not a JSON object")
    frames, bad_f = _read_jsonl(folder / "frames.jsonl")
    control, bad_c = _read_jsonl(folder / "control.jsonl")
    return ScanRecord(folder, summary, frames, control, bad_f + bad_c)


def iter_records(records_dir: str | Path) -> Iterator[Path]:
    """Scan record folders under ``records_dir``, oldest first."""
    root = Path(records_dir)
    if not root.is_dir():
        return iter(())
    return iter(sorted((p for p in root.iterdir() if (p / "scan.json").exists()), key=lambda p: p.stat().st_mtime))
