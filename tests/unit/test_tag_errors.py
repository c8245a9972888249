"""The pose-tag judge (sim_devices.truth.tag_errors): a tag's error told apart into the frame's time and the
control states' own."""

from __future__ import annotations

import pytest

from sim_devices.truth import Truth, state_errors, tag_errors

RATE_DEG_S = 25.0


def _truth(n_frames: int) -> Truth:
    steps = [{"t_s": 100.0 + i * 0.004, "theta_deg": 45.0 + RATE_DEG_S * i * 0.004} for i in range(1000)]
    frames = [{"stamp_ns": 10_000 + k, "t_s": 100.5 + k / 30, "theta_deg": 45.0 + RATE_DEG_S * (0.5 + k / 30)}
              for k in range(n_frames)]
    return Truth(header={"build": {"encoder_zero_deg": {"theta": 0.2}}}, steps=steps, frames=frames)


def test_a_tag_late_by_its_frame_time_and_one_off_in_its_state_are_told_apart() -> None:
    truth = _truth(40)
    lines = []
    for k, line in enumerate(truth.frames):
        at_s = line["t_s"] + 0.003                              # tagged for 3 ms after the acquisition
        state_err = 0.05 if k % 2 else -0.05                    # and the control states ±0.05° off
        theta = 45.0 + RATE_DEG_S * (at_s - 100.0) + state_err + 0.2   # + the encoder's drawn zero
        lines.append({"stamp_ns": line["stamp_ns"], "phase": "sweep", "acquired_ns": round(at_s * 1e9),
                      "pose": {"theta_deg": theta}})
    e = tag_errors(truth, lines)
    assert e.n == 40
    assert e.acq_median_ms == pytest.approx(3.0, abs=0.01)
    assert e.acq_p99_ms == pytest.approx(3.0, abs=0.01)
    assert e.state_p50_deg == pytest.approx(0.05, abs=1e-3) and e.state_p99_deg == pytest.approx(0.05, abs=1e-3)
    # the whole: 3 ms at 25°/s = 0.075°, ± the states' 0.05°
    assert e.p99_deg == pytest.approx(0.125, abs=1e-3) and e.p50_deg == pytest.approx(0.075, abs=1e-3)


def test_records_without_acquired_times_have_no_split() -> None:
    truth = _truth(5)
    lines = [{"stamp_ns": f["stamp_ns"], "phase": "sweep", "pose": {"theta_deg": f["theta_deg"] + 0.2}}
             for f in truth.frames]
    e = tag_errors(truth, lines)
    assert e.p99_deg == pytest.approx(0.0, abs=1e-9)
    assert e.acq_p99_ms != e.acq_p99_ms and e.state_p99_deg != e.state_p99_deg   # NaN: not known


def test_nothing_joined_is_an_error() -> None:
    with pytest.raises(ValueError, match="no sweep frame"):
        tag_errors(_truth(3), [{"stamp_ns": 1, "phase": "sweep", "pose": {"theta_deg": 0.0}}])


def test_the_control_states_own_error_and_the_shift_that_fits_them() -> None:
    truth = _truth(1)
    states = []
    for i in range(100):
        t_s = 100.5 + i * 0.02
        late_s = 0.004                                    # the states' θ is 4 ms old at their stamps
        wobble = 0.01 if i % 2 else -0.01
        theta = 45.0 + RATE_DEG_S * (t_s - late_s - 100.0) + wobble + 0.2
        states.append({"stamp_ns": round(t_s * 1e9), "phase": "sweep", "measured": {"theta_deg": theta}})
    states.append({"stamp_ns": round(101.0 * 1e9), "phase": "approach", "measured": {"theta_deg": 0.0}})
    e = state_errors(truth, states)
    assert e.n == 100
    assert e.best_shift_ms == pytest.approx(-4.0, abs=0.5)
    assert e.p99_deg == pytest.approx(RATE_DEG_S * 0.004 + 0.01, abs=1e-3)
    with pytest.raises(ValueError, match="no sweep control state"):
        state_errors(truth, states[-1:])


def test_the_worlds_theta_rate_shows_a_joint_moving_in_bursts() -> None:
    """A joint covering each 20 ms step in 10 ms and then standing has a p1 rate of 0 and a p99 of twice the
    mean; a steady one has all three at the mean."""
    def states(truth: Truth) -> list[dict[str, object]]:
        return [{"stamp_ns": round((100.5 + i * 0.02) * 1e9), "phase": "sweep",
                 "measured": {"theta_deg": 0.0}} for i in range(100)]
    steady = _truth(1)
    e = state_errors(steady, states(steady))
    assert (e.rate_p1_deg_s, e.rate_p50_deg_s, e.rate_p99_deg_s) == pytest.approx((RATE_DEG_S,) * 3, rel=1e-6)
    bursts = []
    for i in range(1000):
        t_s = i * 0.004
        cycle, into = divmod(t_s, 0.02)
        bursts.append({"t_s": 100.0 + t_s, "theta_deg": 45.0 + RATE_DEG_S * (cycle * 0.02 + 2.0 * min(into, 0.01))})
    jerky = Truth(header={}, steps=bursts, frames=[])
    e = state_errors(jerky, states(jerky))
    assert e.rate_p1_deg_s == pytest.approx(0.0, abs=1e-6)
    assert e.rate_p99_deg_s == pytest.approx(2.0 * RATE_DEG_S, rel=1e-6)
