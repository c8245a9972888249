"""What the benches share: a table on stdout and JSON under ``bench/results/``, timing, work folders, messages."""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shared_schema import messages as m

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def report(name: str, columns: Sequence[str], rows: Sequence[Sequence[Any]],
           extra: Mapping[str, Any] | None = None) -> Path:
    """Print ``rows`` as a table and write ``bench/results/<name>.json``; returns the JSON path."""
    widths = [max(len(str(c)), *(len(_fmt(r[i])) for r in rows)) if rows else len(str(c))
              for i, c in enumerate(columns)]
    print(" | ".join(str(c).ljust(w) for c, w in zip(columns, widths, strict=True)))
    print("-+-".join("-" * w for w in widths))
    for r in rows:
        print(" | ".join(_fmt(v).ljust(w) for v, w in zip(r, widths, strict=True)))
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / f"{name}.json"
    doc = {
        "bench": name,
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"python": platform.python_version(), "node": platform.node(), "cpu": platform.processor()},
        "columns": list(columns),
        "rows": [list(r) for r in rows],
        **(extra or {}),
    }
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return path


def seed_list(text: str) -> list[int]:
    """An argparse ``type``: comma-separated integer seeds ("1000,1001"); a bad one is a usage error (exit 2)."""
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must be comma-separated integers, got {text!r}") from None


def rounded(values: Mapping[str, Any], key: str, digits: int) -> Any:
    """``values[key]`` rounded to ``digits`` when it is a float, else as it is (None when absent): a table cell."""
    v = values.get(key)
    return round(v, digits) if isinstance(v, float) else v


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def median_ms(fn: Callable[[], object], repeats: int, *, warm_up: bool = True) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls (ms), after one untimed call if ``warm_up``."""
    if warm_up:
        fn()  # first-call imports and caches are not the steady state
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


@contextlib.contextmanager
def work_folder(prefix: str, keep: bool = False) -> Iterator[Path]:
    """A fresh temporary folder for a run's records and logs; removed afterwards unless ``keep``.

    A kept folder's path goes to stderr, so the table on stdout stays clean.
    """
    work = Path(tempfile.mkdtemp(prefix=prefix))
    try:
        yield work
    finally:
        if keep:
            print(f"work folder kept: {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)


@contextlib.contextmanager
def rig_and_hosts(tmp: Path, rig_id: str, rig_args: Sequence[str], control_config: Path | None = None,
                  hosts_start_s: float = 120.0) -> Iterator[tuple[Any, Any, Any]]:
    """A simulated rig (``sarcoscan rig`` with ``rig_args``, 5× profile speed, truth log) and both hosts as
    processes of ours, records under ``tmp/scans``; yields (rig, Zenoh session, connection) once both hosts'
    tokens are seen. Every process is ended on the way out."""
    from sarcoscan.client import Connection, require_hosts, session_for
    from sarcoscan.procs import Child
    from sim_devices.launch import RigProcess

    rig = RigProcess(tmp, rig_id=rig_id, speed_scale=5.0, extra_args=tuple(rig_args))
    with rig:
        children = [Child("imaging", ["imaging-host", "--endpoints", str(rig.endpoints_path), "--records",
                                      str(tmp / "scans")], tmp / "logs")]
        try:
            control = ["control-host", "--endpoints", str(rig.endpoints_path)]
            children.append(Child("control", control + (["--config", str(control_config)] if control_config else []),
                                  tmp / "logs"))
            ep = rig.endpoints
            conn = Connection(ep.rig_id, ep.zenoh_listen, None, ep)
            with session_for(conn) as session:
                require_hosts(session, conn, ("control", "imaging"), hosts_start_s)
                yield rig, session, conn
        finally:
            for c in reversed(children):
                c.stop()


BENCH_SCAN_ID = "20261212T000000Z-bench0"
"""The scan id of the benches' synthetic messages."""


def bench_state(i: int, rig_id: str) -> m.ControlState:
    """A sweep-phase ControlState of cycle ``i`` (θ creeping 0.01° a cycle), as the control host sends."""
    pose = m.JointPose(z_mm=105.4, theta_deg=45.0 + i * 0.01, r_mm=60.0, psi_deg=0.0)
    return m.ControlState(rig_id=rig_id, sender="bench", scan_id=BENCH_SCAN_ID, cycle=i,
                          phase=m.ScanPhase.SWEEP, commanded=pose, measured=pose, planned=pose, psi_ahrs_deg=0.1,
                          force_raw_n=2.6, force_comp_n=2.5, force_ref_n=2.5, loop_period_ms=20.0, overruns=0,
                          safety=m.SafetyState.OK)


def bench_frame(i: int, image: np.ndarray[Any, np.dtype[np.uint8]], rig_id: str) -> m.UsFrame:
    """UsFrame number ``i`` carrying ``image`` (0.1 mm pixels), as the imaging host sends."""
    pose = m.JointPose(z_mm=105.4, theta_deg=45.0, r_mm=60.0, psi_deg=0.0)
    return m.UsFrame(rig_id=rig_id, sender="bench", scan_id=BENCH_SCAN_ID, frame_seq=i, image=image,
                     axial_spacing_mm=0.1, lateral_spacing_mm=0.1, pose=pose, force_n=2.5)
