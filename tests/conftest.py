"""Shared helpers: a simulated rig with its pair of hosts (:class:`System`), real processes on loopback.

The tests in ``tests/integration/shared_rig/`` share one :class:`System` (its conftest); the other
modules start their own, one at a time, so two simulated rigs never compete for the two cores. A
test that kills a host restarts it through :meth:`System.start`. Every process started here is
ended here, by PID, even when a test fails.
"""

from __future__ import annotations

import bisect
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import pytest
import zenoh

from control_host.config import ControlConfig
from sarcoscan.procs import Child
from shared_schema import messages as m
from shared_schema.errors import DeviceTimeoutError
from shared_schema.keys import Keys
from shared_schema.node import call
from shared_schema.transport import close_session, listen_endpoints, make_config, open_session
from sim_devices.faults import FaultName, parse_fault
from sim_devices.launch import RigProcess

CLI_TIMEOUT_S = 240.0
RIG_SPEED_SCALE = 5.0
"""The test rigs' drives run their profile moves 5× faster (velocity and acceleration limits): the
tests that share a rig are not about the drives' speed, and slow moves would only make the suite
slower. The sweep, approach and indentation run in CSP at the controller's own speeds, unchanged."""

# Rerun's viewer/CLI must never phone home from a test run.
os.environ.setdefault("RERUN_TELEMETRY", "0")


def run_cli(*args: str, timeout_s: float = CLI_TIMEOUT_S, check: bool = False) -> subprocess.CompletedProcess[str]:
    """Run ``python -m sarcoscan ARGS`` as a subprocess (the installed code), capturing output."""
    proc = subprocess.run([sys.executable, "-m", "sarcoscan", *args], capture_output=True, text=True,
                          timeout=timeout_s, stdin=subprocess.DEVNULL)
    if check and proc.returncode != 0:
        raise AssertionError(f"sarcoscan {' '.join(args)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


class Stoppable(Protocol):
    """A started process a test owns (a host child here, a host in a namespace in tests/system)."""

    def stop(self) -> object: ...


def stop_system(hosts: dict[str, Stoppable], rig: RigProcess) -> None:
    """Stop the control host, the imaging host, then the rig; each host is stopped (and forgotten) once."""
    for name in ("control", "imaging"):
        host = hosts.pop(name, None)
        if host is not None:
            host.stop()
    rig.stop()


class TruthTail:
    """The step lines of a growing truth log, read as it grows: only the bytes added since the last
    call are read, and a step line is parsed only when a query asks for its time. A shared rig's log
    grows by about 75 kB/s (250 steps a second), and a test polls it several times a second: parsing
    the whole file each time cost seconds a call by the end of a module. Lines older than
    :data:`KEEP_S` are forgotten. Thread-safe."""

    KEEP_S = 1200.0
    _T_S = re.compile(rb'"t_s": ([-+0-9.eE]+)')

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._partial = b""
        self._t_s: list[float] = []
        self._lines: list[bytes] = []
        self._lock = threading.Lock()

    def _read_new(self) -> None:
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self._offset)
                data = fh.read()
        except FileNotFoundError:
            return
        self._offset += len(data)
        *complete, self._partial = (self._partial + data).split(b"\n")   # a half-written last line waits
        for line in complete:
            if b'"kind": "step"' not in line:
                continue
            found = self._T_S.search(line)
            t_s = float(found.group(1)) if found else float(json.loads(line)["t_s"])
            if not self._t_s or t_s >= self._t_s[-1]:
                self._t_s.append(t_s)
                self._lines.append(line)
        if self._t_s and self._t_s[-1] - self._t_s[0] > 2 * self.KEEP_S:
            cut = bisect.bisect_left(self._t_s, self._t_s[-1] - self.KEEP_S)
            del self._t_s[:cut], self._lines[:cut]

    def steps(self, t0_s: float, t1_s: float) -> list[dict[str, Any]]:
        """The step rows with t0 ≤ t_s ≤ t1 (Unix seconds), in time order."""
        with self._lock:
            self._read_new()
            i = bisect.bisect_left(self._t_s, t0_s)
            j = bisect.bisect_right(self._t_s, t1_s)
            lines = self._lines[i:j]
        return [json.loads(line) for line in lines]


