"""Opening Zenoh sessions the one way sarcoscan does (docs/architecture.md, docs/library-notes.md §1).

Every process opens a *peer* session that listens on its own endpoint (loopback, a free port,
unless configured) and connects to the endpoints it is given. Multicast scouting is always off;
gossip stays on (it only runs over sessions that exist). Callers close the session in a
``finally``/``with`` — a callback subscriber left declared hangs the interpreter at exit.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from shared_schema.codec import encode
from shared_schema.config import load_dataclass, path_field
from shared_schema.errors import ConfigError

log = logging.getLogger(__name__)

ENCODING = "application/msgpack"
LOOPBACK_LISTEN = "tcp/127.0.0.1:0"


def make_config(listen: Iterable[str] = (LOOPBACK_LISTEN,), connect: Iterable[str] = (),
                config_file: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> zenoh.Config:
    """A peer config: ``config_file`` (JSON5) if given, then listen/connect, multicast off, overrides.

    An explicit ``listen``/``connect`` replaces the file's; pass ``None``-free iterables.
    """
    if config_file is not None:
        try:
            conf = zenoh.Config.from_json5(Path(config_file).read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"cannot read Zenoh config {config_file}: {exc.strerror}") from exc
        except Exception as exc:  # zenoh raises ZError for bad JSON5
            raise ConfigError(f"Zenoh config {config_file} is invalid: {exc}") from exc
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("peer"))
    listen = list(listen)
    connect = list(connect)
    if listen or config_file is None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect or config_file is None:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # The admin space tells a process the port it got for "port 0" (see listen_endpoints).
    conf.insert_json5("adminspace/enabled", "true")
    for key, value in (overrides or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a session, turning Zenoh's errors into a one-line ConfigError."""
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise ConfigError(f"cannot open Zenoh session: {exc}") from exc


def close_session(session: zenoh.Session) -> None:
    """Close a session; a peer that hangs can make close time out, which is logged, not raised."""
    try:
        session.close()  # type: ignore[no-untyped-call]
    except Exception as exc:
        log.warning("zenoh session close: %s", exc)


def put_message(session: zenoh.Session, key: str, message: Any) -> None:
    """Encode ``message`` and put it on ``key``."""
    session.put(key, encode(message), encoding=ENCODING)


def listen_endpoints(session: zenoh.Session) -> list[str]:
    """The endpoints this session actually listens on (after port 0 was resolved)."""
    zid = str(session.info.zid())
    out: list[str] = []
    for reply in session.get(f"@/{zid}/**", timeout=2.0):
        if reply.ok is None:
            continue
        try:
            data = json.loads(reply.ok.payload.to_string())
        except (ValueError, UnicodeDecodeError):
            continue
        locators = data.get("locators") if isinstance(data, dict) else None
        if isinstance(locators, list):
            out.extend(str(loc) for loc in locators)
    return out


@dataclass(frozen=True)
class ZenohSettings:
    """A host's Zenoh settings: an optional JSON5 file, where it listens, what it connects to."""

    config_file: str = field(default="", metadata=path_field())
    listen: tuple[str, ...] = (LOOPBACK_LISTEN,)
    connect: tuple[str, ...] = ()

    def plus_connect(self, endpoints: Iterable[str]) -> ZenohSettings:
        """These settings with more endpoints to connect to."""
        return replace(self, connect=tuple(self.connect) + tuple(endpoints))

    def open(self) -> zenoh.Session:
        """Open the session these settings describe."""
        return open_session(make_config(listen=self.listen, connect=self.connect,
                                        config_file=self.config_file or None))


def zenoh_settings_from_table(table: Any, where: str, base_dir: Path | None = None) -> ZenohSettings:
    """Parse a host config's ``[zenoh]`` table (``config_file``, ``listen``, ``connect``).

    A relative ``config_file`` is resolved against ``base_dir`` (the host config's folder); with
    a config file and no ``listen`` here, the file's own listen endpoints apply.
    """
    if table is None:
        return ZenohSettings()
    settings = load_dataclass(ZenohSettings, table, where, prefix="zenoh.", base_dir=base_dir)
    if settings.config_file and "listen" not in table:
        settings = replace(settings, listen=())
    return settings
