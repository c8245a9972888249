"""The probe's steady clock (imaging_host/probe/frame_clock.py) on drawn frame streams.

Each stream: frames acquired on a 30 frames/s clock, each acquisition up to 4 ms before its slot (the
simulated world's last step; ``--quantised``, the default), a share of them lost at random, and each
stamped 40 ms ± σ later (gaussian). Per σ and loss share, over ``--seeds`` streams of ``--frames``:
the probe's stamps and the steady stamps against the true acquisition plus the mean latency (RMS, p99
of |error|, ms; the steady ones over the frames the clock fitted), the share fitted, the share numbered
a period off (|error| > 12 ms), and the frames counted missed against those lost.

Usage: ``python -m bench.frame_clock [--frames N] [--seeds N] [--no-quantised]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from bench.common import report
from imaging_host.probe.frame_clock import FrameClock

PERIOD_S = 1 / 30
LATENCY_S = 0.040
QUANTUM_S = 0.004
SIGMAS_S = (0.001, 0.003, 0.005, 0.007, 0.010)
LOSSES = (0.0, 0.1, 0.3)


def one_stream(n: int, sigma_s: float, loss: float, seed: int, quantised: bool) -> dict[str, float]:
    """Draw one stream and run it through a FrameClock; its figures (ms, shares)."""
    rng = np.random.default_rng(seed)
    k = np.flatnonzero(rng.random(n) >= loss)
    acquired_s = 1.7e9 + k * PERIOD_S - (rng.uniform(0.0, QUANTUM_S, len(k)) if quantised else 0.0)
    stamps_ns = np.round((acquired_s + LATENCY_S + rng.normal(0.0, sigma_s, len(k))) * 1e9).astype(np.int64)
    clock = FrameClock(PERIOD_S)
    out = [clock.add(int(s)) for s in stamps_ns]
    # against the acquisition plus the mean latency: what a perfect stamp would be. The steady stamps'
    # line runs through the slots, so they are off by the 0–4 ms the world's step lies before its slot.
    raw_ms = (stamps_ns / 1e9 - acquired_s - LATENCY_S) * 1e3
    steady_ms = (np.array([c.steady_ns for c in out]) / 1e9 - acquired_s - LATENCY_S) * 1e3
    steady_ms -= np.median(steady_ms)    # its constant part is the temporal calibration's to measure
    fitted = np.array([c.fitted for c in out])
    s = steady_ms[fitted] if fitted.any() else steady_ms
    return {"raw_rms_ms": float(np.sqrt(np.mean(raw_ms ** 2))), "raw_p99_ms": float(np.percentile(np.abs(raw_ms), 99)),
            "steady_rms_ms": float(np.sqrt(np.mean(s ** 2))), "steady_p99_ms": float(np.percentile(np.abs(s), 99)),
            "fitted": float(fitted.mean()), "misnumbered": float(np.mean(np.abs(s) > 12.0)),
            "missed_counted": float(sum(c.missed for c in out[1:])), "lost": float(n - len(k))}


def main(argv: list[str] | None = None) -> int:
    """Run the bench; print the table and write bench/results/frame_clock.json."""
    ap = argparse.ArgumentParser(prog="python -m bench.frame_clock", description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--no-quantised", dest="quantised", action="store_false",
                    help="acquisitions exactly on their slots (a hardware clock)")
    args = ap.parse_args(argv)
    rows, results = [], []
    for sigma_s in SIGMAS_S:
        for loss in LOSSES:
            runs = [one_stream(args.frames, sigma_s, loss, seed, args.quantised) for seed in range(args.seeds)]
            mean = {key: float(np.mean([r[key] for r in runs])) for key in runs[0]}
            worst_p99 = max(r["steady_p99_ms"] for r in runs)
            results.append({"sigma_ms": sigma_s * 1e3, "loss": loss, "runs": runs})
            rows.append([sigma_s * 1e3, loss, round(mean["raw_rms_ms"], 2), round(mean["raw_p99_ms"], 2),
                         round(mean["steady_rms_ms"], 2), round(worst_p99, 2), round(mean["fitted"], 3),
                         round(mean["misnumbered"] * 100, 2), int(mean["missed_counted"]), int(mean["lost"])])
    report("frame_clock", ["σ ms", "lost", "probe RMS ms", "probe p99 ms", "steady RMS ms", "steady p99 ms (worst)",
                           "fitted", "misnumbered %", "missed counted", "lost (mean)"], rows,
           {"frames": args.frames, "seeds": args.seeds, "quantised": args.quantised, "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
