"""Fixtures shared by the EPOS4 contract tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from shared_schema.robot import Robot
from sim_devices.emulators.epos4 import DriveBusEmulator

EPOS4_SPEED_SCALE = 10.0
"""The emulated drives move 10x faster: these tests are about the protocol, not about speed."""


@pytest.fixture
def emulator(robot: Robot) -> Iterator[DriveBusEmulator]:
    """Four emulated EPOS4 drives behind a socketcand server on loopback; ``robot`` comes from the test module."""
    emu = DriveBusEmulator(robot, speed_scale=EPOS4_SPEED_SCALE)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()
