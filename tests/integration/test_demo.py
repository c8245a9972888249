"""``sarcoscan demo --headless --json`` end to end, from the installed package."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(600)


def _rerun_cli() -> list[str]:
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent))
    assert exe, "the rerun CLI ships with rerun-sdk and must be installed"
    return [exe]


def test_demo_headless(tmp_path: Path) -> None:
    out = tmp_path / "scans"
    env = {**os.environ, "RERUN_TELEMETRY": "0"}
    env.pop("DISPLAY", None)
    proc = subprocess.run([sys.executable, "-m", "sarcoscan", "demo", "--headless", "--json", "--out", str(out)],
                          capture_output=True, text=True, timeout=540, env=env, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr[-4000:]
    s = json.loads(proc.stdout)
    assert s["status"] == "complete", s["reason"]
    pids = [s["hosts"][h]["pid"] for h in ("rig", "imaging", "control")]
    assert len(set(pids)) == 3
    for pid in pids:
        assert not Path(f"/proc/{pid}").exists(), f"process {pid} is still alive"
    assert all(s["hosts"][h]["exit_status"] == 0 for h in ("rig", "imaging", "control")), s["hosts"]
    # the bars of the control and imaging issues (exact figures: bench/system)
    assert abs(s["force"]["mean_n"] - 2.5) <= 0.1 and s["force"]["std_n"] <= 0.2
    assert s["psi_tracking_error_deg"]["mean"] <= 1.0
    assert 23.0 <= s["thickness"]["mean_mm"] <= 29.0     # the phantom's ham: 26 mm uncompressed
    record = Path(s["files"]["record"])
    assert record == out / s["scan_id"]
    assert json.loads((record / "scan.json").read_text())["status"] == "complete"
    report = (record / "report.html").read_text()
    assert report.count("<img src='data:image/png;base64,") >= 3
    rrd = Path(s["files"]["rrd"])
    assert rrd.exists() and rrd.stat().st_size > 10_000
    verify = subprocess.run([*_rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120,
                            env=env)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([*_rerun_cli(), "rrd", "print", str(rrd)], capture_output=True, text=True,
                             timeout=120, env=env)
    assert printed.returncode == 0, printed.stderr
    text = printed.stdout + printed.stderr
    for entity in ("/plots/force/measured", "/plots/psi/ahrs", "/us/bmode", "/plots/thickness"):
        assert entity in text, f"{entity} missing from the recording"
