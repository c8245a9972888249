"""Imaging bench: depth → surface points → arcs, per 640×480 frame, and the fit error per phantom.

Frames are the simulated rig's own (``sim_devices.emulators.astra``, as it publishes them: each shipped
phantom on its table, axial noise σ_z(z), grazing-angle dropouts), seen by the shipped camera.
Rendering is not timed.

- ``imaging_timing``: wall time per frame (median, p90, max over every frame and repeat) of the
  band selection alone, surface extraction, the ``fast`` 1-arc fit, and extraction + fit
  together (target ≤ 10 ms median), plus a 5-frame extraction (the imaging host's default).
- ``imaging_fit``: over several trials of 5 frames each, the error of the fitted arcs against
  the phantom's true cross-section: centre and radius error for cylinders (1 arc), and for every
  phantom the distance from the fitted arcs (each over its span) to the true surface with 1 and
  ``auto`` arcs, with Eq. 1 / Eq. 2 of the fit.

Run: ``python -m bench.imaging [--frames N] [--repeats K] [--trials T]``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.common import report
from imaging_host.arcfit import ArcFitResult, fit_arcs
from imaging_host.camera.base import CameraModel, DepthImage
from imaging_host.surface import band_points, extract_surface
from shared_schema.robot import Robot, load_robot
from sim_devices.emulators.astra import DepthNoise, render_clean
from sim_devices.world.phantom import Phantom, Shape, load_phantom, shipped_phantoms

FRAMES_PER_FIT = 5
TARGET_MS = 10.0
ELLIPSE_SAMPLES = 40000  # dense sampling of the true cross-section: < 0.01 mm spacing
ARC_SAMPLES = 200


def _frames(robot: Robot, model: CameraModel, phantom: Phantom, n: int, seed: int) -> list[DepthImage]:
    # the rig's camera: the clean render once, fresh noise and dropouts per frame (as the emulator does)
    camera = DepthNoise(robot, render_clean(robot, phantom))
    rng = np.random.default_rng(seed)
    return [DepthImage(camera.frame(rng), model, frame_seq=i) for i in range(n)]


def _stats(times_ms: Sequence[float]) -> tuple[float, float, float]:
    ordered = sorted(times_ms)
    p90 = ordered[min(len(ordered) - 1, math.ceil(0.9 * len(ordered)) - 1)]
    return round(statistics.median(ordered), 3), round(p90, 3), round(ordered[-1], 3)


def bench_timing(robot: Robot, model: CameraModel, n_frames: int, repeats: int) -> dict[str, Any]:
    """Per-frame wall times (ms) for each shipped phantom; prints the table, writes imaging_timing.json."""
    rows: list[list[Any]] = []
    summary: dict[str, Any] = {}
    for name in shipped_phantoms():
        phantom = load_phantom(name)
        frames = _frames(robot, model, phantom, n_frames, seed=1)
        z = phantom.z_center_mm
        extract_surface(frames[:1], z)  # warm the per-camera ray cache: a host pays it once at start
        band_t, extract_t, fit_t, both_t = [], [], [], []
        for _ in range(repeats):
            for frame in frames:
                t0 = time.perf_counter()
                band_points(frame, z, 2.0)
                t1 = time.perf_counter()
                surf = extract_surface([frame], z)
                t2 = time.perf_counter()
                fit_arcs(surf.points_mm(), arcs=1, method="fast")
                t3 = time.perf_counter()
                fit_arcs(extract_surface([frame], z).points_mm(), arcs=1, method="fast")
                t4 = time.perf_counter()
                band_t.append(1e3 * (t1 - t0))
                extract_t.append(1e3 * (t2 - t1))
                fit_t.append(1e3 * (t3 - t2))
                both_t.append(1e3 * (t4 - t3))
        multi_t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            extract_surface(frames[:FRAMES_PER_FIT], z)
            multi_t.append(1e3 * (time.perf_counter() - t0))
        for label, times in (("band selection", band_t), ("extract_surface", extract_t),
                             ("fit_arcs fast, 1 arc", fit_t), ("extract + fit", both_t),
                             (f"extract_surface, {FRAMES_PER_FIT} frames", multi_t)):
            med, p90, worst = _stats(times)
            rows.append([name, label, len(times), med, p90, worst])
        summary[name] = {"extract_plus_fit_median_ms": _stats(both_t)[0],
                         "meets_target": _stats(both_t)[0] <= TARGET_MS}
    report("imaging_timing", ["phantom", "step (per 640x480 frame)", "n", "median_ms", "p90_ms", "max_ms"], rows,
           extra={"target_median_ms": TARGET_MS, "summary": summary})
    return summary


def _distance_to_truth_mm(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64],
                          p: Phantom) -> npt.NDArray[np.float64]:
    t = np.linspace(-math.pi, math.pi, ELLIPSE_SAMPLES)
    ex = p.center_x_mm + p.semi_x_mm * np.cos(t)
    ey = p.center_y_mm + p.semi_y_mm * np.sin(t)
    out = np.empty(x.size)
    for start in range(0, x.size, 64):  # chunks keep the distance matrix small
        sl = slice(start, start + 64)
        out[sl] = np.min(np.hypot(x[sl, None] - ex[None, :], y[sl, None] - ey[None, :]), axis=1)
    return out


def _arcs_vs_truth_mm(result: ArcFitResult, p: Phantom) -> npt.NDArray[np.float64]:
    parts = []
    for arc in result.arcs:
        ang = np.radians(np.linspace(arc.from_deg, arc.to_deg, ARC_SAMPLES))
        parts.append(_distance_to_truth_mm(arc.center_x_mm + arc.radius_mm * np.cos(ang),
                                           arc.center_y_mm + arc.radius_mm * np.sin(ang), p))
    return np.concatenate(parts)


def _worst(values: Sequence[float]) -> float:
    """The value of largest magnitude, with its sign."""
    return max(values, key=abs)


def bench_fit(robot: Robot, model: CameraModel, trials: int) -> None:
    """Fit error against each phantom's truth, over ``trials`` sets of 5 frames; writes imaging_fit.json."""
    rows: list[list[Any]] = []
    for name in shipped_phantoms():
        phantom = load_phantom(name)
        acc: dict[str, list[float]] = {}

        def add(key: str, value: float, acc: dict[str, list[float]] = acc) -> None:
            acc.setdefault(key, []).append(value)

        for trial in range(trials):
            surf = extract_surface(_frames(robot, model, phantom, FRAMES_PER_FIT, seed=100 + trial),
                                   phantom.z_center_mm)
            add("n_points", surf.n_points)
            add("points_max", float(_distance_to_truth_mm(surf.x_mm, surf.y_mm, phantom).max()))
            for arcs in ("1", "auto"):
                result = fit_arcs(surf.points_mm(), arcs=1 if arcs == "1" else "auto")
                dist = _arcs_vs_truth_mm(result, phantom)
                add(f"{arcs}:n_arcs", len(result.arcs))
                add(f"{arcs}:max", float(dist.max()))
                add(f"{arcs}:rms", float(np.sqrt(np.mean(dist ** 2))))
                add(f"{arcs}:eq1", result.total_error_mm)
                add(f"{arcs}:eq2", result.average_error_mm)
                if arcs == "1":
                    arc = result.arcs[0]
                    add("centre", math.hypot(arc.center_x_mm - phantom.center_x_mm,
                                             arc.center_y_mm - phantom.center_y_mm))
                    add("radius", arc.radius_mm - phantom.semi_x_mm)
        cylinder = phantom.shape == Shape.CYLINDER
        for arcs in ("1", "auto"):
            rows.append([
                name, phantom.shape.value, arcs, round(statistics.mean(acc[f"{arcs}:n_arcs"]), 2),
                round(statistics.mean(acc["n_points"]), 1), round(max(acc["points_max"]), 3),
                round(max(acc["centre"]), 3) if cylinder and arcs == "1" else "-",
                round(_worst(acc["radius"]), 3) if cylinder and arcs == "1" else "-",
                round(max(acc[f"{arcs}:max"]), 3), round(statistics.mean(acc[f"{arcs}:rms"]), 3),
                round(statistics.mean(acc[f"{arcs}:eq1"]), 3), round(statistics.mean(acc[f"{arcs}:eq2"]), 4),
            ])
    report("imaging_fit", ["phantom", "shape", "arcs", "n_arcs", "n_points", "points_to_truth_max_mm",
                           "centre_err_max_mm", "radius_err_worst_mm", "arc_to_truth_max_mm",
                           "arc_to_truth_rms_mm", "eq1_total_mm", "eq2_average_mm"], rows,
           extra={"trials": trials, "frames_per_fit": FRAMES_PER_FIT,
                  "note": "errors against each phantom's true cross-section at z_center_mm; "
                          "radius_err_worst = the signed error of largest magnitude"})


def main(argv: Sequence[str] | None = None) -> int:
    """Run both benches; ``--frames`` per phantom for timing, ``--repeats`` over them, ``--trials`` for error."""
    parser = argparse.ArgumentParser(prog="python -m bench.imaging", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10, help="rendered frames per phantom for timing")
    parser.add_argument("--repeats", type=int, default=3, help="passes over those frames")
    parser.add_argument("--trials", type=int, default=5, help="independent 5-frame fits per phantom")
    args = parser.parse_args(argv)
    robot = load_robot()
    model = CameraModel.from_spec(robot.camera)
    bench_timing(robot, model, max(FRAMES_PER_FIT, args.frames), max(1, args.repeats))
    print()
    bench_fit(robot, model, max(1, args.trials))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
