"""Automatic muscle thickness against the known layer depths of rendered frames."""

from __future__ import annotations

import dataclasses
import math
from types import MappingProxyType

import numpy as np
import pytest

from imaging_host.thickness import Reject, ThicknessParams, measure_thickness
from shared_schema.errors import InputError
from sim_devices.emulators.bmode import BmodeParams, layered_profiles, render_bmode
from sim_devices.emulators.bmode import no_contact_profiles as no_contact
from sim_devices.world.interfaces import Segment, Tissue
from tests.unit.test_bmode import APERTURE_MM, DEPTH_MM, N_SAMPLES

DZ_MM = DEPTH_MM / N_SAMPLES
DX_MM = APERTURE_MM / 126
SKIN_MM = 1.5


@dataclasses.dataclass(frozen=True)
class Case:
    fat_mm: float
    muscle_mm: float
    radius_mm: float
    tilt_deg: float
    gel_mm: float


def random_cases(n: int, seed: int) -> list[Case]:
    """Thicknesses 15–40 mm, fat 3–15 mm, thigh radii 50–90 mm (bone radius ≥ 10 mm), tilt ±6°, gel 0–1 mm."""
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        fat, muscle = rng.uniform(3.0, 15.0), rng.uniform(15.0, 40.0)
        radius = max(rng.uniform(50.0, 90.0), SKIN_MM + fat + muscle + rng.uniform(10.0, 30.0))
        cases.append(Case(fat, muscle, radius, rng.uniform(-6.0, 6.0), rng.uniform(0.0, 1.0)))
    return cases


def render_case(case: Case, rng: np.random.Generator, params: BmodeParams | None = None) -> np.ndarray:
    profiles = layered_profiles(fat_mm=case.fat_mm, muscle_mm=case.muscle_mm, radius_mm=case.radius_mm,
                                tilt_deg=case.tilt_deg, gel_mm=case.gel_mm)
    return render_bmode(profiles, depth_mm=DEPTH_MM, n_samples=N_SAMPLES, rng=rng,
                        params=params or BmodeParams())


