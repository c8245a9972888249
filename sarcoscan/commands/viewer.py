"""``sarcoscan viewer``: bridge ``sarco/<rig>/**`` to Rerun (a viewer, a server, or a file)."""

from __future__ import annotations

import argparse
import os
import threading

from sarcoscan.service import run_until_signal
from sarcoscan.viewer import ViewerBridge, ViewerSinks
from shared_schema.endpoints import load_endpoints
from shared_schema.errors import ConfigError
from shared_schema.keys import DEFAULT_RIG_ID, check_rig_id
from shared_schema.transport import close_session, make_config, open_session


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--save", metavar="FILE.rrd", help="write the recording(s) to a file; {scan_id} in the path "
                   "becomes each scan's id")
    p.add_argument("--connect", metavar="URL", help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--serve", type=int, metavar="PORT", help="serve gRPC on 127.0.0.1:PORT for viewers")
    p.add_argument("--spawn", action="store_true", help="spawn a local Rerun viewer (needs a display)")
    p.add_argument("--endpoints", help="the rig's endpoints file (to find Zenoh)")
    p.add_argument("--connect-zenoh", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config file")
    p.add_argument("--rig-id", default=None)


def run(args: argparse.Namespace) -> int:
    connect = list(args.connect_zenoh)
    rig_id = args.rig_id or DEFAULT_RIG_ID
    if args.endpoints:
        ep = load_endpoints(args.endpoints)
        connect += list(ep.zenoh_listen)
        rig_id = args.rig_id or ep.rig_id
    check_rig_id(rig_id)
    sinks = ViewerSinks(save=args.save or "", connect=args.connect or "", serve_port=args.serve, spawn=args.spawn)
    if not (sinks.save or sinks.connect or sinks.serve_port is not None or sinks.spawn):
        raise ConfigError("say where the data go: --save FILE.rrd, --connect URL, --serve PORT or --spawn")
    if sinks.spawn and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise ConfigError("--spawn needs a display; use --save FILE.rrd or --serve PORT")

    def body(stop: threading.Event) -> None:
        session = open_session(make_config(connect=connect, config_file=args.zenoh_config))
        bridge = None
        try:
            bridge = ViewerBridge(session, rig_id, sinks)
            while not stop.wait(0.5):
                pass
        finally:
            if bridge is not None:
                bridge.close()
            close_session(session)

    return run_until_signal(body)
