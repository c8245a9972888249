"""``sarcoscan estop``: publish EStop — the control host quick-stops the rig."""

from __future__ import annotations

import argparse
import time

from sarcoscan.client import add_connection_arguments, resolve, session_for
from shared_schema import messages as m
from shared_schema.node import TypedPublisher


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_connection_arguments(p)
    p.add_argument("--reason", default="operator emergency stop")


def run(args: argparse.Namespace) -> int:
    conn = resolve(args)
    with session_for(conn) as session:
        pub = TypedPublisher(session, conn.keys.estop)
        # a fresh session needs a moment before its publications reach the control host: repeat
        for _ in range(10):
            pub.put(m.EStop(rig_id=conn.rig_id, sender="cli", reason=args.reason))
            time.sleep(0.05)
    print(f"EStop sent to rig {conn.rig_id}")
    return 0
