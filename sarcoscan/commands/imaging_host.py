"""``sarcoscan imaging-host``: run the imaging host until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
from dataclasses import replace

from imaging_host.config import load_imaging_config
from imaging_host.node import ImagingNode
from sarcoscan.service import add_host_arguments, load_host_config, run_node, run_until_signal


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_host_arguments(p, "imaging")
    p.add_argument("--records", help="folder for scan records (default: scans/)")
    p.add_argument("--phantom", help="name of the phantom being scanned, for the record")


def run(args: argparse.Namespace) -> int:
    config = load_host_config(load_imaging_config, args)
    if args.records:
        config = replace(config, records_dir=args.records)
    if args.phantom:
        config = replace(config, phantom=args.phantom)
    banner = f"imaging host up (rig {config.rig_id})"
    return run_until_signal(lambda stop: run_node(ImagingNode(config), stop, banner))
