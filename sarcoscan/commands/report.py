"""``sarcoscan report SCAN_DIR``: (re)write the HTML report of a scan record."""

from __future__ import annotations

import argparse

from imaging_host.record import read_record
from imaging_host.report import write_report
from sarcoscan.output import print_json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scan_dir", metavar="SCAN_DIR", help="a scan record folder (scans/<scan_id>)")
    p.add_argument("--json", action="store_true", help="print {report, status} as JSON")


def run(args: argparse.Namespace) -> int:
    record = read_record(args.scan_dir)
    path = write_report(record.path)
    if args.json:
        print_json({"report": str(path), "status": record.status.value, "scan_id": record.scan_id})
    else:
        print(f"{path}  ({record.status})")
    return 0
