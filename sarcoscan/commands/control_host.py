"""``sarcoscan control-host``: run the control host until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import threading
from dataclasses import replace
from pathlib import Path

from control_host.hardware import HardwareRig
from control_host.host_config import load_control_host_config
from control_host.node import ControlNode
from sarcoscan.realtime import enable_realtime
from sarcoscan.service import add_host_arguments, load_host_config, run_node, run_until_signal
from shared_schema.endpoints import load_endpoints
from shared_schema.errors import ConfigError
from shared_schema.robot import load_robot
from shared_schema.transport import insecure_reasons

log = logging.getLogger(__name__)

REAL_CAN = "socketcan"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_host_arguments(p, "control")
    p.add_argument("--calibration", metavar="FILE",
                   help="the rig's calibration file (overrides the config's calibration_file); it must exist — "
                        "to create one, name it in the config and run sarcoscan calibrate")
    p.add_argument("--insecure-lab", action="store_true",
                   help="drive real hardware (socketcan) without TLS and the access-control list (a closed lab only)")


def run(args: argparse.Namespace) -> int:
    config = load_host_config(load_control_host_config, args)
    if args.calibration is not None:
        path = Path(args.calibration).resolve()
        if not path.is_file():
            raise ConfigError(f"--calibration {args.calibration}: no such file (omit it to use the config's "
                              "calibration_file, or to run uncalibrated)")
        config = replace(config, control=replace(config.control, calibration_file=str(path)))
    if args.endpoints:
        zid = load_endpoints(args.endpoints).extra.get("zid")
        if isinstance(zid, str) and zid:
            config = replace(config, zenoh=config.zenoh.trusting_sim_rig([zid]))
    if config.can.interface == REAL_CAN:
        reasons = insecure_reasons(config.zenoh)
        if reasons and not args.insecure_lab:
            # real drives on a session anyone on the network could command: refuse (exit 2)
            raise ConfigError(f"refusing to drive real hardware ({REAL_CAN}) without TLS and the access-control "
                              f"list: {'; '.join(reasons)} (deploy/README.md §4; --insecure-lab to override)")
        for reason in reasons:
            log.warning("--insecure-lab: %s", reason)
    robot = load_robot(config.robot_file or None)
    # before any thread exists, so the loop, the receivers and Zenoh's threads all inherit it
    enable_realtime(config.realtime_priority, config.lock_memory)

    def body(stop: threading.Event) -> None:
        node = ControlNode(config, robot, lambda: HardwareRig(config, robot))
        run_node(node, stop, f"control host up (rig {config.rig_id})")

    return run_until_signal(body)
