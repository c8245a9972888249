"""Screening drawn subjects end to end: a rig per subject (``--subject-seed``), both hosts, a thigh scan.

The subjects are every judgement seed in 1000–1079 whose true uncompressed anterior TMT lies 1.5–3 mm
either side of its sex's cut-off (chosen by that rule, not by outcome). For each, by the truth log's
header: the scan's zero-force anterior TMT within 1 mm of ``tmt_uncompressed_mm``, and the verdict the
truth's (below / at or above the cut-off). And the softest and the stiffest thigh of those seeds (by the
same rule): the true force over the sweep within 0.05 N of F_ref, its SD ≤ 0.05 N, and the probe within
1.5° of the normal at p95 (the bench's figures over 20 subjects: docs/control.md). About 30 s a subject:
a marked suite (``make subjects``), not in ``make test``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from imaging_host.screening import load_criteria
from sarcoscan.procs import Child
from shared_schema.messages import ScreeningResult, Sex
from sim_devices.launch import RigProcess
from sim_devices.truth import read_truth, sweep_quality
from sim_devices.world.subject import draw_subject

pytestmark = [pytest.mark.subjects, pytest.mark.timeout(600)]

CRITERION = load_criteria()["hida2018_tmt"]
SEEDS = range(1000, 1080)
NEAR_MM = (1.5, 3.0)


def _softest_and_stiffest() -> list[int]:
    stiffness = {seed: draw_subject(seed).stiffness_n_per_mm for seed in SEEDS}
    return [min(stiffness, key=stiffness.__getitem__), max(stiffness, key=stiffness.__getitem__)]


def _near_the_cutoff() -> list[int]:
    out = []
    for seed in SEEDS:
        subject = draw_subject(seed)
        gap = abs(float(subject.truth()["tmt_uncompressed_mm"]) - CRITERION.cutoff_mm(subject.sex))  # type: ignore[arg-type]
        if NEAR_MM[0] <= gap <= NEAR_MM[1]:
            out.append(seed)
    return out


@pytest.fixture
def subject_rig(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[RigProcess, Path]]:
    rig = RigProcess(tmp_path, rig_id=f"subj{request.param}", speed_scale=5.0,
                     extra_args=("--subject-seed", str(request.param)))
    with rig:
        hosts = [Child("imaging", ["imaging-host", "--endpoints", str(rig.endpoints_path), "--records",
                                   str(tmp_path / "scans")], tmp_path / "logs"),
                 Child("control", ["control-host", "--endpoints", str(rig.endpoints_path)], tmp_path / "logs")]
        try:
            yield rig, tmp_path
        finally:
            for host in hosts:
                host.stop()


@pytest.mark.parametrize("subject_rig", _near_the_cutoff(), indirect=True)
def test_a_subject_near_the_cutoff_gets_the_truths_verdict_and_tmt(subject_rig: tuple[RigProcess, Path]) -> None:
    rig, _ = subject_rig
    assert rig.truth_log_path is not None
    drawn = read_truth(rig.truth_log_path).header["subject"]
    sex = Sex(drawn["sex"])
    proc = subprocess.run([sys.executable, "-m", "sarcoscan", "scan", "--endpoints", str(rig.endpoints_path),
                           "--target", "thigh", "--sex", sex.value, "--json"],
                          capture_output=True, text=True, timeout=500, stdin=subprocess.DEVNULL, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads(proc.stdout)
    assert s["status"] == "complete", s["reason"]
    screening = s["screening"]
    truth_mm = float(drawn["tmt_uncompressed_mm"])
    cutoff = CRITERION.cutoff_mm(sex)
    assert cutoff is not None
    expected = ScreeningResult.BELOW_CUTOFF if truth_mm < cutoff else ScreeningResult.ABOVE_CUTOFF
    assert screening["tmt_0n_mm"] is not None, screening
    assert abs(screening["tmt_0n_mm"] - truth_mm) <= 1.0, (screening["tmt_0n_mm"], truth_mm)
    assert screening["result"] == expected.value, (screening["result"], screening.get("reasons"), truth_mm, cutoff)


@pytest.mark.parametrize("subject_rig", _softest_and_stiffest(), indirect=True)
def test_the_force_and_the_normal_hold_on_the_softest_and_the_stiffest_thigh(
        subject_rig: tuple[RigProcess, Path]) -> None:
    rig, _ = subject_rig
    assert rig.truth_log_path is not None
    drawn = read_truth(rig.truth_log_path).header["subject"]
    proc = subprocess.run([sys.executable, "-m", "sarcoscan", "scan", "--endpoints", str(rig.endpoints_path),
                           "--target", "thigh", "--sex", drawn["sex"], "--no-screening", "--json"],
                          capture_output=True, text=True, timeout=500, stdin=subprocess.DEVNULL, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads(proc.stdout)
    assert s["status"] == "complete", s["reason"]
    quality = sweep_quality(Path(s["files"]["record"]), rig.truth_log_path)
    k = drawn["stiffness_n_per_mm"]
    assert abs(quality["force_mean_n"] - 2.5) <= 0.05, (k, quality)
    assert quality["force_sd_n"] <= 0.05, (k, quality)
    assert quality["normal_p95_deg"] <= 1.5, (k, quality)
