"""Motion of one simulated EPOS4: profile position (PPM) and cyclic synchronous position (CSP).

Positions are held in increments (float, reported rounded), velocities in increments/s and
accelerations in increments/s². Every limit is read live from the drive's dictionary through
:class:`DriveParameters` — the master may rewrite any of them by SDO — and multiplied by
``speed_scale`` so tests can run moves quickly. Callers hold the drive's lock.
"""

from __future__ import annotations

import math
import struct
from typing import Any

from shared_schema.devices.cia402 import (
    Controlword,
    Obj,
    Statusword,
    inc_s_from_rpm,
    interpolation_period_s,
    rpm_from_inc_s,
)

POSITION_EPS_INC = 0.5
DEFAULT_SYNC_PERIOD_S = 0.01
"""CSP period when neither 0x60C2 nor 0x1006 is set."""
US_PER_S = 1e6


class DriveParameters:
    """The drive's motion parameters, decoded from its ``LocalNode`` dictionary on each read."""

    def __init__(self, node: Any, quadcounts_per_rev: int, speed_scale: float) -> None:
        self.node = node
        self.quadcounts_per_rev = quadcounts_per_rev
        self.speed_scale = speed_scale

    def _unpack(self, fmt: str, index: int, subindex: int = 0) -> int:
        value: int = struct.unpack(fmt, self.node.get_data(index, subindex))[0]
        return value

    def inc_s(self, rpm: float) -> float:
        """Increments/s (scaled) of an EPOS4 velocity in rpm (or increments/s² of rpm/s)."""
        return inc_s_from_rpm(rpm, self.quadcounts_per_rev) * self.speed_scale

    def rpm(self, inc_s: float) -> float:
        """EPOS4 velocity (rpm, unscaled) of a speed in increments/s."""
        return rpm_from_inc_s(inc_s / self.speed_scale, self.quadcounts_per_rev)

    def limits_inc(self) -> tuple[int, int]:
        """Software position limits 0x607D (min, max), increments."""
        return self._unpack("<l", Obj.SOFTWARE_LIMITS, 1), self._unpack("<l", Obj.SOFTWARE_LIMITS, 2)

    def target_inc(self) -> int:
        """Target position 0x607A, increments."""
        return self._unpack("<l", Obj.TARGET_POSITION)

    def max_velocity_inc_s(self) -> float:
        """0x607F, increments/s."""
        return self.inc_s(self._unpack("<L", Obj.MAX_PROFILE_VELOCITY))

    def profile_velocity_inc_s(self) -> float:
        """0x6081, increments/s."""
        return self.inc_s(self._unpack("<L", Obj.PROFILE_VELOCITY))

    def profile_accel_inc_s2(self) -> float:
        """0x6083, increments/s²."""
        return self.inc_s(self._unpack("<L", Obj.PROFILE_ACCEL))

    def profile_decel_inc_s2(self) -> float:
        """0x6084, increments/s²."""
        return self.inc_s(self._unpack("<L", Obj.PROFILE_DECEL))

    def quick_stop_decel_inc_s2(self) -> float:
        """0x6085, increments/s²."""
        return self.inc_s(self._unpack("<L", Obj.QUICK_STOP_DECEL))

    def quick_stop_option(self) -> int:
        """0x605A."""
        return self._unpack("<h", Obj.QUICK_STOP_OPTION)

    def interpolation_period_s(self) -> float:
        """The CSP period (s): 0x60C2, or 0x1006 (µs) if 0x60C2 is unset."""
        value = self._unpack("B", Obj.INTERPOLATION_PERIOD, 1)
        if value:
            return interpolation_period_s(value, self._unpack("b", Obj.INTERPOLATION_PERIOD, 2))
        return self._unpack("<L", Obj.SYNC_PERIOD) / US_PER_S or DEFAULT_SYNC_PERIOD_S


