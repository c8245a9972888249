"""The temporal calibration: how late the ultrasound frames are stamped, against the drives' positions.

Routine (``sarcoscan calibrate temporal``; docs/calibration.md). At θ = 90°, ψ = 0 (the probe
vertical over the top of the thigh or phantom, as the stiffness routine stands), mid-way along the
Z stroke, the probe approaches until first contact, pushes on to :data:`PRELOAD_N`, then moves r
periodically, r(t) = r_c − A·(1 − cos 2πt/T) (A = :data:`AMPLITUDE_MM`, T = :data:`PERIOD_S`,
:data:`N_PERIODS` periods: smooth at both ends, never less pushed than at r_c, so contact holds),
and lifts off. All of it runs in CSP under the safety supervisor, like the stiffness routine.

Each cycle logs the drives' r with its TPDO receive time — the time the pose tags carry. Pushed in by
Δr, the tissue under the face is compressed by Δr, and the echoes below the skin come up in the image
by about as much: the imaging host measures, per frame, how far the image moved along its depth
(imaging_host/frame_motion.py), stamped with the frames' own stamps. With d the delay between a
frame's acquisition and its stamp, as seen on the control host's clock,

    shift_i = a + b·r(t_i − d)

for frames stamped t_i. For each d, a and b follow by linear least squares; d is the one with the
least squared residual (a 1 ms grid over [:data:`MIN_DELAY_S`, :data:`MAX_DELAY_S`], refined by
SciPy's bounded scalar minimiser), with b > 0: the image moves with the push, never against it.
This is the approach of PLUS's temporal calibration (a periodic motion seen by both streams, the lag
that best aligns them), with the alignment done on the signals themselves rather than normalised
copies: the gain b (image mm per mm of r) is itself a check that the image followed the probe.

What d holds: the frames' latency to the probe PC, the probe PC's clock offset, minus the delay of the
drives' TPDOs — exactly the correction the pose tagging needs, whatever its parts. Its SD follows from
the residual and the signal's slope (σ_d = σ / (b·√Σ ṙ²)). The period (0.8 s) is twice the largest delay
searched: a fit a period away lies outside the range, and half a period away needs b < 0, which is refused.
"""

from __future__ import annotations

import concurrent.futures
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize_scalar

from control_host.calibration import CalibrationRejected, CalibrationStopped, watched_wait
from control_host.clock import Clock
from control_host.config import ControlConfig
from control_host.cycle import ControlPhase, RetractFrom
from control_host.gravity import FeedbackModel
from control_host.in_air import Abort, InAir
from control_host.loop_timer import LoopTimer
from control_host.radial_push import RadialPushController
from control_host.rig_io import MoveWatch, RigIO
from control_host.runner import CycleReport, run_cycles
from control_host.safety import ExternalSignals, FaultCode, SafetySupervisor
from shared_schema import messages as m
from shared_schema.config import NonNegative, NonNegativeInt, load_dataclass
from shared_schema.errors import ConfigError, DeviceError, SarcoscanError
from shared_schema.messages import JointPose
from shared_schema.robot import Robot

TEMPORAL_SECTION = m.CalibrationRoutine.TEMPORAL.value
THETA_DEG = 90.0
PSI_DEG = 0.0
PRELOAD_N = 1.5
"""The force (N) the periodic motion starts from: well in contact on the softest thigh of the paper's
Table 2 (0.27 N/mm) and, with the push's 1.5 mm on the stiffest (0.90 N/mm), below 3 N."""
AMPLITUDE_MM = 1.0
"""A in r(t) = r_c − A·(1 − cos 2πt/T): the probe goes 2A = 2 mm in and back each period (mm)."""
PERIOD_S = 0.8
N_PERIODS = 8
MAX_PRELOAD_PUSH_MM = 15.0
"""Beyond first contact without reaching the preload: give up (the softest thigh needs about 6 mm)."""
MIN_DELAY_S = -0.1
MAX_DELAY_S = 0.4
"""The delays searched (s): 20–80 ms of a probe PC's latency and a few ms of clock offset lie well
inside; a larger one is a clock that is not synchronised (deploy/ runs chrony), not a latency."""
MOTION_TIMEOUT_S = 10.0

