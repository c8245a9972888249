"""The newest sample of a sensor stream, shared between its receiver thread and its readers.

:class:`LatestSample` is the slot; :class:`StreamDriver` is what the Net F/T and myAHRS+ drivers
offer on top of it (latest, stale, wait_for_sample, close, ``with``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Generic, Protocol, Self, TypeVar

from shared_schema.errors import DeviceTimeoutError
from shared_schema.threads import Workers


@dataclass(frozen=True, kw_only=True)
class Received:
    """When a sample reached the host; sensor samples carry it after their own fields."""

    recv_monotonic_ns: int      # time.monotonic_ns() at receipt (for staleness)
    recv_epoch_ns: int          # time.time_ns() at receipt (the clock of stamp_ns)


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


class StreamDriver(Generic[S]):
    """The reading side of a streaming sensor driver: one receiver thread, the newest sample, close.

    Subclasses start their receiver with ``self._workers.start(...)``, loop while
    ``not self._workers.stopping``, ``put`` samples into ``self._slot`` and release their port
    in :meth:`_release` (called once, after the receiver ended).
    """

    def __init__(self, owner: str, what: str, join_timeout_s: float) -> None:
        self._slot: LatestSample[S] = LatestSample()
        self._workers = Workers(owner, join_timeout_s=join_timeout_s)
        self._what = what   # names the stream in timeout messages, e.g. "$RPY from myAHRS+ on /dev/ttyACM0"

    def latest(self) -> S | None:
        """The newest sample, or None before the first one; never blocks."""
        return self._slot.latest()

    def stale(self, max_age_s: float) -> bool:
        """True if no sample arrived within the last ``max_age_s`` seconds (or none ever)."""
        return self._slot.stale(max_age_s)

    def wait_for_sample(self, timeout_s: float = 2.0) -> S:
        """Block until a sample newer than the call arrives (s); DeviceTimeoutError otherwise (tools only)."""
        return self._slot.wait_newer(timeout_s, self._what)

    def close(self) -> None:
        """End the receiver and release the port; safe to call twice."""
        if self._workers.stop():
            self._release()

    def _release(self) -> None:
        """Close the socket or serial port (once, after the receiver thread ended)."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
