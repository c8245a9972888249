"""The fault × phase matrix (docs/safety.md, "Fault matrix"): every rig fault, landed in every phase
class, judged by the rig's truth log.

Each cell arms or injects one fault (``sarcoscan rig-fault``, ``--when`` for the short phases), runs
the motion that phase belongs to through the CLI, and judges what the world did:

* the true force never above ``force_limit_n`` + 0.5 N from the fault on;
* the run ends aborted or refused, with a reason and no traceback — or, where the table says a
  fault is harmless in that phase, complete;
* at the end the probe is released (true force under the contact threshold) or, where the summary
  says the drives were quick-stopped in place, the operator's ``release`` frees it.

It measures, on the world's clock: when the fault reached the world (the truth log lists it), when
the control host first published a safety state other than ``ok`` (detection), and when the rig
was in its safe end state (released, or standing still). ``make test`` runs the cells in
:data:`IN_MAKE_TEST` (with the other safety tests, each phase class and detection path); the full
cross product runs with ``make fault-matrix`` (``-m "fault_matrix or not fault_matrix"``: every
cell) and writes its table to ``$SARCOSCAN_FAULT_MATRIX_JSON`` and beside it as markdown (default:
the test's temporary folder).
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pytest

from control_host.config import ControlConfig
from shared_schema import messages as m
from shared_schema.keys import Keys
from shared_schema.node import subscribe
from tests.conftest import FORCE_MARGIN_N, System

pytestmark = pytest.mark.timeout(300)

FORCE_LIMIT_N = ControlConfig().force_limit_n
RELEASED_N = ControlConfig().force_contact_n
STILL_MM_DEG = 0.05
"""A joint that changes by less than this (mm or deg) over the rest of the window stands still."""
SCAN = ("--z", "105.4", "--theta", "80:100")
"""A short sweep: every phase of a scan, in about 12 s on the shared (5× faster) rig."""
END_WINDOW_S = 1.0
"""The truth log is read this long past the CLI's exit (the end state must hold, not just begin)."""

# Faults (the rig's own, plus the operator's EStop). The joint each drive fault goes to is chosen so
# that every axis is exercised once.
FAULTS = (
    "ft_stall", "ahrs_stall", "igtl_stall", "can_silent:theta", "drive_fault:r", "ahrs_garbage:nan",
    "ahrs_garbage:jump:25", "ft_saturate", "ft_status_error", "ft_bias_step:3", "drive_ignore:theta",
    "drive_preop:z", "tpdo_stall:psi", "can_bus_off", "estop",
)
STIFFEN = "tissue_stiffen:20:0.5"
"""The tissue 20× stiffer within 0.5 s: beyond what the force loop absorbs, so the force limit itself
trips. Also beyond the envelope within which the true force stays under limit + 0.5 N
(docs/safety.md, "Physical limits": measured on the sweep, 12× in 0.5 s peaked at 5.88 N with no
trip, 20× in 0.5 s at 7.8-8.1 N with the trip and the probe released 0.23-0.24 s after it began)."""
STIFFEN_PEAK_N = 12.0
"""For :data:`STIFFEN`, the true force must stay inside the Nano17's rated range (12 N)."""
STIFFEN_RELEASE_S = 1.0
"""… and the probe be released within this long of the stiffening's start."""
PHASES = ("idle", "moving", "contact", "sweep", "indentation", "stiffness", "calibration")
"""idle: injected before the request — the arc fit runs then too: the control host asks for the arcs
while it plans the request, before it accepts the scan and before anything moves, so a fault landed
during the fit is met where an idle one is, at the scan start (the camera has no fault of its own);
moving: the first motion in air; contact: the first touch (the approach); sweep; the screening
indentation; the stiffness routine's push; calibration: the gravity calibration's first move in air
(``sarcoscan calibrate``: six orientations with r retracted)."""
IN_CONTACT_PHASES = ("contact", "sweep", "indentation", "stiffness")