# The bounds a fit must meet to be stored (set on variation seeds 0–999, docs/calibration.md)
MIN_FRAMES = 60
"""Fewer frames than this in the window (eight periods at 30 frames/s give about 190; the simulated
probe on a loaded 2-core machine, whose renderer then falls behind, gave 88): the probe stream dropped
most of its frames, and the estimate would rest on fewer than 7 frames a period."""
MIN_R_SQUARED = 0.9
"""The image must follow the push: the shift explained by r at the best delay."""
GAIN_RANGE = (0.3, 1.5)
"""Image shift per mm of r (b): about 1 when the tissue under the face takes the whole push."""
MAX_DELAY_SD_S = 0.002
"""The delay's standard error must be below this (s): the bench's goal is 2 ms."""


@dataclass(frozen=True)
class TemporalCalibration:
    """The temporal section: the frames' delay (s) with its standard error (s), the gain b (image mm per
    r mm), the fraction of the shift's variance r explains, the RMS residual (mm) over ``n_frames``,
    and the push's amplitude A (mm) and period (s)."""

    frame_delay_s: float
    frame_delay_sd_s: NonNegative = 0.0
    gain: float = 1.0
    r_squared: float = 1.0
    residual_rms_mm: NonNegative = 0.0
    n_frames: NonNegativeInt = 0
    amplitude_mm: NonNegative = AMPLITUDE_MM
    period_s: NonNegative = PERIOD_S

    def to_section(self) -> dict[str, Any]:
        """As the calibration file stores it."""
        return asdict(self)

    def text(self) -> str:
        """One line for the operator."""
        return (f"ultrasound frames stamped {self.frame_delay_s * 1e3:.1f} ± {self.frame_delay_sd_s * 1e3:.1f} ms "
                f"after acquisition; image moved {self.gain:.2f} mm per mm of r (R² {self.r_squared:.3f}, residual "
                f"{self.residual_rms_mm:.3f} mm over {self.n_frames} frames)")


def _linear_fit(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64]) -> tuple[float, float, float]:
    """(a, b, sum of squared residuals) of y ≈ a + b·x."""
    xc, yc = x - x.mean(), y - y.mean()
    sxx = float(np.dot(xc, xc))
    b = float(np.dot(xc, yc)) / sxx if sxx > 0 else 0.0
    a = float(y.mean()) - b * float(x.mean())
    res = yc - b * xc
    return a, b, float(np.dot(res, res))


