"""The probe's steady clock: stamps fitted over the frame index (imaging_host/probe/frame_clock.py)."""

from __future__ import annotations

import numpy as np
import pytest

from imaging_host.config import load_imaging_config
from imaging_host.probe.frame_clock import MIN_STEADY_FRAMES, FrameClock
from shared_schema.errors import ConfigError

PERIOD_S = 1 / 30
T0_NS = 1_766_000_000_000_000_000   # a Unix time in ns (Dec 2025): the clock must not lose ns at this size
MEAN_LATENCY_S = 0.045


def _stream(n: int, jitter_s: float, seed: int, period_s: float = PERIOD_S,
            drop: range = range(0)) -> tuple[np.ndarray, np.ndarray]:
    """(acquisition ns, probe stamp ns) of ``n`` frames at a steady rate, latency 45 ms ± ``jitter_s``."""
    rng = np.random.default_rng(seed)
    k = np.array([i for i in range(n) if i not in drop])
    acquired = T0_NS + np.round(k * period_s * 1e9).astype(np.int64)
    latency = MEAN_LATENCY_S + rng.normal(0.0, jitter_s, len(k))
    return acquired, acquired + np.round(latency * 1e9).astype(np.int64)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_latency_scatter_is_fitted_out_and_the_mean_latency_kept(seed: int) -> None:
    acquired, stamps = _stream(600, 0.005, seed=seed)
    clock = FrameClock(PERIOD_S)
    out = [clock.add(int(s)) for s in stamps]
    assert not any(c.fitted for c in out[:MIN_STEADY_FRAMES - 1])
    assert sum(c.fitted for c in out[MIN_STEADY_FRAMES:]) >= 0.95 * (len(out) - MIN_STEADY_FRAMES)
    settled = slice(120, None)   # past the first full window
    steady_err_ms = (np.array([c.steady_ns for c in out])[settled] - acquired[settled]) / 1e6 - MEAN_LATENCY_S * 1e3
    raw_err_ms = (stamps[settled] - acquired[settled]) / 1e6 - MEAN_LATENCY_S * 1e3
    assert np.sqrt(np.mean(raw_err_ms ** 2)) > 4.5                # what the probe PC's stamps carry (σ 5 ms)
    assert np.sqrt(np.mean(steady_err_ms ** 2)) < 1.5              # 2σ/√90 ≈ 1.05 ms expected
    assert abs(np.mean(steady_err_ms)) < 0.5                       # the mean latency stays for the calibration
    assert np.percentile(np.abs(steady_err_ms), 99) < 3.5          # the tail the pose tags' p99 sees
    assert clock.period_s == pytest.approx(PERIOD_S, rel=2e-3)
    assert sum(c.missed for c in out) == 0


@pytest.mark.parametrize("seed", [1, 2])
def test_stamps_too_scattered_to_number_are_left_as_the_probe_gave_them(seed: int) -> None:
    acquired, stamps = _stream(1500, 0.010, seed=seed)       # σ 10 ms: 30 % of the period
    clock = FrameClock(PERIOD_S)
    out = [clock.add(int(s)) for s in stamps]
    steady = np.array([c.steady_ns for c in out])
    assert sum(c.fitted for c in out) < 0.3 * len(out)
    raw_err = (stamps - acquired) / 1e6 - MEAN_LATENCY_S * 1e3
    steady_err = (steady - acquired) / 1e6 - MEAN_LATENCY_S * 1e3
    assert np.sqrt(np.mean(steady_err ** 2)) <= 1.05 * np.sqrt(np.mean(raw_err ** 2))


def test_lost_frames_are_counted_and_do_not_bend_the_line() -> None:
    acquired, stamps = _stream(400, 0.004, seed=2, drop=range(200, 205))
    clock = FrameClock(PERIOD_S)
    out = [clock.add(int(s)) for s in stamps]
    missed = [c.missed for c in out]
    assert missed[200] == 5 and sum(missed) == 5
    steady = np.array([c.steady_ns for c in out])
    err_ms = (steady[150:] - acquired[150:]) / 1e6 - MEAN_LATENCY_S * 1e3
    assert np.max(np.abs(err_ms)) < 4.0


