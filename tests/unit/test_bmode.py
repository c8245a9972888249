"""The B-mode renderer: geometry exact in mm, tissue contrasts as a sonographer expects them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_devices.emulators.bmode import (
    DEFAULT_N_LINES,
    BmodeParams,
    axial_spacing_mm,
    lateral_spacing_mm,
    layered_profiles,
    render_bmode,
)
from sim_devices.emulators.bmode import no_contact_profiles as no_contact
from sim_devices.world.interfaces import BeamProfile, Segment, Tissue

DEPTH_MM = 60.0
N_SAMPLES = 512
APERTURE_MM = 38.0
DZ_MM = DEPTH_MM / N_SAMPLES


def _render(profiles: tuple[BeamProfile, ...], seed: int = 0, **kw: object) -> np.ndarray:
    return render_bmode(profiles, depth_mm=DEPTH_MM, n_samples=N_SAMPLES, rng=np.random.default_rng(seed), **kw)  # type: ignore[arg-type]


def _rows(a_mm: float, b_mm: float) -> slice:
    return slice(round(a_mm / DZ_MM), round(b_mm / DZ_MM))


def test_shape_dtype_and_spacing() -> None:
    img = _render(layered_profiles(fat_mm=8.0, muscle_mm=25.0))
    assert img.shape == (N_SAMPLES, DEFAULT_N_LINES)
    assert img.dtype == np.uint8
    assert axial_spacing_mm(DEPTH_MM, N_SAMPLES) == pytest.approx(60.0 / 512)
    assert lateral_spacing_mm(APERTURE_MM, DEFAULT_N_LINES) == pytest.approx(38.0 / 126)


def test_no_contact_is_a_dark_noise_floor() -> None:
    img = _render(no_contact())
    assert float(img.mean()) < 25.0
    assert int(np.percentile(img, 99)) < 60
    assert img.std() > 0.0  # noise, not a constant


def test_layer_contrasts() -> None:
    fat, muscle = 10.0, 25.0
    img = _render(layered_profiles(fat_mm=fat, muscle_mm=muscle)).astype(float)
    fascia, bone = 1.5 + fat, 1.5 + fat + muscle
    fat_level = img[_rows(3.0, fascia - 1.0)].mean()
    muscle_level = img[_rows(fascia + 1.0, bone - 1.0)].mean()
    shadow_level = img[_rows(bone + 2.0, DEPTH_MM)].mean()
    fascia_line = img[_rows(fascia - 0.2, fascia + 0.2)].mean()
    cortex_line = img[_rows(bone - 0.2, bone + 0.2)].mean()
    skin_level = img[_rows(0.0, 1.5)].mean()
    assert fat_level < muscle_level - 10           # fat hypoechoic
    assert fascia_line > muscle_level + 60         # bright superficial aponeurosis
    assert cortex_line > fascia_line               # bone cortex the brightest
    assert cortex_line > 200
    assert shadow_level < 0.5 * muscle_level       # acoustic shadow below bone
    assert skin_level > fat_level + 30             # bright skin line


@pytest.mark.parametrize("n_samples", [384, 512, 1024])
def test_boundary_echoes_peak_at_the_true_depth(n_samples: int) -> None:
    """Flat layers: the laterally averaged peak of each interface echo is within one sample of the truth."""
    fat, muscle = 7.3, 21.7
    dz = DEPTH_MM / n_samples
    img = render_bmode(layered_profiles(fat_mm=fat, muscle_mm=muscle), depth_mm=DEPTH_MM, n_samples=n_samples,
                       rng=np.random.default_rng(5))
    profile = img.astype(float).mean(axis=1)
    for truth_mm in (1.5 + fat, 1.5 + fat + muscle):
        lo, hi = round((truth_mm - 1.0) / dz), round((truth_mm + 1.0) / dz)
        peak_mm = (lo + int(np.argmax(profile[lo:hi]))) * dz
        assert abs(peak_mm - truth_mm) <= max(dz, 0.12)


def test_uncoupled_lines_stay_dark_and_coupled_ones_show_tissue() -> None:
    profiles = list(layered_profiles(fat_mm=6.0, muscle_mm=20.0))
    for j in range(20):
        profiles[j] = (Segment(Tissue.AIR, 0.0, math.inf),)
    img = _render(tuple(profiles)).astype(float)
    assert img[:, 2:15].mean() < 25.0
    assert img[:, 40:90].mean() > 50.0


def test_tgc_compensates_depth_attenuation() -> None:
    profiles = layered_profiles(fat_mm=3.0, muscle_mm=52.0)
    shallow, deep = _rows(5.0, 9.0), _rows(45.0, 53.0)
    with_tgc = _render(profiles).astype(float)
    no_tgc = _render(profiles, params=BmodeParams(tgc_db_cm_mhz=0.0)).astype(float)
    drop_no_tgc = no_tgc[shallow].mean() - no_tgc[deep].mean()
    drop_tgc = with_tgc[shallow].mean() - with_tgc[deep].mean()
    assert drop_no_tgc > 40.0                 # attenuation is there …
    assert abs(drop_tgc) < 0.6 * drop_no_tgc  # … and TGC gives most of it back


def test_speckle_varies_with_the_generator_and_repeats_with_the_seed() -> None:
    profiles = layered_profiles(fat_mm=8.0, muscle_mm=25.0)
    a, b, c = _render(profiles, seed=1), _render(profiles, seed=1), _render(profiles, seed=2)
    assert np.array_equal(a, b)
    muscle = _rows(12.0, 30.0)
    corr = np.corrcoef(a[muscle].ravel().astype(float), c[muscle].ravel().astype(float))[0, 1]
    assert corr < 0.5


def test_gel_standoff_is_anechoic() -> None:
    img = _render(layered_profiles(fat_mm=6.0, muscle_mm=20.0, gel_mm=3.0)).astype(float)
    assert img[_rows(0.3, 2.5)].mean() < 30.0


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        render_bmode((), depth_mm=DEPTH_MM, n_samples=N_SAMPLES, rng=np.random.default_rng(0))
    with pytest.raises(ValueError):
        render_bmode(no_contact(), depth_mm=0.0, n_samples=N_SAMPLES, rng=np.random.default_rng(0))


def test_oblique_incidence_weakens_boundary_echoes_not_speckle() -> None:
    profiles = layered_profiles(fat_mm=8.0, muscle_mm=25.0)
    fascia = _rows(1.5 + 8.0 - 0.2, 1.5 + 8.0 + 0.2)
    muscle = _rows(12.0, 30.0)
    normal = _render(profiles, seed=3).astype(float)
    oblique = _render(profiles, seed=3, incidence_deg=20.0).astype(float)
    assert oblique[fascia].mean() < normal[fascia].mean() - 30.0
    assert oblique[muscle].mean() == pytest.approx(normal[muscle].mean(), abs=3.0)
