"""Fixtures and helpers shared by the contract tests: a world the test sets, the robot, polling.

EPOS4: one emulator fixture for both EPOS4 modules. Sensors (Net F/T, myAHRS+): a ``WorldView``
whose snapshot the test sets, the stall check both stream drivers must pass.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import pytest

from control_host.drivers.stream import StreamDriver
from shared_schema.robot import Robot, load_robot
from sim_devices.emulators.epos4 import DriveBusEmulator
from sim_devices.world.interfaces import BeamProfile, WorldSnapshot

EPOS4_SPEED_SCALE = 10.0
"""The emulated drives move 10x faster: these tests are about the protocol, not about speed."""

Vec3 = tuple[float, float, float]


@pytest.fixture
def robot() -> Robot:
    """The packaged robot description (a module may override it)."""
    return load_robot()


@pytest.fixture
def emulator(robot: Robot) -> Iterator[DriveBusEmulator]:
    """Four emulated EPOS4 drives behind a socketcand server on loopback (modules for other devices override it)."""
    with DriveBusEmulator(robot, speed_scale=EPOS4_SPEED_SCALE) as emu:
        yield emu


def world_snapshot(force_n: Vec3 = (0.0, 0.0, 0.0), torque_nm: Vec3 = (0.0, 0.0, 0.0),
                   tilt_deg: float = 0.0) -> WorldSnapshot:
    """A world state with the given sensor load (N, N·m) and frame tilt (deg); everything else neutral."""
    return WorldSnapshot(t_s=time.time(), z_mm=0.0, theta_deg=90.0, r_mm=60.0, psi_deg=0.0, psi_motor_deg=0.0,
                         contact=False, force_n=0.0, indentation_mm=None, contact_x_mm=None, contact_y_mm=None,
                         normal_error_deg=None, muscle_thickness_mm=None, probe_x_mm=0.0, probe_y_mm=0.0,
                         probe_axis_deg=90.0, sensor_force_n=force_n, sensor_torque_nm=torque_nm,
                         frame_tilt_deg=tilt_deg, faults=())


class SetWorld:
    """A WorldView whose snapshot the test sets (a test input, not a mocked device)."""

    def __init__(self, snap: WorldSnapshot) -> None:
        self._lock = threading.Lock()
        self._snap = snap

    def set(self, snap: WorldSnapshot) -> None:
        """Replace the state the emulators read from now on."""
        with self._lock:
            self._snap = snap

    def snapshot(self) -> WorldSnapshot:
        with self._lock:
            return self._snap

    def beam_profiles(self, n_lines: int, aperture_mm: float, depth_mm: float) -> tuple[BeamProfile, ...]:
        return ()


def wait_until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` (s) passes (generous: the box may be loaded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


class StallableDevice(Protocol):
    """An emulator with the ``*_stall`` fault."""

    def stall(self, on: bool) -> None: ...


def assert_driver_sees_stall(driver: StreamDriver[Any], device: StallableDevice) -> None:
    """A silent sensor makes the driver stale within 0.3 s (the last sample is kept); it recovers after."""
    driver.wait_for_sample(5.0)
    assert not driver.stale(1.0)
    device.stall(True)
    time.sleep(0.6)
    assert driver.stale(0.3)
    assert driver.latest() is not None  # the last sample is kept, just old
    device.stall(False)
    driver.wait_for_sample(5.0)
    assert not driver.stale(1.0)
