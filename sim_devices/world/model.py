"""The World: mechanism + phantom + contact, stepped at a fixed rate on its own thread.

Each step reads the drives' motor positions (a :class:`MotorSource`), turns them into true joint
positions (end stops, the ψ cable), places the probe (paper Eq. 3), and computes the contact,
the force, what the F/T sensor and the AHRS feel, and the true muscle thickness under the probe.
The step thread keeps absolute deadlines (``t_k = t_0 + k/rate``) so the rate does not drift;
a late step is taken late. After a stall longer than ``RESYNC_PERIODS`` periods (the machine was
busy) the schedule restarts from now instead of firing the missed steps in a burst — each is
counted in ``overruns``. Snapshots
are immutable and swapped under a lock, so :meth:`World.snapshot` is thread-safe and cheap.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

from shared_schema.robot import Robot
from shared_schema.threads import Workers
from sim_devices.world.disturbance import TissueFault, TissueFaultKind, TissueFaults
from sim_devices.world.interfaces import BeamProfile, MotorSource, WorldSnapshot
from sim_devices.world.mechanism import Mechanism, contact_torque_nm, gravity_torque_nm, probe_pose_mm
from sim_devices.world.phantom import Phantom
from sim_devices.world.tissue import (
    PhantomScene,
    contact_geometry,
    normal_force_n,
    sensor_wrench,
    true_muscle_thickness_mm,
)

log = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 250.0
MIN_RATE_HZ = 200.0
RATE_FILTER_TAU_S = 0.02
"""Low-pass time constant of the indentation rate (s): the drives' positions arrive in steps."""

RESYNC_PERIODS = 5
"""A step later than this many periods restarts the schedule (no burst of catch-up steps)."""

FRAME_TILT_OFFSET_DEG = 90.0  # the AHRS on the roll frame reads θ + ψ − 90° (docs/control.md)

StepListener = Callable[[WorldSnapshot], None]