COMPLETES = {
    # (fault, phase): why the run may complete
    ("igtl_stall", "stiffness"): "the stiffness routine uses no ultrasound frame",
    (STIFFEN, "indentation"): "the indentation pushes to F_ref on rising force: stiffer tissue reaches it sooner",
    (STIFFEN, "stiffness"): "the routine measures the stiffness: stiffer tissue is what it reports",
    ("drive_ignore:theta", "indentation"): "θ is never commanded away again: the anterior site and home are both θ 90°",
    ("drive_ignore:theta", "stiffness"): "the routine holds θ at 90° (home) and moves r only",
    ("igtl_stall", "calibration"): "the calibration uses no ultrasound frame",
    ("ft_bias_step:3", "calibration"): "a bias there from the routine's first move is the bias it measures "
                                       "(a step between its orientations is refused: the fit's residual)",
}
"""Cells where the motion is right to finish: the fault does not touch what that motion uses."""

IN_MAKE_TEST = {("ahrs_garbage:nan", "stiffness"), ("ft_stall", "indentation"), ("ahrs_stall", "contact"),
                (STIFFEN, "sweep"), ("ft_stall", "calibration")}
"""The cells ``make test`` runs: the phase classes no other integration test lands a fault in (the
indentation, the stiffness routine) and the force limit itself. The other phase classes and
detection paths are in ``tests/integration/shared_rig/test_safety_system.py`` and
``test_estop_latch.py`` (idle, moving in air, the sweep; stale sensors, drive faults, TPDO age,
imaging and control host lost, the EStop, the probe stream) and, with a simulated plant instead
of the rig, in ``tests/unit/test_garbage_in.py`` (following error, NMT state, RDT status and
saturation, garbage rolls). A cell costs 5-30 s: the whole matrix is ``make fault-matrix``."""


def _cells() -> Iterator[Any]:
    cells = [(f, p) for p in PHASES for f in FAULTS] + [(STIFFEN, p) for p in IN_CONTACT_PHASES]
    for fault, phase in cells:
        marks = () if (fault, phase) in IN_MAKE_TEST else (pytest.mark.fault_matrix,)
        yield pytest.param(fault, phase, marks=marks, id=f"{phase}-{fault}")


@dataclass
class CellResult:
    """One cell as measured (times in s from the fault reaching the world)."""

    fault: str
    phase: str
    exit_code: int
    status: str
    fault_code: str | None
    end_state: str | None
    reason: str
    peak_force_n: float
    in_contact_after_fault: bool
    detection_s: float | None
    safe_end_s: float | None
    end: str   # released | in air | quick-stopped in contact (freed by release) | complete


