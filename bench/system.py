"""System bench: where the demo's wall time goes, and Zenoh latency between two processes.

* ``demo``: runs ``sarcoscan demo --headless --json`` (rig, imaging host, control host and
  viewer bridge as separate processes) while a Zenoh session of this bench listens to the
  rig's ScanStatus and ScanResult (connected as soon as the rig's endpoints file appears).
  The split: start-up, scan and shutdown from the demo's own ``demo_timing_s`` (monotonic);
  inside the scan, on the one wall clock of all processes: *fit + plan* = the demo's scan time
  minus (ScanResult stamp − first ScanStatus stamp), i.e. the ScanRequest → ScanReply call in
  which the control host asks the imaging host for arcs and plans the sweep; *to the stand-off*
  = first ScanStatus ("scan accepted": drive recovery, homing, Z, positioning, F/T bias) → the
  first ControlState of the approach in ``control.jsonl``; *approach + settle*, *sweep* and
  *lift-off* from the ControlState stamps of each phase; *home + record* = last lift-off state →
  the ScanResult (going home, closing the record, the report).
* ``zenoh``: a ping-pong between this process and a child process (``--pong``), each with a peer
  session opened by ``shared_schema.transport`` and typed endpoints of ``shared_schema.node``
  (real codec). The child stamps each ping on arrival (after decoding) and publishes it back
  with that stamp; all stamps share the machine's wall clock. Per message: forward = child
  receive − ping stamp (encode, Zenoh, decode), back = our receive − child stamp, and the round
  trip. ControlState (~0.5 KB, express as the control host sends it) and a 640×480 uint8 UsFrame
  (≈300 KB, Zenoh moves it through shared memory on one host).

    python -m bench.system [--only demo|zenoh] [--pings 300] [--frames 100]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import bench_frame, bench_state, report, work_folder
from shared_schema import messages as m
from shared_schema.codec import encode
from shared_schema.endpoints import load_endpoints
from shared_schema.jsonl import read_jsonl
from shared_schema.keys import Keys
from shared_schema.node import TypedPublisher, now_ns, subscribe
from shared_schema.transport import close_session, listen_endpoints, make_config, open_session

DEMO_TIMEOUT_S = 600.0
ENDPOINTS_WAIT_S = 120.0
PONG_START_S = 60.0
PONG_WAIT_S = 5.0             # a ping unanswered this long is counted lost
PING_GAP_S = 0.005            # between ControlState pings (the loop sends one per 20 ms)
FRAME_GAP_S = 0.02            # between UsFrame pings (the probe streams ~30 frames/s)
FRAME_SHAPE = (480, 640)      # 307 200 B of B-mode
WARMUP = 20
BENCH_RIG = "benchzenoh"
LOOP_PHASES = ("approach", "sweep", "lift_off", "retracting")   # ControlState phases of the loop, in order
PHASE_LABEL = {"approach": "approach + settle", "sweep": "sweep", "lift_off": "lift-off",
               "retracting": "safety retract"}
MERGE_BELOW_S = 0.05          # ScanStatus phases shorter than this are merged into the next row
DEMO_ATTEMPTS = 2             # a loaded machine can trip the supervisor (stale sensor data)


# --------------------------------------------------------------------------- the demo split


class StatusListener:
    """ScanStatus and ScanResult of one rig, with the sender's stamp of each (epoch ns)."""

    def __init__(self, connect: tuple[str, ...], rig_id: str) -> None:
        self.session = open_session(make_config(connect=connect))
        keys = Keys(rig_id)
        self.statuses: list[tuple[int, str, str]] = []       # (stamp_ns, scan_id, phase)
        self.results: list[tuple[int, str]] = []             # (stamp_ns, scan_id)
        self._lock = threading.Lock()
        self._subs = [subscribe(self.session, keys.scan_status, m.ScanStatus, self._on_status),
                      subscribe(self.session, keys.scan_result, m.ScanResult, self._on_result)]

    def _on_status(self, st: m.ScanStatus) -> None:
        with self._lock:
            self.statuses.append((st.stamp_ns, st.scan_id, str(st.phase)))

    def _on_result(self, r: m.ScanResult) -> None:
        with self._lock:
            self.results.append((r.stamp_ns, r.scan_id))

    def close(self) -> None:
        """Undeclare and close (a callback subscriber left declared hangs the interpreter at exit)."""
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        close_session(self.session)


