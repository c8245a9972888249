"""A cheap B-mode renderer for layered tissue (PROTOCOLS §7): beam profiles in, 8-bit image out.

The image model is a ray/convolution model per scan line:

    envelope = T(z) · A_tissue(z) · speckle · (1 + texture) + Σ_interfaces T(z_b) · R_b · δ(z − z_b)

blurred by a Gaussian point-spread function, amplified by a time-gain compensation (TGC) that
gives back most of the nominal soft-tissue attenuation, plus an electronic noise floor, then
log-compressed to 8 bits over a fixed dynamic range. ``T`` is the two-way transmission (depth
attenuation per tissue and losses at interfaces; ``AIR`` and bone stop the beam → acoustic shadow).

Geometry is exact and shared with the thickness measurement: row ``i`` samples the depth
``i · depth_mm / n_samples`` below the probe face, column ``j`` is scan line ``j`` of
``len(profiles)`` lines spread over ``aperture_mm`` (lateral spacing ``aperture_mm / (lines − 1)``).
Interfaces are placed with sub-sample precision, so the peak of each boundary echo is at the
true interface depth.

Speed: all random textures (speckle, muscle fibre streaks, fat septa, noise) are precomputed once
per geometry at twice the frame size and cropped at a random offset per frame; a frame is a
handful of vectorised numpy passes (≈ 2–4 ms at 512 × 127).
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Final

import numpy as np
import numpy.typing as npt

from sim_devices.world.interfaces import BeamProfile, Segment, Tissue

DEFAULT_N_SAMPLES: Final = 512     # axial samples per line (the SDK scan-converts to a chosen size)
DEFAULT_N_LINES: Final = 127       # Interson array SDK NBOFLINES
DEFAULT_APERTURE_MM: Final = 38.0  # Interson array SDK: lateral spacing 38 / (lines − 1)
DEFAULT_DEPTH_MM: Final = 60.0

# Tissue ↔ small integer index for lookup tables; order is the table order below.
TISSUE_ORDER: Final = (Tissue.AIR, Tissue.GEL, Tissue.SKIN, Tissue.FAT, Tissue.MUSCLE, Tissue.BONE)
_TISSUE_INDEX: Final = MappingProxyType({t: i for i, t in enumerate(TISSUE_ORDER)})
_AIR: Final = 0
_TEXTURE_SEED: Final = 20201  # textures are fixed per geometry; per-frame variation comes from `rng`
_MIN_AMPLITUDE: Final = 1e-6  # below −120 dB: keeps log10 finite


@dataclass(frozen=True)
class TissueAcoustics:
    """How one tissue looks: mean backscatter (dB re full scale), attenuation, texture gains."""

    backscatter_db: float          # mean speckle level before TGC/attenuation (0 dB = white)
    attenuation_db_cm_mhz: float   # one-way attenuation coefficient
    fibre_gain: float = 0.0        # weight of laterally elongated streaks (muscle perimysium)
    septa_gain: float = 0.0        # weight of sparse bright dots/strands (fat septa)


def _default_acoustics() -> MappingProxyType[Tissue, TissueAcoustics]:
    return MappingProxyType({
        Tissue.AIR: TissueAcoustics(backscatter_db=-200.0, attenuation_db_cm_mhz=0.0),
        Tissue.GEL: TissueAcoustics(backscatter_db=-62.0, attenuation_db_cm_mhz=0.02),
        Tissue.SKIN: TissueAcoustics(backscatter_db=-15.0, attenuation_db_cm_mhz=0.8),
        Tissue.FAT: TissueAcoustics(backscatter_db=-41.0, attenuation_db_cm_mhz=0.6, septa_gain=6.0),
        Tissue.MUSCLE: TissueAcoustics(backscatter_db=-31.0, attenuation_db_cm_mhz=0.9, fibre_gain=2.0),
        # Bone: bright cortex material but ~20 dB/cm/MHz, so the beam dies within a fraction of a mm.
        Tissue.BONE: TissueAcoustics(backscatter_db=-10.0, attenuation_db_cm_mhz=20.0),
    })


def _default_interfaces() -> MappingProxyType[tuple[Tissue, Tissue], tuple[float, float]]:
    # (upper, lower) → (specular echo peak dB re full scale, one-way transmission loss dB)
    return MappingProxyType({
        (Tissue.GEL, Tissue.SKIN): (-9.0, 0.5),
        (Tissue.SKIN, Tissue.FAT): (-16.0, 0.3),
        (Tissue.FAT, Tissue.MUSCLE): (-8.0, 0.8),      # superficial aponeurosis (fascia lata)
        (Tissue.MUSCLE, Tissue.BONE): (2.0, 8.0),      # periosteum / cortex: very bright (saturates)
        (Tissue.FAT, Tissue.BONE): (2.0, 8.0),
        (Tissue.SKIN, Tissue.MUSCLE): (-8.0, 0.8),
        (Tissue.MUSCLE, Tissue.FAT): (-9.0, 0.8),
        (Tissue.MUSCLE, Tissue.MUSCLE): (-12.0, 0.3),  # intermuscular septum (if a world emits one)
    })


@dataclass(frozen=True)
class BmodeParams:
    """Imaging settings of the simulated probe (frequency, PSF, TGC, dynamic range) and tissue table."""

    frequency_mhz: float = 7.5
    dynamic_range_db: float = 50.0          # log compression window: [−DR, 0] dB → [0, 255]
    gain_db: float = 0.0                    # overall receive gain
    noise_floor_db: float = -47.0           # mean electronic noise after TGC (what a no-contact frame shows)
    tgc_db_cm_mhz: float = 0.8              # TGC slope as a one-way attenuation it compensates (two-way applied)
    psf_axial_sigma_mm: float = 0.20        # Gaussian PSF of the boundary echoes and final blur
    psf_lateral_sigma_mm: float = 0.35
    speckle_axial_sigma_mm: float = 0.12    # resolution cell of the speckle pattern
    speckle_lateral_sigma_mm: float = 0.30
    fibre_length_mm: float = 2.5            # lateral extent (σ) of muscle fibre streaks
    fibre_density_per_mm2: float = 0.25
    septa_density_per_mm2: float = 0.05
    boundary_ripple: float = 0.25           # lateral brightness variation of boundary echoes (fraction)
    default_interface_db: float = -14.0     # echo of a tissue change missing from the table
    acoustics: MappingProxyType[Tissue, TissueAcoustics] = field(default_factory=_default_acoustics)
    interfaces: MappingProxyType[tuple[Tissue, Tissue], tuple[float, float]] = field(
        default_factory=_default_interfaces)

    def __hash__(self) -> int:  # MappingProxyType is unhashable; hash the scalar settings + items
        return hash((self.frequency_mhz, self.dynamic_range_db, self.gain_db, self.noise_floor_db,
                     self.tgc_db_cm_mhz, self.psf_axial_sigma_mm, self.psf_lateral_sigma_mm,
                     self.speckle_axial_sigma_mm, self.speckle_lateral_sigma_mm, self.fibre_length_mm,
                     self.fibre_density_per_mm2, self.septa_density_per_mm2, self.boundary_ripple,
                     self.default_interface_db, tuple(self.acoustics.items()),
                     tuple(self.interfaces.items())))


DEFAULT_PARAMS: Final = BmodeParams()


def axial_spacing_mm(depth_mm: float, n_samples: int) -> float:
    """Axial sample spacing (mm): row ``i`` is at depth ``i ·`` this."""
    return depth_mm / n_samples


def lateral_spacing_mm(aperture_mm: float, n_lines: int) -> float:
    """Lateral line spacing (mm) of ``n_lines`` lines across ``aperture_mm``."""
    return aperture_mm / (n_lines - 1) if n_lines > 1 else aperture_mm


def layered_profiles(*, fat_mm: float, muscle_mm: float, skin_mm: float = 1.5, gel_mm: float = 0.0,
                     radius_mm: float = math.inf, tilt_deg: float = 0.0, n_lines: int = DEFAULT_N_LINES,
                     aperture_mm: float = DEFAULT_APERTURE_MM) -> tuple[BeamProfile, ...]:
    """Beam profiles of a thigh-like cylinder (concentric skin, fat, muscle, bone) under a flat probe face (mm, deg).

    A stand-alone geometry with known truth, for calibration, benches and tests (the world computes its own
    profiles from the phantom). The face touches the skin at the centre line; beams are parallel;
    ``radius_mm`` = inf gives flat layers; ``tilt_deg`` tilts the layers against the face. Under the centre
    line the interfaces lie at gel, gel + skin, gel + skin + fat and gel + skin + fat + muscle mm.
    """
    out = []
    tilt = math.tan(math.radians(tilt_deg))
    insets = (0.0, skin_mm, skin_mm + fat_mm, skin_mm + fat_mm + muscle_mm)
    for j in range(n_lines):
        x = (j - (n_lines - 1) / 2.0) * lateral_spacing_mm(aperture_mm, n_lines)
        if math.isinf(radius_mm):
            d = [gel_mm + inset + x * tilt for inset in insets]
        else:
            d = [gel_mm + radius_mm - math.sqrt(max((radius_mm - inset) ** 2 - x * x, 0.0)) + x * tilt
                 for inset in insets]
        segs = [Segment(Tissue.GEL, 0.0, d[0])] if d[0] > 0.0 else []
        segs += [Segment(Tissue.SKIN, max(d[0], 0.0), d[1]), Segment(Tissue.FAT, d[1], d[2]),
                 Segment(Tissue.MUSCLE, d[2], d[3]), Segment(Tissue.BONE, d[3], math.inf)]
        out.append(tuple(segs))
    return tuple(out)


def no_contact_profiles(n_lines: int = DEFAULT_N_LINES) -> tuple[BeamProfile, ...]:
    """Every line in air (probe lifted off)."""
    return ((Segment(Tissue.AIR, 0.0, math.inf),),) * n_lines


@dataclass(frozen=True)
class _Textures:
    """Precomputed random fields, each (2·n_samples, 2·n_lines), cropped per frame."""

    speckle: npt.NDArray[np.float32]   # Rayleigh envelope, mean-square 1
    fibre: npt.NDArray[np.float32]     # ≥ 0, laterally elongated streaks
    septa: npt.NDArray[np.float32]     # ≥ 0, sparse dots/strands
    noise: npt.NDArray[np.float32]     # Rayleigh, mean 1
    ripple: npt.NDArray[np.float32]    # (16, 2·n_lines) smooth lateral modulation around 1
    psf_axial: npt.NDArray[np.float32]
    psf_lateral: npt.NDArray[np.float32]
    impulse_scale: float               # impulse weight that gives a blurred peak of 1


def _gaussian_kernel(sigma_px: float) -> npt.NDArray[np.float32]:
    sigma_px = max(sigma_px, 0.3)
    half = max(1, math.ceil(3.0 * sigma_px))
    x = np.arange(-half, half + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma_px) ** 2)
    out: npt.NDArray[np.float32] = (k / k.sum()).astype(np.float32)
    return out


def _fft_blur(field_: npt.NDArray[np.complex128] | npt.NDArray[np.float64], sigma_ax_px: float,
              sigma_lat_px: float) -> npt.NDArray[np.complex128]:
    """Circular Gaussian blur in the frequency domain (textures wrap, so crops never see an edge)."""
    ny, nx = field_.shape
    fy = np.fft.fftfreq(ny)[:, None]
    fx = np.fft.fftfreq(nx)[None, :]
    h = np.exp(-2.0 * (math.pi ** 2) * ((fy * sigma_ax_px) ** 2 + (fx * sigma_lat_px) ** 2))
    out: npt.NDArray[np.complex128] = np.fft.ifft2(np.fft.fft2(field_) * h)
    return out


@functools.lru_cache(maxsize=8)
def _textures(n_samples: int, n_lines: int, dz_mm: float, dx_mm: float, params: BmodeParams) -> _Textures:
    rng = np.random.default_rng(_TEXTURE_SEED)
    ny, nx = 2 * n_samples, 2 * n_lines
    # Fully developed speckle: complex Gaussian scatterers through the PSF → Rayleigh envelope.
    iq = rng.standard_normal((ny, nx)) + 1j * rng.standard_normal((ny, nx))
    env = np.abs(_fft_blur(iq, params.speckle_axial_sigma_mm / dz_mm, params.speckle_lateral_sigma_mm / dx_mm))
    speckle = env / np.sqrt(np.mean(env ** 2))
    # Muscle: sparse scatterers smeared laterally into short streaks (perimysium in a transverse view).
    area_mm2 = ny * dz_mm * nx * dx_mm
    fibre_pts = np.zeros((ny, nx))
    n_fibre = int(params.fibre_density_per_mm2 * area_mm2)
    fibre_pts[rng.integers(0, ny, n_fibre), rng.integers(0, nx, n_fibre)] = rng.uniform(0.5, 1.0, n_fibre)
    fibre = np.real(_fft_blur(fibre_pts, 0.08 / dz_mm, params.fibre_length_mm / dx_mm))
    fibre = np.clip(fibre / max(float(np.percentile(fibre, 99.0)), _MIN_AMPLITUDE), 0.0, 1.5)
    # Fat: fewer, rounder bright septa.
    septa_pts = np.zeros((ny, nx))
    n_septa = int(params.septa_density_per_mm2 * area_mm2)
    septa_pts[rng.integers(0, ny, n_septa), rng.integers(0, nx, n_septa)] = rng.uniform(0.3, 1.0, n_septa)
    septa = np.real(_fft_blur(septa_pts, 0.15 / dz_mm, 1.0 / dx_mm))
    septa = np.clip(septa / max(float(np.percentile(septa, 99.5)), _MIN_AMPLITUDE), 0.0, 1.5)
    noise = rng.rayleigh(scale=math.sqrt(2.0 / math.pi), size=(ny, nx))  # mean 1
    ripple_raw = np.real(_fft_blur(rng.standard_normal((16, nx)), 0.0, 1.5 / dx_mm))
    ripple_raw /= max(float(np.std(ripple_raw)), _MIN_AMPLITUDE)
    ripple = np.clip(1.0 + params.boundary_ripple * ripple_raw, 0.3, 2.0)
    sigma_ax_px = params.psf_axial_sigma_mm / dz_mm
    psf_axial = _gaussian_kernel(sigma_ax_px)
    def frozen(a: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
        out = a.astype(np.float32)
        out.setflags(write=False)
        return out

    return _Textures(speckle=frozen(speckle), fibre=frozen(fibre), septa=frozen(septa), noise=frozen(noise),
                     ripple=frozen(ripple), psf_axial=psf_axial,
                     psf_lateral=_gaussian_kernel(params.psf_lateral_sigma_mm / dx_mm),
                     impulse_scale=1.0 / float(psf_axial.max()))


def _convolve_axis(img: npt.NDArray[np.float32], kernel: npt.NDArray[np.float32], axis: int) -> npt.NDArray[np.float32]:
    """Same-size convolution along one axis with edge replication (a few shifted multiply-adds)."""
    half = len(kernel) // 2
    pad = [(0, 0), (0, 0)]
    pad[axis] = (half, half)
    padded = np.pad(img, pad, mode="edge")
    n = img.shape[axis]
    out = np.zeros_like(img)
    for k, w in enumerate(kernel):
        sl = padded[k:k + n, :] if axis == 0 else padded[:, k:k + n]
        out += w * sl
    return out


def _db_to_amp(db: npt.NDArray[np.float64] | list[float] | float) -> npt.NDArray[np.float64]:
    return np.power(10.0, np.asarray(db, dtype=np.float64) / 20.0)


def render_bmode(profiles: tuple[BeamProfile, ...] | list[BeamProfile], *, depth_mm: float = DEFAULT_DEPTH_MM,
                 n_samples: int = DEFAULT_N_SAMPLES, rng: np.random.Generator,
                 params: BmodeParams = DEFAULT_PARAMS,
                 aperture_mm: float = DEFAULT_APERTURE_MM) -> npt.NDArray[np.uint8]:
    """Render one 8-bit B-mode frame, shape ``(n_samples, len(profiles))``: rows axial (from the face), columns lines.

    ``profiles`` gives, per scan line, the tissue segments (mm below the face); ``depth_mm`` is the imaged
    depth, ``aperture_mm`` the lateral field of view (both mm). A line that starts in ``AIR`` is not coupled
    and shows only the noise floor. ``rng`` varies speckle and noise from frame to frame.
    """
    n_lines = len(profiles)
    if n_lines < 1 or n_samples < 8 or not (depth_mm > 0.0 and math.isfinite(depth_mm)):
        raise ValueError(f"need ≥ 1 line, ≥ 8 samples and a positive depth (got {n_lines}, {n_samples}, {depth_mm})")
    dz = axial_spacing_mm(depth_mm, n_samples)
    dx = lateral_spacing_mm(aperture_mm, n_lines)
    tex = _textures(n_samples, n_lines, dz, dx, params)
    tissue_idx, impulses = _tissue_map(profiles, n_samples, dz, params, tex, rng)

    acoustics = [params.acoustics[t] for t in TISSUE_ORDER]
    backscatter = _db_to_amp([a.backscatter_db for a in acoustics]).astype(np.float32)
    backscatter[_AIR] = 0.0
    # two-way attenuation per sample (dB) of each tissue, accumulated down the line
    att_db = np.array([2.0 * a.attenuation_db_cm_mhz * params.frequency_mhz * dz / 10.0 for a in acoustics],
                      dtype=np.float32)
    fibre_gain = np.array([a.fibre_gain for a in acoustics], dtype=np.float32)
    septa_gain = np.array([a.septa_gain for a in acoustics], dtype=np.float32)

    oy, ox = (int(v) for v in rng.integers(0, (n_samples, n_lines), size=2))
    fy, fx = (int(v) for v in rng.integers(0, (n_samples, n_lines), size=2))
    sy, sx = (int(v) for v in rng.integers(0, (n_samples, n_lines), size=2))
    ny_, nx_ = (int(v) for v in rng.integers(0, (n_samples, n_lines), size=2))
    speckle = tex.speckle[oy:oy + n_samples, ox:ox + n_lines]
    texture = (1.0 + fibre_gain[tissue_idx] * tex.fibre[fy:fy + n_samples, fx:fx + n_lines]
               + septa_gain[tissue_idx] * tex.septa[sy:sy + n_samples, sx:sx + n_lines])
    scatter = backscatter[tissue_idx] * speckle * texture

    # Depth attenuation (cumulative, evaluated at the sample above, so an interface echo sees the loss
    # down to it) and the interface losses folded into the same dB ramp.
    loss_db = np.cumsum(att_db[tissue_idx], axis=0) + impulses.loss_db
    z_cm = (np.arange(n_samples, dtype=np.float32) * dz / 10.0)[:, None]
    tgc_db = 2.0 * params.tgc_db_cm_mhz * params.frequency_mhz * z_cm + params.gain_db
    gain = np.power(np.float32(10.0), (tgc_db - loss_db) / np.float32(20.0))
    gain[tissue_idx == _AIR] = 0.0

    envelope = scatter * gain + impulses.echo * gain
    envelope = _convolve_axis(envelope, tex.psf_axial, axis=0)
    envelope = _convolve_axis(envelope, tex.psf_lateral, axis=1)
    envelope += np.float32(float(_db_to_amp(params.noise_floor_db))) * tex.noise[ny_:ny_ + n_samples, nx_:nx_ + n_lines]
    db = 20.0 * np.log10(np.maximum(envelope, _MIN_AMPLITUDE))
    scale = 255.0 / params.dynamic_range_db
    return np.clip((db + params.dynamic_range_db) * scale, 0.0, 255.0).astype(np.uint8)


@dataclass(frozen=True)
class _Impulses:
    echo: npt.NDArray[np.float32]     # specular echoes (sub-sample split deltas), before PSF
    loss_db: npt.NDArray[np.float32]  # cumulative interface transmission loss (two-way dB)


def _tissue_map(profiles: tuple[BeamProfile, ...] | list[BeamProfile], n_samples: int, dz: float,
                params: BmodeParams, tex: _Textures, rng: np.random.Generator,
                ) -> tuple[npt.NDArray[np.intp], _Impulses]:
    """Per-pixel tissue index, the interface echoes and their cumulative losses."""
    n_lines = len(profiles)
    tissue_idx = np.zeros((n_samples, n_lines), dtype=np.intp)
    echo = np.zeros((n_samples, n_lines), dtype=np.float32)
    loss = np.zeros((n_samples + 1, n_lines), dtype=np.float32)  # loss steps, accumulated below
    rows = np.arange(n_samples, dtype=np.float64) * dz
    ripple_row = int(rng.integers(0, tex.ripple.shape[0]))
    ripple_off = int(rng.integers(0, n_lines))
    ripple = tex.ripple[ripple_row, ripple_off:ripple_off + n_lines]
    depth_mm = n_samples * dz
    for j, profile in enumerate(profiles):
        segments = [s for s in profile if s.end_mm > s.start_mm and s.start_mm < depth_mm]
        if not segments or segments[0].tissue is Tissue.AIR:
            continue  # not coupled: this line stays AIR (noise floor only)
        starts = np.array([max(s.start_mm, 0.0) for s in segments])
        ids = np.array([_TISSUE_INDEX[s.tissue] for s in segments], dtype=np.intp)
        seg = np.searchsorted(starts, rows, side="right") - 1
        col = np.where(seg >= 0, ids[np.maximum(seg, 0)], _AIR)
        last_end = segments[-1].end_mm
        col[rows >= last_end] = _AIR
        tissue_idx[:, j] = col
        # the face/first-tissue interface (probe lens to gel or skin) has no echo of its own here
        for upper, lower in itertools.pairwise(segments):
            if lower.tissue is Tissue.AIR:
                break  # an air gap inside the line reflects everything: nothing deeper is seen
            peak_db, trans_db = params.interfaces.get((upper.tissue, lower.tissue),
                                                      (params.default_interface_db, 0.5))
            if upper.tissue is lower.tissue and (upper.tissue, lower.tissue) not in params.interfaces:
                continue
            pos = lower.start_mm / dz
            i0 = math.floor(pos)
            frac = pos - i0
            amp = float(_db_to_amp(peak_db)) * tex.impulse_scale * float(ripple[j])
            if 0 <= i0 < n_samples:
                echo[i0, j] += amp * (1.0 - frac)
            if 0 <= i0 + 1 < n_samples:
                echo[i0 + 1, j] += amp * frac
            step = min(max(i0 + 2, 0), n_samples)  # loss applies below the echo itself
            loss[step, j] += 2.0 * trans_db
    return tissue_idx, _Impulses(echo=echo, loss_db=np.cumsum(loss, axis=0)[:n_samples])
