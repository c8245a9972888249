"""The temporal calibration's two halves: the image's axial motion (imaging_host/frame_motion.py) on a
real thigh image moved by known amounts, and the delay fit (control_host/temporal_calibration.py) on
signals drawn the way the routine makes them, with the bounds that refuse a fit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.ndimage import shift as nd_shift

from control_host.calibration import CalibrationRejected, CalibrationStopped
from control_host.clock import ManualClock
from control_host.config import ControlConfig
from control_host.gravity import FeedbackModel, GravityModel
from control_host.rig_io import Measurements
from control_host.safety import FaultCode
from control_host.temporal_calibration import (
    AMPLITUDE_MM,
    N_PERIODS,
    PERIOD_S,
    TemporalCalibration,
    check_temporal_calibration,
    fit_frame_delay,
    run_temporal_calibration,
    temporal_from_section,
)
from imaging_host.frame_motion import MotionBuffer, axial_profile, profile_shift
from shared_schema import messages as m
from shared_schema.errors import ConfigError, InputError, SchemaError
from shared_schema.robot import load_robot
from tests.unit.plant import Plant, PlantParams

ROBOT = load_robot()

DATA = Path(__file__).resolve().parents[1] / "data" / "rectus_56.png"
MM_PER_PX = 10.0 / 95.9   # the image's ruler (tests/data/README.md)


def _real_frame() -> np.ndarray:
    img = cv2.imread(str(DATA), cv2.IMREAD_GRAYSCALE)
    assert img is not None
    return np.ascontiguousarray(img[100:700, 400:680]).astype(np.float64)


def _moved(image: np.ndarray, rows: float, rng: np.random.Generator) -> np.ndarray:
    """The image with its content ``rows`` deeper (sub-pixel, spline), fresh speckle-like noise added."""
    moved = nd_shift(image, (rows, 0.0), order=3, mode="nearest")
    noisy = moved * rng.rayleigh(1.0 / math.sqrt(math.pi / 2), moved.shape)   # multiplicative, mean 1
    return np.clip(noisy, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("rows", [-9.4, -2.5, 0.0, 3.3, 12.7])
def test_a_real_image_moved_by_known_rows_is_measured_within_a_twentieth_of_a_mm(rows: float) -> None:
    rng = np.random.default_rng(7)
    base = _real_frame()
    ref = axial_profile(_moved(base, 0.0, rng), MM_PER_PX)
    shift_mm, corr = profile_shift(ref, axial_profile(_moved(base, rows, rng), MM_PER_PX), MM_PER_PX)
    assert shift_mm == pytest.approx(rows * MM_PER_PX, abs=0.05)
    assert corr > 0.9


def test_the_buffer_gives_each_frame_of_a_window_against_its_first() -> None:
    rng = np.random.default_rng(3)
    base = _real_frame()
    buf = MotionBuffer(capacity=50)
    moves = [0.0, 2.0, 4.0, 6.0, 4.0, 2.0]
    for i, rows in enumerate(moves):
        buf.add(1_000_000_000 + i * 33_000_000, _moved(base, rows, rng), MM_PER_PX)
    buf.add(1_000_000_000, _moved(base, 0.0, rng), MM_PER_PX)    # a stamp going back: dropped
    stamps, shifts, _, spacing = buf.shifts(1_030_000_000, 2_000_000_000)   # from the second frame on
    assert stamps == [1_000_000_000 + i * 33_000_000 for i in range(1, 6)]
    assert spacing == MM_PER_PX
    assert np.allclose(shifts, [(r - 2.0) * MM_PER_PX for r in moves[1:]], atol=0.05)
    with pytest.raises(InputError, match="frame"):
        buf.shifts(3_000_000_000, 4_000_000_000)


def test_a_window_across_an_imaging_depth_change_is_refused() -> None:
    rng = np.random.default_rng(4)
    base = _real_frame()
    buf = MotionBuffer()
    buf.add(1_000, _moved(base, 0.0, rng), MM_PER_PX)
    buf.add(2_000, _moved(base, 0.0, rng), MM_PER_PX * 1.5)
    with pytest.raises(InputError, match="imaging depth changed"):
        buf.shifts(0, 10_000)


def _routine_signals(delay_s: float, gain: float = 0.9, jitter_s: float = 0.003, noise_mm: float = 0.02,
                     seed: int = 11) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """r as the drives report it (100 Hz, TPDO stamps with 0.5 ms of scatter) over the periodic push, and
    the frames' stamps (30 Hz, ``delay_s`` late with ``jitter_s`` of scatter) and image shifts."""
    rng = np.random.default_rng(seed)
    duration = N_PERIODS * PERIOD_S
    r_t = np.arange(0.0, duration, 0.01) + rng.uniform(0, 0.0005, math.ceil(duration / 0.01))
    r_t.sort()

    def r_of(t: np.ndarray) -> np.ndarray:
        return 40.0 - AMPLITUDE_MM * (1 - np.cos(2 * np.pi * t / PERIOD_S))

    acquired = np.arange(-0.2, duration + 0.2, 1 / 30)
    stamps = acquired + delay_s + rng.normal(0, jitter_s, len(acquired))
    shift = 0.3 + gain * (r_of(acquired) - 40.0) + rng.normal(0, noise_mm, len(acquired))
    return stamps, shift, r_t, r_of(r_t)


