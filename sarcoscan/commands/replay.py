"""``sarcoscan replay SCAN_DIR``: publish a recorded scan again and re-run its thickness analysis."""

from __future__ import annotations

import argparse
import sys

from imaging_host.reanalysis import reanalyze
from imaging_host.record import read_record
from sarcoscan.client import add_connection_arguments, resolve, session_for
from sarcoscan.output import print_json
from sarcoscan.replay import ReplayCounts, publish_record
from shared_schema.codec import to_json_object
from shared_schema.errors import InputError
from shared_schema.keys import check_rig_id, replay_rig_id


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scan_dir", metavar="SCAN_DIR")
    add_connection_arguments(p)
    p.add_argument("--as-rig", default=None, metavar="ID",
                   help="rig id to publish under (default <rig>-replay; never a live rig's id)")
    p.add_argument("--speed", type=float, default=1.0, help="pace multiplier (0: as fast as possible)")
    p.add_argument("--no-publish", action="store_true", help="only re-run the thickness analysis")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    if not args.speed >= 0:
        raise InputError("--speed must be >= 0")
    record = read_record(args.scan_dir)
    conn = resolve(args)
    target = args.as_rig or replay_rig_id(conn.rig_id)
    check_rig_id(target)
    if target == conn.rig_id:
        raise InputError(f"refusing to replay onto the live rig id {target!r}")
    counts = ReplayCounts(states=0, frames=0)
    if not args.no_publish:
        with session_for(conn) as session:
            counts = publish_record(session, record, target, args.speed)
    again = reanalyze(record)
    recorded = record.summary.thickness if record.summary else None
    out = {
        "scan_id": record.scan_id, "status": record.status.value, "published_as": target,
        "published": {"states": counts.states, "frames": counts.frames},
        "recorded_thickness": to_json_object(recorded) if recorded else {},
        "replayed_thickness": to_json_object(again.thickness),
        "slices": [{"slice": s.slice_index, "thickness": to_json_object(s.thickness)} for s in again.slices],
    }
    if args.json:
        print_json(out)
    else:
        t = again.thickness
        print(f"replayed {counts.frames} frames, {counts.states} states as rig {target}", file=sys.stderr)
        print(f"thickness now {t.mean_mm} ± {t.std_mm} mm over {t.n_frames_measured} frames "
              f"(recorded: {recorded.mean_mm if recorded else None} ± {recorded.std_mm if recorded else None} mm)")
        for a in t.per_angle:
            print(f"  θ {a.theta_deg:5.0f}°  {a.thickness_mm:.2f} mm  (n={a.n})")
    return 0