def test_a_probe_pc_that_drops_every_third_frame_still_gets_them_numbered() -> None:
    rng = np.random.default_rng(9)
    lost = [i for i in range(3000) if rng.random() < 0.3]            # what a busy PC drops (the simulated rig's)
    acquired, stamps = _stream(3000, 0.005, seed=9, drop=range(0))
    keep = np.setdiff1d(np.arange(3000), lost)
    acquired, stamps = acquired[keep], stamps[keep]
    clock = FrameClock(PERIOD_S)
    out = [clock.add(int(s)) for s in stamps]
    fitted = np.array([c.fitted for c in out])
    err_ms = (np.array([c.steady_ns for c in out]) - acquired) / 1e6 - MEAN_LATENCY_S * 1e3
    assert fitted.mean() > 0.95
    assert np.mean(np.abs(err_ms[fitted]) > 12.0) < 0.005              # misnumbered by a period: rare
    assert np.percentile(np.abs(err_ms[fitted]), 99) < 5.0                # the probe's own: 13 ms
    assert abs(sum(c.missed for c in out[1:]) - len(lost)) <= 0.01 * len(lost)


def test_a_long_silence_starts_a_new_line() -> None:
    _, first = _stream(100, 0.002, seed=3)
    _, second = _stream(100, 0.002, seed=4)
    second = second + (first[-1] - T0_NS) + 2_000_000_000          # 2 s after the last frame
    clock = FrameClock(PERIOD_S)
    for s in first:
        clock.add(int(s))
    restart = clock.add(int(second[0]))
    assert not restart.fitted and restart.steady_ns == second[0]
    assert restart.missed == round(2.0 / PERIOD_S)                 # the silence, counted on the nominal period
    out = [clock.add(int(s)) for s in second[1:]]
    assert not out[MIN_STEADY_FRAMES - 3].fitted and out[-1].fitted


def test_a_new_frame_rate_starts_a_new_line_within_a_few_frames() -> None:
    _, at_30 = _stream(150, 0.001, seed=5)
    _, at_20 = _stream(150, 0.001, seed=6, period_s=0.05)
    at_20 = at_20 + (at_30[-1] - T0_NS) + 50_000_000
    clock = FrameClock(PERIOD_S)
    for s in at_30:
        clock.add(int(s))
    out = [clock.add(int(s)) for s in at_20]
    assert sum(c.missed for c in out[:10]) <= 10        # read as lost frames only until the new line is fitted
    assert clock.period_s == pytest.approx(0.05, rel=5e-3)
    assert sum(c.missed for c in out[40:]) == 0


def test_a_stamp_going_back_restarts_the_line() -> None:
    _, stamps = _stream(50, 0.001, seed=7)
    clock = FrameClock(PERIOD_S)
    for s in stamps:
        clock.add(int(s))
    back = clock.add(int(stamps[10]))
    assert not back.fitted and back.steady_ns == stamps[10] and back.missed == 0


def test_without_a_fit_the_stamps_are_the_probes() -> None:
    _, stamps = _stream(200, 0.002, seed=8, drop=range(100, 103))
    clock = FrameClock(PERIOD_S, fit_frames=0)
    out = [clock.add(int(s)) for s in stamps]
    assert [c.steady_ns for c in out] == [int(s) for s in stamps]
    assert not any(c.fitted for c in out)
    assert [c.missed for c in out][100] == 3 and sum(c.missed for c in out) == 3


@pytest.mark.parametrize(("period_s", "fit_frames"), [(0.0, 90), (-1.0, 90), (PERIOD_S, 5)])
def test_bad_arguments_are_refused(period_s: float, fit_frames: int) -> None:
    with pytest.raises(ValueError, match="must be"):
        FrameClock(period_s, fit_frames)


@pytest.mark.parametrize("value", [5, -1, 1001])
def test_the_config_refuses_a_fit_too_short_to_be_a_line(tmp_path, value: int) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "imaging.toml"
    path.write_text(f"probe_stamp_fit_frames = {value}\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="probe_stamp_fit_frames"):
        load_imaging_config(path)
