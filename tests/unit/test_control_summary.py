"""The control side of the summary: a ScanOutcome as the ControlSummary the final ScanStatus carries."""

from __future__ import annotations

import json
import math

from control_host.loop_timer import LoopStats
from control_host.safety import FaultCode
from control_host.sequencer import ForceStats, ScanOutcome, SliceResult
from control_host.summary import control_summary
from shared_schema import codec
from shared_schema import messages as m
from shared_schema.messages import SliceStatus

HOSTS = m.Hosts(control=m.HostInfo(pid=11), rig=m.HostInfo(pid=None))


def _slice(i: int, status: SliceStatus, theta_last_deg: float | None) -> SliceResult:
    return SliceResult(index=i, z_mm=95.0 + 20 * i, arcs=(), status=status, reason="", n_steps=165 if i == 0 else 40,
                       n_cycles=400, theta_first_deg=45.0, theta_last_deg=theta_last_deg,
                       force=ForceStats(2.5, 0.01, 2.6, 400), psi_error_mean_deg=0.1, psi_error_max_deg=0.5)


def _outcome(**changes: object) -> ScanOutcome:
    base: dict[str, object] = dict(
        status=SliceStatus.ABORTED, reason="AHRS data stale", fault_code=FaultCode.AHRS_STALE,
        slices=(_slice(0, SliceStatus.COMPLETE, 127.0), _slice(1, SliceStatus.ABORTED, 60.0)),
        force_ref_n=2.5, force=ForceStats(mean_n=2.51, std_n=0.02, max_n=2.7, n=800), psi_error_mean_deg=0.12,
        psi_error_max_deg=0.9,
        loop=LoopStats(rate_hz=50.0, n_cycles=800, period_mean_ms=20.0, period_p99_ms=20.4, period_max_ms=23.0,
                       late_p99_ms=0.3, overruns=1),
        duration_s=61.5, end_state="retracted, quick-stopped")
    base.update(changes)
    return ScanOutcome(**base)  # type: ignore[arg-type]


def test_an_aborted_two_slice_scan() -> None:
    c = control_summary(_outcome(), {"ft": 0.0042, "ahrs": 0.108}, HOSTS)
    assert c.force == m.ForceSummary(ref_n=2.5, mean_n=2.51, std_n=0.02, max_n=2.7, n=800)
    assert c.psi_tracking_error_deg == m.PsiTracking(mean=0.12, max=0.9)
    assert c.loop == m.LoopSummary(rate_hz=50.0, period_p99_ms=20.4, period_max_ms=23.0, overruns=1, n_cycles=800,
                                   stream_age_max_ms=m.StreamAges(ft=4.2, ahrs=108.0))
    assert [(s.z_mm, s.status, s.n_steps, s.theta_last_deg) for s in c.slices] == [
        (95.0, m.SliceStatus.COMPLETE, 165, 127.0), (115.0, m.SliceStatus.ABORTED, 40, 60.0)]
    assert c.fault_code == "ahrs_stale" and c.end_state == "retracted, quick-stopped"
    assert c.hosts == HOSTS and c.duration_s == 61.5


def test_a_scan_refused_before_moving_is_strict_json() -> None:
    # nothing swept, no cycle run: no force samples, the timer's statistics are not numbers
    nan_loop = LoopStats(rate_hz=50.0, n_cycles=0, period_mean_ms=math.nan, period_p99_ms=math.nan,
                         period_max_ms=math.inf, late_p99_ms=math.nan, overruns=0)
    c = control_summary(_outcome(slices=(), force=None, psi_error_mean_deg=None, psi_error_max_deg=None,
                                 loop=nan_loop, end_state="not moved", fault_code=FaultCode.NO_POSITIONS),
                        {"ft": math.inf}, HOSTS)
    assert c.force == m.ForceSummary(ref_n=2.5, mean_n=None, std_n=None, max_n=None, n=0)
    assert c.loop.period_p99_ms is None and c.loop.period_max_ms is None
    assert c.loop.stream_age_max_ms == m.StreamAges()
    status = m.ScanStatus(rig_id="rig0", sender="control", scan_id="s", phase=m.ScanPhase.ABORTED, progress=1.0,
                          slice_index=0, contact_force_n=0.2, control=c)
    assert codec.decode(codec.encode(status), m.ScanStatus) == status
    json.dumps(codec.to_json_object(c), allow_nan=False)
