"""Bench: the Net F/T and myAHRS+ emulators on loopback — rate, inter-arrival, latency, CPU.

Each emulator runs alone in a child process (so its CPU time is its own, read from
``/proc/<pid>/stat``); this process is the client on the raw wire protocol. The world is a
ramp: Fz and the frame tilt rise linearly with the Unix time, so each record's value tells
when it was sampled, and latency = host receive time − that time (resolution: one force step
1/320 N at 10 N/s ≈ 0.3 ms plus noise of the same size; 0.01° at 100°/s = 0.1 ms for the AHRS).

Run: ``python -m bench.sensors [--seconds S] [--rates 1000,7000]``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import multiprocessing as mp
import os
import socket
import statistics
import time
from collections.abc import Sequence
from multiprocessing.connection import Connection
from typing import Any

import serial

from bench.common import report
from shared_schema.devices import myahrs
from shared_schema.devices.netft import RDT_RECORD, RdtCommand, pack_request
from shared_schema.robot import load_robot
from sim_devices.world.interfaces import BeamProfile, WorldSnapshot

FORCE_SLOPE_N_S = 10.0
FORCE_SPAN_N = 20.0          # Fz sweeps −10 … +10 N (inside the Nano17's ±12 N)
TILT_SLOPE_DEG_S = 100.0
TILT_SPAN_DEG = 300.0        # tilt sweeps −150 … +150°


def _ramp(t_s: float, slope: float, span: float) -> float:
    return (t_s * slope) % span - span / 2.0


def _sample_time(value: float, recv_s: float, slope: float, span: float) -> float:
    """The Unix time (s) at which the ramp had ``value``, latest not after ``recv_s`` + one period."""
    period = span / slope
    phase = (value + span / 2.0) / slope
    k = math.floor((recv_s - phase) / period)
    t = k * period + phase
    if recv_s - t > period / 2:   # value near the wrap: pick the nearer cycle
        t += period
    return t


class RampWorld:
    """A WorldView whose Fz and frame tilt are ramps of the Unix time (picklable for a child)."""

    def snapshot(self) -> WorldSnapshot:
        t = time.time()
        return WorldSnapshot(
            t_s=t, z_mm=0.0, theta_deg=90.0, r_mm=60.0, psi_deg=0.0, psi_motor_deg=0.0, contact=False,
            force_n=0.0, indentation_mm=None, contact_x_mm=None, contact_y_mm=None, normal_error_deg=None,
            muscle_thickness_mm=None, probe_x_mm=0.0, probe_y_mm=0.0, probe_axis_deg=90.0,
            sensor_force_n=(0.0, 0.0, _ramp(t, FORCE_SLOPE_N_S, FORCE_SPAN_N)), sensor_torque_nm=(0.0, 0.0, 0.0),
            frame_tilt_deg=_ramp(t, TILT_SLOPE_DEG_S, TILT_SPAN_DEG), faults=())

    def beam_profiles(self, n_lines: int, aperture_mm: float, depth_mm: float) -> tuple[BeamProfile, ...]:
        return ()


def _child(kind: str, rate_hz: float, conn: Connection) -> None:
    """Run one emulator until the parent says stop; sends its endpoint first."""
    robot = load_robot()
    emu: Any
    if kind == "netft":
        from sim_devices.emulators.netft import NetFtEmulator
        emu = NetFtEmulator(RampWorld(), robot, rate_hz=rate_hz)
        emu.start()
        conn.send(emu.endpoint().rdt_port)
    else:
        from sim_devices.emulators.myahrs import AhrsEmulator
        emu = AhrsEmulator(RampWorld(), robot)
        emu.start()
        conn.send(emu.port)
    conn.recv()
    emu.stop()


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _pct(values: Sequence[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _bench_netft(port: int, seconds: float, cpf: float) -> dict[str, float]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(1.0)
    sock.sendto(pack_request(RdtCommand.START_REALTIME), ("127.0.0.1", port))
    arrivals: list[int] = []
    latencies: list[float] = []
    seqs: list[int] = []
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            data = sock.recv(2048)
            mono, epoch = time.monotonic_ns(), time.time()
            rdt_seq, _ft, _st, _fx, _fy, fz, _tx, _ty, _tz = RDT_RECORD.unpack(data)
            arrivals.append(mono)
            seqs.append(rdt_seq)
            t_sample = _sample_time(fz / cpf, epoch, FORCE_SLOPE_N_S, FORCE_SPAN_N)
            latencies.append((epoch - t_sample) * 1e3)
    finally:
        sock.sendto(pack_request(RdtCommand.STOP), ("127.0.0.1", port))
        sock.close()
    return _summary(arrivals, latencies, lost=sum(b - a - 1 for a, b in itertools.pairwise(seqs)))


def _bench_ahrs(port: str, seconds: float) -> dict[str, float]:
    ser = serial.Serial(port, 115200, timeout=1.0)
    try:
        ser.reset_input_buffer()
        for cmd, arg in (("mode", "AC"), ("asc_out", "RPY"), ("divider", "1")):
            ser.write(myahrs.request(cmd, arg))
        time.sleep(0.2)
        ser.reset_input_buffer()
        arrivals: list[int] = []
        latencies: list[float] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            line = ser.readline()
            mono, epoch = time.monotonic_ns(), time.time()
            fields = myahrs.split_frame(line.rstrip(b"\r\n"))
            if not fields or fields[0] != "$RPY":
                continue
            arrivals.append(mono)
            t_sample = _sample_time(float(fields[2]), epoch, TILT_SLOPE_DEG_S, TILT_SPAN_DEG)
            latencies.append((epoch - t_sample) * 1e3)
    finally:
        ser.close()
    return _summary(arrivals, latencies, lost=0)


def _summary(arrivals: list[int], latencies: list[float], lost: int) -> dict[str, float]:
    gaps_ms = [(b - a) / 1e6 for a, b in itertools.pairwise(arrivals)]
    span_s = (arrivals[-1] - arrivals[0]) / 1e9 if len(arrivals) > 1 else float("nan")
    return {
        "n": len(arrivals),
        "rate_hz": (len(arrivals) - 1) / span_s if span_s else float("nan"),
        "lost": lost,
        "gap_p50_ms": _pct(gaps_ms, 0.50),
        "gap_p99_ms": _pct(gaps_ms, 0.99),
        "gap_max_ms": max(gaps_ms) if gaps_ms else float("nan"),
        "latency_p50_ms": statistics.median(latencies) if latencies else float("nan"),
        "latency_p99_ms": _pct(latencies, 0.99),
    }


def _run(kind: str, rate_hz: float, seconds: float) -> dict[str, float]:
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_child, args=(kind, rate_hz, child), daemon=True)
    proc.start()
    try:
        endpoint = parent.recv()
        assert proc.pid is not None
        time.sleep(0.2)
        cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
        if kind == "netft":
            result = _bench_netft(int(endpoint), seconds, load_robot().netft.counts_per_force)
        else:
            result = _bench_ahrs(str(endpoint), seconds)
        result["cpu_pct"] = 100.0 * (_cpu_s(proc.pid) - cpu0) / (time.monotonic() - t0)
        parent.send("stop")
        proc.join(timeout=10.0)
    finally:
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5.0)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Run the sensor bench and write ``bench/results/sensors.json``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="measurement window per row (s)")
    parser.add_argument("--rates", default="1000", help="RDT rates to try, Hz, comma-separated")
    args = parser.parse_args(argv)
    columns = ["device", "set_hz", "rate_hz", "n", "lost", "gap_p50_ms", "gap_p99_ms", "gap_max_ms",
               "latency_p50_ms", "latency_p99_ms", "emulator_cpu_pct"]
    rows: list[list[Any]] = []
    for rate in (float(r) for r in args.rates.split(",")):
        r = _run("netft", rate, args.seconds)
        rows.append(["netft-rdt", rate, r["rate_hz"], r["n"], r["lost"], r["gap_p50_ms"], r["gap_p99_ms"],
                     r["gap_max_ms"], r["latency_p50_ms"], r["latency_p99_ms"], r["cpu_pct"]])
    a = _run("ahrs", 100.0, args.seconds)
    rows.append(["myahrs-rpy", 100.0, a["rate_hz"], a["n"], a["lost"], a["gap_p50_ms"], a["gap_p99_ms"],
                 a["gap_max_ms"], a["latency_p50_ms"], a["latency_p99_ms"], a["cpu_pct"]])
    report("sensors", columns, rows, extra={
        "seconds": args.seconds,
        "load_avg_1min": os.getloadavg()[0],
        "notes": "latency = host receive time minus the ramp time encoded in the value; resolution about "
                 "0.3 ms (F/T) and 0.1 ms (AHRS). lost = rdt_sequence gaps. CPU = the emulator's child process.",
    })
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
