"""``sarcoscan plan`` as a user runs it: a subprocess, its stdout, stderr and exit status."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

TABLE3_ARC = {"center_x_mm": 4.37, "center_y_mm": -25.65, "radius_mm": 58.75, "n_points": 29,
              "first_index": 0, "last_index": 28, "from_deg": 10.0, "to_deg": 170.0}


def run_plan(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sarcoscan", "plan", *args],
                          capture_output=True, text=True, timeout=120, check=False)


def write(tmp_path: Path, doc: Any, name: str = "arcs.json") -> str:
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
    return str(path)


def fit_arcs_doc(*arcs: dict[str, Any]) -> dict[str, Any]:
    return {"method": "paper", "arcs": list(arcs), "total_error_mm": 5.28, "average_error_mm": 0.18}


@pytest.mark.timeout(180)
def test_defaults_json(tmp_path: Path) -> None:
    proc = run_plan(write(tmp_path, fit_arcs_doc(TABLE3_ARC)), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)  # exactly one JSON object on stdout
    assert set(doc) == {"method", "probe_offset_mm", "poses"}
    assert doc["method"] == "exact" and doc["probe_offset_mm"] == 30.0
    poses = doc["poses"]
    assert len(poses) == 165 and poses[0]["theta_deg"] == 45.0 and poses[-1]["theta_deg"] == 127.0
    for p in poses:  # every contact point on the arc
        d = math.hypot(p["x_mm"] - 4.37, p["y_mm"] + 25.65)
        assert abs(d - 58.75) < 0.01
        assert p["arc"] == 0


@pytest.mark.timeout(240)
def test_fit_arcs_json_feeds_plan(tmp_path: Path) -> None:
    """The user's pipeline: fit-arcs --json on the phantom example, its stdout as ARCS.json."""
    points = Path(__file__).resolve().parents[2] / "examples" / "phantom_z105.csv"
    fit = subprocess.run([sys.executable, "-m", "sarcoscan", "fit-arcs", str(points), "--json"],
                         capture_output=True, text=True, timeout=120, check=False)
    assert fit.returncode == 0, fit.stderr
    arcs = json.loads(fit.stdout)["arcs"]
    proc = run_plan(write(tmp_path, fit.stdout), "--method", "paper", "--json")
    assert proc.returncode == 0, proc.stderr
    poses = json.loads(proc.stdout)["poses"]
    assert len(poses) == 165
    a = arcs[0]
    dist = [abs(math.hypot(p["x_mm"] - a["center_x_mm"], p["y_mm"] - a["center_y_mm"]) - a["radius_mm"])
            for p in poses]
    assert max(dist) < 1.5  # the paper's stepping: about 1 mm off at H = 30 (docs/paper-notes.md)


@pytest.mark.timeout(180)
def test_options_and_single_arc_without_end_angles(tmp_path: Path) -> None:
    bare = {k: TABLE3_ARC[k] for k in ("center_x_mm", "center_y_mm", "radius_mm")}
    proc = run_plan(write(tmp_path, fit_arcs_doc(bare)), "--theta", "60:70", "--dtheta", "2.5",
                    "--method", "paper", "--probe-offset", "20", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["method"] == "paper" and doc["probe_offset_mm"] == 20.0
    assert [p["theta_deg"] for p in doc["poses"]] == [60.0, 62.5, 65.0, 67.5, 70.0]


@pytest.mark.timeout(180)
def test_table_without_json(tmp_path: Path) -> None:
    proc = run_plan(write(tmp_path, fit_arcs_doc(TABLE3_ARC)), "--theta", "90:91")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "theta_deg" in lines[1] and len(lines) == 2 + 3
    assert lines[2].split()[0] == "90.00"


@pytest.mark.timeout(180)
def test_unreachable_range_names_the_limit(tmp_path: Path) -> None:
    # centre 36 mm to the right: ψ passes +30° before θ = 90°
    off = dict(TABLE3_ARC, center_x_mm=36.0, center_y_mm=0.0, radius_mm=40.0)
    proc = run_plan(write(tmp_path, fit_arcs_doc(off)), "--theta", "60:120", "--json")
    assert proc.returncode == 2 and proc.stdout == ""
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "psi limit 30" in err[0] and "θ = " in err[0]


MALFORMED = [
    ("{not json", "not valid JSON"),
    ([1, 2], "arcs"),
    ({"arcs": []}, "arcs"),
    ({"arcs": [{"center_x_mm": 1.0, "center_y_mm": 2.0}]}, "radius_mm"),
    ({"arcs": [dict(TABLE3_ARC, radius_mm=-5.0)]}, "radius"),
    ({"arcs": [dict(TABLE3_ARC, center_x_mm="x")]}, "center_x_mm"),
    ({"arcs": [TABLE3_ARC, {k: v for k, v in TABLE3_ARC.items() if k != "to_deg"}]}, "to_deg"),
]
BAD_ARGS = [
    ["--theta", "45"], ["--theta", "a:b"], ["--theta", "45:nan"], ["--theta", "1:2:3"],
    ["--dtheta", "0"], ["--dtheta", "-0.5"], ["--dtheta", "5.5"], ["--dtheta", "nan"],
    ["--probe-offset", "-1"], ["--method", "magic"],
]


@pytest.mark.timeout(180)
def test_malformed_file_as_a_process(tmp_path: Path) -> None:
    proc = run_plan(write(tmp_path, "{not json"))
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1 and "not valid JSON" in proc.stderr


# The remaining cases go through the same entry point in-process (a subprocess each would cost
# seconds on a loaded machine): exit status, stdout and stderr as the console script gives them.


def main_in_process(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    from sarcoscan.cli import main
    try:
        code = main(["plan", *args])
    except SystemExit as exc:  # argparse usage errors exit from inside the parser
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(("doc", "needle"), MALFORMED)
def test_malformed_arcs_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], doc: Any, needle: str) -> None:
    code, out, err = main_in_process(capsys, write(tmp_path, doc))
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err


@pytest.mark.parametrize("args", BAD_ARGS)
def test_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str]) -> None:
    code, out, err = main_in_process(capsys, write(tmp_path, fit_arcs_doc(TABLE3_ARC)), *args)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = main_in_process(capsys, str(tmp_path / "nope.json"))
    assert code == 2 and out == "" and "cannot read" in err


def test_theta_beyond_the_joint_names_the_limit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = main_in_process(capsys, write(tmp_path, fit_arcs_doc(TABLE3_ARC)), "--theta", "10:90")
    assert code == 2 and out == "" and "theta limit 20" in err and len(err.strip().splitlines()) == 1