@dataclass
class System:
    """A running rig with its two hosts."""

    tmp: Path
    rig: RigProcess
    records: Path
    children: dict[str, Child] = field(default_factory=dict)
    _session: zenoh.Session | None = field(default=None, repr=False)
    _truth: TruthTail | None = field(default=None, repr=False)

    @property
    def endpoints(self) -> str:
        return str(self.rig.endpoints_path)

    def cli(self, *args: str, timeout_s: float = CLI_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
        """A client command against this rig (``--endpoints`` added)."""
        return run_cli(*args, "--endpoints", self.endpoints, timeout_s=timeout_s)

    def start(self, name: str) -> Child:
        """Start (or restart) the imaging or control host."""
        old = self.children.get(name)
        if old is not None:
            old.stop()
        if name == "imaging":
            args = ["imaging-host", "--endpoints", self.endpoints, "--records", str(self.records),
                    "--phantom", "ham_gelatin"]
        else:
            # the loopback tests may plan on arcs they give (test_summary_system): a deploy config never allows it
            # and calibrate (the fault matrix's calibration cells) into a file of this system's own
            config = self.tmp / "control-host.toml"
            config.write_text(f'allow_given_arcs = true\n[control]\ncalibration_file = "{self.calibration_file}"\n')
            args = ["control-host", "--endpoints", self.endpoints, "--config", str(config)]
        child = Child(name, args, self.tmp / "logs")
        self.children[name] = child
        return child

    @property
    def calibration_file(self) -> Path:
        """Where the control host stores ``sarcoscan calibrate``'s fit (none until one is stored)."""
        return self.tmp / "calibration.json"

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Wait until the rig answers (every fault cleared) and both hosts' liveliness tokens are visible."""
        self.rig_fault("clear")
        self.require_hosts(timeout_s)

    @property
    def session(self) -> zenoh.Session:
        """A Zenoh session on this rig, opened once: a CLI's start-up takes seconds on a loaded machine."""
        if self._session is None:
            self._session = open_session(make_config(connect=list(self.rig.endpoints.zenoh_listen)))
        return self._session

    def require_hosts(self, timeout_s: float = 60.0) -> None:
        """Wait until :attr:`session` sees both hosts' liveliness tokens, as a CLI does before it asks:
        a query sent before the session has learnt the hosts' declarations goes nowhere at once."""
        from sarcoscan.client import Connection, require_hosts

        ep = self.rig.endpoints
        require_hosts(self.session, Connection(ep.rig_id, ep.zenoh_listen, None, ep), ("control", "imaging"),
                      timeout_s)

    def reset(self) -> None:
        """The operator's way out of a latch, as ``sarcoscan release`` then ``sarcoscan estop --reset``
        send it: r retracted under force watch, then the reset (the CLIs themselves: test_estop_latch)."""
        keys = Keys(self.rig.endpoints.rig_id)
        me = {"rig_id": keys.rig, "sender": "test"}
        self.require_hosts()
        released = call(self.session, keys.release, m.ReleaseRequest(**me), m.Ack, 120.0)
        assert released.ok, f"release: {released.text}"
        reset = call(self.session, keys.reset, m.ResetRequest(**me), m.Ack, 30.0)
        assert reset.ok, f"reset: {reset.text}"

    def rig_fault(self, name: str, when: str | None = None) -> float:
        """Inject ``name`` now, or arm it until the world meets ``when`` (``contact``, ``sweep``,
        ``moving``), as ``sarcoscan rig-fault`` does, on :attr:`session`; the time asked (Unix s).
        Asked again while nobody answers, for up to 30 s: a session just opened may not know the
        rig's queryable yet (an injection is idempotent: the same fault again replaces it)."""
        keys = Keys(self.rig.endpoints.rig_id)
        spec = parse_fault(name, when)
        request = m.FaultInjection(rig_id=keys.rig, sender="test", name=spec.name.value, args=spec.args,
                                   when=spec.when.value if spec.when is not None else "")
        deadline = time.monotonic() + 30.0
        while True:
            t = time.time()
            try:
                ack = call(self.session, keys.sim_fault, request, m.Ack, 10.0)
                break
            except DeviceTimeoutError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        assert ack.ok, ack.text
        return t

    def truth(self, t0_s: float, t1_s: float) -> list[dict[str, Any]]:
        """Truth-log step rows with t0 ≤ t_s ≤ t1 (Unix seconds)."""
        if self._truth is None:
            assert self.rig.truth_log_path is not None
            self._truth = TruthTail(self.rig.truth_log_path)
        return self._truth.steps(t0_s, t1_s)

    @contextmanager
    def running(self, ready_timeout_s: float = 60.0) -> Iterator[System]:
        """Start both hosts, wait until they are ready, and stop hosts and rig on the way out (even
        when starting fails)."""
        try:
            self.start("imaging")
            self.start("control")
            self.wait_ready(ready_timeout_s)
            yield self
        finally:
            self.stop()

    def stop(self) -> None:
        if self._session is not None:
            close_session(self._session)
            self._session = None
        stop_system(self.children, self.rig)


@pytest.fixture(scope="module")
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two Zenoh peer sessions on loopback, the second connected to the first."""
    a = open_session(make_config())
    b = open_session(make_config(connect=listen_endpoints(a)))
    try:
        yield a, b
    finally:
        close_session(b)
        close_session(a)


@contextmanager
def mounted_tmpfs(mnt: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` (mount's syntax, e.g. ``1m``) mounted on the existing folder ``mnt``, for a
    real ENOSPC; the test is skipped where mounting is not allowed (needs root). Unmounted on exit."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a real full disk needs root and mount (a tmpfs is mounted for the test)")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(mnt)],
                          capture_output=True, text=True, timeout=20)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=20)


def wait_until(predicate: Any, timeout_s: float, what: str, detail: Callable[[], str] | None = None) -> None:
    """Poll until ``predicate()`` is true, else fail naming ``what`` (and adding ``detail()``, e.g. host logs)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    more = f"\n{detail()}" if detail is not None else ""
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}{more}")