class PhaseWatch:
    """The control host's phases and safety states as it publishes them (ScanStatus, ControlState)."""

    def __init__(self, system: System) -> None:
        keys = Keys(system.rig.endpoints.rig_id)
        self._cond = threading.Condition()
        self.phases: set[str] = set()
        self.first_unsafe_s: float | None = None
        self._subs = [subscribe(system.session, keys.state, m.ControlState, self._on_state),
                      subscribe(system.session, keys.scan_status, m.ScanStatus, self._on_status)]

    def _on_state(self, state: m.ControlState) -> None:
        with self._cond:
            self.phases.add(str(state.phase))
            if state.safety is not m.SafetyState.OK and self.first_unsafe_s is None:
                self.first_unsafe_s = time.time()
            self._cond.notify_all()

    def _on_status(self, status: m.ScanStatus) -> None:
        with self._cond:
            self.phases.add(str(status.phase))
            self._cond.notify_all()

    def wait_phase(self, phase: str, proc: subprocess.Popen[str], timeout_s: float = 90.0) -> None:
        """Until ``phase`` is seen (AssertionError if the run ends or the time runs out first)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while phase not in self.phases:
                if proc.poll() is not None:
                    raise AssertionError(f"the run ended before {phase} (seen: {sorted(self.phases)})")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {phase} within {timeout_s} s (seen: {sorted(self.phases)})")
                self._cond.wait(min(left, 0.05))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]


def _start(system: System, phase: str) -> subprocess.Popen[str]:
    if phase == "stiffness":
        argv = ["stiffness", "--z", "105.4"]
    elif phase == "calibration":
        argv = ["calibrate", "gravity"]
    elif phase == "indentation":
        argv = ["scan", *SCAN]
    else:
        argv = ["scan", *SCAN, "--no-screening"]
    return subprocess.Popen([sys.executable, "-m", "sarcoscan", *argv, "--endpoints", system.endpoints, "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _touching(rows: list[dict[str, Any]]) -> bool:
    return any(r["force_n"] >= RELEASED_N for r in rows)


def _sweeping(rows: list[dict[str, Any]]) -> bool:
    return any(a["force_n"] >= RELEASED_N and b["force_n"] >= RELEASED_N and abs(b["theta_deg"] - a["theta_deg"]) > 0
               for a, b in itertools.pairwise(rows))


def _wait_for_truth(system: System, proc: subprocess.Popen[str], sweeping: bool, timeout_s: float = 90.0) -> None:
    """Until the truth log shows the probe touching, or sweeping (θ moving in contact): what
    ``--when contact`` / ``--when sweep`` wait for, for the EStop, which is no rig fault."""
    t0 = time.time()
    deadline = time.monotonic() + timeout_s
    seen = _sweeping if sweeping else _touching
    while not seen(system.truth(t0, time.time())):
        assert proc.poll() is None, "the run ended before the probe got there"
        assert time.monotonic() < deadline, f"not there within {timeout_s} s"
        time.sleep(0.02)


def _wait_for_motion(system: System, proc: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """Until the truth log shows a joint moving (what ``--when moving`` waits for), for the EStop."""
    t0 = time.time()
    deadline = time.monotonic() + timeout_s
    joints = ("z_mm", "theta_deg", "r_mm", "psi_deg")

    def moving() -> bool:
        rows = system.truth(t0, time.time())
        return any(abs(b[j] - a[j]) > 0.01 for a, b in itertools.pairwise(rows) for j in joints)

    while not moving():
        assert proc.poll() is None, "the run ended before anything moved"
        assert time.monotonic() < deadline, f"nothing moved within {timeout_s} s"
        time.sleep(0.02)


def _inject(system: System, fault: str, when: str | None = None) -> float:
    if fault == "estop":
        proc = system.cli("estop", "--reason", "fault matrix")
        assert proc.returncode == 0, proc.stderr
        return time.time()
    return system.rig_fault(fault, when)


def _fired_at(system: System, fault: str, t_asked: float, t_end: float) -> float:
    """When the fault reached the world: the first truth row that lists it (the EStop: when it was sent)."""
    if fault == "estop":
        return t_asked
    for row in system.truth(t_asked - 0.05, t_end):
        if fault in row["faults"]:
            return float(row["t_s"])
    raise AssertionError(f"{fault} never reached the world (truth log from {t_asked:.2f} to {t_end:.2f})")


def _safe_end(rows: list[dict[str, Any]], t_fire: float) -> tuple[float | None, bool, bool]:
    """(the time from which the rig stayed safe, whether the probe touched after the fault, whether it
    stayed in contact to the end): released for good if it was in contact, else standing still."""
    after = [r for r in rows if r["t_s"] >= t_fire]
    touched = any(r["force_n"] >= RELEASED_N for r in after)
    in_contact_at_end = bool(after) and after[-1]["force_n"] >= RELEASED_N
    if touched and not in_contact_at_end:
        last_touch = max(i for i, r in enumerate(after) if r["force_n"] >= RELEASED_N)
        return (after[last_touch + 1]["t_s"] if last_touch + 1 < len(after) else None), touched, False
    final = after[-1] if after else None
    if final is None:
        return None, touched, in_contact_at_end
    joints = ("z_mm", "theta_deg", "r_mm", "psi_deg")
    t_still = final["t_s"]
    for r in reversed(after):
        if any(abs(r[j] - final[j]) >= STILL_MM_DEG for j in joints):
            break
        t_still = r["t_s"]
    return t_still, touched, in_contact_at_end


DEADLINES = {
    # fault: (the detection path, its deadline) as docs/safety.md's conditions table states them
    "ft_stall": ("ft_stale", "60 ms + 1 cycle (4 cycles at 50 Hz)"),
    "ahrs_stall": ("ahrs_stale", "100 ms + 1 cycle (6 cycles)"),
    "igtl_stall": ("probe_stale (imaging host) → scan_abort",
                   "3 s (probe_stale_s) after the later of the fault and the first approach, + 0.1 s watch + 1 cycle"),
    "can_silent:theta": ("tpdo_stale (heartbeat_lost at 400 ms)", "250 ms + 1 cycle (14 cycles)"),
    "drive_fault:r": ("drive_fault (EMCY)", "1 cycle after the EMCY"),
    "ahrs_garbage:nan": ("ahrs_stale (garbage)", "the cycle the sample is read (1)"),
    "ahrs_garbage:jump:25": ("ahrs_stale (roll jump)", "the cycle the sample is read (1)"),
    "ft_saturate": ("ft_stale (saturation)", "the cycle the record is read (1)"),
    "ft_status_error": ("ft_stale (RDT status)", "the cycle the record is read (1)"),
    "ft_bias_step:3": ("tare_implausible at the stand-off; in contact: none (reads as more force)", "the tare"),
    "drive_ignore:theta": ("following_error", "250 ms of set-points beyond 4° (≥ 13 cycles)"),
    "drive_preop:z": ("drive_not_operational", "next heartbeat (100 ms) + 1 cycle (6 cycles)"),
    "tpdo_stall:psi": ("tpdo_stale", "250 ms + 1 cycle (14 cycles)"),
    "can_bus_off": ("device_error / tpdo_stale", "250 ms + 1 cycle (14 cycles)"),
    "estop": ("estop", "next cycle (1)"),
    STIFFEN: ("force_limit", "next cycle after F_r > 6 N (1)"),
}


def _table(results: list[CellResult]) -> str:
    """The matrix as the markdown table docs/safety.md holds."""
    lines = ["| phase | fault | detection path (deadline) | detected after | safe end after | end | peak true force "
             "| outcome (exit, status, code) |", "|---|---|---|---|---|---|---|---|"]

    def s(v: float | None) -> str:
        return "—" if v is None else f"{v:.2f} s"

    for r in sorted(results, key=lambda r: (PHASES.index(r.phase), r.fault)):
        path, deadline = DEADLINES.get(r.fault, ("?", "?"))
        lines.append(f"| {r.phase} | `{r.fault}` | {path} ({deadline}) | {s(r.detection_s)} | {s(r.safe_end_s)} "
                     f"| {r.end} | {r.peak_force_n:.2f} N | {r.exit_code}, {r.status}, {r.fault_code or '—'} |")
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def matrix_results(tmp_path_factory: pytest.TempPathFactory) -> Iterator[list[CellResult]]:
    results: list[CellResult] = []
    yield results
    out = Path(os.environ.get("SARCOSCAN_FAULT_MATRIX_JSON")
               or str(tmp_path_factory.mktemp("matrix") / "fault_matrix.json"))
    out.write_text(json.dumps([asdict(r) for r in results], indent=1), encoding="utf-8")
    out.with_suffix(".md").write_text(_table(results), encoding="utf-8")
    print(f"fault matrix: {len(results)} cells in {out} and {out.with_suffix('.md')}")


RECOVER_S = 20.0
"""How long the operator's release + reset is retried after a fault is cleared: after a CAN bus off
the drives' heartbeats took up to about 7 s to be heard again (release refused meanwhile, with the
reason "heartbeat lost"; measured in the first full run of the matrix, 2 of 6 bus-off cells)."""


def _recover(system: System) -> None:
    """Clear every rig fault, then release and reset as an operator would, retried while refused."""
    system.rig_fault("clear")
    deadline = time.monotonic() + RECOVER_S
    while True:
        try:
            system.reset()
            return
        except AssertionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)


@pytest.fixture
def cell_rig(system: System) -> Iterator[System]:
    """The shared system; after each cell no fault armed and the latch reset (the package's
    ``operator_clean_state`` leaves it so before the first)."""
    yield system
    _recover(system)


@pytest.mark.parametrize("fault, phase", list(_cells()))
def test_a_fault_in_a_phase_ends_safe(cell_rig: System, matrix_results: list[CellResult], fault: str,
                                      phase: str) -> None:
    system = cell_rig
    watch = PhaseWatch(system)
    proc: subprocess.Popen[str] | None = None
    try:
        when = {"moving": "moving", "contact": "contact", "sweep": "sweep", "stiffness": "contact",
                "calibration": "moving"}.get(phase)
        if phase == "idle":
            t_asked = _inject(system, fault)
            proc = _start(system, phase)
        elif when is not None and fault != "estop":
            t_asked = _inject(system, fault, when)   # armed: the rig fires it when its world gets there
            proc = _start(system, phase)
        else:
            proc = _start(system, phase)
            if phase in ("contact", "stiffness", "sweep"):
                _wait_for_truth(system, proc, sweeping=phase == "sweep")
            elif phase == "calibration":   # it publishes no phase: its first move, seen in the truth log
                _wait_for_motion(system, proc)
            else:
                watch.wait_phase({"indentation": "indentation", "moving": "positioning"}[phase], proc)
            t_asked = _inject(system, fault)
        out, err = proc.communicate(timeout=240)
        t_end = time.time() + END_WINDOW_S
        time.sleep(END_WINDOW_S)
    finally:
        watch.close()
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "Traceback" not in err, err[-3000:]
    summary: dict[str, Any] = json.loads(out) if out.strip() else {}
    t_fire = _fired_at(system, fault, t_asked, t_end)
    rows = system.truth(t_fire - 0.05, t_end)
    assert rows, "no truth rows after the fault"
    peak = max(r["force_n"] for r in rows)
    t_safe, touched, in_contact_at_end = _safe_end(rows, t_fire)
    done = "measured" if phase == "stiffness" else "stored"   # the stiffness routine's or the calibration's
    status = str(summary.get("status") or (done if summary.get("ok") else "refused or stopped"))
    end_state = summary.get("end_state")
    if proc.returncode == 0:
        end = "complete"
    elif in_contact_at_end:
        end = "quick-stopped in contact (freed by release)"
    else:
        end = "released" if touched else "in air"
    detection = None if watch.first_unsafe_s is None else max(0.0, watch.first_unsafe_s - t_fire)
    result = CellResult(fault=fault, phase=phase, exit_code=proc.returncode, status=status,
                        fault_code=summary.get("fault_code"), end_state=end_state,
                        reason=str(summary.get("reason") or (err.strip().splitlines() or [""])[-1]),
                        peak_force_n=round(peak, 2), in_contact_after_fault=touched,
                        detection_s=None if detection is None else round(detection, 3),
                        safe_end_s=None if t_safe is None else round(max(0.0, t_safe - t_fire), 3), end=end)
    matrix_results.append(result)
    print(json.dumps(asdict(result)))
    if fault == STIFFEN:
        assert peak <= STIFFEN_PEAK_N, f"true force reached {peak:.2f} N: {result}"
        if phase == "sweep":   # held at F_ref, the loop cannot absorb it: the limit itself trips
            assert result.fault_code == "force_limit" and result.end == "released", result
            assert result.safe_end_s is not None and result.safe_end_s <= STIFFEN_RELEASE_S, result
    else:
        assert peak <= FORCE_LIMIT_N + FORCE_MARGIN_N, f"true force reached {peak:.2f} N: {result}"
    if (fault, phase) in COMPLETES:
        assert proc.returncode in (0, 1), result
    else:
        assert proc.returncode == 1, f"the run did not stop on {fault} in {phase}: {result}"
        assert result.reason, result
    if phase == "calibration":
        assert not touched, f"the calibration touched something: {result}"   # r retracted throughout
        if proc.returncode == 0:   # a fit was stored: the next cells' scans take its removal (nominal model)
            system.calibration_file.unlink()
        else:                      # stopped or refused: nothing written (the package's scans run uncalibrated)
            assert not system.calibration_file.exists(), f"a calibration stopped by {fault} was written"
    if in_contact_at_end:
        # only a quick stop in place may leave the probe on the patient; release must free it
        assert end_state is None or "quick-stopped" in str(end_state), result
        _recover(system)   # a bus off or a faulted r drive cannot retract until it is cleared
        last = system.truth(time.time() - 0.5, time.time())
        assert last and all(r["force_n"] < RELEASED_N for r in last), "release did not free the patient"