@pytest.mark.parametrize("delay_s", [0.021, 0.047, 0.079, -0.004])
def test_the_delay_is_found_within_a_millisecond(delay_s: float) -> None:
    cal = fit_frame_delay(*_routine_signals(delay_s))
    assert cal.frame_delay_s == pytest.approx(delay_s, abs=0.001)
    assert cal.gain == pytest.approx(0.9, abs=0.02)
    assert cal.frame_delay_sd_s < 0.001
    check_temporal_calibration(cal)


def test_an_image_that_does_not_follow_the_push_is_refused() -> None:
    stamps, _, r_t, r = _routine_signals(0.05)
    still = np.random.default_rng(5).normal(0.0, 0.05, len(stamps))    # the image moved at random
    with pytest.raises(CalibrationRejected):
        check_temporal_calibration(fit_frame_delay(stamps, still, r_t, r))
    with pytest.raises(CalibrationRejected):   # against the push: only a wrong alignment at the range's edge fits
        check_temporal_calibration(fit_frame_delay(*_routine_signals(0.05, gain=-0.9)))
    with pytest.raises(CalibrationRejected, match="did not move with the push"):
        fit_frame_delay(stamps, np.zeros(len(stamps)), r_t, r)   # a frozen image


def test_a_delay_beyond_the_searched_range_is_refused() -> None:
    """An unsynchronised clock (0.6 s): the fit lands at the edge or on a wrong alignment, never stored."""
    with pytest.raises(CalibrationRejected):
        check_temporal_calibration(fit_frame_delay(*_routine_signals(0.6)))


def test_too_few_frames_are_refused() -> None:
    stamps, shift, r_t, r = _routine_signals(0.05)
    with pytest.raises(CalibrationRejected, match="frames overlap"):
        fit_frame_delay(stamps[::4], shift[::4], r_t, r)


def test_the_section_round_trips_and_a_bad_one_is_refused() -> None:
    cal = TemporalCalibration(frame_delay_s=0.052, frame_delay_sd_s=0.0004, n_frames=230)
    assert temporal_from_section(cal.to_section(), "f") == 0.052
    assert temporal_from_section(None, "f") is None
    with pytest.raises(ConfigError, match="frame_delay_s"):
        temporal_from_section({**cal.to_section(), "frame_delay_s": 2.0}, "f")
    with pytest.raises(ConfigError, match="temporal"):
        temporal_from_section({**cal.to_section(), "frame_delay_s": "soon"}, "f")


def test_the_messages_bound_their_windows_and_arrays() -> None:
    head = {"rig_id": "r", "sender": "t"}
    with pytest.raises(SchemaError):
        m.FrameMotionRequest(**head, from_ns=10, to_ns=5)
    with pytest.raises(SchemaError):
        m.FrameMotionRequest(**head, from_ns=1, to_ns=1 + 16 * 10**9)
    with pytest.raises(SchemaError, match="one length"):
        m.FrameMotion(**head, stamps_ns=np.zeros(3, np.int64), shift_mm=np.zeros(2), correlation=np.zeros(3),
                      axial_spacing_mm=0.1)
    with pytest.raises(SchemaError, match="frame_delay_s"):
        m.ScanStatus(**head, scan_id="s", phase=m.ScanPhase.SWEEP, progress=0.0, slice_index=0,
                     contact_force_n=0.2, frame_delay_s=math.nan)


