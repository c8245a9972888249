"""A steady clock for the probe's frames: their stamps, fitted by a line over the frame index.

A B-mode probe acquires at a steady rate, but the probe PC stamps each frame when it arrives there,
after a latency that varies from frame to frame (USB transfer, the driver's buffering, the PC's
load). That scatter goes straight into the pose tags: at 25 °/s, 4 ms of scatter is 0.1° of θ.
PLUS's buffers filter the stamps the same way (a line fitted to the recent frames' stamps against
their frame numbers, docs/calibration.md, "The frames' stamps"): since frame k is acquired at
t₀ + k·T, the fitted line at k is its stamp with the scatter averaged out, and what is left is the
*mean* latency, which the temporal calibration measures.

The frame number is not on the wire (OpenIGTLink IMAGE carries only a stamp), so the index is
inferred: the newest frame's index is the nearest integer to where its stamp falls on the current
line, which is wrong only when a stamp is more than half a period off it. Before the line exists the
gaps between stamps decide, and they scatter by √2 times as much, so a gap counts as frames lost
only when it is well above the median gap (:data:`WARMUP_MISSED_GAPS`). A line whose period disagrees
with the median of its gaps per frame (:data:`MAX_PERIOD_DISAGREEMENT`) was built on a wrong index
and is started again. The fit is causal — each frame gets the line through it and
the frames before it, evaluated at its own index — so a frame's steady stamp is known when it
arrives. The line's value at its newest point has a standard error of about 2σ/√N for N frames
(σ the latency's scatter): 90 frames, 3 s at 30 frames/s, take 5 ms of scatter to 1 ms.

A long silence (the stream restarted) or frames that keep falling away from the line (the rate
changed: a new imaging depth, another probe) start a new fit; until it has :data:`MIN_STEADY_FRAMES`
frames, frames keep their own stamps. Stamps that scatter by more than a fifth of a period cannot be
numbered reliably and keep their own stamps too (:data:`MAX_SCATTER_PERIODS`): the clock is for a probe
PC whose scatter is a few ms at 30 frames/s, as measured on the bench (docs/calibration.md).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

_NS_PER_S = 1_000_000_000
MIN_FIT_FRAMES = 10
"""Frames a line needs before it numbers the frames (before: the gaps between stamps do)."""
MIN_STEADY_FRAMES = 30
"""Frames a line needs before its stamps replace the probe's (fewer: the probe's own stamps): the
scatter it is judged by is not known from fewer."""
DEFAULT_FIT_FRAMES = 90
"""The frames the line is fitted over (3 s at 30 frames/s; imaging config ``probe_stamp_fit_frames``)."""
RESTART_GAP_S = 1.0
"""A silence this long (s) or a stamp going back: the stream restarted, and a new line starts."""
AMBIGUOUS_PERIODS = 0.25
"""A frame further than this from its nearest index on the line (in frame periods) is numbered by the
stream's losses: where they are rare (:data:`RARE_LOSS`) it takes, of the two indices it lies between,
the one nearest the last frame's next; where frames are often lost, the nearest."""
RARE_LOSS = 0.05
"""Below this share of lost frames over the line's frames, losses are rare (a probe PC keeping up;
``bench.frame_clock``: 0.01 % of frames numbered a period off at 5 ms of scatter); above it (a busy probe
PC dropping every third frame) preferring the next index numbered about 1 % wrong in drawn streams, the
nearest 0.2 %."""
OFF_LINE_PERIODS = 0.35
"""A frame this far from its index on the line (in frame periods) does not enter the fit."""
RESTART_OFF_LINE = (5, 10)
"""This many of the last frames off the line (5 of 10; by chance, with 5 ms of scatter at 30 frames/s, about
2 % of frames are off it, so about once in 10⁶ frames, estimated): the rate or the clock changed, and a new
line starts."""
MAX_SCATTER_PERIODS = 0.2
"""Stamps that scatter about their line by more than this (robust SD, in periods: 6.7 ms at 30 frames/s) are
too far apart to number: one frame in a hundred would be half a period off its line, and its index a guess. The
frames then keep the probe's own stamps."""
MISSED_GAP_PERIODS = 1.5
"""Without a line (``fit_frames`` 0, or after a silence): a gap above this many nominal periods is frames
missed."""
WARMUP_MISSED_GAPS = 1.8
"""While a line is being started: a gap above this many median gaps is frames missed (at 5 ms of scatter a
single lost frame is then still seen 5 times in 6, and a 1.8× gap is 3.8σ of the gaps' scatter)."""
MAX_PERIOD_DISAGREEMENT = 0.05
"""The line's period against the median gap per frame of the frames it holds: further apart than this
fraction (or four standard errors of that median, if more), the line was built on a wrong index (a frame
lost while it started) and starts again."""


