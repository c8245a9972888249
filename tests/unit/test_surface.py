"""Depth frames → thigh surface points at a Z: geometry, band, envelope, outliers, order, errors.

The frames here are ray-cast in the test itself (an elliptic cylinder along Z, optionally on a
table, under the shipped pinhole camera), so every expected number follows from geometry.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pytest

from imaging_host.arcfit import ArcFitResult, fit_arcs
from imaging_host.camera.base import CameraModel, DepthImage, as_matrix4
from imaging_host.surface import SurfacePoints, back_project, band_points, extract_surface
from shared_schema.errors import ConfigError, FitError, InputError
from shared_schema.robot import load_robot
from sim_devices.emulators.astra import DepthNoise, render_clean, render_depth_mm
from sim_devices.world.phantom import Phantom, load_phantom, shipped_phantoms

MODEL = CameraModel.from_spec(load_robot().camera)
SIGMA_MM = 1.3  # Astra-class axial noise at ~0.42 m (docs/library-notes.md §5: 1.2 mm + 1.9·(z−0.4)² mm)


@dataclass(frozen=True)
class Prism:
    """An elliptic cylinder along robot Z (a thigh or phantom), mm."""

    cx_mm: float
    cy_mm: float
    semi_x_mm: float
    semi_y_mm: float
    z_center_mm: float = 100.0
    length_mm: float = 300.0


HAM = Prism(4.37, -25.65, 58.75, 58.75)             # the paper's ham-gelatin phantom (Table 3)
TABLE_Y_MM = HAM.cy_mm - HAM.semi_y_mm               # the table it rests on


def render(model: CameraModel, prism: Prism, *, table_y_mm: float | None = None, sigma_mm: float = 0.0,
           rng: np.random.Generator | None = None) -> npt.NDArray[np.uint16]:
    """Depth (uint16 mm along the optical axis) of ``prism`` (and a table Y = const) seen by ``model``."""
    rx, ry, rz = (r.astype(np.float64) for r in model.robot_rays())
    tx, ty, tz = model.position_mm
    ox, oy = tx - prism.cx_mm, ty - prism.cy_mm
    ax2, ay2 = prism.semi_x_mm ** 2, prism.semi_y_mm ** 2
    a = rx * rx / ax2 + ry * ry / ay2
    b = 2.0 * (ox * rx / ax2 + oy * ry / ay2)
    c = ox * ox / ax2 + oy * oy / ay2 - 1.0
    disc = b * b - 4.0 * a * c
    d = np.full(rx.shape, np.inf)
    hit = disc >= 0
    d[hit] = (-b[hit] - np.sqrt(disc[hit])) / (2.0 * a[hit])
    d[np.abs(tz + d * rz - prism.z_center_mm) > prism.length_mm / 2] = np.inf
    if table_y_mm is not None:
        with np.errstate(divide="ignore"):
            d_table = np.where(ry < 0, (table_y_mm - ty) / ry, np.inf)
        d = np.minimum(d, d_table)
    if sigma_mm > 0:
        assert rng is not None
        d = d + rng.normal(0.0, sigma_mm, d.shape)
    return np.where(np.isfinite(d) & (d > 0) & (d < 65535), np.round(d), 0).astype(np.uint16)


def frames_of(prism: Prism, n: int = 5, seed: int = 0, **kw: object) -> list[DepthImage]:
    rng = np.random.default_rng(seed)
    return [DepthImage(render(MODEL, prism, rng=rng, sigma_mm=SIGMA_MM, **kw), MODEL)  # type: ignore[arg-type]
            for _ in range(n)]


def fit_circle(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64]) -> tuple[float, float, float]:
    """Geometric least-squares circle (centre X, Y, radius; mm) — a reference, independent of arcfit."""
    from scipy.optimize import least_squares

    a = np.column_stack([x, y, np.ones_like(x)])
    sol = np.linalg.lstsq(a, -(x * x + y * y), rcond=None)[0]
    cx, cy = -sol[0] / 2, -sol[1] / 2
    start = [cx, cy, math.sqrt(cx * cx + cy * cy - sol[2])]
    res = least_squares(lambda p: np.hypot(x - p[0], y - p[1]) - p[2], start)
    return float(res.x[0]), float(res.x[1]), float(res.x[2])


def radial_error(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], p: Prism) -> npt.NDArray[np.float64]:
    return np.asarray(np.hypot(x - p.cx_mm, y - p.cy_mm) - p.semi_x_mm)


# --------------------------------------------------------------------------- back-projection


def test_back_projection_of_the_shipped_camera_matches_the_pinhole_by_hand() -> None:
    depth = np.zeros((MODEL.height_px, MODEL.width_px), np.uint16)
    pixels = [(0, 0, 400), (639, 479, 1000), (320, 100, 500), (17, 400, 350)]
    for u, v, d in pixels:
        depth[v, u] = d
    x, y, z = back_project(DepthImage(depth, MODEL))
    assert x.size == len(pixels)  # zeros are no data
    got = sorted(zip(x.tolist(), y.tolist(), z.tolist(), strict=True))
    # camera x = robot X, camera y = robot Z, optical axis = robot −Y from (0, 456, 0)
    want = sorted(((d * (u - MODEL.cx_px) / MODEL.fx_px, 456.0 - d, d * (v - MODEL.cy_px) / MODEL.fy_px)
                   for u, v, d in pixels))
    np.testing.assert_allclose(np.array(got), np.array(want), atol=1e-3)


def test_back_projection_follows_a_general_rigid_transform() -> None:
    ang = math.radians(7.0)
    turn = np.array([[math.cos(ang), -math.sin(ang), 0, 0], [math.sin(ang), math.cos(ang), 0, 0],
                     [0, 0, 1, 0], [0, 0, 0, 1]])
    shift = np.eye(4)
    shift[:3, 3] = [12.0, -3.0, 40.0]
    m = shift @ turn @ MODEL.matrix()
    model = CameraModel(width_px=8, height_px=6, fx_px=7.0, fy_px=6.5, cx_px=3.5, cy_px=2.5,
                        robot_from_camera=m.tolist())
    depth = (np.arange(48, dtype=np.uint16).reshape(6, 8) + 400).astype(np.uint16)
    x, y, z = back_project(DepthImage(depth, model))
    v, u = np.mgrid[0:6, 0:8]
    cam = np.stack([depth * (u - 3.5) / 7.0, depth * (v - 2.5) / 6.5, depth.astype(float), np.ones((6, 8))])
    robot = np.einsum("ij,jhw->ihw", m, cam)
    np.testing.assert_allclose(np.stack([x, y, z]), robot[:3].reshape(3, -1), atol=1e-3)


def test_camera_model_and_depth_image_refuse_what_they_cannot_be() -> None:
    with pytest.raises(ConfigError, match="rotation"):
        CameraModel(width_px=4, height_px=4, fx_px=1, fy_px=1, cx_px=1, cy_px=1,
                    robot_from_camera=(np.eye(4) * [2, 1, 1, 1]).tolist())
    with pytest.raises(ConfigError, match="focal"):
        CameraModel(width_px=4, height_px=4, fx_px=0, fy_px=1, cx_px=1, cy_px=1,
                    robot_from_camera=as_matrix4(np.eye(4), "test"))
    with pytest.raises(InputError, match="uint16"):
        DepthImage(np.zeros((480, 640), np.float32), MODEL)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="640x480"):
        DepthImage(np.zeros((48, 64), np.uint16), MODEL)


# --------------------------------------------------------------------------- band


def test_band_keeps_exactly_the_pixels_within_the_half_width_of_z() -> None:
    depth = np.full((MODEL.height_px, MODEL.width_px), 400, np.uint16)  # a flat plane at Y = 56
    x, y = band_points(DepthImage(depth, MODEL), 100.0, 2.0)
    rows = np.arange(MODEL.height_px)
    z_of_row = 400 * (rows - MODEL.cy_px) / MODEL.fy_px
    in_band = np.abs(z_of_row - 100.0) <= 2.0
    assert x.size == in_band.sum() * MODEL.width_px and x.size > 0
    np.testing.assert_allclose(y, 56.0)
    assert x.min() == pytest.approx(400 * (0 - MODEL.cx_px) / MODEL.fx_px, abs=1e-3)


# --------------------------------------------------------------------------- the whole extraction


@pytest.mark.timeout(60)
def test_points_lie_on_the_thigh_not_on_the_table_ordered_and_evenly_spaced() -> None:
    surf = extract_surface(frames_of(HAM, table_y_mm=TABLE_Y_MM), 105.4)
    x, y = surf.x_mm, surf.y_mm
    assert np.all(np.diff(x) > 0)                                   # ordered along the surface
    assert 30 <= surf.n_points <= 50                                # the paper had 29–32
    assert np.max(np.abs(radial_error(x, y, HAM))) < 1.0            # on the phantom, none on the table
    assert y.min() > TABLE_Y_MM + 10
    steps = np.hypot(np.diff(x), np.diff(y))
    assert np.median(steps) == pytest.approx(4.0, rel=0.15)         # one point per 4 mm of surface
    assert steps.max() < 2.5 * 4.0
    # it covers the visible dome well past ±60° from the top
    angles = np.degrees(np.arctan2(x - HAM.cx_mm, y - HAM.cy_mm))
    assert angles.min() < -60 and angles.max() > 60
    assert surf.pixels_not_thigh > 0 and surf.pixels_used > 0      # the table was in the band, and dropped
    assert surf.pixels_in_band == surf.pixels_used + surf.pixels_rejected


@pytest.mark.timeout(60)
def test_cylinder_points_give_the_true_circle_within_a_millimetre() -> None:
    surf = extract_surface(frames_of(HAM, table_y_mm=TABLE_Y_MM), 105.4)
    cx, cy, r = fit_circle(surf.x_mm, surf.y_mm)
    assert math.hypot(cx - HAM.cx_mm, cy - HAM.cy_mm) < 1.0
    assert abs(r - HAM.semi_x_mm) < 1.0


@pytest.mark.timeout(60)
def test_outliers_are_removed() -> None:
    rng = np.random.default_rng(5)
    frames = []
    for f in frames_of(HAM, table_y_mm=TABLE_Y_MM, seed=3):
        d = f.depth_mm.copy()
        spikes = rng.random(d.shape) < 0.02                          # 2 % of pixels 25–60 mm off
        d[spikes & (d > 0)] -= rng.integers(25, 60, size=int((spikes & (d > 0)).sum())).astype(np.uint16)
        frames.append(DepthImage(d, MODEL))
    surf = extract_surface(frames, 105.4)
    assert surf.pixels_outliers > 0
    assert np.max(np.abs(radial_error(surf.x_mm, surf.y_mm, HAM))) < 1.0


@pytest.mark.timeout(60)
def test_mixed_pixels_at_the_silhouette_are_not_taken_for_the_surface() -> None:
    # Real structured-light cameras report depths between the two surfaces at a depth edge.
    frames = []
    for f in frames_of(HAM, table_y_mm=TABLE_Y_MM, seed=4):
        d = f.depth_mm.astype(np.int32)
        left, right = d[:, :-1], d[:, 1:]
        edge = np.abs(left - right) > 30
        mixed = d.copy()
        mixed[:, :-1][edge] = (left[edge] + right[edge]) // 2     # the near side of each edge pixel pair
        frames.append(DepthImage(mixed.astype(np.uint16), MODEL))
    bx, by = band_points(frames[0], 105.4, 2.0)
    floating = (np.abs(radial_error(bx, by, HAM)) > 3) & (by > TABLE_Y_MM + 3)
    assert floating.sum() > 10                                         # they are there, in the band
    surf = extract_surface(frames, 105.4)
    assert np.max(np.abs(radial_error(surf.x_mm, surf.y_mm, HAM))) < 1.0
    cx, cy, r = fit_circle(surf.x_mm, surf.y_mm)
    assert math.hypot(cx - HAM.cx_mm, cy - HAM.cy_mm) < 1.0 and abs(r - HAM.semi_x_mm) < 1.0


@pytest.mark.timeout(60)
def test_median_over_frames_ignores_one_bad_frame() -> None:
    frames = frames_of(HAM, n=5, table_y_mm=TABLE_Y_MM)
    moved = Prism(HAM.cx_mm + 15.0, HAM.cy_mm + 8.0, HAM.semi_x_mm, HAM.semi_y_mm)
    frames[2] = frames_of(moved, n=1, seed=9, table_y_mm=TABLE_Y_MM)[0]  # the subject twitched once
    surf = extract_surface(frames, 105.4)
    assert np.max(np.abs(radial_error(surf.x_mm, surf.y_mm, HAM))) < 1.0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("shift_x_mm", [-110.0, 110.0])
def test_a_thigh_off_to_one_side_is_seen_past_its_equator_on_the_near_side(shift_x_mm: float) -> None:
    side = Prism(HAM.cx_mm + shift_x_mm, HAM.cy_mm, HAM.semi_x_mm, HAM.semi_y_mm)
    surf = extract_surface(frames_of(side, n=3, table_y_mm=TABLE_Y_MM), 105.4)
    assert np.all(np.diff(np.arctan2(surf.x_mm - side.cx_mm, surf.y_mm - side.cy_mm)) > 0)  # surface order
    assert np.max(np.abs(radial_error(surf.x_mm, surf.y_mm, side))) < 1.0
    near_side = -np.sign(shift_x_mm) * np.degrees(np.arctan2(surf.x_mm - side.cx_mm, surf.y_mm - side.cy_mm))
    assert near_side.max() > 85                                         # seen obliquely, down its near flank


@pytest.mark.timeout(60)
def test_without_a_table_and_with_a_single_frame() -> None:
    surf = extract_surface(frames_of(HAM, n=1), 105.4)
    assert surf.n_frames == 1 and surf.pixels_not_thigh == 0
    assert np.max(np.abs(radial_error(surf.x_mm, surf.y_mm, HAM))) < 1.5


@pytest.mark.timeout(60)
def test_an_ellipse_is_followed_too() -> None:
    pig = Prism(0.0, -40.0, 65.0, 50.0)
    surf = extract_surface(frames_of(pig, table_y_mm=pig.cy_mm - pig.semi_y_mm), 100.0)
    resid = ((surf.x_mm - pig.cx_mm) / pig.semi_x_mm) ** 2 + ((surf.y_mm - pig.cy_mm) / pig.semi_y_mm) ** 2 - 1
    assert np.max(np.abs(resid)) < 0.04  # ≈ 1 mm on a 50–65 mm ellipse
    assert np.all(np.diff(surf.x_mm) > 0)


@pytest.mark.timeout(60)
def test_the_thigh_is_the_largest_arch_not_a_small_object_beside_it() -> None:
    frames = frames_of(HAM, n=3, table_y_mm=TABLE_Y_MM)
    cup = Prism(95.0, TABLE_Y_MM + 10.0, 12.0, 10.0)                # a small bump on the table
    small = render(MODEL, cup)
    out = []
    for f in frames:
        d = f.depth_mm.copy()
        closer = (small > 0) & ((d == 0) | (small < d))
        d[closer] = small[closer]
        out.append(DepthImage(d, MODEL))
    surf = extract_surface(out, 105.4)
    assert surf.x_mm.max() < 70 and np.max(np.abs(radial_error(surf.x_mm, surf.y_mm, HAM))) < 1.0


# --------------------------------------------------------------------------- errors


def test_bad_arguments_are_input_errors() -> None:
    frames = frames_of(HAM, n=1)
    with pytest.raises(InputError, match="at least one"):
        extract_surface([], 100.0)
    with pytest.raises(InputError, match="finite"):
        extract_surface(frames, float("nan"))
    with pytest.raises(InputError, match="band"):
        extract_surface(frames, 100.0, band_mm=0.0)
    with pytest.raises(InputError, match="bin"):
        extract_surface(frames, 100.0, bin_mm=-1.0)


def test_z_outside_the_view_is_an_input_error_naming_the_range() -> None:
    with pytest.raises(InputError, match="outside the camera's view") as info:
        extract_surface(frames_of(HAM, n=1, table_y_mm=TABLE_Y_MM), 400.0)
    assert not isinstance(info.value, FitError)


def test_no_thigh_at_that_z_is_a_fit_error() -> None:
    short = Prism(HAM.cx_mm, HAM.cy_mm, HAM.semi_x_mm, HAM.semi_y_mm, z_center_mm=100.0, length_mm=100.0)
    frames = frames_of(short, n=2, table_y_mm=TABLE_Y_MM)
    with pytest.raises(FitError, match="no thigh seen at Z = -100 mm"):  # only the flat table there
        extract_surface(frames, -100.0)
    blank = [DepthImage(np.zeros((MODEL.height_px, MODEL.width_px), np.uint16), MODEL)]
    with pytest.raises(FitError, match="no data at all"):
        extract_surface(blank, 100.0)
    with pytest.raises(FitError, match="no depth data within"):      # in view, but nothing there
        extract_surface(frames_of(short, n=1), -100.0)


def test_too_few_points_is_a_fit_error() -> None:
    with pytest.raises(FitError, match="too few surface points"):
        extract_surface(frames_of(HAM, n=1), 105.4, bin_mm=40.0)


# --------------------------------------------------------------------------- acceptance: the rig's own frames
# The simulated rig's renderer (sim_devices.emulators.astra) ray-casts each shipped phantom with
# its table, axial noise σ_z(z) and grazing-angle dropouts; the fitted arc must find the truth.

ROBOT = load_robot()
N_RIG_FRAMES = 5


@functools.cache
def _rig_camera(name: str) -> DepthNoise:
    """The rig's camera model of one phantom: rendered once, fresh noise and dropouts per frame."""
    return DepthNoise(ROBOT, render_clean(ROBOT, load_phantom(name)))


