"""Running a long-lived process until SIGINT/SIGTERM, then stopping it cleanly with exit 0."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Protocol, TypeVar

from shared_schema.endpoints import RigEndpoints, load_endpoints

log = logging.getLogger(__name__)

_POLL_S = 0.5
"""How often a waiting body looks at the stop event (s); a timed wait keeps signals prompt."""


class HostConfig(Protocol):
    """A host's config that can be pointed at a (simulated) rig's endpoints file."""

    def with_endpoints(self: C, ep: RigEndpoints) -> C: ...


C = TypeVar("C", bound=HostConfig)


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


def add_host_arguments(p: argparse.ArgumentParser, host: str) -> None:
    """``--config`` and ``--endpoints``, the options every host command takes."""
    p.add_argument("--config", help=f"{host} host config (TOML)")
    p.add_argument("--endpoints", help="the rig's endpoints file (simulated rig)")


def load_host_config(load: Callable[[str | None], C], args: argparse.Namespace) -> C:
    """The host config of ``--config`` (``load(None)``: the defaults), pointed at ``--endpoints`` if given."""
    config = load(args.config)
    return config.with_endpoints(load_endpoints(args.endpoints)) if args.endpoints else config