def run_demo(work: Path) -> tuple[dict[str, Any], StatusListener | None]:
    """Run ``sarcoscan demo --headless --json`` in ``work``; its summary and the status listener."""
    out = work / "scans"
    endpoints = out / ".demo-run" / "endpoints.json"
    proc = subprocess.Popen([sys.executable, "-m", "sarcoscan", "demo", "--headless", "--json", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, text=True,
                            env={**os.environ, "RERUN_TELEMETRY": "0"}, start_new_session=True)
    listener: StatusListener | None = None
    try:
        deadline = time.monotonic() + ENDPOINTS_WAIT_S
        while listener is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                ep = load_endpoints(endpoints)
            except Exception:  # not written yet (or half written): poll again
                time.sleep(0.05)
                continue
            listener = StatusListener(tuple(ep.zenoh_listen), ep.rig_id)
        stdout, _ = proc.communicate(timeout=DEMO_TIMEOUT_S)
    except BaseException:
        _kill_group(proc)
        if listener is not None:
            listener.close()
        raise
    if proc.returncode not in (0, 1) or not stdout.strip():
        if listener is not None:
            listener.close()
        raise RuntimeError(f"sarcoscan demo exited {proc.returncode} without a summary")
    summary: dict[str, Any] = json.loads(stdout)
    return summary, listener


def _kill_group(proc: subprocess.Popen[str]) -> None:
    """End the demo by its id (its own process group; on SIGTERM it stops its children first)."""
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(30.0)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(5.0)


def demo_split(summary: dict[str, Any], listener: StatusListener | None) -> list[list[Any]]:
    """Rows (part, seconds, source) of the demo's wall time."""
    timing = summary["demo_timing_s"]
    scan_id = summary.get("scan_id")
    record = (summary.get("files") or {}).get("record")
    control = read_jsonl(Path(record) / "control.jsonl") if record else []
    stamps: dict[str, list[int]] = {}
    for c in control:
        stamps.setdefault(c["phase"], []).append(c["stamp_ns"])
    rows: list[list[Any]] = [["start-up (rig, hosts, viewer up)", timing["startup"], "demo_timing_s"]]
    statuses = sorted((st[0], st[2]) for st in (listener.statuses if listener else []) if st[1] == scan_id)
    results = [r[0] for r in (listener.results if listener else []) if r[1] == scan_id]
    loop_stamps = [t for phase in LOOP_PHASES for t in stamps.get(phase, [])]
    if not (statuses and results and loop_stamps):
        rows.append(["scan (no split: ScanStatus, ScanResult or ControlStates missing)", timing["scan"],
                     "demo_timing_s"])
    else:
        first_status, result = statuses[0][0], min(results)
        loop_start, loop_end = min(loop_stamps), max(loop_stamps)
        rows.append(["fit + plan (ScanRequest -> ScanReply)", timing["scan"] - (result - first_status) / 1e9,
                     "demo scan - (ScanResult - first ScanStatus)"])
        # before the loop: each ScanStatus phase until the next one (recover+homing, Z, positioning+tare)
        before = _transitions([st for st in statuses if st[0] < loop_start])
        names: list[str] = []
        for i, (t, phase) in enumerate(before):
            end = before[i + 1][0] if i + 1 < len(before) else loop_start
            names.append(phase)
            if i + 1 == len(before) and (end - t) / 1e9 < MERGE_BELOW_S and len(names) == 1 and i > 0:
                # a last, momentary status (e.g. "approach" just before the loop): part of the row before
                rows[-1][0] += f"+{phase}"
                rows[-1][1] += (end - t) / 1e9
            elif (end - t) / 1e9 >= MERGE_BELOW_S or i + 1 == len(before):
                rows.append([f"before the loop: {'+'.join(names)}", (end - before[i - len(names) + 1][0]) / 1e9,
                             "ScanStatus stamps"])
                names = []
        # the loop: each ControlState phase from its first state to the first of the next phase present
        present = [p for p in LOOP_PHASES if p in stamps]
        for i, phase in enumerate(present):
            end = min(stamps[present[i + 1]]) if i + 1 < len(present) else max(stamps[phase])
            rows.append([PHASE_LABEL[phase], (end - min(stamps[phase])) / 1e9, "control.jsonl stamps"])
        # after the loop: going home until the final status, then the imaging host closes the record
        terminal = [t for t, phase in statuses if phase in ("complete", "aborted") and t >= loop_end]
        done = min(terminal) if terminal else result
        rows.append(["after the loop: home", (done - loop_end) / 1e9, "last ControlState -> final ScanStatus"])
        rows.append(["record + report (imaging host)", (result - done) / 1e9, "final ScanStatus -> ScanResult"])
    rows += [["shutdown (stop every process)", timing["shutdown"], "demo_timing_s"],
             ["total", timing["total"], "demo_timing_s"]]
    return rows


def _transitions(statuses: list[tuple[int, str]]) -> list[tuple[int, str]]:
    """(stamp ns, phase) at each change of phase, in time order."""
    out: list[tuple[int, str]] = []
    for t, phase in statuses:
        if not out or out[-1][1] != phase:
            out.append((t, phase))
    return out


def bench_demo(work: Path, attempts: int) -> None:
    """Run the demo until a scan completes (at most ``attempts`` times); report the last run's split."""
    failures: list[str] = []
    summary: dict[str, Any] = {}
    rows: list[list[Any]] = []
    load_before = os.getloadavg()
    for attempt in range(1, max(1, attempts) + 1):
        listener: StatusListener | None = None
        try:
            load_before = os.getloadavg()
            summary, listener = run_demo(work / f"attempt-{attempt}")
            rows = demo_split(summary, listener)
        finally:
            if listener is not None:
                listener.close()
        if summary.get("status") == "complete":
            break
        failures.append(f"attempt {attempt}: {summary.get('status')}: {summary.get('reason')}")
    report("system_demo", ["part", "seconds", "source"], rows, extra={
        "status": summary.get("status"), "scan_id": summary.get("scan_id"), "failed_attempts": failures,
        "demo_timing_s": summary.get("demo_timing_s"), "load_avg_before": list(load_before),
        "load_avg_after": list(os.getloadavg()), "cpus": os.cpu_count()})
    print(f"demo status: {summary.get('status')}" + (f"; earlier attempts: {failures}" if failures else ""))


# --------------------------------------------------------------------------- Zenoh ping-pong


def _ping_keys(rig: str) -> tuple[str, str, str, str]:
    base = f"sarco/{rig}/bench"
    return f"{base}/ping/state", f"{base}/ping/frame", f"{base}/pong/state", f"{base}/pong/frame"


def pong(connect: str, rig: str) -> int:
    """The child: echo every ping back stamped with its arrival time, until stdin closes."""
    ping_state, ping_frame, pong_state, pong_frame = _ping_keys(rig)
    session = open_session(make_config(connect=[connect]))
    try:
        pub_state = TypedPublisher(session, pong_state, express=True)
        pub_frame = TypedPublisher(session, pong_frame)

        def echo_state(msg: m.ControlState) -> None:
            pub_state.put(replace(msg, stamp_ns=now_ns()))

        def echo_frame(msg: m.UsFrame) -> None:
            pub_frame.put(replace(msg, stamp_ns=now_ns()))

        subs = [subscribe(session, ping_state, m.ControlState, echo_state),
                subscribe(session, ping_frame, m.UsFrame, echo_frame)]
        print("ready", flush=True)
        sys.stdin.read()  # the parent closes our stdin when it is done
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        close_session(session)
    return 0


class _Echoes:
    """Pongs by ping index: (child stamp ns, our receive ns)."""

    def __init__(self) -> None:
        self.got: dict[int, tuple[int, int]] = {}
        self.cond = threading.Condition()

    def add(self, index: int, child_ns: int) -> None:
        t = now_ns()
        with self.cond:
            self.got[index] = (child_ns, t)
            self.cond.notify_all()

    def wait(self, index: int, timeout_s: float) -> tuple[int, int] | None:
        with self.cond:
            self.cond.wait_for(lambda: index in self.got, timeout_s)
            return self.got.get(index)


def _pingpong(pub: TypedPublisher, make: Any, echoes: _Echoes, n: int, gap_s: float) -> dict[str, list[float]]:
    """``n`` pings after WARMUP; forward/back/rtt in ms; lost pings counted."""
    fwd: list[float] = []
    back: list[float] = []
    rtt: list[float] = []
    lost = 0
    for i in range(n + WARMUP):
        sent = pub.put(make(i))
        echo = echoes.wait(i, PONG_WAIT_S)
        if echo is None:
            lost += 1
        elif i >= WARMUP:
            child_ns, ours_ns = echo
            fwd.append((child_ns - sent.stamp_ns) / 1e6)
            back.append((ours_ns - child_ns) / 1e6)
            rtt.append((ours_ns - sent.stamp_ns) / 1e6)
        time.sleep(gap_s)
    return {"forward": fwd, "back": back, "rtt": rtt, "lost": [float(lost)]}


def _wait_first_pong(pub: TypedPublisher, make: Any, echoes: _Echoes) -> None:
    """Ping until the route exists (the child's subscriber may not be known yet)."""
    deadline = time.monotonic() + PONG_START_S
    probe = -1
    while time.monotonic() < deadline:
        pub.put(make(probe))
        if echoes.wait(probe, 0.2) is not None:
            return
        probe -= 1
    raise RuntimeError(f"no pong within {PONG_START_S:g} s")


def bench_zenoh(n_pings: int, n_frames: int) -> list[list[Any]]:
    """The ping-pong against a child process; rows (message, bytes, direction, n, p50, p99, max, lost)."""
    rig = f"bench{os.getpid()}"
    ping_state, ping_frame, pong_state, pong_frame = _ping_keys(rig)
    session = open_session(make_config())
    child: subprocess.Popen[str] | None = None
    subs: list[Any] = []
    rows: list[list[Any]] = []
    try:
        endpoint = next(e for e in listen_endpoints(session) if e.startswith("tcp/"))
        child = subprocess.Popen([sys.executable, "-m", "bench.system", "--pong", endpoint, "--rig", rig],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert child.stdout is not None
        if child.stdout.readline().strip() != "ready":
            raise RuntimeError("the pong process did not start")
        state_echoes, frame_echoes = _Echoes(), _Echoes()
        subs = [subscribe(session, pong_state, m.ControlState, lambda s: state_echoes.add(s.cycle, s.stamp_ns)),
                subscribe(session, pong_frame, m.UsFrame, lambda f: frame_echoes.add(f.frame_seq, f.stamp_ns))]
        pub_state = TypedPublisher(session, ping_state, express=True)
        pub_frame = TypedPublisher(session, ping_frame)
        image = np.random.default_rng(1).integers(0, 256, FRAME_SHAPE, dtype=np.uint8)
        cases = (("ControlState", pub_state, lambda i: bench_state(i, BENCH_RIG), state_echoes, n_pings, PING_GAP_S,
                  len(encode(bench_state(0, BENCH_RIG)))),
                 ("UsFrame 640x480", pub_frame, lambda i: bench_frame(i, image, BENCH_RIG), frame_echoes, n_frames,
                  FRAME_GAP_S, len(encode(bench_frame(0, image, BENCH_RIG)))))
        for name, pub, make, echoes, n, gap, size in cases:
            _wait_first_pong(pub, make, echoes)
            res = _pingpong(pub, make, echoes, n, gap)
            for direction in ("forward", "back", "rtt"):
                v = np.asarray(res[direction])
                rows.append([name, size, direction, len(v), float(np.percentile(v, 50)), float(np.percentile(v, 99)),
                             float(v.max()), int(res["lost"][0])])
    finally:
        for sub in subs:
            sub.undeclare()
        if child is not None:
            if child.stdin is not None:
                child.stdin.close()
            try:
                child.wait(15.0)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait(5.0)
        close_session(session)
    return rows


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    """Run the system bench; print the tables and write bench/results/system_*.json."""
    parser = argparse.ArgumentParser(prog="python -m bench.system", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", choices=["demo", "zenoh"], help="run one part only")
    parser.add_argument("--pings", type=int, default=300, help="ControlState round trips")
    parser.add_argument("--frames", type=int, default=100, help="UsFrame round trips")
    parser.add_argument("--keep", action="store_true", help="keep the demo's work folder")
    parser.add_argument("--attempts", type=int, default=DEMO_ATTEMPTS,
                        help="demo runs until one completes (a loaded machine can abort a scan)")
    parser.add_argument("--pong", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--rig", default=BENCH_RIG, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.pong:
        return pong(args.pong, args.rig)
    if args.only in (None, "zenoh"):
        rows = bench_zenoh(args.pings, args.frames)
        report("system_zenoh", ["message", "bytes", "direction", "n", "p50_ms", "p99_ms", "max_ms", "lost"], rows,
               extra={"load_avg": list(os.getloadavg()), "cpus": os.cpu_count(),
                      "notes": "two processes, peer sessions on loopback TCP (shared memory for large payloads); "
                               "stamps on the shared wall clock; forward/back include encode and decode"})
        print()
    if args.only in (None, "demo"):
        with work_folder("bench-system-", args.keep) as work:
            bench_demo(work, args.attempts)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