def fit_frame_delay(frame_t_s: npt.ArrayLike, shift_mm: npt.ArrayLike, r_t_s: npt.ArrayLike,
                    r_mm: npt.ArrayLike) -> TemporalCalibration:
    """The delay d (s) for which shift ≈ a + b·r(t − d), b > 0 (module docstring). ``frame_t_s`` are
    the frames' stamps and ``r_t_s`` the positions' (both s, one clock and origin); only frames whose
    t − d lies within the logged r for every searched d take part, so each d is judged on the same
    frames. CalibrationRejected when too few frames take part or no d gives b > 0."""
    ft = np.asarray(frame_t_s, dtype=np.float64)
    fs = np.asarray(shift_mm, dtype=np.float64)
    rt = np.asarray(r_t_s, dtype=np.float64)
    rv = np.asarray(r_mm, dtype=np.float64)
    if not (len(ft) == len(fs) and len(rt) == len(rv) and len(rt) >= 2):
        raise CalibrationRejected("the temporal calibration needs frames and at least two positions")
    if not (np.all(np.isfinite(ft)) and np.all(np.isfinite(fs)) and np.all(np.isfinite(rt))
            and np.all(np.isfinite(rv)) and np.all(np.diff(rt) > 0)):
        raise CalibrationRejected("the temporal calibration's samples must be finite, positions in time order")
    use = (ft - MAX_DELAY_S >= rt[0]) & (ft - MIN_DELAY_S <= rt[-1])
    ft, fs = ft[use], fs[use]
    if len(ft) < MIN_FRAMES:
        raise CalibrationRejected(f"{len(ft)} ultrasound frames overlap the push (need {MIN_FRAMES}): did the "
                                  "probe stream drop frames?")

    def sse(d: float) -> float:
        _, b, s = _linear_fit(np.interp(ft - d, rt, rv), fs)
        return s if b > 0 else math.inf

    grid = np.arange(MIN_DELAY_S, MAX_DELAY_S + 1e-9, 0.001)
    costs = np.array([sse(float(d)) for d in grid])
    if not np.any(np.isfinite(costs)):
        raise CalibrationRejected("the image did not move with the push at any delay (gain ≤ 0): is the probe "
                                  "on the skin, the image live?")
    k = int(np.argmin(costs))
    lo, hi = float(grid[max(0, k - 1)]), float(grid[min(len(grid) - 1, k + 1)])
    best = minimize_scalar(sse, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    d = float(best.x) if math.isfinite(float(best.fun)) and float(best.fun) <= costs[k] else float(grid[k])
    r_at = np.interp(ft - d, rt, rv)
    _, b, s = _linear_fit(r_at, fs)
    n = len(ft)
    sigma = math.sqrt(s / max(1, n - 3))
    total = float(np.sum((fs - fs.mean()) ** 2))
    slope = np.gradient(rv, rt)                       # ṙ (mm/s) at the logged positions
    rdot = np.interp(ft - d, rt, slope)
    info = b * b * float(np.dot(rdot, rdot))
    sd = sigma / math.sqrt(info) if info > 0 else math.inf
    return TemporalCalibration(frame_delay_s=d, frame_delay_sd_s=sd, gain=b,
                               r_squared=1.0 - s / total if total > 0 else 0.0, residual_rms_mm=sigma, n_frames=n)


def check_temporal_calibration(cal: TemporalCalibration) -> None:
    """CalibrationRejected unless the image followed the push closely and the delay is well determined
    and inside the searched range (the bounds above; a NaN fails)."""
    if not cal.n_frames >= MIN_FRAMES:
        raise CalibrationRejected(f"only {cal.n_frames} frames (need {MIN_FRAMES}): nothing stored")
    if not (cal.r_squared >= MIN_R_SQUARED and GAIN_RANGE[0] <= cal.gain <= GAIN_RANGE[1]):
        raise CalibrationRejected(f"the image did not follow the push (R² {cal.r_squared:.2f}, need "
                                  f"{MIN_R_SQUARED}; {cal.gain:.2f} mm per mm of r, need {GAIN_RANGE[0]}–"
                                  f"{GAIN_RANGE[1]}): did the subject move, the probe slip? Nothing stored")
    if not MIN_DELAY_S + 0.002 <= cal.frame_delay_s <= MAX_DELAY_S - 0.002:
        raise CalibrationRejected(f"the frame delay {cal.frame_delay_s * 1e3:.0f} ms is at the edge of the range "
                                  f"searched ({MIN_DELAY_S * 1e3:.0f} to {MAX_DELAY_S * 1e3:.0f} ms): are the "
                                  "probe PC's and this host's clocks synchronised? Nothing stored")
    if not cal.frame_delay_sd_s <= MAX_DELAY_SD_S:
        raise CalibrationRejected(f"the frame delay is not well determined (± {cal.frame_delay_sd_s * 1e3:.1f} ms, "
                                  f"bound {MAX_DELAY_SD_S * 1e3:g} ms): nothing stored")


def temporal_from_section(section: Any, where: str) -> float | None:
    """The frame delay (s) of a calibration file's temporal section, else (None) none."""
    if section is None:
        return None
    cal = load_dataclass(TemporalCalibration, dict(section), f"{where}: bad temporal section",
                         prefix=f"{TEMPORAL_SECTION}.")
    if not (math.isfinite(cal.frame_delay_s) and abs(cal.frame_delay_s) <= m.MAX_FRAME_DELAY_S):
        raise ConfigError(f"{where}: bad temporal section: frame_delay_s must be within "
                          f"±{m.MAX_FRAME_DELAY_S:g} s, got {cal.frame_delay_s}")
    return cal.frame_delay_s


class PushCycleController(RadialPushController):
    """Approach → push to the preload → periodic push (HOLD) → lift off, at fixed Z, θ = 90°, ψ = 0 (CSP)."""

    def __init__(self, z_mm: float, config: ControlConfig, robot: Robot) -> None:
        super().__init__(config, robot)
        self._z = z_mm
        self.r_centre_mm: float | None = None
        self.completed_periodic = False

    def _pose(self, r_mm: float) -> JointPose:
        return JointPose(z_mm=self._z, theta_deg=THETA_DEG, r_mm=r_mm, psi_deg=PSI_DEG)

    def retract_from(self) -> RetractFrom:
        """A safety retract holds θ = 90°, ψ = 0 and goes back to the stand-off above first contact."""
        r_max = self._robot.joint("r").max
        r = self._r_cmd if self._r_cmd is not None else r_max
        base = self.r_contact_mm
        goal = min(r_max, base + self._cfg.standoff_mm) if base is not None else r_max
        return RetractFrom(hold=self._pose(r), r_goal_mm=goal)

    @property
    def pushing_periodically(self) -> bool:
        """True in the periodic push (the cycles whose positions the fit uses)."""
        return self._phase is ControlPhase.HOLD

    def _advance(self, t_s: float, dt_s: float, force_n: float, r_meas_mm: float) -> None:
        assert self._r_cmd is not None
        cfg = self._cfg
        r_min = self._robot.joint("r").min
        if self._phase is ControlPhase.APPROACH:
            if self._approach(t_s, dt_s, force_n, r_meas_mm, "temporal calibration"):
                self._enter(ControlPhase.PUSH, t_s)
        elif self._phase is ControlPhase.PUSH:
            if force_n >= PRELOAD_N:
                self.r_centre_mm = self._r_cmd
                self._enter(ControlPhase.HOLD, t_s)
                return
            self._r_cmd = max(r_min, self._r_cmd - cfg.approach_contact_speed_mm_s * dt_s)
            pushed = (self.r_contact_mm if self.r_contact_mm is not None else r_meas_mm) - self._r_cmd
            if self._r_cmd <= r_min + 2 * AMPLITUDE_MM:
                self._fail(t_s, FaultCode.COMMAND_LIMIT, "temporal calibration: the push would leave the r stroke")
            elif pushed > MAX_PRELOAD_PUSH_MM:
                self._fail(t_s, FaultCode.NO_CONTACT, f"temporal calibration: {PRELOAD_N:g} N not reached after "
                           f"{pushed:.1f} mm (F_r {force_n:.2f} N)")
        elif self._phase is ControlPhase.HOLD:
            assert self.r_centre_mm is not None
            elapsed = t_s - self._phase_t
            if elapsed >= N_PERIODS * PERIOD_S:
                self._r_cmd = self.r_centre_mm
                self.completed_periodic = True
                self._enter(ControlPhase.LIFT_OFF, t_s)
                return
            self._r_cmd = self.r_centre_mm - AMPLITUDE_MM * (1.0 - math.cos(2.0 * math.pi * elapsed / PERIOD_S))
        elif self._phase is ControlPhase.LIFT_OFF:
            base = self.r_contact_mm if self.r_contact_mm is not None else r_meas_mm
            self._lift_off(dt_s, r_meas_mm, base + cfg.standoff_mm)


FrameMotionSource = Callable[[int, int], m.FrameMotion]
"""Asks the imaging host how the image moved over [from_ns, to_ns] (the frames' stamps, epoch ns)."""


def run_temporal_calibration(rig: RigIO, clock: Clock, config: ControlConfig, robot: Robot,
                             feedback: FeedbackModel, motion: FrameMotionSource,
                             signals: ExternalSignals | None = None, z_mm: float | None = None,
                             watch: MoveWatch | None = None) -> TemporalCalibration:
    """Run the routine at ``z_mm`` (mm; None: the middle of the Z stroke) and fit the delay.

    Prepared in air like the stiffness routine (tared at θ = 90°, ψ = 0). CalibrationStopped when the
    supervisor tripped (quick-stopped); CalibrationRejected when the routine gave up by itself (no
    contact: it lifted off) or the fit is refused; DeviceError from the rig. Leaves r retracted; while
    the imaging host measures the frames, ``watch`` sees every cycle's reading (as in the other routines)."""
    signals = signals if signals is not None else ExternalSignals()
    z_spec, r_spec = robot.joint("z"), robot.joint("r")
    z = 0.5 * (z_spec.min + z_spec.max) if z_mm is None else z_mm
    supervisor = SafetySupervisor(config, robot)
    in_air = InAir(rig, clock, config, robot, supervisor, signals, feedback, require_imaging=False,
                   go_home_after=frozenset())
    controller = PushCycleController(z, config, robot)
    r_log: list[tuple[int, float]] = []

    def on_cycle(report: CycleReport) -> None:
        j, stamp = report.measurements.joints, report.measurements.joints_epoch_ns
        # one sample per TPDO: a repeated stamp is the same reading
        if controller.pushing_periodically and j is not None and stamp is not None \
                and (not r_log or stamp > r_log[-1][0]):
            r_log.append((stamp, j.r_mm))

    try:
        in_air.preflight()
        in_air.home_if_needed()
        start = JointPose(z_mm=z, theta_deg=THETA_DEG, r_mm=r_spec.max, psi_deg=PSI_DEG)
        tared = in_air.prepare(start, tare=True)
        rig.enter_csp()
        end = run_cycles(rig, clock, config, robot, supervisor, signals, tared, controller,
                         LoopTimer(config.period_s), on_cycle=on_cycle, require_imaging=False)
    except Abort as ab:
        raise CalibrationStopped(ab.verdict.code or FaultCode.DEVICE_ERROR, ab.verdict.reason) from ab
    short = end.stop_short(rig)
    if short is not None:
        tripped, code, reason = short
        if tripped:
            raise CalibrationStopped(code, reason)
        raise CalibrationRejected(reason)
    try:
        in_air.retract_r()
    except Abort as ab:
        raise CalibrationStopped(ab.verdict.code or FaultCode.DEVICE_ERROR, ab.verdict.reason) from ab
    if not controller.completed_periodic or len(r_log) < 2:
        raise CalibrationRejected("the periodic push did not complete")
    t0_ns = r_log[0][0]

    def ask_and_fit() -> TemporalCalibration:
        answer = motion(t0_ns + int(MIN_DELAY_S * 1e9), r_log[-1][0] + int(MAX_DELAY_S * 1e9))
        frame_t = (answer.stamps_ns.astype(np.int64) - t0_ns) / 1e9
        r_t = np.array([(s - t0_ns) / 1e9 for s, _ in r_log])
        return fit_frame_delay(frame_t, answer.shift_mm, r_t, [r for _, r in r_log])

    # the imaging host takes a while: the rig is read (and watched) every cycle meanwhile, which also
    # feeds the drives' master-heartbeat watchdog (a plain wait of a quarter second faults them on 0x8130)
    with concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="temporal") as pool:
        future = pool.submit(ask_and_fit)
        for _ in watched_wait(future, rig, clock, config, watch, MOTION_TIMEOUT_S):
            pass
        try:
            return future.result()
        except (CalibrationRejected, DeviceError):
            raise
        except SarcoscanError as exc:   # the imaging host's refusal or its silence: the rig is whole (retracted)
            raise CalibrationRejected(f"the imaging host did not give the frames' motion: {exc}") from exc
