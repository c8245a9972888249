"""The control host's calibration file: one JSON file per rig, versioned, bound to the rig's devices.

Layout (``calibration_version`` 1, docs/calibration.md)::

    {"calibration_version": 1, "id": "…", "date": "2026-12-18T00:15:00Z", "rig_id": "rig0",
     "devices": {"drive_serials": {"psi": …, "r": …, "theta": …, "z": …}, "netft_serial": "FT…"},
     "sections": {"gravity": {…}}}

Each routine owns one section; writing a section keeps the others, gives the file a new ``id`` and
``date``, and the scan summary names the pair. The file is bound to the devices it was measured
with: a file whose ``devices`` differ from what the drives (0x1018) and the Net F/T (``cfgcalsn``)
say now is another rig's, and is refused, never used. So is a file that is not JSON, has another
version or a malformed section. A file that does not exist means "uncalibrated".
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from control_host.rig_io import RigIdentity
from shared_schema import messages as m
from shared_schema.atomic import write_json_atomic
from shared_schema.config import read_json_object
from shared_schema.errors import ConfigError

log = logging.getLogger(__name__)

CALIBRATION_VERSION = 1
KNOWN_SECTIONS = frozenset(r.value for r in m.CalibrationRoutine if r is not m.CalibrationRoutine.ALL)


class CalibrationFileError(ConfigError):
    """A calibration file that must not be used: unreadable, malformed, another version or another rig's."""


@dataclass(frozen=True)
class CalibrationFile:
    """A calibration file as read and checked against the rig (``sections`` by routine name)."""

    path: Path
    ref: m.CalibrationRef
    rig_id: str
    devices: RigIdentity
    sections: Mapping[str, Mapping[str, Any]]

    def section(self, name: str) -> Mapping[str, Any] | None:
        """The section a routine wrote (None: that routine has not been run on this rig)."""
        return self.sections.get(name)


def _identity_from_json(obj: object, where: str) -> RigIdentity:
    if not isinstance(obj, dict):
        raise CalibrationFileError(f"{where}: 'devices' must be an object")
    serials, netft = obj.get("drive_serials"), obj.get("netft_serial")
    if not (isinstance(serials, dict) and all(isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool)
                                              for k, v in serials.items())):
        raise CalibrationFileError(f"{where}: 'devices.drive_serials' must map joint names to integers")
    if not isinstance(netft, str):
        raise CalibrationFileError(f"{where}: 'devices.netft_serial' must be a string")
    return RigIdentity(drive_serials=dict(serials), netft_serial=netft)


def parse_calibration(path: Path, data: Mapping[str, Any]) -> CalibrationFile:
    """Check the layout of a calibration file's content; CalibrationFileError naming what is wrong."""
    where = f"calibration file {path}"
    version = data.get("calibration_version")
    if version != CALIBRATION_VERSION:
        raise CalibrationFileError(f"{where}: calibration_version {version!r} is not {CALIBRATION_VERSION} "
                                   "(not a sarcoscan calibration file, or another version's)")
    cal_id, date, rig_id = data.get("id"), data.get("date"), data.get("rig_id")
    if not (isinstance(cal_id, str) and cal_id and isinstance(date, str) and date and isinstance(rig_id, str)):
        raise CalibrationFileError(f"{where}: 'id', 'date' and 'rig_id' must be non-empty strings")
    sections = data.get("sections")
    if not isinstance(sections, dict) or not all(isinstance(v, dict) for v in sections.values()):
        raise CalibrationFileError(f"{where}: 'sections' must map routine names to objects")
    unknown = sorted(set(sections) - KNOWN_SECTIONS)
    if unknown:
        raise CalibrationFileError(f"{where}: unknown sections {unknown} (known: {sorted(KNOWN_SECTIONS)})")
    return CalibrationFile(path=path, ref=m.CalibrationRef(id=cal_id, date=date), rig_id=rig_id,
                           devices=_identity_from_json(data.get("devices"), where), sections=sections)


def load_calibration(path: str | Path, rig: RigIdentity, rig_id: str) -> CalibrationFile | None:
    """The rig's calibration file, checked: None when ``path`` does not exist (uncalibrated);
    CalibrationFileError when it cannot be read, is malformed, or was made on other devices or
    for another rig id."""
    p = Path(path)
    if not p.exists():
        return None
    try:
        data = read_json_object(p, "calibration file")
    except ConfigError as exc:
        raise CalibrationFileError(str(exc)) from exc
    cal = parse_calibration(p, data)
    if cal.rig_id != rig_id:
        raise CalibrationFileError(f"calibration file {p} is rig {cal.rig_id!r}'s, not this rig's ({rig_id!r})")
    diffs = rig.differences(cal.devices)
    if diffs:
        raise CalibrationFileError(f"calibration file {p} was measured on other devices ({'; '.join(diffs)}): "
                                   "another rig's, or a device was replaced — recalibrate")
    return cal


def _set_aside(path: Path, why: str) -> None:
    """Keep a refused file beside the new one (nothing lost): ``<name>.refused-<UTC>.json``."""
    aside = path.with_name(f"{path.stem}.refused-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}{path.suffix}")
    path.replace(aside)
    log.warning("calibration file %s set aside as %s: %s", path, aside, why)


def store_section(path: str | Path, rig: RigIdentity, rig_id: str, name: str,
                  section: Mapping[str, Any]) -> CalibrationFile:
    """Write routine ``name``'s ``section`` into the rig's calibration file (:func:`store_sections`)."""
    return store_sections(path, rig, rig_id, {name: section})


def store_sections(path: str | Path, rig: RigIdentity, rig_id: str,
                   new: Mapping[str, Mapping[str, Any]]) -> CalibrationFile:
    """Write the routines' sections ``new`` (name → section) into the rig's calibration file, atomically
    and together, with a new id and date; the other sections of a valid file for this rig are kept. A
    file this rig must not use (another rig's, malformed) is set aside first, not overwritten. Returns
    the file as written."""
    unknown = sorted(set(new) - KNOWN_SECTIONS)
    if unknown or not new:
        raise ValueError(f"unknown calibration sections {unknown}" if unknown else "no section to store")
    p = Path(path)
    sections: dict[str, Mapping[str, Any]] = {}
    try:
        old = load_calibration(p, rig, rig_id)
    except CalibrationFileError as exc:
        _set_aside(p, str(exc))
        old = None
    if old is not None:
        sections.update(old.sections)
    sections.update({name: dict(section) for name, section in new.items()})
    now = time.gmtime()   # one instant for the date and the id
    date = time.strftime("%Y-%m-%dT%H:%M:%SZ", now)
    cal_id = f"{time.strftime('%Y%m%dT%H%M%SZ', now)}-{uuid.uuid4().hex[:8]}"
    write_json_atomic(p, {"calibration_version": CALIBRATION_VERSION, "id": cal_id, "date": date, "rig_id": rig_id,
                          "devices": rig.to_json(), "sections": sections})
    return CalibrationFile(path=p, ref=m.CalibrationRef(id=cal_id, date=date), rig_id=rig_id, devices=rig,
                           sections=sections)