# ------------------------------------------------------------------ the routine on the unit-test plant

EPOCH_S = 1.8e9           # the plant's clock starts at 0: ControlState-like stamps need an epoch
DELAY_S = 0.047           # how late the fake probe PC stamps its frames


class _StampedPlant(Plant):
    """The plant, its positions stamped as the drives' TPDOs are (epoch ns), and r logged at each read."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.r_log: list[tuple[float, float]] = []

    def read(self) -> Measurements:
        meas = super().read()
        self.r_log.append((self.t_s, self.pos["r"]))
        return replace(meas, joints_epoch_ns=round((EPOCH_S + self.t_s) * 1e9))


def _frames_of(plant: _StampedPlant) -> Callable[[int, int], m.FrameMotion]:
    """A fake imaging host: frames acquired at 30 Hz over what the plant did, the image moving 0.9 mm per mm
    of r (plus 0.02 mm of noise), stamped ``DELAY_S`` late."""
    def motion(from_ns: int, to_ns: int) -> m.FrameMotion:
        log = np.array(list(plant.r_log))     # one copy: the routine's thread goes on reading the plant
        t, r = log[:, 0], log[:, 1]
        acquired = np.arange(t[0], t[-1], 1 / 30)
        stamps = np.round((EPOCH_S + acquired + DELAY_S) * 1e9).astype(np.int64)
        keep = (stamps >= from_ns) & (stamps <= to_ns)
        shift = 0.9 * (np.interp(acquired, t, r) - r[0]) + np.random.default_rng(2).normal(0, 0.02, len(acquired))
        return m.FrameMotion(rig_id="r", sender="fake", stamps_ns=stamps[keep], shift_mm=shift[keep],
                             correlation=np.ones(int(keep.sum())), axial_spacing_mm=0.1)
    return motion


@pytest.mark.parametrize("k_n_per_mm", [0.27, 0.90])   # the softest and stiffest thigh of the paper's Table 2
def test_the_routine_pushes_periodically_in_contact_and_finds_the_delay(k_n_per_mm: float) -> None:
    clock = ManualClock()
    plant = _StampedPlant(clock, ROBOT, PlantParams(stiffness_n_per_mm=k_n_per_mm))
    cfg = ControlConfig()
    cal = run_temporal_calibration(plant, clock, cfg, ROBOT, FeedbackModel.from_config(cfg, GravityModel(0.15)),
                                   _frames_of(plant))
    assert cal.frame_delay_s == pytest.approx(DELAY_S, abs=0.002)
    check_temporal_calibration(cal)
    # the periodic part: 2 mm deep each period, never out of contact, never near the force limit
    r = np.array([p.r_mm for _, p in plant.sent])
    deepest = np.flatnonzero((r[1:-1] < r[:-2]) & (r[1:-1] <= r[2:]) & (r[1:-1] < r.min() + 0.05)) + 1
    assert len(deepest) == N_PERIODS
    between = r[deepest[0]: deepest[-1] + 1]
    assert float(between.max() - between.min()) == pytest.approx(2 * AMPLITUDE_MM, abs=0.05)
    assert plant.max_true_force_n < 1.5 + 2 * AMPLITUDE_MM * k_n_per_mm + 0.3 < cfg.force_limit_n
    assert {round(p.theta_deg, 6) for _, p in plant.sent} == {90.0} and {p.psi_deg for _, p in plant.sent} == {0.0}
    assert plant.pos["r"] == pytest.approx(ROBOT.joint("r").max, abs=0.1)   # retracted at the end


def test_a_stale_force_stream_mid_routine_stops_it_with_the_rig_quick_stopped() -> None:
    clock = ManualClock()
    plant = _StampedPlant(clock, ROBOT)
    cfg = ControlConfig()

    def stall_once_pushing(from_ns: int, to_ns: int) -> m.FrameMotion:   # never asked: the trip comes first
        raise AssertionError("the routine asked for the frames after a trip")

    plant.ft_stall_at_s = 12.0     # in the periodic push (CSP runs from 0.4 to 15.3 s of the plant's clock)
    with pytest.raises(CalibrationStopped) as stopped:
        run_temporal_calibration(plant, clock, cfg, ROBOT, FeedbackModel.from_config(cfg, GravityModel(0.15)),
                                 stall_once_pushing)
    assert stopped.value.code is FaultCode.FT_STALE and plant.quick_stopped
