"""The sensors as imperfect as real ones: what each device makes of the world's truth.

Each model takes the true quantity from the world and the unit's :mod:`~sim_devices.world.build`
figures and returns what the device would put on its wire; the emulators call them through one
hook each and keep only the protocol. The models:

* :class:`FtSensorModel` — Net F/T: the weight's moment with the true centre of mass, a constant
  bias, a thermal drift that starts at the drawn rate and settles (``rate·τ·(1 − e^(−t/τ))``, t
  from power-on), white noise per sample; the box's bias command (tare) sees the load averaged
  over ``TARE_SAMPLES`` samples, so a tare keeps a little noise and all of the bias and drift.
* :class:`AhrsSensorModel` — myAHRS+: a first-order lag (its attitude filter), a roll and pitch
  bias, white noise.
* :class:`StructuredLightError` — the Astra: a static, spatially correlated depth-bias field (σ
  growing with z²), projector shadows (the projector sits ``projector_baseline_mm`` beside the IR
  camera: surfaces it cannot light have no data), holes and flying pixels at depth edges (fresh
  each frame). The white axial noise and the 1 mm steps stay in the emulator.
* :class:`UsFrameTiming` and :class:`DelayLine` — the probe PC: a frame reaches it ``latency``
  (mean ± jitter) after acquisition, is stamped with the probe PC's clock (off by
  ``clock_offset_s``) at that moment, and is delivered then — PlusServer stamps frames on
  arrival, which is why PLUS has a temporal calibration.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from sim_devices.world.build import AhrsBuild, Build, DepthBuild, UsTimingBuild
from sim_devices.world.interfaces import WorldSnapshot
from sim_devices.world.mechanism import GRAVITY_M_S2, MM_PER_M
from sim_devices.world.tissue import sensor_axes

TARE_SAMPLES = 16
"""Samples the Net F/T averages for its bias command (chosen): the tare keeps σ/4 of noise."""

DEPTH_REF_MM = 500.0            # the bias field's σ is given at 0.5 m and grows with (z / 0.5 m)²
EDGE_JUMP_MM = 15.0             # a depth step larger than this between neighbours is an edge
EDGE_HOLE_P = 0.35              # each frame, an edge pixel has no data with this probability …
EDGE_FLY_P = 0.25               # … or is a flying pixel (a depth between the two sides) with this one
SHADOW_TOL_PX = 0.25            # projector-column tolerance of the shadow test (the render is exact)

FloatImage = npt.NDArray[np.float64]
T = TypeVar("T")


class FtSensorModel:
    """What the Net F/T reports for the world's wrench (sensor frame: N, N·m)."""

    def __init__(self, build: Build, seed: int | None = None, t0_s: float | None = None) -> None:
        self.ft = build.ft
        self._mass_kg = build.probe_mass_kg
        self._com_axial_m = build.com_axial_offset_mm / MM_PER_M
        self._com_lateral_m = build.com_lateral_mm / MM_PER_M
        self._rng = random.Random(seed)
        self.t0_s = time.time() if t0_s is None else t0_s

    def drift(self, t_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The thermal drift at epoch ``t_s`` (force N, torque N·m), zero at power-on."""
        tau = self.ft.drift_tau_s
        settle_s = tau * (1.0 - math.exp(-max(0.0, t_s - self.t0_s) / tau))
        return (tuple(r / 60.0 * settle_s for r in self.ft.drift_force_n_per_min),
                tuple(r / 60.0 * settle_s for r in self.ft.drift_torque_nm_per_min))

    def wrench(self, snap: WorldSnapshot, noise_scale: float = 1.0) -> tuple[list[float], list[float]]:
        """Force (N) and torque (N·m) as the box measures them; ``noise_scale`` 0 = no white noise."""
        force = list(snap.sensor_force_n)
        torque = list(snap.sensor_torque_nm)
        # the world puts the centre of mass at H/2 on the axis; the drawn one sits elsewhere:
        # τ_y = r_z·F_x − r_x·F_z for the weight at (lateral, −(H/2 + axial))
        (_, xy), (_, zy) = sensor_axes(snap.probe_axis_deg)
        weight_n = self._mass_kg * GRAVITY_M_S2
        gx, gz = -weight_n * xy, -weight_n * zy
        torque[1] += -self._com_axial_m * gx - self._com_lateral_m * gz
        drift_f, drift_t = self.drift(snap.t_s)
        gauss = self._rng.gauss
        sf, st = self.ft.noise_force_n * noise_scale, self.ft.noise_torque_nm * noise_scale
        out_f = [f + b + d + (gauss(0.0, sf) if sf else 0.0)
                 for f, b, d in zip(force, self.ft.bias_force_n, drift_f, strict=True)]
        out_t = [t + b + d + (gauss(0.0, st) if st else 0.0)
                 for t, b, d in zip(torque, self.ft.bias_torque_nm, drift_t, strict=True)]
        return out_f, out_t

    def tare_wrench(self, snap: WorldSnapshot) -> tuple[list[float], list[float]]:
        """What the bias command stores: the reading averaged over ``TARE_SAMPLES`` samples."""
        return self.wrench(snap, noise_scale=1.0 / math.sqrt(TARE_SAMPLES))


class AhrsSensorModel:
    """What the myAHRS+ reports for the roll frame's true tilt (deg): lagged, biased, noisy."""

    def __init__(self, build: AhrsBuild, seed: int | None = None) -> None:
        self.ahrs = build
        self._rng = random.Random(seed)
        self._roll: float | None = None
        self._pitch = 0.0
        self._t_s = 0.0

    def angles(self, roll_deg: float, pitch_deg: float, t_s: float) -> tuple[float, float]:
        """Measured (roll, pitch) in deg for the true angles at epoch ``t_s`` (call in time order)."""
        if self._roll is None:
            self._roll, self._pitch = roll_deg, pitch_deg  # powered on at rest: the filter has settled
        else:
            dt = max(0.0, t_s - self._t_s)
            tau = self.ahrs.lag_s
            alpha = 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)
            self._roll += alpha * (roll_deg - self._roll)
            self._pitch += alpha * (pitch_deg - self._pitch)
        self._t_s = max(self._t_s, t_s)
        sigma, gauss = self.ahrs.noise_deg, self._rng.gauss
        return (self._roll + self.ahrs.roll_bias_deg + (gauss(0.0, sigma) if sigma else 0.0),
                self._pitch + self.ahrs.pitch_bias_deg + (gauss(0.0, sigma) if sigma else 0.0))


