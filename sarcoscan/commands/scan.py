"""``sarcoscan scan``: ask the running hosts for a scan, show progress, print the summary.

Exit 0 complete, 1 aborted, 2 bad input or rejected. Ctrl-C sends ScanAbort and waits for the
record to close as aborted.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from control_host.planner import PlanMethod
from control_host.scan_job import FIT_METHODS, request_problems
from sarcoscan.client import Connection, add_connection_arguments, require_hosts, resolve, session_for
from sarcoscan.output import print_json
from shared_schema import messages as m
from shared_schema.errors import InputError, SarcoscanError
from shared_schema.node import call, subscribe

REQUEST_TIMEOUT_S = 30.0      # the control host fits and plans every slice before it answers
RESULT_TIMEOUT_S = 900.0      # a multi-slice scan at the paper's speed takes minutes
RESULT_AFTER_END_S = 15.0     # after the control host's final status, how long the record may take


def _floats(text: str, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{what} must be numbers separated by commas, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise InputError(f"{what} must be finite numbers, got {text!r}")
    return values


def _theta_range(text: str) -> tuple[float, float]:
    parts = text.split(":")
    if len(parts) != 2:
        raise InputError(f"--theta takes A:B in degrees, got {text!r}")
    a, b = (_floats(p, "--theta")[0] for p in parts)
    return a, b


REQUEST_DEFAULTS = m.ScanRequest(rig_id="", sender="", z_mm=())
"""A request of the ScanRequest's own defaults: an option left out leaves its field at these (one place)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = REQUEST_DEFAULTS
    add_connection_arguments(p)
    p.add_argument("--z", default="105.4", metavar="MM[,MM…]", help="Z of each slice (default 105.4)")
    p.add_argument("--theta", default=None, metavar="A:B",
                   help=f"θ range, degrees (default {d.theta_from_deg:g}:{d.theta_to_deg:g})")
    p.add_argument("--dtheta", type=float, default=None, metavar="D", help=f"δθ, degrees (default {d.dtheta_deg:g})")
    p.add_argument("--force", type=float, default=None, metavar="N",
                   help=f"F_ref, newtons (default {d.force_ref_n:g})")
    p.add_argument("--speed", type=float, default=None, metavar="DEG_S",
                   help=f"θ speed, °/s (default {d.theta_speed_deg_s:g})")
    p.add_argument("--arcs", default=None, metavar="N|auto", help=f"arcs per slice (default {d.arcs})")
    p.add_argument("--fit-method", default=None, choices=list(FIT_METHODS),
                   help=f"arc fitting method (default {d.fit_method})")
    p.add_argument("--method", default=None, choices=[method.value for method in PlanMethod],
                   help=f"planner (default {d.plan_method})")
    p.add_argument("--subject", default="", metavar="ID", help="pseudonymous subject id (no names)")
    p.add_argument("--sex", default="unknown", choices=["male", "female", "unknown"])
    p.add_argument("--json", action="store_true", help="print the scan summary as JSON")


