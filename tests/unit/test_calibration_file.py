"""The calibration file: versioned, bound to the rig's device identities, never used when it is another rig's."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from control_host.calibration_file import (
    CALIBRATION_VERSION,
    CalibrationFileError,
    load_calibration,
    store_section,
)
from control_host.rig_io import RigIdentity

RIG = RigIdentity(drive_serials={"z": 0x1001, "theta": 0x1002, "r": 0x1003, "psi": 0x1004}, netft_serial="FT10001")
GRAVITY = {"probe_mass_kg": 0.155, "bias_n": 0.12}


def test_a_missing_file_is_uncalibrated_and_a_stored_section_reads_back_with_its_id_and_date(tmp_path: Path) -> None:
    path = tmp_path / "calibration-rig0.json"
    assert load_calibration(path, RIG, "rig0") is None
    first = store_section(path, RIG, "rig0", "gravity", GRAVITY)
    data = json.loads(path.read_text(encoding="utf-8"))
    assert data["calibration_version"] == CALIBRATION_VERSION and data["rig_id"] == "rig0"
    assert data["devices"] == {"drive_serials": {"psi": 0x1004, "r": 0x1003, "theta": 0x1002, "z": 0x1001},
                               "netft_serial": "FT10001"}
    loaded = load_calibration(path, RIG, "rig0")
    assert loaded is not None and loaded.ref == first.ref and loaded.section("gravity") == GRAVITY
    assert first.ref.date.endswith("Z") and first.ref.id
    second = store_section(path, RIG, "rig0", "gravity", {**GRAVITY, "probe_mass_kg": 0.16})
    assert second.ref.id != first.ref.id    # every write is a new calibration
    again = load_calibration(path, RIG, "rig0")
    assert again is not None and again.section("gravity") == {**GRAVITY, "probe_mass_kg": 0.16}


@pytest.mark.parametrize("other", [
    RigIdentity(drive_serials={**RIG.drive_serials, "theta": 0x2002}, netft_serial="FT10001"),
    RigIdentity(drive_serials=dict(RIG.drive_serials), netft_serial="FT99999"),
])
def test_a_file_measured_on_other_devices_is_refused_and_set_aside_when_replaced(tmp_path: Path,
                                                                               other: RigIdentity) -> None:
    path = tmp_path / "calibration-rig0.json"
    store_section(path, other, "rig0", "gravity", GRAVITY)
    with pytest.raises(CalibrationFileError, match="other devices") as exc:
        load_calibration(path, RIG, "rig0")
    assert ("theta drive serial" in str(exc.value)) or ("Net F/T serial" in str(exc.value))
    # a calibration on this rig replaces it; the refused one is kept beside it, not overwritten
    new = store_section(path, RIG, "rig0", "gravity", GRAVITY)
    aside = sorted(tmp_path.glob("calibration-rig0.refused-*.json"))
    assert len(aside) == 1 and json.loads(aside[0].read_text(encoding="utf-8"))["devices"] == other.to_json()
    loaded = load_calibration(path, RIG, "rig0")
    assert loaded is not None and loaded.ref == new.ref


def test_a_file_for_another_rig_id_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "cal.json"
    store_section(path, RIG, "rig1", "gravity", GRAVITY)
    with pytest.raises(CalibrationFileError, match="rig 'rig1'"):
        load_calibration(path, RIG, "rig0")


@pytest.mark.parametrize(("text", "match"), [
    ("{not json", "not JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"gravity": {"probe_mass_kg": 0.15}}', "calibration_version None"),      # no version: not this format
    (json.dumps({"calibration_version": 99}), "calibration_version 99"),
    (json.dumps({"calibration_version": 1, "id": "x", "date": "d", "rig_id": "rig0", "devices": RIG.to_json(),
                 "sections": {"flux_capacitor": {}}}), "unknown sections"),
    (json.dumps({"calibration_version": 1, "id": "x", "date": "d", "rig_id": "rig0",
                 "devices": {"drive_serials": {"z": "one"}, "netft_serial": "FT1"}, "sections": {}}),
     "drive_serials"),
    (json.dumps({"calibration_version": 1, "id": "", "date": "d", "rig_id": "rig0", "devices": RIG.to_json(),
                 "sections": {}}), "non-empty"),
])
def test_a_corrupt_or_foreign_file_is_refused_with_what_is_wrong(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "cal.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(CalibrationFileError, match=match):
        load_calibration(path, RIG, "rig0")