class StructuredLightError:
    """The static part of a structured-light camera's error, and its per-frame edge artefacts."""

    def __init__(self, build: DepthBuild, width_px: int, height_px: int) -> None:
        self.depth = build
        self.shape = (height_px, width_px)
        self.unit_field: npt.NDArray[np.float32] | None = None
        if build.bias_sigma_at_500_mm > 0.0:
            white = np.random.default_rng(build.bias_field_seed).standard_normal(self.shape)
            smooth = ndimage.gaussian_filter(white, sigma=build.bias_corr_px, mode="reflect")
            smooth /= max(float(np.std(smooth)), 1e-12)
            self.unit_field = smooth.astype(np.float32)

    def bias_mm(self, depth_mm: FloatImage) -> FloatImage:
        """The static depth bias (mm) at these depths (mm): the unit's field, σ ∝ z²; NaN stays NaN."""
        return self.bias_at_mm(depth_mm, slice(None), slice(None))

    def bias_at_mm(self, depth_mm: FloatImage, rows: slice, cols: slice) -> FloatImage:
        """The static depth bias (mm) of the pixels ``[rows, cols]`` at these depths (mm): the window's part
        of :meth:`bias_mm`, for an object drawn over a render (the calibration sphere)."""
        if self.unit_field is None:
            return np.zeros_like(depth_mm)
        scale = self.depth.bias_sigma_at_500_mm * (depth_mm / DEPTH_REF_MM) ** 2
        return np.asarray(self.unit_field[rows, cols] * scale, dtype=np.float64)

    def shadow(self, depth_mm: FloatImage, fx_px: float) -> npt.NDArray[np.bool_]:
        """Pixels the projector cannot light (True), from the clean depth (mm, NaN = no surface).

        The projector sits ``b`` along the camera's −x: a point at column u and depth z falls on
        projector column u' = u + fx·b/z. Along a row, u' grows on every surface the projector
        lights; where it drops below the largest u' to its left, something nearer to the
        projector is in the way.
        """
        b = self.depth.projector_baseline_mm
        finite = np.isfinite(depth_mm) & (depth_mm > 0.0)
        if b <= 0.0:
            return np.zeros(self.shape, dtype=bool)
        u = np.arange(self.shape[1], dtype=np.float64)[np.newaxis, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            up = np.where(finite, u + fx_px * b / np.where(finite, depth_mm, 1.0), -np.inf)
        running = np.maximum.accumulate(up, axis=1)
        before = np.concatenate([np.full((self.shape[0], 1), -np.inf), running[:, :-1]], axis=1)
        return np.asarray(finite & (up < before - SHADOW_TOL_PX), dtype=np.bool_)

    @staticmethod
    def edges(depth_mm: FloatImage, valid: npt.NDArray[np.bool_]) -> tuple[npt.NDArray[np.intp], FloatImage]:
        """Valid pixels next to a depth step > ``EDGE_JUMP_MM`` (flat indices) and the other side's depth (mm)."""
        d = np.where(valid, depth_mm, np.nan)
        other = np.full(d.shape, np.nan)
        best = np.zeros(d.shape)
        for axis in (0, 1):
            for shift in (1, -1):
                n = np.roll(d, shift, axis=axis)
                # no wrap-around at the image border
                if axis == 0:
                    n[0 if shift == 1 else -1, :] = np.nan
                else:
                    n[:, 0 if shift == 1 else -1] = np.nan
                with np.errstate(invalid="ignore"):
                    jump = np.abs(n - d)
                take = np.isfinite(jump) & (jump > EDGE_JUMP_MM) & (jump > best)
                best[take] = jump[take]
                other[take] = n[take]
        idx = np.flatnonzero(best > 0.0)
        return idx, other.ravel()[idx]


class UsFrameTiming:
    """When an ultrasound frame reaches the probe PC and what stamp it gets there (s)."""

    def __init__(self, build: UsTimingBuild, seed: int | None = None) -> None:
        self.timing = build
        self._rng = random.Random(seed)

    def next_latency_s(self) -> float:
        """The latency of the next frame (s): the mean plus a jitter draw, never below half the mean."""
        t = self.timing
        if t.jitter_s <= 0.0:
            return t.latency_s
        return max(0.5 * t.latency_s, t.latency_s + self._rng.gauss(0.0, t.jitter_s))

    def stamp_s(self, acquired_s: float, latency_s: float) -> float:
        """The probe PC's stamp (epoch s on its clock) of a frame acquired at ``acquired_s`` (world clock)."""
        return acquired_s + latency_s + self.timing.clock_offset_s


class DelayLine(Generic[T]):
    """Hands items to ``sink`` at their due time (monotonic s), in order (a FIFO pipeline).

    :meth:`run` is the thread's body (give it the owner's ``Workers``); an item already due when
    pushed and with nothing queued before it goes to the sink at once, on the caller's thread.
    """

    def __init__(self, sink: Callable[[T], None]) -> None:
        self._sink = sink
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int, T]] = []
        self._order = itertools.count()
        self._last_due_s = -math.inf

    def push(self, item: T, due_s: float) -> None:
        """Deliver ``item`` at monotonic time ``due_s`` (never before an item pushed earlier)."""
        with self._cond:
            due_s = max(due_s, self._last_due_s)
            self._last_due_s = due_s
            if not self._heap and due_s <= time.monotonic():
                deliver_now = True
            else:
                deliver_now = False
                heapq.heappush(self._heap, (due_s, next(self._order), item))
                self._cond.notify_all()
        if deliver_now:
            self._sink(item)

    def run(self, stop: threading.Event, poll_s: float = 0.05) -> None:
        """Deliver queued items when due until ``stop`` is set."""
        while not stop.is_set():
            with self._cond:
                if not self._heap:
                    self._cond.wait(poll_s)
                    continue
                wait_s = self._heap[0][0] - time.monotonic()
                if wait_s > 0.0:
                    self._cond.wait(min(wait_s, poll_s))
                    continue
                _, _, item = heapq.heappop(self._heap)
            self._sink(item)
