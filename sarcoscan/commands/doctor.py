"""``sarcoscan doctor``: check that every configured device answers (read-only)."""

from __future__ import annotations

import argparse

from control_host.host_config import load_control_host_config
from imaging_host.config import load_imaging_config
from sarcoscan.doctor import check_ahrs, check_drives, check_netft, check_probe
from sarcoscan.output import print_json
from shared_schema.endpoints import load_endpoints
from shared_schema.robot import load_robot


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--control-config", help="control host config (TOML)")
    p.add_argument("--imaging-config", help="imaging host config (TOML)")
    p.add_argument("--endpoints", help="the rig's endpoints file (simulated rig)")
    p.add_argument("--side", choices=["control", "imaging", "both"], default="both")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    ctl = load_control_host_config(args.control_config)
    img = load_imaging_config(args.imaging_config)
    if args.endpoints:
        ep = load_endpoints(args.endpoints)
        ctl, img = ctl.with_endpoints(ep), img.with_endpoints(ep)
    rows = []
    if args.side in ("control", "both"):
        robot = load_robot(ctl.robot_file or None)
        rows += check_drives(ctl, robot)
        rows += [check_netft(ctl), check_ahrs(ctl)]
    if args.side in ("imaging", "both"):
        rows.append(check_probe(img.probe_host, img.probe_port))
    if args.json:
        print_json({"ok": all(r.ok for r in rows),
                    "checks": [{"device": r.device, "ok": r.ok, "detail": r.detail} for r in rows]})
    else:
        for r in rows:
            print(f"{'OK ' if r.ok else 'BAD'}  {r.device:<18} {r.detail}")
    return 0 if all(r.ok for r in rows) else 1
