"""Control bench: loop timing and tracking quality at 50-500 Hz, and F/T → CAN latency.

Two parts, both against real processes on loopback:

* ``rates``: one simulated rig (``RigProcess``, ham-gelatin phantom, truth log on) and one
  imaging host (it fits the arcs); then, for each loop rate, a fresh control host configured by
  a TOML file with ``[control] loop_rate_hz = …`` and one paper scan through ``sarcoscan scan``
  (z 105.4 mm, θ 45°→127°, δθ 0.5°, 2.5 N, 25 °/s). Loop timing: the final ScanStatus stats
  (the control host's own ``LoopTimer``: cycles, period p99/max, overruns) and the p50/p99 of
  the per-cycle ``loop_period_ms`` in the record's ``control.jsonl`` (every ControlState of the
  scan's cycles). Quality: the rig's truth log over the sweep window (first to last
  ControlState stamp of phase ``sweep``), rows in contact: true force mean/SD and the p95 of
  the true normal error.
* ``latency``: the production drivers in this process (``HardwareRig``: EPOS4 over socketcand,
  Net F/T RDT, myAHRS+) against a rig of their own, paced at 50 Hz like the loop. Each cycle
  reads the newest measurements, derives F_r as the loop does (``FeedbackModel``), computes an r
  set-point from it (r_hold − K·(F_ref − F_r), bounded to ±0.2 mm) and sends the CSP set-points. A third
  socketcand client records the bus server's timestamp of every frame. Measured per cycle:
  F/T sample age at the read (host UDP receive → read), host read → ``command_csp`` returned,
  and F/T receive → the r drive's RPDO1 as stamped by the bus server (all on one wall clock).
  What the drive does with it (applied at the next SYNC, 10 ms) is ``bench.can``'s subject.

    python -m bench.control [--rates 50,100,200,500] [--theta 45:127] [--cycles 500] [--only rates|latency]
                            [--attempts 2] [--stale-limits FT_S,AHRS_S] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import psutil  # type: ignore[import-untyped]

from bench.common import report, work_folder
from control_host.calibration import gravity_from_section
from control_host.clock import MonotonicClock
from control_host.config import ControlConfig
from control_host.gravity import FeedbackModel
from control_host.hardware import HardwareRig, open_hardware_rig
from control_host.host_config import ControlHostConfig
from control_host.rig_io import pose_with
from sarcoscan.client import Connection, require_hosts, session_for
from sarcoscan.commands.scan import REQUEST_DEFAULTS
from sarcoscan.procs import Child
from shared_schema.endpoints import CanEndpoint, RigEndpoints
from shared_schema.errors import DeviceTimeoutError
from shared_schema.jsonl import read_jsonl
from shared_schema.robot import load_robot
from sim_devices.launch import RigProcess
from sim_devices.truth import read_truth

RATES_HZ = (50.0, 100.0, 200.0, 500.0)
PHANTOM = "ham_gelatin"
SCAN_Z_MM = 105.4
HOSTS_START_S = 90.0          # generous: a loaded machine
SCAN_TIMEOUT_S = 600.0
LOOP_PHASES = ("approach", "sweep", "lift_off", "retracting")   # ControlStates of run_cycles
RPDO1_COB_BASE = 0x200
LATENCY_RATE_HZ = 50.0
LATENCY_WARMUP_CYCLES = 25
SETPOINT_BOUND_MM = 0.2       # keep the r wiggle in air tiny
FRAME_WAIT_S = 0.5            # wait for the bus recorder to hear the last frames
MAX_ATTEMPTS = 2              # per rate: a loaded machine can fail a start or a scan
HOST_POLL_S = 1.0             # between checks that the new control host is still alive


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values), q)) if values else None


def _connection(ep: RigEndpoints) -> Connection:
    return Connection(ep.rig_id, ep.zenoh_listen, None, ep)


# --------------------------------------------------------------------------- loop rates


def _write_control_toml(path: Path, rate_hz: float, stale_s: tuple[float, float] | None) -> Path:
    """A control host config: the loop rate (Hz) and, if given, the F/T and AHRS staleness limits (s)."""
    text = f"[control]\nloop_rate_hz = {rate_hz!r}\n"
    if stale_s is not None:
        text += f"ft_stale_s = {stale_s[0]!r}\nahrs_stale_s = {stale_s[1]!r}\n"
    path.write_text(text, encoding="utf-8")
    return path


def _scan(endpoints: Path, theta: str) -> dict[str, Any]:
    """Run one paper scan through ``sarcoscan scan --json``; returns its summary."""
    proc = subprocess.run([sys.executable, "-m", "sarcoscan", "scan", "--endpoints", str(endpoints),
                           "--z", str(SCAN_Z_MM), "--theta", theta, "--sex", "male", "--subject", "BENCH",
                           "--json"], capture_output=True, text=True, timeout=SCAN_TIMEOUT_S,
                          stdin=subprocess.DEVNULL)
    if proc.returncode not in (0, 1) or not proc.stdout.strip():
        raise RuntimeError(f"sarcoscan scan exited {proc.returncode}: {proc.stderr[-2000:]}")
    summary: dict[str, Any] = json.loads(proc.stdout)
    return summary


def _quality(truth_log: Path, control: list[dict[str, Any]]) -> dict[str, Any]:
    """True force mean/SD (N) and |normal error| p95 (deg) over the sweep window, rows in contact."""
    sweep = [c["stamp_ns"] for c in control if c["phase"] == "sweep"]
    if not sweep:
        return {"force_mean_n": None, "force_sd_n": None, "normal_p95_deg": None, "n_truth": 0, "sweep_s": None}
    t0, t1 = min(sweep) / 1e9, max(sweep) / 1e9
    rows = [r for r in read_truth(truth_log).steps if t0 <= r["t_s"] <= t1 and r["contact"]]
    force = [r["force_n"] for r in rows if r["force_n"] is not None]
    normal = [abs(r["normal_error_deg"]) for r in rows if r["normal_error_deg"] is not None]
    return {"force_mean_n": statistics.fmean(force) if force else None,
            "force_sd_n": statistics.pstdev(force) if len(force) > 1 else None,
            "normal_p95_deg": _pct(normal, 95), "n_truth": len(rows), "sweep_s": t1 - t0}


def _cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` and its threads so far, s."""
    t = psutil.Process(pid).cpu_times()
    return float(t.user + t.system)


