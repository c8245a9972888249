"""NMT error control of one simulated EPOS4: the heartbeat consumer (0x1016) watching the master.

Off until the master writes 0x1016 (bits 23–16 the producer's node id, 15–0 the timeout in ms),
as on a real EPOS4; monitoring starts at the first heartbeat heard, and one loss raises one event
(re-armed by the next heartbeat). docs/protocols.md §3.2.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from shared_schema.devices.cia402 import HEARTBEAT_COB_BASE, NODE_ID_MASK

MAX_QUEUED_S = 1.0
"""A heartbeat stamped longer ago than this is taken as just heard (a clock step, not a delay)."""
TIME_MASK = 0xFFFF
PRODUCER_SHIFT = 16
MS_PER_S = 1000.0


class HeartbeatConsumer:
    """Watches one heartbeat producer on ``network``; :meth:`lost` tells when it went silent."""

    def __init__(self, network: Any, lock: threading.RLock) -> None:
        self.network = network
        self._lock = lock
        self.producer = 0
        self.timeout_s = 0.0
        self._last_s: float | None = None

    def configure(self, value: int) -> None:
        """Apply a 0x1016 sub 1 value; node 0 or time 0 turns the consumer off."""
        node = (value >> PRODUCER_SHIFT) & NODE_ID_MASK
        time_ms = value & TIME_MASK
        if self.producer:
            self.network.unsubscribe(HEARTBEAT_COB_BASE + self.producer, self._on_heartbeat)
        self._last_s = None
        if node == 0 or time_ms == 0:
            self.producer = 0
            self.timeout_s = 0.0
            return
        self.producer = node
        self.timeout_s = time_ms / MS_PER_S
        self.network.subscribe(HEARTBEAT_COB_BASE + node, self._on_heartbeat)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            # When the frame reached the bus (hub stamp), not when this thread got to it: a busy
            # process must not mistake its own queueing delay for a silent master.
            queued_s = min(max(time.time() - timestamp, 0.0), MAX_QUEUED_S)
            self._last_s = time.monotonic() - queued_s

    def lost(self, now_s: float) -> bool:
        """True once (per loss) if the producer has been silent longer than the timeout at ``now_s``
        (monotonic s)."""
        with self._lock:
            last = self._last_s
            if last is None or self.timeout_s <= 0.0 or now_s - last <= self.timeout_s:
                return False
            self._last_s = None
            return True
