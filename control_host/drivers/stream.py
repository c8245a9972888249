"""The newest sample of a sensor stream, shared between its receiver thread and its readers."""

from __future__ import annotations

import time
from typing import Generic, Protocol, TypeVar

from shared_schema.errors import DeviceTimeoutError


class Stamped(Protocol):
    """A sample that knows when it arrived (``time.monotonic_ns()``)."""

    @property
    def recv_monotonic_ns(self) -> int: ...


S = TypeVar("S", bound=Stamped)


class LatestSample(Generic[S]):
    """One slot: the receiver ``put``s, readers take the newest without blocking.

    A plain attribute assignment is atomic in CPython, so neither side takes a lock.
    """

    def __init__(self) -> None:
        self._sample: S | None = None

    def put(self, sample: S) -> None:
        """Store the newest sample (receiver thread)."""
        self._sample = sample

    def latest(self) -> S | None:
        """The newest sample, or None before the first; never blocks."""
        return self._sample

    def stale(self, max_age_s: float) -> bool:
        """True if no sample arrived within the last ``max_age_s`` seconds (or none ever)."""
        sample = self._sample
        if sample is None:
            return True
        return (time.monotonic_ns() - sample.recv_monotonic_ns) > max_age_s * 1e9

    def wait_newer(self, timeout_s: float, what: str, poll_s: float = 0.001) -> S:
        """Block until a sample newer than the call arrives; DeviceTimeoutError naming ``what`` otherwise.

        For start-up and tools, never for the control loop.
        """
        start_ns = time.monotonic_ns()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sample = self._sample
            if sample is not None and sample.recv_monotonic_ns >= start_ns:
                return sample
            time.sleep(poll_s)
        raise DeviceTimeoutError(f"no {what} within {timeout_s} s")