def _wait_control_host(child: Child, rig: RigProcess) -> bool:
    """Wait for the new control host's liveliness token; False if it exited first (s: HOSTS_START_S)."""
    conn = _connection(rig.endpoints)
    deadline = time.monotonic() + HOSTS_START_S
    with session_for(conn) as session:
        while time.monotonic() < deadline:
            if not child.alive():
                return False
            try:
                require_hosts(session, conn, ("control", "imaging"), HOST_POLL_S)
                return True
            except DeviceTimeoutError:
                continue
    return False


def run_rate(rig: RigProcess, work: Path, rate_hz: float, theta: str, stale_s: tuple[float, float] | None = None,
             attempts: int = MAX_ATTEMPTS) -> tuple[list[Any], list[str]]:
    """One control host at ``rate_hz`` (Hz), one scan; the row of the rates table and any failed attempts.

    On a loaded machine a host may fail to start (an SDO timeout) or a scan may abort (a lost
    heartbeat): each rate gets up to ``attempts`` tries, and the failures are reported.
    """
    toml = _write_control_toml(work / f"control-{rate_hz:g}hz.toml", rate_hz, stale_s)
    failures: list[str] = []
    summary: dict[str, Any] = {}
    for attempt in range(1, max(1, attempts) + 1):
        child = Child(f"control-{rate_hz:g}hz-{attempt}", ["control-host", "--config", str(toml),
                                                           "--endpoints", str(rig.endpoints_path)], work / "logs")
        try:
            if not _wait_control_host(child, rig):
                failures.append(f"attempt {attempt}: control host did not come up: {child.tail(2)}")
                continue
            load_1min = os.getloadavg()[0]
            cpu0_s, wall0_s = _cpu_s(child.pid), time.monotonic()
            summary = _scan(rig.endpoints_path, theta)
            cpu_pct = 100.0 * (_cpu_s(child.pid) - cpu0_s) / (time.monotonic() - wall0_s)
        finally:
            child.stop()
        if summary.get("status") == "complete":
            break
        failures.append(f"attempt {attempt}: scan {summary.get('status')}: {summary.get('reason')}")
    if not summary:
        return [f"{rate_hz:g}", "no host", *([None] * (len(RATE_COLUMNS) - 2))], failures
    loop = summary.get("loop") or {}
    record = Path(summary["files"]["record"])
    control = read_jsonl(record / "control.jsonl")
    periods = [c["loop_period_ms"] for c in control if c["phase"] in LOOP_PHASES]
    assert rig.truth_log_path is not None
    q = _quality(rig.truth_log_path, control)
    return [f"{rate_hz:g}", summary.get("status"), loop.get("n_cycles"), len(periods), _pct(periods, 50),
            _pct(periods, 99), loop.get("period_p99_ms"), loop.get("period_max_ms"), loop.get("overruns"),
            q["force_mean_n"], q["force_sd_n"], q["normal_p95_deg"], q["n_truth"], q["sweep_s"],
            round(cpu_pct, 1), round(load_1min, 1)], failures


