"""What the client commands (scan, stiffness, estop, rig-fault, doctor) share: finding Zenoh."""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import zenoh

from shared_schema.endpoints import RigEndpoints, load_endpoints
from shared_schema.errors import DeviceTimeoutError
from shared_schema.keys import DEFAULT_RIG_ID, Keys, check_rig_id
from shared_schema.node import wait_for_tokens
from shared_schema.transport import LOOPBACK_LISTEN, close_session, make_config, open_session

HOST_WAIT_S = 15.0
"""How long scan/stiffness wait for the hosts' liveliness tokens (docs/cli.md)."""


def add_connection_arguments(p: argparse.ArgumentParser) -> None:
    """--endpoints, --connect, --zenoh-config, --rig-id."""
    p.add_argument("--endpoints", help="the rig's endpoints file (to find Zenoh and the rig id)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="a Zenoh endpoint to connect to (e.g. tls/imaging-pc:7447); repeatable")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (e.g. deploy/…/operator.json5)")
    p.add_argument("--rig-id", default=None, help=f"rig id (default {DEFAULT_RIG_ID} or the endpoints file's)")


@dataclass(frozen=True)
class Connection:
    """Where to connect, resolved from the arguments."""

    rig_id: str
    connect: tuple[str, ...]
    zenoh_config: str | None
    endpoints: RigEndpoints | None

    @property
    def keys(self) -> Keys:
        return Keys(self.rig_id)


def resolve(args: argparse.Namespace) -> Connection:
    """The connection the arguments name (ConfigError if they are wrong)."""
    ep = load_endpoints(args.endpoints) if args.endpoints else None
    rig_id = args.rig_id or (ep.rig_id if ep else DEFAULT_RIG_ID)
    check_rig_id(rig_id)
    connect = tuple(args.connect) + (ep.zenoh_listen if ep else ())
    return Connection(rig_id, connect, args.zenoh_config, ep)


@contextmanager
def session_for(conn: Connection) -> Iterator[zenoh.Session]:
    """A client peer session; listens on loopback only and is closed on exit."""
    # with a config file (two machines) it says where to listen, if anywhere; else loopback, a free port
    listen: tuple[str, ...] = () if conn.zenoh_config else (LOOPBACK_LISTEN,)
    session = open_session(make_config(listen=listen, connect=conn.connect, config_file=conn.zenoh_config))
    try:
        yield session
    finally:
        close_session(session)


def require_hosts(session: zenoh.Session, conn: Connection, hosts: tuple[str, ...],
                  timeout_s: float = HOST_WAIT_S) -> None:
    """Wait for the hosts' liveliness tokens; DeviceTimeoutError naming the missing ones."""
    missing = wait_for_tokens(session, [conn.keys.alive(h) for h in hosts], timeout_s)
    if missing:
        names = ", ".join(k.rsplit("/", 1)[-1] + " host" for k in missing)
        raise DeviceTimeoutError(f"no {names} on rig {conn.rig_id} after {timeout_s:g} s — is it running, "
                                 "and does --endpoints/--connect point at it?")
