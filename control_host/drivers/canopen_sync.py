"""The bus's SYNC (CiA 301), phase-locked to the control loop's set-points.

In cyclic synchronous position (CSP) a drive latches its target at each SYNC and reaches it within one
interpolation period. A free-running SYNC producer beside a loop of its own period runs at a phase that
drifts with the loop's jitter: now and then a SYNC latches no new target (the joint stops for a period)
or two came between SYNCs (one is never seen). A 50 Hz loop against a 10 ms SYNC moved the joints in
10 ms bursts (docs/control.md, "The set-points against the drives' SYNC").

So the loop sends the SYNC itself, right after its set-points (:meth:`SyncProducer.cycle`), as CSP masters
do, and the drives' interpolation period is the loop's period. A thread of this module's own sends the
SYNC at the same period while the loop does not — before the first set-point, during profile-position
moves, and after a loop cycle :data:`FILL_IN_PERIODS` periods late — so the drives' positions (TPDOs on
every SYNC) keep coming whatever the loop does.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import can
import canopen

from control_host.loop_timer import READER_PRIORITY_OFFSET, realtime_thread
from shared_schema.devices.cia402 import SYNC_COB_ID
from shared_schema.errors import ConfigError
from shared_schema.threads import Workers

logger = logging.getLogger(__name__)

FILL_IN_PERIODS = 1.5
"""After the loop's SYNC, the producer's own comes this many periods later if the loop's next has not:
late enough that a loop cycle delayed by half a period is not doubled, early enough that a stalled loop
costs the drives' positions no more than a period and a half."""


class SyncProducer:
    """SYNC every ``period_s`` (s) on ``network``'s bus: the loop's, sent after its set-points, or this
    object's own thread's when the loop's does not come."""

    def __init__(self, network: canopen.Network, period_s: float, cob_id: int = SYNC_COB_ID) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ConfigError(f"the SYNC period must be a positive number of seconds, got {period_s!r}")
        self._network = network
        self.period_s = period_s
        self._cob_id = cob_id
        self._lock = threading.Lock()
        self._due_s = time.monotonic()
        self.sent_by_loop = 0        # SYNCs that followed the loop's set-points
        self.sent_free = 0           # SYNCs of the producer's own thread
        self.failed = 0
        self._workers = Workers("canopen-sync", join_timeout_s=2.0)

    def start(self) -> None:
        """Start the producer's thread (idempotent): SYNC from now on, every period."""
        if not self._workers.started:
            with self._lock:
                self._due_s = time.monotonic()
            self._workers.start(self._run, "tx")

    def stop(self) -> None:
        """No more SYNC from the thread (shutdown)."""
        self._workers.stop()

    @contextmanager
    def cycle(self) -> Iterator[None]:
        """``with sync.cycle(): <send the set-points>`` — the SYNC follows them, with no SYNC of the
        producer's thread among them (every drive latches this cycle's target at the same SYNC).
        The next SYNC of the thread comes :data:`FILL_IN_PERIODS` periods later unless the loop's does.
        Nothing is sent if the body raises."""
        with self._lock:
            yield
            self._send(by_loop=True)
            self._due_s = time.monotonic() + FILL_IN_PERIODS * self.period_s

    def _send(self, by_loop: bool) -> None:
        bus = self._network.bus
        if bus is None:
            return
        try:
            # straight to the bus: Network.send_message also re-raises the receiver thread's errors,
            # which must not end the SYNC
            bus.send(can.Message(arbitration_id=self._cob_id, data=b"", is_extended_id=False))
        except Exception as exc:  # a bus error now must not end the SYNC for good
            if self.failed % 50 == 0:
                logger.warning("SYNC not sent: %s", exc)
            self.failed += 1
            return
        if by_loop:
            self.sent_by_loop += 1
        else:
            self.sent_free += 1

    def _run(self) -> None:
        realtime_thread(READER_PRIORITY_OFFSET)
        wait_s = 0.0
        while not self._workers.stop_event.wait(wait_s):
            with self._lock:
                now = time.monotonic()
                if now >= self._due_s:
                    self._send(by_loop=False)
                    self._due_s += self.period_s
                    if self._due_s <= now:   # woke late (a stall of this thread): no burst of catch-up SYNCs
                        self._due_s = now + self.period_s
                wait_s = max(0.0, self._due_s - time.monotonic())