RATE_COLUMNS = ["rate_hz", "status", "cycles", "states_recorded", "period_p50_ms", "period_p99_ms",
                "host_period_p99_ms", "host_period_max_ms", "overruns", "true_force_mean_n", "true_force_sd_n",
                "normal_err_p95_deg", "truth_rows", "sweep_s", "control_cpu_pct", "load_1min"]


def bench_rates(rates: list[float], theta: str, work: Path, stale_s: tuple[float, float] | None = None,
                attempts: int = MAX_ATTEMPTS) -> tuple[list[list[Any]], dict[str, list[str]]]:
    """The rig and the imaging host once, a control host per rate; rows of RATE_COLUMNS, failed attempts."""
    rows: list[list[Any]] = []
    failures: dict[str, list[str]] = {}
    with RigProcess(work / "rig", phantom=PHANTOM) as rig:
        imaging = Child("imaging", ["imaging-host", "--endpoints", str(rig.endpoints_path), "--records",
                                    str(work / "scans"), "--phantom", PHANTOM], work / "logs")
        try:
            for rate in rates:
                print(f"bench.control: scanning at {rate:g} Hz", file=sys.stderr, flush=True)
                row, failed = run_rate(rig, work, rate, theta, stale_s, attempts)
                rows.append(row)
                if failed:
                    failures[f"{rate:g}"] = failed
        finally:
            imaging.stop()
    return rows, failures


# --------------------------------------------------------------------------- F/T → CAN latency


class BusRecorder:
    """A socketcand client of its own that keeps (server timestamp s, CAN id) of every frame it hears."""

    def __init__(self, endpoint: CanEndpoint) -> None:
        self.bus = can.Bus(interface="socketcand", host=endpoint.host, port=endpoint.port,
                           channel=endpoint.channel)
        self.frames: list[tuple[float, int]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bus-recorder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.1)
            if msg is not None:
                with self._lock:
                    self.frames.append((msg.timestamp, msg.arbitration_id))

    def stamps_of(self, can_id: int) -> list[float]:
        """Server timestamps (Unix s) of the frames with ``can_id`` so far, in order."""
        with self._lock:
            return [t for t, i in self.frames if i == can_id]

    def close(self) -> None:
        """Stop recording and close the connection."""
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


def _cycles(hw: HardwareRig, cfg: ControlConfig, n: int) -> list[tuple[float, float, float, float]]:
    """``n`` loop-like cycles at LATENCY_RATE_HZ; per cycle (F/T receive, read start, send return) in Unix s
    and the AHRS sample's age at the read, s."""
    robot = hw.robot
    feedback = FeedbackModel.from_config(cfg, gravity_from_section(None, robot, ""))  # latency only: nominal mass
    clock = MonotonicClock(timer_slack_ns=cfg.timer_slack_ns)
    hw.enter_csp()
    hold = hw.read().joints
    assert hold is not None
    out: list[tuple[float, float, float, float]] = []
    period_s = 1.0 / LATENCY_RATE_HZ
    deadline = clock.now_s()
    for _ in range(n):
        deadline += period_s
        clock.sleep_until(deadline)
        read_epoch_s = time.time()
        meas = hw.read()
        fb = feedback.derive(meas)
        force_ref_n = REQUEST_DEFAULTS.force_ref_n
        force = fb.force_comp_n if fb.force_comp_n is not None else force_ref_n
        corr = max(-SETPOINT_BOUND_MM, min(SETPOINT_BOUND_MM, cfg.force_kp_mm_per_n * (force_ref_n - force)))
        hw.command_csp(pose_with(hold, r_mm=hold.r_mm - corr))
        sent_epoch_s = time.time()
        # ft_age_s is measured from read()'s own monotonic stamp, a few µs after read_epoch_s
        out.append((read_epoch_s - meas.ft_age_s, read_epoch_s, sent_epoch_s, meas.ahrs_age_s))
    return out


