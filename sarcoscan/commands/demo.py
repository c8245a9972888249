"""``sarcoscan demo``: the loopback demo scan (rig, both hosts, viewer bridge)."""

from __future__ import annotations

import argparse
from pathlib import Path

from sarcoscan.demo import DemoOptions, run_demo
from sarcoscan.output import print_json
from sarcoscan.scanning import print_summary
from shared_schema.errors import InputError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--phantom", default="ham_gelatin", help="phantom name or TOML file (default ham_gelatin)")
    p.add_argument("--out", default="scans", help="records folder (default scans/)")
    p.add_argument("--rrd", default="", help="Rerun recording file (default: inside the record)")
    p.add_argument("--headless", action="store_true", help="never spawn a viewer; save the recording")
    p.add_argument("--z", type=float, default=105.4, metavar="MM", help="slice Z (default 105.4, the paper's)")
    p.add_argument("--speed-scale", type=float, default=1.0, help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true", help="print the scan summary as JSON")


def run(args: argparse.Namespace) -> int:
    if not args.speed_scale > 0:
        raise InputError("--speed-scale must be > 0")
    summary, code = run_demo(DemoOptions(phantom=args.phantom, out_dir=Path(args.out), rrd=args.rrd,
                                         headless=args.headless, z_mm=args.z, speed_scale=args.speed_scale))
    if args.json:
        print_json(summary)
    else:
        print_summary(summary)
        files = summary.get("files", {})
        for key in ("report", "rrd"):
            if files.get(key):
                print(f"  {key}: {files[key]}")
    return code