def rig_frames(name: str, n: int, seed: int) -> list[DepthImage]:
    """``n`` frames of the shipped phantom ``name`` as the simulated rig's Astra renders them."""
    rng = np.random.default_rng(seed)
    return [DepthImage(_rig_camera(name).frame(rng), MODEL) for _ in range(n)]


@functools.cache
def rig_surface(name: str) -> tuple[Phantom, SurfacePoints]:
    phantom = load_phantom(name)
    return phantom, extract_surface(rig_frames(name, N_RIG_FRAMES, seed=2020), phantom.z_center_mm)


def test_the_rig_camera_helper_gives_what_the_renderer_gives() -> None:
    clean = render_depth_mm(ROBOT, load_phantom("ham_gelatin"), noise=False)
    np.testing.assert_array_equal(_rig_camera("ham_gelatin").clean_u16, clean)


def _shipped(shape: str) -> list[str]:
    return [n for n in shipped_phantoms() if load_phantom(n).shape == shape]


def distance_to_ellipse_mm(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64],
                           p: Phantom) -> npt.NDArray[np.float64]:
    """Distance (mm) of each point to the phantom's true cross-section (dense sampling, < 0.01 mm)."""
    t = np.linspace(-math.pi, math.pi, 40000)
    ex = p.center_x_mm + p.semi_x_mm * np.cos(t)
    ey = p.center_y_mm + p.semi_y_mm * np.sin(t)
    return np.asarray(np.min(np.hypot(x[:, None] - ex[None, :], y[:, None] - ey[None, :]), axis=1))