def _accuracy(cases: list[Case], seed: int, params: BmodeParams | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    rng = np.random.default_rng(seed)
    errors, sup_errors, rejected = [], [], 0
    for case in cases:
        est = measure_thickness(render_case(case, rng, params), DZ_MM, DX_MM)
        if not est.accepted:
            rejected += 1
            continue
        assert est.thickness_mm is not None and est.superficial_depth_mm is not None
        assert 0.0 <= est.confidence <= 1.0
        errors.append(est.thickness_mm - case.muscle_mm)
        sup_errors.append(est.superficial_depth_mm - (case.gel_mm + SKIN_MM + case.fat_mm))
    return np.array(errors), np.array(sup_errors), rejected


@pytest.mark.timeout(120)
def test_accuracy_over_many_random_frames() -> None:
    cases = random_cases(200, seed=11)
    errors, sup_errors, rejected = _accuracy(cases, seed=12)
    assert rejected <= 0.1 * len(cases)
    assert len(errors) + rejected == len(cases)
    assert abs(float(errors.mean())) <= 0.3
    assert float(errors.std()) <= 0.5
    assert abs(float(sup_errors.mean())) <= 0.3
    assert float(np.percentile(np.abs(errors), 95)) <= 1.0


@pytest.mark.timeout(120)
def test_accuracy_in_a_poor_image() -> None:
    """Less gain, coarse fibre clutter in the muscle and patchy fascia echoes: still within bounds."""
    base = BmodeParams()
    acoustics = dict(base.acoustics)
    acoustics[Tissue.MUSCLE] = dataclasses.replace(acoustics[Tissue.MUSCLE], fibre_gain=3.5)
    poor = dataclasses.replace(base, gain_db=-12.0, boundary_ripple=0.5, acoustics=MappingProxyType(acoustics))
    cases = random_cases(80, seed=21)
    errors, _, rejected = _accuracy(cases, seed=22, params=poor)
    assert rejected <= 0.1 * len(cases)
    assert len(errors) + rejected == len(cases)
    assert abs(float(errors.mean())) <= 0.3
    assert float(errors.std()) <= 0.5


def test_flat_layers_measure_the_truth_at_two_resolutions() -> None:
    for n_samples, depth_mm in ((512, 60.0), (1024, 50.0)):
        img = render_bmode(layered_profiles(fat_mm=9.0, muscle_mm=27.0), depth_mm=depth_mm, n_samples=n_samples,
                           rng=np.random.default_rng(3))
        est = measure_thickness(img, depth_mm / n_samples, DX_MM)
        assert est.accepted, est.reason
        assert est.thickness_mm == pytest.approx(27.0, abs=0.3)
        assert est.superficial_depth_mm == pytest.approx(SKIN_MM + 9.0, abs=0.3)
        assert est.deep_depth_mm == pytest.approx(SKIN_MM + 9.0 + 27.0, abs=0.3)
        assert est.reason == ""


def test_curved_layers_are_measured_under_the_centre_line() -> None:
    """A small thigh (bone radius ~12 mm): the deep boundary curves ~4 mm across the field, the centre counts."""
    case = Case(fat_mm=5.0, muscle_mm=30.0, radius_mm=48.5, tilt_deg=0.0, gel_mm=0.0)
    est = measure_thickness(render_case(case, np.random.default_rng(4)), DZ_MM, DX_MM)
    assert est.accepted, est.reason
    assert est.thickness_mm == pytest.approx(30.0, abs=0.3)


def test_no_contact_frames_are_rejected() -> None:
    rng = np.random.default_rng(5)
    for _ in range(10):
        est = measure_thickness(render_bmode(no_contact(), depth_mm=DEPTH_MM, n_samples=N_SAMPLES, rng=rng),
                                DZ_MM, DX_MM)
        assert not est.accepted
        assert est.reason == Reject.NO_CONTACT
        assert est.thickness_mm is None
        assert est.confidence == 0.0


def test_centre_out_of_contact_is_rejected() -> None:
    profiles = list(layered_profiles(fat_mm=6.0, muscle_mm=25.0))
    for j in range(30, 97):
        profiles[j] = (Segment(Tissue.AIR, 0.0, math.inf),)
    img = render_bmode(tuple(profiles), depth_mm=DEPTH_MM, n_samples=N_SAMPLES, rng=np.random.default_rng(6))
    est = measure_thickness(img, DZ_MM, DX_MM)
    assert not est.accepted and est.reason == Reject.NO_CONTACT


def test_edge_lines_out_of_contact_still_measure() -> None:
    profiles = list(layered_profiles(fat_mm=6.0, muscle_mm=25.0))
    for j in (*range(0, 12), *range(115, 127)):
        profiles[j] = (Segment(Tissue.AIR, 0.0, math.inf),)
    img = render_bmode(tuple(profiles), depth_mm=DEPTH_MM, n_samples=N_SAMPLES, rng=np.random.default_rng(7))
    est = measure_thickness(img, DZ_MM, DX_MM)
    assert est.accepted, est.reason
    assert est.thickness_mm == pytest.approx(25.0, abs=0.3)


def test_muscle_deeper_than_the_image_has_no_deep_boundary() -> None:
    img = render_bmode(layered_profiles(fat_mm=6.0, muscle_mm=80.0), depth_mm=DEPTH_MM, n_samples=N_SAMPLES,
                       rng=np.random.default_rng(8))
    est = measure_thickness(img, DZ_MM, DX_MM)
    assert not est.accepted
    assert est.reason == Reject.NO_BOUNDARIES


def test_speckle_without_boundaries_is_rejected() -> None:
    profiles = ((Segment(Tissue.MUSCLE, 0.0, math.inf),),) * 127
    img = render_bmode(profiles, depth_mm=DEPTH_MM, n_samples=N_SAMPLES, rng=np.random.default_rng(9))
    est = measure_thickness(img, DZ_MM, DX_MM)
    assert not est.accepted
    assert est.reason in (Reject.NO_BOUNDARIES, Reject.TRACKING_FAILED, Reject.LOW_CONFIDENCE)


def test_implausibly_thin_muscle_is_rejected() -> None:
    img = render_bmode(layered_profiles(fat_mm=8.0, muscle_mm=2.5), depth_mm=DEPTH_MM, n_samples=N_SAMPLES,
                       rng=np.random.default_rng(10))
    est = measure_thickness(img, DZ_MM, DX_MM)
    assert not est.accepted


def test_params_bound_the_thickness() -> None:
    img = render_bmode(layered_profiles(fat_mm=5.0, muscle_mm=35.0), depth_mm=DEPTH_MM, n_samples=N_SAMPLES,
                       rng=np.random.default_rng(12))
    assert measure_thickness(img, DZ_MM, DX_MM).accepted
    est = measure_thickness(img, DZ_MM, DX_MM, params=ThicknessParams(max_thickness_mm=30.0))
    assert not est.accepted  # the true pair is out of bounds and no other pair is plausible


@pytest.mark.parametrize("bad", [np.zeros((512, 127), np.float32), np.zeros((512,), np.uint8),
                                 np.zeros((4, 127), np.uint8)])
def test_bad_images_raise_input_error(bad: np.ndarray) -> None:
    with pytest.raises(InputError):
        measure_thickness(bad, DZ_MM, DX_MM)


@pytest.mark.parametrize(("dz", "dx"), [(0.0, DX_MM), (DZ_MM, -1.0), (math.nan, DX_MM)])
def test_bad_spacings_raise_input_error(dz: float, dx: float) -> None:
    with pytest.raises(InputError):
        measure_thickness(np.zeros((512, 127), np.uint8), dz, dx)


@pytest.mark.parametrize("fat_mm", [1.0, 1.8, 2.5])
def test_thin_compressed_fat_under_a_bright_skin_line(fat_mm: float) -> None:
    """Fat squeezed to 1–2.5 mm: the fat trough is narrow and the window above the fascia reaches the skin."""
    rng = np.random.default_rng(13)
    errors = []
    for _ in range(8):
        img = render_bmode(layered_profiles(fat_mm=fat_mm, muscle_mm=24.0, skin_mm=1.2, radius_mm=60.0),
                           depth_mm=DEPTH_MM, n_samples=N_SAMPLES, rng=rng)
        est = measure_thickness(img, DZ_MM, DX_MM)
        if est.accepted:
            assert est.thickness_mm is not None
            errors.append(est.thickness_mm - 24.0)
    assert len(errors) >= 7
    assert max(abs(e) for e in errors) <= 0.3
