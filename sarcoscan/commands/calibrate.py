"""``sarcoscan calibrate ROUTINE``: a calibration routine run by the control host on the rig as it
stands, stored in the control host's calibration file (docs/calibration.md).

Exit 0 when stored; 1 when it was refused — residuals out of their bounds, the control host's state
(latched, busy), or a trip that stopped it — with the reason; 2 on bad usage, when no control host
answers or it has no calibration file.
"""

from __future__ import annotations

import argparse
import sys

from sarcoscan.client import add_connection_arguments, require_hosts, resolve, session_for
from sarcoscan.output import print_json
from shared_schema import messages as m
from shared_schema.node import call

TIMEOUT_S = 180.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("routine", choices=[r.value for r in m.CalibrationRoutine],
                   help="gravity: probe mass, centre of mass and the six F/T biases; ahrs: the AHRS roll bias "
                        "against the weight's direction (both: probe in air at 8 poses, about 22 s); camera: the "
                        "depth camera's pose and focal length, probe-offset: H (both: the sphere on the probe "
                        "clip at 12 poses, located by the imaging host); all: each in turn, written only if "
                        "every one passed")
    add_connection_arguments(p)
    p.add_argument("--json", action="store_true",
                   help='print {"ok": …, "text": …} (the control host\'s answer) on stdout, whatever the outcome')


def run(args: argparse.Namespace) -> int:
    conn = resolve(args)
    with session_for(conn) as session:
        require_hosts(session, conn, ("control",))
        request = m.CalibrateRequest(rig_id=conn.rig_id, sender="cli", routine=m.CalibrationRoutine(args.routine))
        ack = call(session, conn.keys.calibrate, request, m.Ack, TIMEOUT_S)
    if args.json:
        print_json({"ok": ack.ok, "text": ack.text})
    if not ack.ok:
        print(f"sarcoscan calibrate: {ack.text}", file=sys.stderr)
        return 1
    if not args.json:
        print(ack.text)
    return 0
