"""``sarcoscan control-host``: run the control host until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import threading

from control_host.hardware import HardwareRig
from control_host.host_config import load_control_host_config
from control_host.node import ControlNode
from sarcoscan.realtime import enable_realtime
from sarcoscan.service import add_host_arguments, load_host_config, run_node, run_until_signal
from shared_schema.robot import load_robot


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_host_arguments(p, "control")


def run(args: argparse.Namespace) -> int:
    config = load_host_config(load_control_host_config, args)
    robot = load_robot(config.robot_file or None)
    # before any thread exists, so the loop, the receivers and Zenoh's threads all inherit it
    enable_realtime(config.realtime_priority, config.lock_memory)

    def body(stop: threading.Event) -> None:
        node = ControlNode(config, robot, lambda: HardwareRig(config, robot))
        run_node(node, stop, f"control host up (rig {config.rig_id})")

    return run_until_signal(body)
