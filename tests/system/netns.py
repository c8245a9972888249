"""Two network namespaces joined by a veth pair, and processes of ours started inside them.

The namespaces and the veth pair get unique names (this process's id plus random hex); the
addresses are a /30 in 10.231.x.x that exists only inside these namespaces. ``Lab.delete()``
removes both namespaces, which also removes the veth pair, and is safe to call twice.
A process started with ``ip netns exec NS …`` keeps its PID (``ip`` execs the command), so it
is ended by that PID's process group like any other child.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from sarcoscan.procs import ChildProcess

IP_TIMEOUT_S = 20.0
SUBNET_PREFIX = "10.231"


class NamespaceUnavailable(RuntimeError):
    """Network namespaces cannot be made here (not root, no ``ip``, no kernel support)."""


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=IP_TIMEOUT_S)


def _ip_ok(*args: str) -> None:
    proc = _ip(*args)
    if proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip()}")


def why_no_namespaces() -> str | None:
    """Why namespaces cannot be made here, or None if they can."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if shutil.which("ip") is None:
        return "iproute2 ('ip') is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (CI runs as root)"
    return None


@dataclass(frozen=True)
class Side:
    """One namespace: its name, its veth end and its address on the link."""

    netns: str
    veth: str
    address: str


class Lab:
    """``imaging`` and ``control`` namespaces joined by a veth pair (10.231.x.1 / .2, a /30)."""

    def __init__(self) -> None:
        reason = why_no_namespaces()
        if reason is not None:
            raise NamespaceUnavailable(reason)
        tag = f"{os.getpid() % 100000}{secrets.token_hex(2)}"
        third = 1 + secrets.randbelow(250)
        self.imaging = Side(f"sarco-img-{tag}", f"svi{tag}", f"{SUBNET_PREFIX}.{third}.1")
        self.control = Side(f"sarco-ctl-{tag}", f"svc{tag}", f"{SUBNET_PREFIX}.{third}.2")
        self._made: list[str] = []

    def create(self) -> None:
        """Make both namespaces, the veth pair between them, addresses, and bring everything up."""
        try:
            for side in (self.imaging, self.control):
                proc = _ip("netns", "add", side.netns)
                if proc.returncode != 0:
                    raise NamespaceUnavailable(f"ip netns add failed: {proc.stderr.strip()}")
                self._made.append(side.netns)
            _ip_ok("link", "add", self.imaging.veth, "netns", self.imaging.netns, "type", "veth",
                   "peer", "name", self.control.veth, "netns", self.control.netns)
            for side in (self.imaging, self.control):
                _ip_ok("-n", side.netns, "addr", "add", f"{side.address}/30", "dev", side.veth)
                _ip_ok("-n", side.netns, "link", "set", side.veth, "up")
                _ip_ok("-n", side.netns, "link", "set", "lo", "up")
        except RuntimeError as exc:  # e.g. no veth support in this kernel or container
            self.delete()
            raise NamespaceUnavailable(str(exc)) from None
        except BaseException:
            self.delete()
            raise

    def set_link(self, side: Side, up: bool) -> None:
        """Take one end of the veth link down or bring it back up."""
        _ip_ok("-n", side.netns, "link", "set", side.veth, "up" if up else "down")

    def delete(self) -> None:
        """Delete the namespaces we made (the veth pair goes with them)."""
        while self._made:
            name = self._made.pop()
            _ip("netns", "del", name)


class NsProcess(ChildProcess):
    """A process of ours inside a namespace (``ip netns exec`` keeps its PID), in its own process group."""

    def __init__(self, name: str, netns: str, argv: Sequence[str], log_dir: Path) -> None:
        super().__init__(name, ["ip", "netns", "exec", netns, *argv], log_dir)



def run_in(netns: str, argv: Sequence[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run a command inside ``netns`` to completion, capturing its output."""
    return subprocess.run(["ip", "netns", "exec", netns, *argv], capture_output=True, text=True,
                          timeout=timeout_s, stdin=subprocess.DEVNULL)
