"""What one control cycle produces and what drives it: phases, commands, the controller protocol.

A controller (:class:`control_host.scan_controller.ScanController`, the stiffness routine's
``StiffnessController``) turns one cycle's measurements into a :class:`Command`; the cycle runner
(:func:`control_host.runner.run_cycles`) sends it, and on a safety trip stops asking the
controller and runs the safety retract (:class:`control_host.retract.Retractor`) from where the
controller says (:meth:`CycleController.retract_from`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol

from control_host.gravity import Feedback
from control_host.rig_io import Measurements
from control_host.safety import FaultCode
from shared_schema.messages import JointPose, ScanPhase

MAX_STEP_DT_S = 0.1               # a longer gap (a stall) is integrated as this long, s (retract)
MAX_STEP_PERIODS = 2.0            # θ, the approach and the PI advance at most this many periods per cycle
ARRIVE_TOL_MM = 0.5               # measured r this close to a goal counts as arrived


class ControlPhase(enum.IntEnum):
    """Where a controller is within its motion."""

    APPROACH = 1
    SETTLE = 2
    SWEEP = 3
    PUSH = 4        # stiffness routine
    HOLD = 5        # stiffness routine
    LIFT_OFF = 6
    RETRACT = 7     # safety retract
    DONE = 8


SCAN_PHASE_OF: dict[ControlPhase, ScanPhase] = {
    ControlPhase.APPROACH: ScanPhase.APPROACH, ControlPhase.SETTLE: ScanPhase.APPROACH,
    ControlPhase.SWEEP: ScanPhase.SWEEP, ControlPhase.PUSH: ScanPhase.SWEEP,
    ControlPhase.HOLD: ScanPhase.SWEEP, ControlPhase.LIFT_OFF: ScanPhase.LIFT_OFF,
    ControlPhase.RETRACT: ScanPhase.RETRACTING, ControlPhase.DONE: ScanPhase.LIFT_OFF,
}
"""The wire phase (ScanStatus/ControlState) of each controller phase."""


@dataclass(frozen=True)
class Failure:
    """Why a controller gave up (it then lifts off by itself)."""

    code: FaultCode
    reason: str


@dataclass(frozen=True)
class Command:
    """One cycle's output: the set-point to send, and where the controller is."""

    pose: JointPose
    planned: JointPose | None
    phase: ControlPhase
    correction_mm: float = 0.0
    psi_correction_deg: float = 0.0
    progress: float = 0.0            # 0..1 within this controller's motion
    done: bool = False
    quick_stop: bool = False         # retract timed out: stop the drives


@dataclass(frozen=True)
class RetractFrom:
    """Where a safety retract starts: the pose to hold (z, θ, ψ; r retracts from its r, mm), the r
    (mm) an open-loop retract goes back to (the stand-off), and what each retract command reports
    (the planned pose, the progress 0..1)."""

    hold: JointPose
    r_goal_mm: float
    planned: JointPose | None = None
    progress: float = 0.0


class PhasedController:
    """What every controller keeps: its phase, when it entered it (loop time, s), and why it gave
    up, if it did (it then lifts off by itself)."""

    def __init__(self) -> None:
        self._phase = ControlPhase.APPROACH
        self._phase_t = 0.0
        self._failure: Failure | None = None

    @property
    def phase(self) -> ControlPhase:
        """The current phase."""
        return self._phase

    @property
    def failure(self) -> Failure | None:
        """Why the controller gave up, if it did."""
        return self._failure

    def _enter(self, phase: ControlPhase, t_s: float) -> None:
        self._phase = phase
        self._phase_t = t_s

    def _fail(self, t_s: float, code: FaultCode, reason: str) -> None:
        self._failure = Failure(code, reason)
        self._enter(ControlPhase.LIFT_OFF, t_s)


class CycleController(Protocol):
    """What :func:`control_host.runner.run_cycles` drives."""

    @property
    def failure(self) -> Failure | None:
        """Why the controller gave up, if it did."""
        ...

    def step(self, t_s: float, meas: Measurements, feedback: Feedback) -> Command:
        """One cycle at loop time ``t_s`` (s)."""
        ...

    def retract_from(self) -> RetractFrom:
        """Where a safety retract starts now (the last commanded pose, or the start if none yet)."""
        ...


def clamp(value: float, lo: float, hi: float) -> float:
    """``value`` limited to [lo, hi]."""
    return min(hi, max(lo, value))