@dataclass(frozen=True)
class ClockedStamp:
    """One frame on the steady clock."""

    steady_ns: int   # the frame's stamp on the fitted line (Unix ns); its own stamp while no line is fitted
    missed: int      # frames lost just before this one (from the index it falls on)
    fitted: bool     # True when ``steady_ns`` comes from the line


class FrameClock:
    """The steady stamps of one frame stream (not thread-safe: one receiver calls :meth:`add`)."""

    def __init__(self, nominal_period_s: float, fit_frames: int = DEFAULT_FIT_FRAMES) -> None:
        if not nominal_period_s > 0.0:
            raise ValueError(f"the nominal frame period must be > 0 s, got {nominal_period_s}")
        if fit_frames != 0 and fit_frames < MIN_FIT_FRAMES:
            raise ValueError(f"fit_frames must be 0 (the probe's own stamps) or ≥ {MIN_FIT_FRAMES}, got {fit_frames}")
        self._nominal_s = nominal_period_s
        self._fit_frames = fit_frames
        self._index: deque[int] = deque(maxlen=max(fit_frames, 2))
        self._offset_s: deque[float] = deque(maxlen=max(fit_frames, 2))
        self._off_line: deque[bool] = deque(maxlen=RESTART_OFF_LINE[1])
        self._base_ns = 0          # the stamp the offsets are measured from (the first of this line)
        self._last_ns: int | None = None
        self._last_k = 0
        self._line: tuple[float, float] | None = None   # (intercept s, period s) over the frames held
        self._scatter_s = 0.0      # the stamps' robust SD about the line (s)

    @property
    def period_s(self) -> float | None:
        """The fitted frame period (s), or None while no line is fitted."""
        return None if self._line is None else self._line[1]

    def add(self, stamp_ns: int) -> ClockedStamp:
        """The next frame, stamped ``stamp_ns`` (Unix ns) by the probe: its steady stamp and the frames
        missed before it."""
        last = self._last_ns
        if last is None or stamp_ns <= last or stamp_ns - last > RESTART_GAP_S * _NS_PER_S \
                or self._fit_frames == 0:
            missed = 0 if last is None or stamp_ns <= last else self._nominal_missed(stamp_ns - last)
            self._restart(stamp_ns)
            return ClockedStamp(stamp_ns, missed, False)
        self._last_ns = stamp_ns
        offset_s = (stamp_ns - self._base_ns) / _NS_PER_S
        line = self._line
        off = False
        if line is None:
            k = self._last_k + 1 + self._warmup_missed(offset_s)
        else:
            at = (offset_s - line[0]) / line[1]
            k = round(at)
            if abs(at - k) > AMBIGUOUS_PERIODS and self._loss_rate() < RARE_LOSS:
                # near half a period off the line the index is a guess: where frames are seldom lost, a
                # frame this late (or early) is more likely the next one than one after a lost frame
                k = min(math.floor(at), math.ceil(at), key=lambda c: abs(c - self._last_k - 1))
            # a frame on the last one's index is not fitted (one of the two is misnumbered), but it is not
            # pushed on either: pushing would misnumber every frame after it
            off = abs(at - k) > OFF_LINE_PERIODS or k <= self._last_k
        missed = max(0, k - self._last_k - 1)
        self._last_k = max(self._last_k, k)
        self._off_line.append(off)
        if sum(self._off_line) >= RESTART_OFF_LINE[0]:
            self._restart(stamp_ns)     # the rate or the clock changed
            return ClockedStamp(stamp_ns, missed, False)
        if not off:
            self._index.append(k)
            self._offset_s.append(offset_s)
            self._refit()
            if self._line is None and line is not None:   # the line broke: start one from here
                self._restart(stamp_ns)
                return ClockedStamp(stamp_ns, missed, False)
        if self._line is None or len(self._index) < MIN_STEADY_FRAMES \
                or self._scatter_s > MAX_SCATTER_PERIODS * self._line[1]:
            return ClockedStamp(stamp_ns, missed, False)
        a, period = self._line
        return ClockedStamp(self._base_ns + round((a + k * period) * _NS_PER_S), missed, True)

    def _loss_rate(self) -> float:
        """The share of indices within the line's frames that no frame took (0 with fewer than two)."""
        if len(self._index) < 2:
            return 0.0
        span = self._index[-1] - self._index[0] + 1
        return max(0.0, 1.0 - len(self._index) / span)

    def _restart(self, stamp_ns: int) -> None:
        """Start a new line at the frame stamped ``stamp_ns``, index 0, forgetting the last one."""
        self._index.clear()
        self._offset_s.clear()
        self._off_line.clear()
        self._line = None
        self._base_ns = stamp_ns
        self._last_ns = stamp_ns
        self._last_k = 0
        self._index.append(0)
        self._offset_s.append(0.0)

    def _nominal_missed(self, gap_ns: int) -> int:
        return _lost_in_gap(gap_ns / _NS_PER_S, self._nominal_s, MISSED_GAP_PERIODS)

    def _warmup_missed(self, offset_s: float) -> int:
        """Frames lost before a frame at ``offset_s`` while no line is fitted: from the gap against the
        median gap of the frames so far (the nominal period until there are six)."""
        gap_s = offset_s - self._offset_s[-1]
        typical_s = self._nominal_s
        if len(self._offset_s) >= 7:     # the median of fewer gaps is too easily one scattered gap
            typical_s = _median_period(np.fromiter(self._index, dtype=np.float64),
                                       np.fromiter(self._offset_s, dtype=np.float64))[0]
        return _lost_in_gap(gap_s, typical_s, WARMUP_MISSED_GAPS)

    def _refit(self) -> None:
        self._line = None
        if len(self._index) < MIN_FIT_FRAMES:
            return
        k = np.fromiter(self._index, dtype=np.float64, count=len(self._index))
        y = np.fromiter(self._offset_s, dtype=np.float64, count=len(self._offset_s))
        period, a = np.polyfit(k, y, 1)
        per_frame, se = _median_period(k, y)
        allowed = max(MAX_PERIOD_DISAGREEMENT * per_frame, 4.0 * se)
        resid = y - (a + period * k)
        scatter = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
        # a line far from the nominal period is not this stream's clock; one that disagrees with its own
        # gaps was built on a wrong index
        if 0.5 * self._nominal_s < period < 2.0 * self._nominal_s and abs(period - per_frame) <= allowed:
            self._line = (float(a), float(period))
            self._scatter_s = scatter


def _lost_in_gap(gap_s: float, period_s: float, above_periods: float) -> int:
    """Frames lost in a gap of ``gap_s`` (s) between two frames ``period_s`` (s) apart: none up to
    ``above_periods`` periods, else the whole periods in it less one, at least one."""
    if gap_s <= above_periods * period_s:
        return 0
    return max(1, round(gap_s / period_s) - 1)


def _median_period(k: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(median gap s, its standard error s) between consecutive frames numbered ``k`` at offsets ``y`` (s).

    Only the gaps between consecutive numbers count (all gaps, per number, when fewer than five are):
    a line numbered wrongly puts a lost frame every few frames, and its period then differs from these
    gaps, which it would not from gaps divided by their numbers. The standard error is from the gaps'
    own scatter (MAD), so that a stream with 5 ms of scatter is not taken for a wrong one by chance.
    """
    dk = np.diff(k)
    gaps = np.diff(y)
    single = dk == 1
    gaps = gaps[single] if np.count_nonzero(single) >= 5 else gaps / np.maximum(dk, 1.0)
    median = float(np.median(gaps))
    se = 1.2533 * 1.4826 * float(np.median(np.abs(gaps - median))) / np.sqrt(len(gaps))
    return median, se
