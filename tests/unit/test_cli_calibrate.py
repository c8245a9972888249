"""``sarcoscan calibrate`` and ``control-host --calibration`` misused: exit 2, one line, nothing started."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sarcoscan", *args], capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL, check=False)


def test_an_unknown_routine_is_bad_usage() -> None:
    proc = _run("calibrate", "camera-extrinsics")
    assert proc.returncode == 2 and "invalid choice: 'camera-extrinsics'" in proc.stderr
    assert "'gravity'" in proc.stderr and "'ahrs'" in proc.stderr and "Traceback" not in proc.stderr


def test_a_calibration_file_named_on_the_command_line_must_exist(tmp_path: Path) -> None:
    missing = tmp_path / "calibration-rig0.json"
    proc = _run("control-host", "--calibration", str(missing))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no such file" in lines[0] and str(missing) in lines[0], proc.stderr
    assert not missing.exists()