class _Progress:
    """A one-line progress bar on stderr (only when stderr is a terminal; else a line per phase)."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.last_phase = ""

    def show(self, st: m.ScanStatus) -> None:
        if self.tty:
            filled = int(st.progress * 30)
            sys.stderr.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {st.progress:4.0%} {st.phase:<11} "
                             f"slice {st.slice_index + 1} {st.message[:40]:<40}")
            sys.stderr.flush()
        elif st.phase != self.last_phase:
            print(f"scan {st.scan_id}: {st.phase} ({st.progress:.0%}) {st.message}", file=sys.stderr)
        self.last_phase = str(st.phase)

    def done(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


def build_request(args: argparse.Namespace, rig_id: str) -> m.ScanRequest:
    """The ScanRequest the arguments describe; options left out keep the request's defaults.

    Raises InputError for malformed values and for a request no rig would run (the control host
    checks it again against its own strokes and force limits).
    """
    given: dict[str, Any] = {}
    if args.theta is not None:
        given["theta_from_deg"], given["theta_to_deg"] = _theta_range(args.theta)
    for option, name in (("dtheta", "dtheta_deg"), ("force", "force_ref_n"), ("speed", "theta_speed_deg_s"),
                         ("arcs", "arcs"), ("fit_method", "fit_method"), ("method", "plan_method")):
        value = getattr(args, option)
        if value is not None:
            given[name] = value
    req = m.ScanRequest(rig_id=rig_id, sender="cli", z_mm=_floats(args.z, "--z"), subject_id=args.subject,
                        sex=m.Sex(args.sex), **given)
    problems = request_problems(req)
    if problems:
        raise InputError("scan rejected: " + "; ".join(problems))
    return req


def execute_scan(session: zenoh.Session, conn: Connection, req: m.ScanRequest,
                 result_timeout_s: float = RESULT_TIMEOUT_S,
                 watch: Callable[[], str | None] | None = None) -> m.ScanResult | None:
    """Send ``req``, show progress on stderr, wait for the imaging host's ScanResult.

    Raises InputError when the control host rejects the request. Ctrl-C — or ``watch()``
    returning a reason (polled twice a second) — sends ScanAbort and waits for the aborted
    result. Returns None if no result arrived.
    """
    results: dict[str, m.ScanResult] = {}
    finals: dict[str, m.ScanStatus] = {}
    got = threading.Event()
    progress = _Progress()
    current = {"scan_id": ""}

    def on_result(r: m.ScanResult) -> None:
        results[r.scan_id] = r
        if r.scan_id == current["scan_id"]:
            got.set()

    def on_status(st: m.ScanStatus) -> None:
        if st.phase in (m.ScanPhase.COMPLETE, m.ScanPhase.ABORTED):
            finals.setdefault(st.scan_id, st)
        if st.scan_id == current["scan_id"]:
            progress.show(st)

    subs = [subscribe(session, conn.keys.scan_result, m.ScanResult, on_result),
            subscribe(session, conn.keys.scan_status, m.ScanStatus, on_status)]
    try:
        reply = call(session, conn.keys.scan, req, m.ScanReply, REQUEST_TIMEOUT_S)
        if not reply.accepted:
            raise InputError("scan rejected: " + "; ".join(reply.reasons))
        scan_id = current["scan_id"] = reply.scan_id
        if scan_id in results:
            got.set()
        print(f"scan {scan_id} accepted", file=sys.stderr)
        reason = None
        try:
            deadline = time.monotonic() + result_timeout_s
            while not got.wait(0.5) and time.monotonic() < deadline:
                final = finals.get(scan_id)
                if final is not None:  # the scan is over: the record should follow soon
                    deadline = min(deadline, time.monotonic() + RESULT_AFTER_END_S)
                reason = watch() if watch is not None else None
                if reason:
                    break
        except KeyboardInterrupt:
            reason = "operator abort (Ctrl-C)"
        if reason and not got.is_set():
            progress.done()
            print(f"aborting scan {scan_id}: {reason}", file=sys.stderr)
            try:
                call(session, conn.keys.scan_abort,
                     m.ScanAbort(rig_id=conn.rig_id, sender="cli", scan_id=scan_id, reason=reason), m.Ack, 5.0)
            except SarcoscanError as exc:
                print(f"abort request failed: {exc}", file=sys.stderr)
            got.wait(60.0)
        progress.done()
        if scan_id not in results and scan_id in finals:
            return _result_without_record(finals[scan_id])
        return results.get(scan_id)
    finally:
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]


def _result_without_record(final: m.ScanStatus) -> m.ScanResult:
    """What is known when the imaging host never closed the record: the control side of the summary."""
    status = "complete" if final.phase is m.ScanPhase.COMPLETE else "aborted"
    reason = (final.message + "; " if final.message else "") + "no scan record: the imaging host did not answer"
    summary = {"scan_id": final.scan_id, "status": "aborted", "reason": reason, "control_status": status,
               **{k: v for k, v in final.stats.items() if k in ("force", "psi_tracking_error_deg", "loop", "hosts")}}
    return m.ScanResult(rig_id=final.rig_id, sender="cli", scan_id=final.scan_id, status="aborted", reason=reason,
                        record_dir="", summary=summary)


def run(args: argparse.Namespace) -> int:
    conn = resolve(args)
    req = build_request(args, conn.rig_id)
    with session_for(conn) as session:
        require_hosts(session, conn, ("control", "imaging"))
        result = execute_scan(session, conn, req)
    if result is None:
        print("sarcoscan scan: the scan ended without a result from the imaging host", file=sys.stderr)
        return 1
    summary: dict[str, Any] = dict(result.summary)
    if args.json:
        print_json(summary)
    else:
        print_summary(summary)
    return 0 if result.status == "complete" else 1


def print_summary(s: dict[str, Any]) -> None:
    t = s.get("thickness") or {}
    f = s.get("force") or {}
    print(f"scan {s.get('scan_id')}: {s.get('status')} {s.get('reason') or ''}".rstrip())
    if t.get("mean_mm") is not None:
        print(f"  muscle thickness {t['mean_mm']:.2f} ± {t.get('std_mm') or 0:.2f} mm "
              f"({t.get('n_frames_measured')} frames, {t.get('n_frames_rejected')} rejected)")
    if f.get("mean_n") is not None:
        print(f"  radial force {f['mean_n']:.2f} ± {f.get('std_n') or 0:.2f} N (max {f.get('max_n'):.2f})")
    sc = s.get("screening") or {}
    if sc:
        print(f"  screening: {sc.get('text')}")
    files = s.get("files") or {}
    if files.get("record"):
        print(f"  record: {files['record']}")