class World:
    """The simulated physical world (implements :class:`WorldView`)."""

    def __init__(self, robot: Robot, phantom: Phantom, motors: MotorSource,
                 rate_hz: float = DEFAULT_RATE_HZ, clock: Callable[[], float] = time.time,
                 on_step: StepListener | None = None) -> None:
        if not rate_hz >= MIN_RATE_HZ:
            raise ValueError(f"world rate must be >= {MIN_RATE_HZ} Hz, got {rate_hz}")
        self.robot = robot
        self.base_phantom = phantom
        self.motors = motors
        self.rate_hz = rate_hz
        self.clock = clock
        self.on_step = on_step
        self.tissue_faults = TissueFaults()
        self.mechanism = Mechanism(robot)
        self._lock = threading.Lock()
        self._workers = Workers("world")
        self._phantom = phantom
        self._prev_t_s: float | None = None
        self._prev_indent_mm = 0.0
        self._rate_mm_s = 0.0
        self._roll_torque_nm = 0.0
        self._extra_faults: tuple[str, ...] = ()
        self.steps = 0
        self.overruns = 0
        self._snapshot = self.step()

    # ------------------------------------------------------------------ stepping
    def step(self, t_s: float | None = None) -> WorldSnapshot:
        """Advance the world to ``t_s`` (epoch s; default: the clock) and return the new snapshot."""
        t = self.clock() if t_s is None else t_s
        dt = 0.0 if self._prev_t_s is None else max(0.0, t - self._prev_t_s)
        phantom = self.tissue_faults.apply(self.base_phantom, t)
        joints = self.mechanism.joints(self.motors.motor_positions(), self._roll_torque_nm)
        px, py, axis = probe_pose_mm(self.robot, joints.theta_deg, joints.r_mm, joints.psi_deg)
        contact = contact_geometry(phantom, joints.z_mm, px, py, axis)
        indent = contact.indentation_mm
        if dt > 0.0:
            raw_rate = (indent - self._prev_indent_mm) / dt
            alpha = dt / (RATE_FILTER_TAU_S + dt)
            self._rate_mm_s += alpha * (raw_rate - self._rate_mm_s)
        if not contact.in_contact:
            self._rate_mm_s = 0.0
        force = normal_force_n(phantom.stiffness_n_per_mm, indent, self._rate_mm_s)
        sensor_f, sensor_t = sensor_wrench(self.robot, axis, force, contact.normal)
        # the cable feels this step's torque on the next step (no algebraic loop)
        self._roll_torque_nm = gravity_torque_nm(self.robot, axis) + contact_torque_nm(
            self.robot, axis, force, contact.normal)
        thickness = (true_muscle_thickness_mm(phantom, joints.z_mm, px, py, axis)
                     if contact.in_contact else None)
        on = contact.in_contact
        snap = WorldSnapshot(
            t_s=t, z_mm=joints.z_mm, theta_deg=joints.theta_deg, r_mm=joints.r_mm,
            psi_deg=joints.psi_deg, psi_motor_deg=joints.psi_motor_deg,
            contact=on, force_n=force, indentation_mm=indent if on else None,
            contact_x_mm=contact.surface_x_mm if on else None,
            contact_y_mm=contact.surface_y_mm if on else None,
            normal_error_deg=contact.normal_error_deg if on else None,
            muscle_thickness_mm=thickness,
            probe_x_mm=px, probe_y_mm=py, probe_axis_deg=axis,
            sensor_force_n=sensor_f, sensor_torque_nm=sensor_t,
            frame_tilt_deg=joints.theta_deg + joints.psi_deg - FRAME_TILT_OFFSET_DEG,
            faults=self._extra_faults + self.tissue_faults.labels(),
        )
        self._prev_t_s, self._prev_indent_mm = t, indent
        with self._lock:
            self._snapshot = snap
            self._phantom = phantom
        self.steps += 1
        if self.on_step is not None:
            self.on_step(snap)
        return snap

    def start(self) -> None:
        """Run :meth:`step` at ``rate_hz`` on a daemon thread until :meth:`stop` (once per world)."""
        if self._workers.started:
            return
        self._workers.start(self._run, "step")

    def stop(self) -> None:
        """Stop the step thread (safe to call twice, or before :meth:`start`)."""
        self._workers.stop()

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        start = time.monotonic()
        k = 0
        stop = self._workers.stop_event
        while not stop.is_set():
            k += 1
            deadline = start + k * period
            delay = deadline - time.monotonic()
            if delay > 0.0:
                if stop.wait(delay):
                    break
            elif delay < -RESYNC_PERIODS * period:
                self.overruns += 1
                start, k = time.monotonic(), 0
            try:
                self.step()
            except Exception:  # a broken step must not kill the world silently: log and go on
                log.exception("world step failed")

    # ------------------------------------------------------------------ WorldView
    def snapshot(self) -> WorldSnapshot:
        """The latest world state (thread-safe)."""
        with self._lock:
            return self._snapshot

    def phantom(self) -> Phantom:
        """The phantom as the faults make it now (moved, stiffened)."""
        with self._lock:
            return self._phantom

    def scan_scene(self) -> tuple[WorldSnapshot, PhantomScene]:
        """The latest world state and the probe's pose on the phantom as it was at that step."""
        with self._lock:
            snap, phantom = self._snapshot, self._phantom
        return snap, PhantomScene(phantom, snap.z_mm, snap.probe_x_mm, snap.probe_y_mm, snap.probe_axis_deg)

    def target_centre_mm(self) -> tuple[float, float, float]:
        """Where the calibration sphere on the probe clip is now (robot mm): the true joints after the
        ψ cable and the true H (the build's), so a routine that locates it sees the rig as built."""
        snap = self.snapshot()
        return self.robot.target.centre_mm(snap.z_mm, snap.theta_deg, snap.r_mm, snap.theta_deg + snap.psi_deg,
                                           self.robot.probe_offset_mm)

    def beam_profiles(self, n_lines: int, aperture_mm: float, depth_mm: float) -> tuple[BeamProfile, ...]:
        """Segments along ``n_lines`` scan lines across ``aperture_mm`` down to ``depth_mm``, now (mm)."""
        return self.scan_scene()[1].beam_profiles(n_lines, aperture_mm, depth_mm)

    # ------------------------------------------------------------------ faults
    def set_device_faults(self, labels: tuple[str, ...]) -> None:
        """The device-side faults in force (shown in the snapshot's ``faults``)."""
        self._extra_faults = tuple(labels)

    def apply_tissue_fault(self, spec: TissueFault) -> None:
        """Apply ``tissue_stiffen``, ``patient_move`` or ``clear`` (the tissue part of it).

        ValueError for any other fault: those belong to a device emulator, not to the world.
        """
        t = self.clock()
        if spec.name == TissueFaultKind.STIFFEN:
            if spec.factor is None:
                raise ValueError(f"{spec.label}: a stiffening needs a factor")
            self.tissue_faults.stiffen(spec.factor, spec.ramp_s, spec.label, t)
        elif spec.name == TissueFaultKind.PATIENT_MOVE:
            if spec.distance_mm is None or spec.speed_mm_s is None:
                raise ValueError(f"{spec.label}: a patient move needs a distance and a speed")
            self.tissue_faults.move(spec.distance_mm, spec.speed_mm_s, self._towards_probe(), spec.label, t)
        elif spec.name == TissueFaultKind.CLEAR:
            self.tissue_faults.clear()
        else:
            raise ValueError(f"{spec.name} is not a tissue fault")

    def _towards_probe(self) -> tuple[float, float]:
        """Unit skin normal under the probe now: the direction the skin moves in ``patient_move``."""
        snap = self.snapshot()
        nx, ny = self.phantom().normal_at(snap.probe_x_mm, snap.probe_y_mm)
        norm = math.hypot(nx, ny)
        return nx / norm, ny / norm
