"""Every key the hosts subscribe to or serve, fuzzed while scans run (issue: garbage in, safe out).

Hypothesis generates hostile payloads (tests/fuzz/payloads.py) — random bytes, MessagePack of the
wrong shape, the right message with wrong types, NaN/inf, extreme and boundary values, huge arrays,
unknown fields — about a thousand per key, put or queried on the shared rig's Zenoh session while a
client runs scans back to back. The hosts must stay up, every scan must complete, no out-of-range
request may be accepted, and the hosts' resident memory must grow by less than 50 MB. A ScanAbort
that names the running scan (or none) stops it by design and is not sent there, nor a well-formed
ScanStatus that announces a new scan (it opens a record, by design: on an open session who may
publish it is the ACL's business, tests/system); the EStop key stops every time and is fuzzed in
its own test, each payload followed by a reset.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import psutil  # type: ignore[import-untyped]
import pytest
import zenoh
from hypothesis import HealthCheck, Phase, given, settings

from control_host.scan_job import request_problems
from sarcoscan.client import Connection, require_hosts, session_for
from shared_schema import messages as m
from shared_schema.codec import decode
from shared_schema.errors import SchemaError
from shared_schema.keys import Keys, is_scan_id
from shared_schema.node import call
from tests.conftest import System
from tests.fuzz.batches import EXAMPLES_PER_KEY, WARM_UP_PER_KEY, BackgroundBatches, Target, targets
from tests.fuzz.payloads import payloads

GENERATION_S_PER_PAYLOAD = 0.02
"""Budget for the background generation (measured: 3.6 ms a payload on a quiet core, about 8 ms next
to an idle rig), generous for a loaded machine."""
N_TARGETS = len(targets(Keys()))
pytestmark = pytest.mark.timeout(int(900 + N_TARGETS * (WARM_UP_PER_KEY + EXAMPLES_PER_KEY) * (1 / 200 + 0.02)))

SEND_RATE_HZ = 200.0
"""Hostile messages per second on one key: content, not volume, is what this test is about (a flood
at the machine's full speed starves every process of the 2-core box, the rig's included; who may
send at all is the ACL's job). Each round's 500 payloads a key then take 2.5 s a key."""
SCAN_THETA = "75:105"
"""The scans run while fuzzing: any complete scan will do, so a short sweep without the screening
indentation (and more scans in the same time)."""
MEMORY_GROWTH_LIMIT_B = 50 * 1024 * 1024
QUERY_TIMEOUT_S = 1.0
QUERIES_IN_FLIGHT = 1
"""Unanswered queries at a time on one key. With 4 the imaging host's resident memory grew by 44.7 MB
on a quiet machine and by 52 MB in a CI run (limit 50); with one at a time by 36.8 MB, in the same
time (174 s for the test on a quiet machine)."""


def _would_run(target: Target, payload: bytes) -> bool:
    """A payload a host would rightly act on (an in-range request, or the start of a scan as the control
    host announces it): not garbage but a forged command, so not sent here — on an open session a
    well-formed message is the ACL's business (tests/system), not the hosts'."""
    if target.name not in ("scan", "stiffness", "arcfit", "abort", "status"):
        return False
    try:
        msg = decode(payload, type(target.example))
    except SchemaError:
        return False
    if isinstance(msg, m.ScanStatus):   # opens a record (imaging_host/node.py _on_status) between two scans
        return msg.phase not in (m.ScanPhase.COMPLETE, m.ScanPhase.ABORTED) and is_scan_id(msg.scan_id)
    if isinstance(msg, m.ScanRequest):
        return not request_problems(msg)
    if isinstance(msg, m.ScanAbort):
        return msg.scan_id == "" or msg.scan_id.startswith("2")  # "whatever runs", or could name a real scan
    return True  # a decodable stiffness or arc-fit request is a real command: fuzz only what is not


@dataclass
class Scans:
    """Scans run back to back by the CLI until stopped; each one's exit status and summary status."""

    system: System
    stop: threading.Event = field(default_factory=threading.Event)
    results: list[tuple[int, str, str]] = field(default_factory=list)
    """(exit status, summary status, summary reason) of each scan."""
    thread: threading.Thread | None = None

    def start(self) -> None:
        self.thread = threading.Thread(target=self._run, name="scans", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            proc = self.system.cli("scan", "--z", "105.4", "--theta", SCAN_THETA, "--no-screening", "--json")
            try:
                summary = json.loads(proc.stdout)
                status, reason = str(summary["status"]), str(summary.get("reason", ""))
            except (json.JSONDecodeError, KeyError, TypeError):
                status, reason = "no summary", proc.stderr.strip()[-300:]
            self.results.append((proc.returncode, status, reason))

    def join(self) -> None:
        self.stop.set()
        assert self.thread is not None
        self.thread.join(timeout=300)


def _rss_b(system: System) -> dict[str, int]:
    return {name: int(psutil.Process(child.pid).memory_info().rss) for name, child in system.children.items()}


@pytest.fixture(scope="module")
def client(system: System) -> Iterator[tuple[zenoh.Session, Keys]]:
    ep = system.rig.endpoints
    conn = Connection(ep.rig_id, ep.zenoh_listen, None, ep)
    with session_for(conn) as session:
        require_hosts(session, conn, ("control", "imaging"), 60.0)   # as a CLI does before it asks
        yield session, conn.keys


class _Replies:
    """The answers to the queries in flight, counted as they come (Zenoh calls back on its own threads)."""

    def __init__(self, target: Target, tally: Counter[str]) -> None:
        self.target, self.tally = target, tally
        self._open = 0
        self._cond = threading.Condition()

    def ask(self, session: zenoh.Session, payload: bytes) -> None:
        """Query ``payload`` without waiting for its answer (the pace is the sender's, not a round trip's),
        with at most :data:`QUERIES_IN_FLIGHT` unanswered: a client's queue, not a flood."""
        with self._cond:
            self._cond.wait_for(lambda: self._open < QUERIES_IN_FLIGHT, QUERY_TIMEOUT_S + 5.0)
            self._open += 1
        session.get(self.target.key, zenoh.handlers.Callback(self._reply, self._done), payload=payload,
                    timeout=QUERY_TIMEOUT_S)

    def _reply(self, reply: zenoh.Reply) -> None:
        with self._cond:
            if reply.ok is None:
                self.tally["rejected"] += 1
                return
            self.tally["answered"] += 1
            body = reply.ok.payload.to_bytes()
            try:
                if self.target.name == "scan" and decode(body, m.ScanReply).accepted:
                    self.tally["accepted"] += 1
                if self.target.name == "stiffness" and decode(body, m.StiffnessResult).ok:
                    self.tally["accepted"] += 1
            except SchemaError:   # a host's own answer it cannot decode is a host bug, counted and failed on
                self.tally["undecodable_answer"] += 1

    def _done(self) -> None:
        with self._cond:
            self._open -= 1
            self._cond.notify_all()

    def wait(self, timeout_s: float) -> int:
        """Wait until every query has finished (answered or timed out); the number still open."""
        with self._cond:
            self._cond.wait_for(lambda: self._open == 0, timeout_s)
            return self._open


def _fuzz(session: zenoh.Session, target: Target, batch: list[bytes], tally: Counter[str]) -> None:
    """Send the hostile ``batch`` (compressed, tests/fuzz/batches.py) to one key (at most SEND_RATE_HZ);
    count what came back."""
    next_s = time.monotonic()
    replies = _Replies(target, tally)
    for packed in batch:
        payload = zlib.decompress(packed)
        if _would_run(target, payload):
            tally["skipped_valid"] += 1
            continue
        next_s = max(next_s + 1.0 / SEND_RATE_HZ, time.monotonic())
        time.sleep(max(0.0, next_s - time.monotonic()))
        tally["sent"] += 1
        if target.query:
            replies.ask(session, payload)
        else:
            session.put(target.key, payload)
    assert replies.wait(QUERY_TIMEOUT_S + 30.0) == 0, f"{target.name}: queries neither answered nor timed out"


def test_hostile_messages_on_every_key_leave_the_hosts_up_and_the_scans_complete(
        system: System, client: tuple[zenoh.Session, Keys], fuzz_batches: BackgroundBatches) -> None:
    session, keys = client
    t0 = time.monotonic()
    by_name = fuzz_batches.result(
        timeout_s=120.0 + GENERATION_S_PER_PAYLOAD * N_TARGETS * (WARM_UP_PER_KEY + EXAMPLES_PER_KEY))
    generated_ = [(target, by_name[target.name]) for target in targets(keys)]
    print(f"payloads generated (waited {time.monotonic() - t0:.1f} s)", flush=True)
    tallies: dict[str, Counter[str]] = {target.name: Counter() for target, _ in generated_}
    # a warm-up round, as the measured one: the memory a host takes for scans and hostile
    # messages at the same time (allocator arenas, 4 MB message buffers) is a high-water mark, no leak
    # (measured: without scans the hosts grew 20-25 MB on the first batch of a key, then by < 1 MB)
    results: list[tuple[int, str, str]] = []
    rss_before: dict[str, int] = {}
    t_start = time.monotonic()
    for name, lo, hi in (("warm-up", 0, WARM_UP_PER_KEY), ("measured", WARM_UP_PER_KEY, None)):
        t0 = time.monotonic()
        scans = Scans(system)
        scans.start()
        try:
            for target, batch in generated_:
                _fuzz(session, target, batch[lo:hi], tallies[target.name])
        finally:
            scans.join()   # waits for the scan in progress to end: both memory figures are taken between scans
        results += scans.results
        print(f"{name} round: {len(scans.results)} scans, {time.monotonic() - t0:.1f} s", flush=True)
        if not rss_before:
            rss_before = _rss_b(system)
    t_sent_s = time.monotonic() - t_start
    for name, tally in tallies.items():
        print(f"fuzz {name}: {dict(tally)}", flush=True)
    rss_after = _rss_b(system)
    growth_mb = {n: round((rss_after[n] - rss_before[n]) / 2**20, 1) for n in rss_before}
    print("resident memory growth: " + ", ".join(f"{n} {g:.1f} MB" for n, g in growth_mb.items()), flush=True)
    report = os.environ.get("SARCOSCAN_FUZZ_REPORT")   # bench/fuzz.py: the figures, whatever the verdict
    if report:
        Path(report).write_text(json.dumps({
            "tallies": {n: dict(t) for n, t in tallies.items()}, "scans": results, "memory_growth_mb": growth_mb,
            "hosts_alive": {n: c.alive() for n, c in system.children.items()}, "send_rate_hz": SEND_RATE_HZ,
            "duration_s": round(t_sent_s, 1)}), encoding="utf-8")
    for name, child in system.children.items():
        assert child.alive(), f"the {name} host died under fuzzing:\n{child.tail()}"
    assert scans.results, "no scan ran while fuzzing"
    assert all(rc == 0 and status == "complete" for rc, status, _ in results), results
    for name, tally in tallies.items():
        assert tally["sent"] >= EXAMPLES_PER_KEY // 2, (name, tally)
        assert tally["accepted"] == 0, f"{name}: an out-of-range request was accepted: {tally}"
        assert tally["undecodable_answer"] == 0, f"{name}: a host answered what its client cannot decode: {tally}"
    for name in rss_before:
        growth = rss_after[name] - rss_before[name]
        assert growth < MEMORY_GROWTH_LIMIT_B, f"the {name} host grew by {growth / 2**20:.0f} MB"


ESTOP_EXAMPLES = int(os.environ.get("SARCOSCAN_FUZZ_ESTOP_EXAMPLES", "25"))
"""Hostile payloads on the EStop key in ``make test``, each followed by a reset (the bench sends more)."""


def test_every_message_on_the_estop_key_stops_latches_and_is_confirmed(
        system: System, client: tuple[zenoh.Session, Keys]) -> None:
    session, keys = client
    system.reset()   # whatever the test before left: r retracted, no latch
    acks: queue.Queue[m.EStopAck] = queue.Queue()
    sub = session.declare_subscriber(keys.estop_ack, lambda s: acks.put(decode(s.payload.to_bytes(), m.EStopAck)))
    me = {"rig_id": keys.rig, "sender": "fuzz"}
    tally: Counter[str] = Counter()
    try:
        @settings(max_examples=ESTOP_EXAMPLES, database=None, deadline=None, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck), derandomize=True)
        @given(payload=payloads(m.EStop(**me)))
        def one(payload: bytes) -> None:
            while not acks.empty():
                acks.get_nowait()
            session.put(keys.estop, payload)
            ack = acks.get(timeout=5.0)                       # every payload is confirmed ...
            assert ack.stopped, ack.text
            reply = call(session, keys.scan, m.ScanRequest(**me, z_mm=(105.4,)), m.ScanReply, 10.0)
            assert not reply.accepted and reply.refused_by_state, reply   # ... and latched
            # the operator's way out: release (r retracted; a stop may land while r still moves), then reset
            released = call(session, keys.release, m.ReleaseRequest(**me), m.Ack, 60.0)
            assert released.ok, released.text
            reset = call(session, keys.reset, m.ResetRequest(**me), m.Ack, 20.0)
            assert reset.ok, reset.text
            tally["stopped_and_latched"] += 1

        one()
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
    assert tally["stopped_and_latched"] == ESTOP_EXAMPLES
    # after the last reset the rig scans again
    after = system.cli("scan", "--z", "105.4", "--theta", SCAN_THETA, "--no-screening", "--json")
    assert after.returncode == 0, after.stderr[-2000:]
