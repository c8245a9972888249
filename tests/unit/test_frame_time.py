"""A CAN frame's bus time on the monotonic clock (control_host/drivers/epos4.py: frame_time_s)."""

from __future__ import annotations

import math
import time

import pytest

from control_host.drivers.epos4 import FRAME_STAMP_MAX_AGE_S, frame_time_s


def test_a_frame_stamped_on_this_hosts_clock_keeps_its_age() -> None:
    before = time.monotonic()
    t = frame_time_s(time.time() - 0.020)
    assert t == pytest.approx(before - 0.020, abs=0.003)


@pytest.mark.parametrize("stamp", [None, math.nan, math.inf])
def test_no_stamp_is_the_read_time(stamp: float | None) -> None:
    before = time.monotonic()
    assert before <= frame_time_s(stamp) <= time.monotonic()


@pytest.mark.parametrize("offset_s", [+0.5, -(FRAME_STAMP_MAX_AGE_S + 0.5), -3600.0])
def test_a_stamp_on_another_clock_is_not_trusted(offset_s: float) -> None:
    """In the future, or older than a frame can be when read: a gateway's own clock, not this host's."""
    before = time.monotonic()
    assert before <= frame_time_s(time.time() + offset_s) <= time.monotonic()
