"""``sarcoscan scan``: ask the running hosts for a scan, show progress, print the summary.

Exit 0 complete, 1 aborted, 2 bad input or rejected. Ctrl-C sends ScanAbort and waits for the
record to close as aborted.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from sarcoscan.client import add_connection_arguments, require_hosts, resolve, session_for
from sarcoscan.output import print_json, summary_json
from sarcoscan.scanning import execute_scan, print_summary
from shared_schema import messages as m
from shared_schema.errors import InputError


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


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_connection_arguments(p)
    p.add_argument("--z", default="105.4", metavar="MM[,MM…]", help="Z of each slice (default 105.4)")
    p.add_argument("--theta", default="45:127", metavar="A:B", help="θ range, degrees (default 45:127)")
    p.add_argument("--dtheta", type=float, default=0.5, metavar="D", help="δθ, degrees (default 0.5)")
    p.add_argument("--force", type=float, default=2.5, metavar="N", help="F_ref, newtons (default 2.5)")
    p.add_argument("--speed", type=float, default=25.0, metavar="DEG_S", help="θ speed, °/s (default 25)")
    p.add_argument("--arcs", default="1", metavar="N|auto")
    p.add_argument("--fit-method", default="fast", choices=["fast", "paper"])
    p.add_argument("--method", default="exact", choices=["exact", "paper"], help="planner")
    p.add_argument("--subject", default="", metavar="ID", help="pseudonymous subject id (no names)")
    p.add_argument("--sex", default="unknown", choices=["male", "female", "unknown"])
    p.add_argument("--json", action="store_true", help="print the scan summary as JSON")


def build_request(args: argparse.Namespace, rig_id: str) -> m.ScanRequest:
    """The ScanRequest the arguments describe (InputError for malformed values)."""
    a, b = _theta_range(args.theta)
    return m.ScanRequest(rig_id=rig_id, sender="cli", z_mm=_floats(args.z, "--z"), theta_from_deg=a,
                         theta_to_deg=b, dtheta_deg=args.dtheta, force_ref_n=args.force,
                         theta_speed_deg_s=args.speed, arcs=args.arcs, fit_method=args.fit_method,
                         plan_method=args.method, subject_id=args.subject, sex=m.Sex(args.sex))


def run(args: argparse.Namespace) -> int:
    conn = resolve(args)
    req = build_request(args, conn.rig_id)
    with session_for(conn) as session:
        require_hosts(session, conn, ("control", "imaging"))
        result = execute_scan(session, conn, req)
    if result is None:
        print("sarcoscan scan: the scan ended without a result from the imaging host", file=sys.stderr)
        return 1
    summary: dict[str, Any] = summary_json(result.summary)
    if args.json:
        print_json(summary)
    else:
        print_summary(summary)
    return 0 if result.status == "complete" else 1