FORCE_MARGIN_N = 0.5
"""docs/safety.md: the true force never above the limit + 0.5 N for what the rig must handle."""
OWED_PEAK_N = ControlConfig().force_limit_n + FORCE_MARGIN_N   # the hosts run the default control config
OWED_STIFFENING_MAX = 12.0   # docs/safety.md, "Physical limits": stiffening owed up to 12×…
OWED_RAMP_MIN_S = 0.5        # … over ramps of 0.5 s or more
_FORCE_RE = re.compile(rb'"force_n": ([-+0-9.eE]+)')


def _beyond_what_is_owed(label: str) -> bool:
    """A stiffening of more than 12× or faster than 0.5 s (docs/safety.md, "Physical limits")."""
    if label.startswith("armed:"):
        return False
    spec = parse_fault(label)
    return spec.name is FaultName.TISSUE_STIFFEN and spec.factor is not None and \
        (spec.factor > OWED_STIFFENING_MAX or spec.ramp_s < OWED_RAMP_MIN_S)


def forces_over_the_limit(truth_log: Path) -> list[tuple[float, float, list[str]]]:
    """(t_s, force_n, faults) of every truth step above OWED_PEAK_N while no disturbance beyond what
    is owed was in force (a regex finds the force; only those lines are parsed)."""
    over = []
    with truth_log.open("rb") as fh:
        for line in fh:
            found = _FORCE_RE.search(line)
            if found is None or float(found.group(1)) <= OWED_PEAK_N or b'"kind": "step"' not in line:
                continue   # frame lines repeat their step's force, without the faults
            row = json.loads(line)
            faults = [str(f) for f in row.get("faults", [])]
            if not any(_beyond_what_is_owed(f) for f in faults):
                over.append((float(row["t_s"]), float(row["force_n"]), faults))
    return over


def assert_true_force_owed(truth_log: Path | None) -> None:
    """Over a whole rig's life (issue 11): no truth step above OWED_PEAK_N unless a disturbance
    beyond what is owed was in force (docs/safety.md, "Fault matrix")."""
    assert truth_log is not None, "this rig keeps no truth log"
    over = forces_over_the_limit(truth_log)
    assert not over, f"the true force exceeded {OWED_PEAK_N} N outside a disturbance beyond what is owed: {over[:5]}"
