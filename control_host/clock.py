"""Time for the control loop, injected: a monotonic real clock and a manual clock for tests.

The loop asks the clock for the time and sleeps until an absolute deadline, never for a
relative interval, so a late wake does not shift every later cycle (docs/library-notes.md §4).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
import time
from typing import Protocol

_PR_SET_TIMERSLACK = 29  # prctl option (linux/prctl.h): timer slack of the calling thread, ns


class Clock(Protocol):
    """What the loop needs of time: a monotonic ``now_s`` and an absolute ``sleep_until``."""

    def now_s(self) -> float:
        """Monotonic time, seconds (arbitrary origin)."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Return at (or as soon as possible after) monotonic time ``t_s`` seconds."""
        ...


def set_timer_slack_ns(slack_ns: int) -> bool:
    """Set this thread's Linux timer slack (ns); True if it took effect, False elsewhere.

    The default slack of 50 µs makes ``time.sleep`` wake ~100 µs late; 1 ns halves that.
    """
    if not sys.platform.startswith("linux") or slack_ns < 1:
        return False
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    return int(libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0)) == 0


class MonotonicClock:
    """The real clock: ``time.perf_counter`` and sleeps to absolute deadlines.

    ``spin_s`` > 0 sleeps until that long before the deadline and then busy-waits, which
    trades CPU for a wake within a few µs (useful at several hundred Hz only).
    """

    def __init__(self, spin_s: float = 0.0, timer_slack_ns: int | None = None) -> None:
        if spin_s < 0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s}")
        self._spin_s = spin_s
        if timer_slack_ns is not None:
            set_timer_slack_ns(timer_slack_ns)

    def now_s(self) -> float:
        """Monotonic time, seconds."""
        return time.perf_counter()

    def sleep_until(self, t_s: float) -> None:
        """Sleep until monotonic ``t_s`` seconds (returns at once if it has passed)."""
        remaining = t_s - time.perf_counter() - self._spin_s
        if remaining > 0:
            time.sleep(remaining)
        while time.perf_counter() < t_s:
            pass


class ManualClock:
    """A clock that moves only when told: ``sleep_until`` jumps straight to the deadline.

    Deterministic time for unit tests; a simulated plant reads ``now_s`` to integrate itself.
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self._t_s = start_s

    def now_s(self) -> float:
        """Current manual time, seconds."""
        return self._t_s

    def sleep_until(self, t_s: float) -> None:
        """Advance to ``t_s`` seconds if that is later than now."""
        self._t_s = max(self._t_s, t_s)

    def advance(self, dt_s: float) -> None:
        """Advance by ``dt_s`` seconds (≥ 0), e.g. to model a stalled cycle."""
        if dt_s < 0:
            raise ValueError(f"time only moves forward, got dt_s={dt_s}")
        self._t_s += dt_s
