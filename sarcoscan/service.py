"""Running a long-lived process until SIGINT/SIGTERM, then stopping it cleanly with exit 0."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType


def run_until_signal(body: Callable[[threading.Event], None]) -> int:
    """Run ``body(stop)`` with ``stop`` set on SIGINT or SIGTERM; returns exit status 0.

    ``body`` must return promptly once ``stop`` is set, leaving its devices safe and its files
    and sessions closed (it owns those in ``try/finally``).
    """
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        body(stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
