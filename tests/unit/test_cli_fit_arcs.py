"""``sarcoscan fit-arcs``: the JSON contract, the table, and exit status 2 with one line for bad input.

The contract cases run the real console entry point in a subprocess; the many bad-input cases
run ``sarcoscan.cli.main`` in-process (the same code path after process start) to keep the suite
fast on a shared machine, and a subprocess sample checks that they hold across the process boundary.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sarcoscan import cli

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
PHANTOM = EXAMPLES / "phantom_z105.csv"
PIGDOLL = EXAMPLES / "pigdoll_z100.csv"
ARC_KEYS = {"center_x_mm", "center_y_mm", "radius_mm", "n_points", "first_index", "last_index",
            "from_deg", "to_deg"}


def sarcoscan(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sarcoscan", *map(str, args)], capture_output=True,
                          text=True, timeout=120, check=False)


@pytest.mark.timeout(180)
def test_json_output_of_the_phantom_example() -> None:
    proc = sarcoscan("fit-arcs", PHANTOM, "--json")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("\n") == 1  # exactly one JSON object on stdout
    doc = json.loads(proc.stdout)
    assert set(doc) == {"method", "joined", "arcs", "total_error_mm", "average_error_mm"}
    assert doc["method"] == "fast"
    [arc] = doc["arcs"]
    assert set(arc) == ARC_KEYS
    assert (arc["n_points"], arc["first_index"], arc["last_index"]) == (29, 0, 28)
    assert arc["radius_mm"] == pytest.approx(58.75, abs=1.0)
    assert (arc["center_x_mm"], arc["center_y_mm"]) == pytest.approx((4.37, -25.65), abs=1.0)
    assert doc["average_error_mm"] == pytest.approx(doc["total_error_mm"] / 29**0.5)
    assert arc["from_deg"] > 90.0 > arc["to_deg"]  # rows run left to right over the top


@pytest.mark.timeout(180)
def test_labels_are_used_by_default_and_paper_agrees_with_fast() -> None:
    fast = json.loads(sarcoscan("fit-arcs", PIGDOLL, "--json").stdout)
    assert [(a["first_index"], a["last_index"]) for a in fast["arcs"]] == [(0, 15), (16, 31)]
    fast = json.loads(sarcoscan("fit-arcs", PHANTOM, "--json").stdout)
    paper = sarcoscan("fit-arcs", PHANTOM, "--json", "--method", "paper")
    assert paper.returncode == 0, paper.stderr
    doc = json.loads(paper.stdout)
    assert doc["method"] == "paper"
    for a, b in zip(fast["arcs"], doc["arcs"], strict=True):
        for key in ("center_x_mm", "center_y_mm", "radius_mm"):
            assert a[key] == pytest.approx(b[key], abs=1e-3)


@pytest.mark.timeout(180)
def test_table_output() -> None:
    proc = sarcoscan("fit-arcs", PIGDOLL)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("2 arc(s) fitted to 32 points, method fast")
    assert "radius" in lines[1] and "from" in lines[1]
    assert lines[3].split()[0] == "1" and lines[4].split()[0] == "2"
    assert "Eq. 1" in lines[-1] and "Eq. 2" in lines[-1]


@pytest.mark.timeout(180)
@pytest.mark.parametrize("args", [("missing.csv",), (str(PHANTOM), "--arcs", "0")], ids=["missing", "arcs-0"])
def test_bad_input_in_a_real_process_is_one_line_and_exit_2(args: tuple[str, ...], tmp_path: Path) -> None:
    proc = sarcoscan("fit-arcs", *(str(tmp_path / a) if a == "missing.csv" else a for a in args))
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "Traceback" not in proc.stderr


def run_in_process(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    try:
        rc = cli.main(["fit-arcs", *args])
    except SystemExit as exc:  # argparse errors exit through the parser
        rc = int(exc.code or 0)
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize(("arcs", "expected"), [("2", 2), ("auto", 1), ("1", 1)])
def test_arc_count_option_on_an_unlabelled_file(capsys: pytest.CaptureFixture[str], arcs: str,
                                                expected: int) -> None:
    rc, out, err = run_in_process(capsys, str(PHANTOM), "--arcs", arcs, "--json")
    assert rc == 0, err
    assert len(json.loads(out)["arcs"]) == expected


def test_auto_finds_the_two_arcs_of_the_doll_without_labels(capsys: pytest.CaptureFixture[str],
                                                            tmp_path: Path) -> None:
    unlabelled = tmp_path / "pig.csv"
    unlabelled.write_text("x,y\n" + "".join(",".join(line.split(",")[:2]) + "\n"
                                            for line in PIGDOLL.read_text().splitlines()[1:]))
    rc, out, err = run_in_process(capsys, str(unlabelled), "--arcs", "auto", "--json")
    assert rc == 0, err
    assert len(json.loads(out)["arcs"]) == 2


def test_matching_arc_count_with_labels_is_accepted(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run_in_process(capsys, str(PIGDOLL), "--arcs", "2", "--json")
    assert rc == 0, err
    assert len(json.loads(out)["arcs"]) == 2


BAD_FILES = {
    "empty": ("", "empty file"),
    "header-only": ("x,y\n", "no points"),
    "wrong-header": ("a,b\n1,2\n", "header must be"),
    "extra-column": ("x,y,z\n1,2,3\n", "header must be"),
    "non-numeric": ("x,y\n1,2\n3,abc\n5,6\n", "line 3: y is not a number"),
    "nan": ("x,y\n1,2\nnan,4\n5,6\n", "line 3: x is not finite"),
    "inf": ("x,y\n1,2\n3,inf\n5,6\n", "not finite"),
    "short-row": ("x,y\n1,2\n3\n5,6\n", "line 3: expected 2 values"),
    "too-few": ("x,y\n1,2\n3,4\n", "at least 3 points"),
    "collinear": ("x,y\n0,0\n1,1\n2,2\n3,3\n", "collinear"),
    "float-label": ("x,y,arc\n0,0,1\n1,1,1.5\n2,0,1\n", "arc label must be an integer"),
    "split-label": ("x,y,arc\n" + "".join(f"{x},{-x * x / 50},{1 if x < 3 or x > 5 else 2}\n"
                                          for x in range(9)), "contiguous"),
    "tiny-arc": ("x,y,arc\n" + "".join(f"{x},{-x * x / 50},{1 if x < 7 else 2}\n" for x in range(9)),
                 "at least 3 points"),
}


@pytest.mark.parametrize(("content", "match"), list(BAD_FILES.values()), ids=list(BAD_FILES))
def test_bad_file_is_exit_2_and_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                         content: str, match: str) -> None:
    path = tmp_path / "points.csv"
    path.write_text(content)
    rc, out, err = run_in_process(capsys, str(path), "--json")
    assert rc == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and match in err, err


@pytest.mark.parametrize(("args", "match"), [
    (("--arcs", "0"), "at least 1"),
    (("--arcs", "two"), "positive integer or 'auto'"),
    (("--method", "mpfit"), "invalid choice"),
    (("--arcs", "11"), "need at least 33 points"),
], ids=["arcs-0", "arcs-text", "method", "arcs-too-many"])
def test_bad_options_are_exit_2_and_one_line(capsys: pytest.CaptureFixture[str], args: tuple[str, ...],
                                             match: str) -> None:
    rc, out, err = run_in_process(capsys, str(PHANTOM), *args)
    assert rc == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and match in err, err


@pytest.mark.parametrize("arcs", ["3", "auto"])
def test_labels_conflicting_with_arcs_is_exit_2(capsys: pytest.CaptureFixture[str], arcs: str) -> None:
    rc, out, err = run_in_process(capsys, str(PIGDOLL), "--arcs", arcs)
    assert rc == 2
    assert out == ""
    assert "labels define 2 arcs" in err and len(err.strip().splitlines()) == 1