class MotionProfiles:
    """The axis of one drive: where it is, how fast it goes, and the set-point it follows."""

    def __init__(self, params: DriveParameters, home_inc: float) -> None:
        self.params = params
        self.position_inc = home_inc
        self.velocity_inc_s = 0.0
        self.demand_inc = home_inc
        self.internal_limit = False
        self._ppm_target: float | None = None
        self._ppm_pending: float | None = None
        self._set_point_ack = False
        self._csp_goal = home_inc
        self._csp_velocity = 0.0

    # ------------------------------------------------------------------ set-points
    def drop_set_points(self) -> None:
        """Forget every PPM set-point (power stage off, fault, mode change)."""
        self._ppm_target = None
        self._ppm_pending = None
        self._set_point_ack = False

    def power_off(self) -> None:
        """The power stage is off: the motor stops where it is."""
        self.velocity_inc_s = 0.0
        self.drop_set_points()

    def hold(self) -> None:
        """Operation enabled: hold the current position until a set-point comes."""
        self.power_off()
        self._csp_goal = self.position_inc
        self._csp_velocity = 0.0
        self.demand_inc = self.position_inc

    def change_mode(self) -> None:
        """A new mode of operation: drop the set-points of the old one, keep moving as is."""
        self.drop_set_points()
        self._csp_goal = self.position_inc
        self._csp_velocity = 0.0

    def clamp_target(self, target_inc: float) -> float:
        """``target_inc`` within the software limits; flags the internal limit if it was outside."""
        lo, hi = self.params.limits_inc()
        clamped = min(hi, max(lo, target_inc))
        self.internal_limit = clamped != target_inc
        return clamped

    def ppm_handshake(self, controlword: int, previous: int) -> None:
        """PPM: a rising edge of bit 4 latches 0x607A (absolute or relative, now or after the
        current move) and raises the acknowledge; bit 4 low drops it (docs/protocols.md §3.3)."""
        if controlword & Controlword.NEW_SET_POINT and not previous & Controlword.NEW_SET_POINT:
            raw = float(self.params.target_inc())
            base = self._ppm_target if self._ppm_target is not None else self.position_inc
            target = self.clamp_target(base + raw if controlword & Controlword.RELATIVE else raw)
            if controlword & Controlword.CHANGE_IMMEDIATELY or self._ppm_target is None:
                self._ppm_target = target
                self._ppm_pending = None
            else:
                self._ppm_pending = target
            self._set_point_ack = True
        elif not controlword & Controlword.NEW_SET_POINT:
            self._set_point_ack = False

    def latch_csp_goal(self) -> None:
        """CSP, at a SYNC: take 0x607A as the goal to reach within one period, no faster than 0x607F.

        The actual position trails the command by about one period (the drive's interpolation lag).
        """
        goal = self.clamp_target(float(self.params.target_inc()))
        period_s = self.params.interpolation_period_s()
        vmax = self.params.max_velocity_inc_s()
        self._csp_goal = goal
        self._csp_velocity = max(-vmax, min(vmax, (goal - self.position_inc) / period_s))

    def ppm_status(self, halt: bool) -> int:
        """Statusword bits 10 and 12 in PPM: target reached (or, with halt, standstill) and ack."""
        bits = Statusword.SET_POINT_ACK if self._set_point_ack else Statusword(0)
        halted = halt and self.velocity_inc_s == 0.0
        if halted or (self._ppm_target is None and self._ppm_pending is None):
            bits |= Statusword.TARGET_REACHED  # with halt: "velocity reached zero" (CiA 402)
        return int(bits)

    # ------------------------------------------------------------------ integration
    def ramp_to_stop(self, decel_inc_s2: float, dt_s: float) -> None:
        """Brake at ``decel_inc_s2`` for ``dt_s``, down to standstill."""
        v = self.velocity_inc_s
        dv = decel_inc_s2 * dt_s
        v = 0.0 if abs(v) <= dv else v - math.copysign(dv, v)
        self.position_inc += 0.5 * (self.velocity_inc_s + v) * dt_s
        self.velocity_inc_s = v
        self.demand_inc = self.position_inc

    def step_ppm(self, dt_s: float, halt: bool) -> None:
        """PPM for ``dt_s``: a trapezoid from 0x6081/0x6083/0x6084 to the latched target."""
        accel = self.params.profile_accel_inc_s2()
        decel = self.params.profile_decel_inc_s2()
        if halt or self._ppm_target is None:
            self.ramp_to_stop(decel, dt_s)
            return
        vmax = min(self.params.profile_velocity_inc_s(), self.params.max_velocity_inc_s())
        if vmax <= 0.0 or accel <= 0.0 or decel <= 0.0:
            return  # a zero profile parameter: the drive does not move (EPOS4 refuses the set-point)
        remaining = self._ppm_target - self.position_inc
        v = self.velocity_inc_s
        direction = math.copysign(1.0, remaining) if remaining else 0.0
        # The fastest speed at the end of this step from which the decel still stops at the
        # target, counting the distance the step itself covers (average of old and new).
        ahead = max(0.0, v * direction)
        c = 2.0 * decel * abs(remaining) - decel * dt_s * ahead
        disc = (decel * dt_s) ** 2 + 4.0 * c
        v_stop = max(0.0, (math.sqrt(disc) - decel * dt_s) / 2.0) if disc > 0.0 else 0.0
        v_wanted = direction * min(vmax, v_stop)
        if v_wanted > v:
            v = min(v_wanted, v + (accel if v >= 0 else decel) * dt_s)
        else:
            v = max(v_wanted, v - (accel if v <= 0 else decel) * dt_s)
        step = 0.5 * (self.velocity_inc_s + v) * dt_s
        if abs(remaining) <= POSITION_EPS_INC or (direction and step * direction >= abs(remaining)):
            self.position_inc = self._ppm_target
            self.velocity_inc_s = 0.0
            self._ppm_target, self._ppm_pending = self._ppm_pending, None
        else:
            self.position_inc += step
            self.velocity_inc_s = v
        self.demand_inc = self.position_inc

    def step_csp(self, dt_s: float) -> None:
        """CSP for ``dt_s``: toward the goal latched at the last SYNC, at the latched velocity."""
        remaining = self._csp_goal - self.position_inc
        step = self._csp_velocity * dt_s
        if step == 0.0 or abs(step) >= abs(remaining) or math.copysign(1.0, step) != math.copysign(1.0, remaining):
            self.position_inc = self._csp_goal
            self.velocity_inc_s = 0.0
            self._csp_velocity = 0.0
        else:
            self.position_inc += step
            self.velocity_inc_s = self._csp_velocity
        self.demand_inc = self._csp_goal

    def enforce_limits(self, before_inc: float) -> None:
        """Stop at a software limit; never move further out. An axis already outside (the master
        narrowed 0x607D) stays where it is rather than jumping to the limit."""
        lo, hi = self.params.limits_inc()
        if self.position_inc > hi and self.position_inc > before_inc:
            self.position_inc = max(before_inc, float(hi))
        elif self.position_inc < lo and self.position_inc < before_inc:
            self.position_inc = min(before_inc, float(lo))
        else:
            return
        self.velocity_inc_s = 0.0
        self.internal_limit = True
