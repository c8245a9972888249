"""The control side of the scan summary: a ScanOutcome as the typed ControlSummary of the final ScanStatus."""

from __future__ import annotations

import math
from collections.abc import Mapping

from control_host.sequencer import ScanOutcome
from shared_schema import messages as m


def _finite(v: float | None) -> float | None:
    return v if v is not None and math.isfinite(v) else None


def control_summary(outcome: ScanOutcome, stream_age_max_s: Mapping[str, float], hosts: m.Hosts) -> m.ControlSummary:
    """The ControlSummary of ``outcome``.

    ``stream_age_max_s``: the oldest sample (s) any cycle of the scan used, by stream (``ft``,
    ``ahrs``); ``hosts``: the control host's (and the rig's) processes. Non-finite statistics
    (no cycle ran) become None: the summary is strict JSON.
    """
    f = outcome.force
    lp = outcome.loop
    ages_ms = {k: v * 1000.0 for k, v in stream_age_max_s.items() if math.isfinite(v)}
    return m.ControlSummary(
        force=m.ForceSummary(ref_n=outcome.force_ref_n, mean_n=_finite(f.mean_n) if f else None,
                             std_n=_finite(f.std_n) if f else None, max_n=_finite(f.max_n) if f else None,
                             n=f.n if f else 0),
        psi_tracking_error_deg=m.PsiTracking(mean=_finite(outcome.psi_error_mean_deg),
                                             max=_finite(outcome.psi_error_max_deg)),
        loop=m.LoopSummary(rate_hz=lp.rate_hz, period_p99_ms=_finite(lp.period_p99_ms),
                           period_max_ms=_finite(lp.period_max_ms), overruns=lp.overruns, n_cycles=lp.n_cycles,
                           stream_age_max_ms=m.StreamAges(ft=ages_ms.get("ft"), ahrs=ages_ms.get("ahrs"))),
        slices=tuple(m.ControlSliceSummary(z_mm=s.z_mm, status=s.status, n_steps=s.n_steps,
                                           theta_first_deg=_finite(s.theta_first_deg),
                                           theta_last_deg=_finite(s.theta_last_deg))
                     for s in outcome.slices),
        end_state=outcome.end_state,
        fault_code=outcome.fault_code.value if outcome.fault_code is not None else None,
        hosts=hosts,
        duration_s=outcome.duration_s,
    )
