"""Running a long-lived process until SIGINT/SIGTERM, then stopping it cleanly with exit 0."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Protocol

log = logging.getLogger(__name__)

_POLL_S = 0.5
"""How often a waiting body looks at the stop event (s); a timed wait keeps signals prompt."""


class Node(Protocol):
    """A host's node: ``start`` brings it up, ``stop`` makes it safe and closes it (safe twice)."""

    def start(self) -> None: ...

    def stop(self) -> None: ...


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


def run_node(node: Node, stop: threading.Event, banner: str) -> None:
    """Start ``node``, log ``banner``, wait until ``stop`` is set, then stop the node (also after an error)."""
    try:
        node.start()
        log.info("%s", banner)
        while not stop.wait(_POLL_S):
            pass
    finally:
        node.stop()
