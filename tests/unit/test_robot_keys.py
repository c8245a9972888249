"""The robot description and the key builder."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared_schema.errors import ConfigError
from shared_schema.keys import Keys, replay_rig_id
from shared_schema.robot import JOINT_NAMES, load_robot


def test_shipped_robot_matches_the_paper() -> None:
    robot = load_robot()
    assert set(robot.joints) == set(JOINT_NAMES)
    z, theta, r, psi = (robot.joint(n) for n in JOINT_NAMES)
    assert z.max - z.min == pytest.approx(190.0)        # 190 mm linear stroke
    assert (theta.min, theta.max) == (20.0, 160.0)      # ±70° about the vertical
    assert r.max - r.min == pytest.approx(40.0)         # 40 mm radial stroke
    assert (psi.min, psi.max) == (-30.0, 30.0)          # ±30° roll
    assert [j.resolution for j in (z, theta, r, psi)] == [0.1, 0.1, 0.1, 0.9]
    assert robot.arch_radius_mm == 77.5
    assert robot.camera.position_mm == (0.0, 456.0, 0.0)
    assert len({j.node_id for j in robot.joints.values()}) == 4


def test_counts_round_trip_within_one_increment() -> None:
    for spec in load_robot().joints.values():
        for value in (spec.min, spec.home, spec.max, (spec.min + spec.max) / 3):
            assert abs(spec.from_counts(spec.to_counts(value)) - value) <= 0.5 / spec.counts_per_unit + 1e-12
        assert spec.counts_per_unit * spec.resolution > 10, "encoder must resolve the control resolution"


def test_camera_intrinsics_from_fov() -> None:
    cam = load_robot().camera
    assert cam.fx_px == pytest.approx(554.26, abs=0.01)   # 320 / tan(30°)
    assert cam.fy_px == pytest.approx(520.6, abs=0.1)     # 240 / tan(24.75°)
    t = cam.robot_from_camera()
    assert [row[2] for row in t[:3]] == [0.0, -1.0, 0.0]  # optical axis looks down −Y


def test_bad_robot_files_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_robot(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = = not toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_robot(bad)
    partial = tmp_path / "partial.toml"
    partial.write_text("[geometry]\narch_radius_mm = 1\n")
    with pytest.raises(ConfigError, match="missing"):
        load_robot(partial)


def test_keys_are_built_in_one_place() -> None:
    k = Keys("rig7")
    assert k.scan == "sarco/rig7/control/scan"
    assert k.alive("imaging") == "sarco/rig7/alive/imaging"
    assert k.sim_fault == "sim/rig7/fault"
    assert replay_rig_id("rig7") == "rig7-replay" and replay_rig_id("rig7-replay") == "rig7-replay"
    for bad in ("", "a/b", "a*", "x" * 65, "sp ace"):
        with pytest.raises(ConfigError):
            Keys(bad)


def test_calibrated_intrinsics_override_the_fov_and_unknown_keys_are_refused(tmp_path: Path) -> None:
    from importlib import resources

    text = resources.files("shared_schema").joinpath("robot.toml").read_text(encoding="utf-8")
    calibrated = tmp_path / "rig.toml"
    calibrated.write_text(text.replace("max_range_mm = 1000.0", "max_range_mm = 1000.0\ncalibrated_fx_px = 570.5\n"
                                       "calibrated_cx_px = 321.25"))
    cam = load_robot(calibrated).camera
    assert (cam.fx_px, cam.cx_px) == (570.5, 321.25)
    assert cam.fy_px == pytest.approx(520.6, abs=0.1)       # still from the FOV
    typo = tmp_path / "typo.toml"
    typo.write_text(text.replace("max_range_mm = 1000.0", "max_range_mm = 1000.0\ncalibrated_fx = 570.5"))
    with pytest.raises(ConfigError, match="unknown key"):
        load_robot(typo)


@pytest.mark.parametrize(("old", "new", "message"), [
    ("node_id = 3\n", "node_id = 300\n", "joints.r.node_id must be >= 1 and <= 127, got 300"),
    ("gear_ratio = 4.4\n", 'gear_ratio = "4.4"\n', "joints.r.gear_ratio must be a number, got '4.4'"),
    ("probe_mass_kg = 0.15 ", "probe_mas_kg = 0.15 ", "unknown key(s) geometry.probe_mas_kg"),
    ("width_px = 640\n", "width_px = 640.0\n", "camera.width_px must be an integer, got 640.0"),
    ("rate_hz = 100\n", "rate_hz = 0\n", "ahrs.rate_hz must be > 0, got 0"),
    ('name = "sarcoscan-rig"\n', 'name = "sarcoscan-rig"\nversion = 2\n', "unknown key(s) version"),
    ("[joints.psi]", "[joints.phi]", "unknown key(s) joints.phi"),
    ("home = 60.0 ", "home = 70.0 ", "joints.r.home 70.0 outside [20.0, 60.0]"),
])
def test_robot_file_errors_name_the_file_and_key(tmp_path: Path, old: str, new: str, message: str) -> None:
    from importlib import resources

    text = resources.files("shared_schema").joinpath("robot.toml").read_text(encoding="utf-8")
    assert old in text
    path = tmp_path / "rig.toml"
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_robot(path)
    assert str(info.value).startswith(f"{path}: {message}")