def bench_latency(n_cycles: int, work: Path) -> list[list[Any]]:
    """F/T receive → RPDO at the bus; rows of (measurement, n, p50, p99, max, unit)."""
    robot = load_robot()
    with RigProcess(work / "latency-rig", phantom=PHANTOM, truth_log=False) as rig:
        config = ControlHostConfig().with_endpoints(rig.endpoints)
        with open_hardware_rig(config, robot) as hw:
            if hw.netft is not None:
                hw.netft.wait_for_sample(5.0)
            recorder = BusRecorder(rig.endpoints.can)
            try:
                cycles = _cycles(hw, config.control, n_cycles + LATENCY_WARMUP_CYCLES)
                time.sleep(FRAME_WAIT_S)
                r_stamps = recorder.stamps_of(RPDO1_COB_BASE + robot.joint("r").node_id)
            finally:
                recorder.close()
    # one r RPDO per cycle and no other sender of it: the k-th frame after the first read answers cycle k
    frames = [t for t in r_stamps if t >= cycles[0][1]][:len(cycles)]
    age_ms, host_ms, bus_ms, wire_ms, ahrs_ms = [], [], [], [], []
    unmatched = len(cycles) - len(frames)
    for k, (ft_s, read_s, sent_s, ahrs_age_s) in enumerate(cycles):
        if k < LATENCY_WARMUP_CYCLES:
            continue
        age_ms.append((read_s - ft_s) * 1e3)
        ahrs_ms.append(ahrs_age_s * 1e3)
        host_ms.append((sent_s - read_s) * 1e3)
        if k < len(frames) and frames[k] >= read_s:
            bus_ms.append((frames[k] - ft_s) * 1e3)
            wire_ms.append((frames[k] - read_s) * 1e3)
        elif k < len(frames):
            unmatched += 1  # a frame stamped before its cycle read: the pairing is off
    rows: list[list[Any]] = []
    for name, values in (("F/T sample age at the read (UDP receive -> read)", age_ms),
                         ("read -> command_csp returned (host, 4 RPDOs)", host_ms),
                         ("read -> r RPDO1 stamped by the bus server", wire_ms),
                         ("F/T receive -> r RPDO1 stamped by the bus server", bus_ms),
                         ("AHRS sample age at the read (100 Hz stream; supervisor limit 100)", ahrs_ms)):
        rows.append([name, len(values), _pct(values, 50), _pct(values, 99), max(values) if values else None, "ms"])
    rows.append(["cycles without a matching r RPDO", len(age_ms), unmatched, "", "", "count"])
    return rows


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    """Run the control bench; print the tables and write bench/results/control_*.json."""
    parser = argparse.ArgumentParser(prog="python -m bench.control", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rates", default=",".join(f"{r:g}" for r in RATES_HZ), help="loop rates, Hz")
    parser.add_argument("--theta", default="45:127", metavar="A:B", help="θ range of each scan, deg")
    parser.add_argument("--cycles", type=int, default=500, help="latency cycles at 50 Hz")
    parser.add_argument("--only", choices=["rates", "latency"], help="run one part only")
    parser.add_argument("--stale-limits", metavar="FT_S,AHRS_S",
                        help="relax the supervisor's F/T and AHRS staleness limits (s; default 0.06,0.1) "
                             "when a loaded machine trips them")
    parser.add_argument("--attempts", type=int, default=MAX_ATTEMPTS,
                        help="scans per rate until one completes (a loaded machine can abort one)")
    parser.add_argument("--keep", action="store_true", help="keep the work folder (records, logs)")
    args = parser.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",") if r.strip()]
    stale_s: tuple[float, float] | None = None
    if args.stale_limits:
        ft_s, ahrs_s = (float(v) for v in args.stale_limits.split(","))
        stale_s = (ft_s, ahrs_s)
    with work_folder("bench-control-", args.keep) as work:
        if args.only in (None, "rates"):
            rows, failures = bench_rates(rates, args.theta, work, stale_s, args.attempts)
            # a run with relaxed limits is a different experiment: it must not overwrite the production one
            report("control_rates_relaxed" if stale_s else "control_rates", RATE_COLUMNS, rows, extra={
                "phantom": PHANTOM, "z_mm": SCAN_Z_MM, "theta": args.theta,
                "dtheta_deg": REQUEST_DEFAULTS.dtheta_deg, "force_ref_n": REQUEST_DEFAULTS.force_ref_n,
                "theta_speed_deg_s": REQUEST_DEFAULTS.theta_speed_deg_s, "load_avg": list(os.getloadavg()),
                "cpus": os.cpu_count(), "failed_attempts": failures,
                "stale_limits_s": list(stale_s) if stale_s else "production (ft 0.06, ahrs 0.1)",
                "notes": "control_cpu_pct: the control host process over the whole scan call (PPM moves "
                         "included), % of one core; period_p50/p99 from control.jsonl loop_period_ms (cycles of "
                         "approach, settle, sweep, "
                         "lift-off); host_period_* and overruns from the control host's LoopTimer (final "
                         "ScanStatus); true force/normal error from the truth log over the sweep window, "
                         "rows in contact"})
            print()
        if args.only in (None, "latency"):
            rows = bench_latency(args.cycles, work)
            report("control_latency", ["measurement", "n", "p50", "p99", "max", "unit"], rows, extra={
                "loop_rate_hz": LATENCY_RATE_HZ, "load_avg": list(os.getloadavg()), "cpus": os.cpu_count(),
                "notes": "production HardwareRig in the bench process against a rig process; times on the "
                         "wall clock shared by both processes; the bus server stamps a frame when it parses it"})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