def arcs_vs_truth_mm(result: ArcFitResult, p: Phantom) -> npt.NDArray[np.float64]:
    """Distance (mm) from the fitted arcs (each over its own span) to the phantom's true surface."""
    out = []
    for arc in result.arcs:
        ang = np.radians(np.linspace(arc.from_deg, arc.to_deg, 200))
        out.append(distance_to_ellipse_mm(arc.center_x_mm + arc.radius_mm * np.cos(ang),
                                          arc.center_y_mm + arc.radius_mm * np.sin(ang), p))
    return np.concatenate(out)


def test_the_shipped_phantoms_include_a_cylinder() -> None:
    assert "ham_gelatin" in _shipped("cylinder")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", _shipped("cylinder"))
def test_rig_frames_of_a_cylinder_phantom_give_its_centre_and_radius_within_1mm(name: str) -> None:
    phantom, surf = rig_surface(name)
    arc = fit_arcs(surf.points_mm(), arcs=1).arcs[0]
    centre_err = math.hypot(arc.center_x_mm - phantom.center_x_mm, arc.center_y_mm - phantom.center_y_mm)
    radius_err = arc.radius_mm - phantom.semi_x_mm
    print(f"\n{name}: {surf.n_points} points, centre error {centre_err:.3f} mm, radius error {radius_err:+.3f} mm")
    assert centre_err < 1.0
    assert abs(radius_err) < 1.0
    assert 29 <= surf.n_points <= 50


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", _shipped("ellipse"))
def test_rig_frames_of_an_ellipse_phantom_follow_its_surface_with_1_and_auto_arcs(name: str) -> None:
    phantom, surf = rig_surface(name)
    on_surface = distance_to_ellipse_mm(surf.x_mm, surf.y_mm, phantom)
    assert on_surface.max() < 1.0                                   # the points lie on the true surface
    errors = {}
    for arcs in (1, "auto"):
        result = fit_arcs(surf.points_mm(), arcs=arcs)  # type: ignore[arg-type]
        dist = arcs_vs_truth_mm(result, phantom)
        errors[arcs] = dist
        print(f"\n{name} arcs={arcs}: {len(result.arcs)} arc(s), Eq.1 total {result.total_error_mm:.2f} mm, "
              f"Eq.2 average {result.average_error_mm:.3f} mm, arc-to-true-surface max {dist.max():.2f} mm "
              f"rms {np.sqrt(np.mean(dist ** 2)):.2f} mm")
    assert errors["auto"].max() < 1.0                               # piecewise arcs follow the ellipse
    assert np.sqrt(np.mean(errors["auto"] ** 2)) <= np.sqrt(np.mean(errors[1] ** 2)) + 0.05


@pytest.mark.timeout(180)
def test_depth_noise_does_not_shrink_the_fitted_circle_on_rig_frames() -> None:
    # Depth noise moves points along their rays; binned by the noisy point, the grazing flanks
    # were pulled inwards (radius −0.22 mm on average before binning by ray). Fixed seeds: deterministic.
    phantom = load_phantom("ham_gelatin")
    radius_err, centre_y_err = [], []
    for trial in range(6):
        frames = rig_frames("ham_gelatin", N_RIG_FRAMES, seed=700 + trial)
        arc = fit_arcs(extract_surface(frames, phantom.z_center_mm).points_mm(), arcs=1).arcs[0]
        radius_err.append(arc.radius_mm - phantom.semi_x_mm)
        centre_y_err.append(arc.center_y_mm - phantom.center_y_mm)
    print(f"\nradius error mean {np.mean(radius_err):+.3f} mm, centre Y error mean {np.mean(centre_y_err):+.3f} mm")
    assert abs(float(np.mean(radius_err))) < 0.12
    assert abs(float(np.mean(centre_y_err))) < 0.12
