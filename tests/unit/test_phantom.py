"""Phantom files, validation and geometry (sim_devices/world/phantom.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared_schema.errors import ConfigError
from sim_devices.world.interfaces import Tissue
from sim_devices.world.phantom import Level, Phantom, Shape, load_phantom, phantom_from_mapping, shipped_phantoms

HAM = {
    "name": "t", "shape": "cylinder", "center_x_mm": 4.37, "center_y_mm": -25.65, "radius_mm": 58.75,
    "length_mm": 210.0, "z_center_mm": 105.0, "stiffness_n_per_mm": 0.676, "fat_mm": 5.0, "muscle_mm": 26.0,
}


def test_shipped_phantoms_load_and_the_default_is_the_papers_ham() -> None:
    assert set(shipped_phantoms()) >= {"ham_gelatin", "pig_doll", "thigh_healthy", "thigh_sarcopenic"}
    for name in shipped_phantoms():
        assert load_phantom(name).name == name
    ham = load_phantom()
    assert ham.name == "ham_gelatin" and ham.shape is Shape.CYLINDER
    assert (ham.center_x_mm, ham.center_y_mm, ham.radius_mm) == (4.37, -25.65, 58.75)  # Table 3
    assert ham.stiffness_n_per_mm == 0.676 and ham.muscle_mm == 26.0
    assert ham.covers_z(105.4) and not ham.covers_z(215.0)
    doll = load_phantom("pig_doll")
    assert doll.shape is Shape.ELLIPSE and doll.length_mm == 500.0
    assert 125.0 <= doll.semi_x_mm + doll.semi_y_mm <= 135.0  # ≈ 130 mm diameter
    healthy, sarco = load_phantom("thigh_healthy"), load_phantom("thigh_sarcopenic")
    assert sarco.muscle_mm < healthy.muscle_mm
    for p in (healthy, sarco):
        assert 0.269 <= p.stiffness_n_per_mm <= 0.902  # Table 2's range


def test_load_from_path_and_bad_files(tmp_path: Path) -> None:
    good = tmp_path / "p.toml"
    good.write_text('name = "p"\nshape = "ellipse"\ncenter_x_mm = 0\ncenter_y_mm = -30\nsemi_x_mm = 70\n'
                    'semi_y_mm = 60\nlength_mm = 200\nz_center_mm = 100\nstiffness_n_per_mm = 0.5\n'
                    'fat_mm = 5\nmuscle_mm = 20\n', encoding="utf-8")
    p = load_phantom(good)
    assert p.skin_mm == 1.5 and p.semi_x_mm == 70.0 and p.source == str(good)
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_phantom(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_phantom(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="no phantom 'nosuch'"):
        load_phantom("nosuch")


@pytest.mark.parametrize(("change", "message"), [
    ({"shape": "cube"}, "shape must be"),
    ({"radius_mm": None}, "cylinder takes radius_mm"),
    ({"semi_x_mm": 50.0}, "cylinder takes radius_mm"),
    ({"stiffnes_n_per_mm": 1.0}, "unknown key"),
    ({"fat_mm": None}, "missing fat_mm"),
    ({"fat_mm": -1.0}, "fat_mm must be >= 0"),
    ({"muscle_mm": 60.0}, "leaves no bone"),
    ({"stiffness_n_per_mm": 0.0}, "stiffness_n_per_mm must be > 0"),
    ({"radius_mm": "big"}, "radius_mm must be a number"),
    ({"length_mm": math.inf}, "length_mm must be a finite number"),
    ({"table_y_mm": 0.0}, "cuts through the phantom"),
])
def test_validation_names_what_is_wrong(change: dict[str, object], message: str) -> None:
    table = {k: v for k, v in {**HAM, **change}.items() if v is not None}
    with pytest.raises(ConfigError, match=message):
        phantom_from_mapping(table, "test.toml")


def test_layers_and_tissue_at_depth() -> None:
    p = phantom_from_mapping(HAM)
    assert [p.level_depth_mm(lv) for lv in Level] == [0.0, 1.5, 6.5, 32.5]
    assert p.tissue_at_depth(-0.1) is Tissue.AIR
    assert p.tissue_at_depth(1.0) is Tissue.SKIN
    assert p.tissue_at_depth(3.0) is Tissue.FAT
    assert p.tissue_at_depth(20.0) is Tissue.MUSCLE
    assert p.tissue_at_depth(40.0) is Tissue.BONE
    assert p.floor_y_mm == pytest.approx(-25.65 - 58.75)


def test_cylinder_distance_and_normal_are_exact() -> None:
    p = phantom_from_mapping(HAM)
    assert p.signed_distance_mm(4.37, -25.65 + 70.0) == pytest.approx(11.25)
    assert p.signed_distance_mm(4.37 + 50.0, -25.65) == pytest.approx(-8.75)
    assert p.normal_at(4.37, 100.0) == pytest.approx((0.0, 1.0))


ELLIPSE = Phantom(name="e", shape=Shape.ELLIPSE, center_x_mm=-5.0, center_y_mm=-40.0, semi_x_mm=80.0,
                  semi_y_mm=60.0, length_mm=300.0, z_center_mm=100.0, stiffness_n_per_mm=0.5,
                  fat_mm=5.0, muscle_mm=20.0)


@settings(max_examples=200, deadline=None)
@given(st.floats(-150.0, 150.0), st.floats(-150.0, 100.0))
def test_ellipse_closest_point_is_on_the_surface_along_the_normal(x: float, y: float) -> None:
    sx, sy = ELLIPSE.closest_surface_point_mm(x, y)
    u, v = (sx - ELLIPSE.center_x_mm) / ELLIPSE.semi_x_mm, (sy - ELLIPSE.center_y_mm) / ELLIPSE.semi_y_mm
    assert u * u + v * v == pytest.approx(1.0, abs=1e-9)
    d = ELLIPSE.signed_distance_mm(x, y)
    assert abs(d) == pytest.approx(math.hypot(x - sx, y - sy), abs=1e-9)
    assert (d < 0) == ELLIPSE.inside(x, y) or abs(d) < 1e-9
    if abs(d) > 1e-6:  # the offset (x, y) − S is along the normal at S
        nx, ny = ELLIPSE.normal_at(x, y)
        assert math.hypot(nx, ny) == pytest.approx(1.0)
        assert (x - sx) * ny - (y - sy) * nx == pytest.approx(0.0, abs=1e-6)
        assert math.copysign(1.0, (x - sx) * nx + (y - sy) * ny) == math.copysign(1.0, d)
    # no sampled surface point is closer than the one found
    t = np.linspace(0, 2 * math.pi, 2000)
    ex = ELLIPSE.center_x_mm + ELLIPSE.semi_x_mm * np.cos(t)
    ey = ELLIPSE.center_y_mm + ELLIPSE.semi_y_mm * np.sin(t)
    assert float(np.min(np.hypot(ex - x, ey - y))) >= abs(d) - 1e-6


def test_line_roots_hit_each_boundary() -> None:
    ox, oy = np.array([0.0, 30.0, 200.0]), np.array([100.0, 100.0, 100.0])
    dx, dy = np.zeros(3), -np.ones(3)
    for level in Level:
        t_in, t_out = ELLIPSE.line_roots_mm(ox, oy, dx, dy, level)
        a, b = ELLIPSE.level_semi_axes_mm(level)
        for t in (t_in[:2], t_out[:2]):
            x, y = ox[:2] + t * dx[:2], oy[:2] + t * dy[:2]
            assert np.allclose(((x + 5.0) / a) ** 2 + ((y + 40.0) / b) ** 2, 1.0)
        assert math.isnan(t_in[2]) and math.isnan(t_out[2])  # x = 200 misses
    t_in, _ = ELLIPSE.line_roots_mm(-5.0, 100.0, 0.0, -1.0, Level.MUSCLE)  # through the vertex
    assert float(t_in[0]) == pytest.approx(100.0 - (20.0 - 1.5 - 5.0))  # top y = 20, 6.5 mm down
