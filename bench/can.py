"""CAN bench: the production EPOS4 driver against the drive emulator over socketcand (loopback).

The emulator runs in its own process (as the rig does), so the numbers include two processes,
TCP on loopback and python-can's socketcand interface. Measures: SDO expedited upload round
trip, profile-position move time against the ideal trapezoid, and, with one CSP set-point and its SYNC
a cycle (the control loop's default period), the interval between TPDOs and the CSP tracking error on
a 25 °/s θ ramp.

    python -m bench.can [--samples 500] [--seconds 5]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from typing import Any

import can

from bench.common import report
from control_host.config import ControlConfig
from control_host.drivers.epos4 import Epos4Bus
from shared_schema.devices.cia402 import SYNC_COB_ID, Obj, tpdo_cob_id
from shared_schema.endpoints import CanEndpoint
from shared_schema.robot import JointSpec, Robot, load_robot
from shared_schema.threads import Workers

BENCH_CONSUMER_MS = 500


class Sniffer:
    """A third socketcand client that records (server timestamp, id) of every frame it hears."""

    def __init__(self, endpoint: CanEndpoint) -> None:
        self.bus = can.Bus(interface="socketcand", host=endpoint.host, port=endpoint.port,
                           channel=endpoint.channel)
        self.frames: list[tuple[float, int]] = []
        self._workers = Workers("can-sniffer")
        self._workers.start(self._run, "recv")

    def _run(self) -> None:
        while not self._workers.stopping:
            msg = self.bus.recv(timeout=0.1)
            if msg is not None:
                self.frames.append((msg.timestamp, msg.arbitration_id))

    def close(self) -> None:
        """Stop recording and close the connection."""
        self._workers.stop()
        self.bus.shutdown()

    def sync_to_tpdo_ms(self, node_id: int) -> list[float]:
        """For each TPDO1 of ``node_id``: ms since the SYNC before it (server clock)."""
        latencies = []
        last_sync: float | None = None
        for stamp, can_id in self.frames:
            if can_id == SYNC_COB_ID:
                last_sync = stamp
            elif can_id == tpdo_cob_id(1, node_id) and last_sync is not None:
                latencies.append((stamp - last_sync) * 1e3)
                last_sync = None
        return latencies


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def _ideal_move_s(spec: JointSpec, distance: float) -> float:
    """Trapezoid time for ``distance`` at the joint's max velocity and acceleration (s)."""
    v, a = spec.max_velocity, spec.max_accel
    if distance <= v * v / a:
        return 2.0 * math.sqrt(distance / a)
    return distance / v + v / a


def _start_emulator() -> tuple[subprocess.Popen[str], CanEndpoint]:
    proc = subprocess.Popen([sys.executable, "-m", "sim_devices.emulators.epos4"],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.kill()
        raise SystemExit("the drive emulator did not start")
    data = json.loads(line)
    return proc, CanEndpoint(**data)


def bench(robot: Robot, endpoint: CanEndpoint, samples: int, seconds: float, cycle_s: float) -> list[list[Any]]:
    """Run every measurement with a bus cycle of ``cycle_s`` (s); rows of (measurement, n, p50, p99, max, unit)."""
    rows: list[list[Any]] = []
    bus = Epos4Bus.from_endpoint(robot, endpoint, cycle_s)
    bus.connect()
    try:
        bus.enable_all()
        z = bus.axis("z")
        rtt = []
        for _ in range(samples):
            t0 = time.perf_counter()
            z.node.sdo.upload(Obj.STATUSWORD, 0)
            rtt.append((time.perf_counter() - t0) * 1e3)
        rows.append(["SDO upload round trip", len(rtt), _pct(rtt, 0.5), _pct(rtt, 0.99), max(rtt), "ms"])

        spec = robot.joint("z")
        move_extra = []
        for i in range(6):
            target = 10.0 if i % 2 == 0 else 0.0
            t0 = time.perf_counter()
            z.move_to(target)
            move_extra.append((time.perf_counter() - t0 - _ideal_move_s(spec, 10.0)) * 1e3)
        rows.append([f"PPM 10 mm move: time beyond the ideal {_ideal_move_s(spec, 10.0):.2f} s", len(move_extra),
                     _pct(move_extra, 0.5), _pct(move_extra, 0.99), max(move_extra), "ms"])

        theta = bus.axis("theta")
        sniffer = Sniffer(endpoint)
        arrivals: list[float] = []
        theta.node.tpdo[1].add_callback(lambda _m: arrivals.append(time.perf_counter()))
        theta.enter_csp()
        start = theta.position()
        speed = 25.0
        errors = []
        t0 = time.perf_counter()
        next_s = t0
        while (elapsed := time.perf_counter() - t0) < seconds:
            # a triangle wave of ±(speed·seconds/4) about the start, inside the limits, as the loop sends it
            phase = (elapsed * speed) % 40.0
            sent = bus.set_targets({"theta": start + (phase if phase < 20.0 else 40.0 - phase)})["theta"]
            errors.append(abs(theta.position() - sent))
            next_s += cycle_s
            time.sleep(max(0.0, next_s - time.perf_counter()))
        sniffer.close()
        latency = sniffer.sync_to_tpdo_ms(theta.spec.node_id)
        rows.append(["SYNC -> TPDO1 at the server (drive latency)", len(latency), _pct(latency, 0.5),
                     _pct(latency, 0.99), max(latency), "ms"])
        intervals = [(b - a) * 1e3 for a, b in itertools.pairwise(arrivals)]
        rows.append([f"TPDO interval, a set-point and SYNC every {cycle_s * 1e3:g} ms", len(intervals),
                     _pct(intervals, 0.5), _pct(intervals, 0.99), max(intervals), "ms"])
        rows.append(["CSP tracking error, 25 deg/s ramp", len(errors), _pct(errors, 0.5), _pct(errors, 0.99),
                     max(errors), "deg"])
        rows.append(["CSP tracking error mean", len(errors), statistics.fmean(errors), "", "", "deg"])
    finally:
        bus.shutdown()
    return rows


def main(argv: list[str] | None = None) -> int:
    """Start the emulator, run the bench, print the table and write bench/results/can.json."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=500, help="SDO round trips")
    parser.add_argument("--seconds", type=float, default=5.0, help="CSP run length")
    args = parser.parse_args(argv)
    shipped = load_robot()
    # The shipped 200 ms drive watchdog trips on this shared, loaded machine (scheduling stalls);
    # the bench measures the bus, so it gives the watchdog room.
    robot = replace(shipped, can=replace(shipped.can, heartbeat_consumer_ms=max(
        shipped.can.heartbeat_consumer_ms, BENCH_CONSUMER_MS)))
    cycle_s = ControlConfig().period_s   # the loop's bus cycle
    proc, endpoint = _start_emulator()
    try:
        rows = bench(robot, endpoint, args.samples, args.seconds, cycle_s)
    finally:
        proc.terminate()
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
    report("can", ["measurement", "n", "p50", "p99", "max", "unit"], rows,
           extra={"transport": "socketcand over loopback TCP, emulator in a subprocess",
                  "cycle_ms": cycle_s * 1e3,
                  "heartbeat_consumer_ms": robot.can.heartbeat_consumer_ms})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
