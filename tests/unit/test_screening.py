"""The screening by the cut-off's protocol: the thickness–force fit, the verdict rules and their
reasons, the default mid-thigh slice, the request fields and their CLI flags."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from control_host.config import ControlConfig
from control_host.scan_job import request_problems, resolve_scan
from imaging_host.record import ScanRecordWriter, read_record
from imaging_host.report import render_report
from imaging_host.scan_summary import IndentationFrame, indentation_frame
from imaging_host.screening import (
    MAX_FIT_RMS_MM,
    MIN_FRAMES,
    anterior_tmt,
    linear_fit,
    load_criteria,
    screen_anterior,
    screen_request,
)
from sarcoscan.commands.scan import add_arguments, build_request
from shared_schema import messages as m
from shared_schema.codec import from_json_object, to_json_object
from shared_schema.errors import InputError
from shared_schema.robot import load_robot
from tests.unit.test_record import _frame, _header, _summary

HIDA = load_criteria()["hida2018_tmt"]
F_REF_N = 2.5


def frames(tmt_0n_mm: float, slope_mm_per_n: float, n: int, *, noise_mm: float = 0.0, k_n_per_mm: float = 0.7,
           seed: int = 1000, accepted: bool = True) -> list[IndentationFrame]:
    """``n`` indentation frames from 0.2 N to F_ref on a linear tissue: t = tmt_0n + slope·F, F = k·(r0 − r)."""
    rng = np.random.default_rng(seed)
    forces = np.linspace(0.2, F_REF_N, n)
    r0 = 40.0
    return [IndentationFrame(force_n=float(f), theta_deg=86.0, z_mm=105.4, r_mm=r0 - float(f) / k_n_per_mm,
                             accepted=accepted, thickness_mm=tmt_0n_mm + slope_mm_per_n * float(f)
                             + float(rng.normal(0.0, noise_mm)), in_contact=True, depth_mm=60.0)
            for f in forces]


def test_linear_fit_recovers_a_line_and_its_residual() -> None:
    fit = linear_fit([0.0, 1.0, 2.0, 3.0], [10.0, 9.0, 8.0, 7.0])
    assert fit is not None
    assert fit.intercept == pytest.approx(10.0) and fit.slope == pytest.approx(-1.0) and fit.rms == pytest.approx(0.0)
    alternating = linear_fit([0.0, 1.0, 2.0, 3.0], [1.0, -1.0, 1.0, -1.0])
    assert alternating is not None and alternating.rms == pytest.approx(0.894427, abs=1e-6)
    assert linear_fit([1.0], [2.0]) is None and linear_fit([1.0, 1.0], [2.0, 3.0]) is None


def test_zero_force_tmt_and_the_eq20_cross_check_on_a_linear_tissue() -> None:
    tmt = anterior_tmt(frames(38.0, -0.5, 60, k_n_per_mm=0.676), F_REF_N)
    assert tmt.tmt_0n_mm == pytest.approx(38.0) and tmt.tmt_fref_mm == pytest.approx(38.0 - 0.5 * F_REF_N)
    assert tmt.fit.n_frames == 60 and tmt.fit.rms_mm == pytest.approx(0.0, abs=1e-9)
    assert tmt.fit.force_min_n == pytest.approx(0.2) and tmt.fit.force_max_n == pytest.approx(F_REF_N)
    assert tmt.fit.stiffness_n_per_mm == pytest.approx(0.676)
    assert tmt.fit.tmt_0n_by_indentation_mm == pytest.approx(38.0)
    assert tmt.theta_deg == pytest.approx(86.0) and tmt.imaging_depth_mm == 60.0
    assert tmt.rf_mm is None and tmt.vi_mm is None and tmt.echo_intensity is None   # until the detector says


def test_rejected_and_out_of_contact_frames_are_not_fitted() -> None:
    good = frames(30.0, -0.4, 25)
    rejected = [IndentationFrame(1.0, 86.0, 105.4, 38.0, False, None, True)]
    untouched = [IndentationFrame(0.05, 86.0, 105.4, 41.0, True, 12.0, False)]   # a wild value out of contact
    tmt = anterior_tmt(good + rejected + untouched, F_REF_N)
    assert tmt.fit.n_frames == 25 and tmt.fit.n_frames_rejected == 1 and tmt.tmt_0n_mm == pytest.approx(30.0)


@pytest.mark.parametrize(("tmt_0n_mm", "sex", "result", "cutoff"), [
    (33.0, m.Sex.FEMALE, m.ScreeningResult.BELOW_CUTOFF, 34.0),
    (35.0, m.Sex.FEMALE, m.ScreeningResult.ABOVE_CUTOFF, 34.0),
    (35.0, m.Sex.MALE, m.ScreeningResult.BELOW_CUTOFF, 36.0),
    (37.0, m.Sex.MALE, m.ScreeningResult.ABOVE_CUTOFF, 36.0),
])
def test_a_verdict_on_the_zero_force_tmt_not_on_the_compressed_one(tmt_0n_mm: float, sex: m.Sex,
                                                                     result: m.ScreeningResult, cutoff: float) -> None:
    # compressed by 2 mm at F_ref: the sweep's value would fall on the other side of 35 → 33, 37 → 35
    sc = screen_anterior(frames(tmt_0n_mm, -0.8, MIN_FRAMES), sex, HIDA, force_ref_n=F_REF_N)
    assert sc.result is result and sc.cutoff_mm == cutoff and sc.reasons == ()
    assert sc.tmt_0n_mm == pytest.approx(tmt_0n_mm) and sc.tmt_fref_mm == pytest.approx(tmt_0n_mm - 2.0)
    assert f"{tmt_0n_mm:.1f} mm" in sc.text and sc.citation == HIDA.citation


def test_unknown_sex_is_indeterminate_but_the_value_is_reported() -> None:
    sc = screen_anterior(frames(30.0, -0.5, 40), m.Sex.UNKNOWN, HIDA, force_ref_n=F_REF_N)
    assert sc.result is m.ScreeningResult.INDETERMINATE and sc.reasons == ("sex_unknown",) and sc.cutoff_mm is None
    assert "sex" in sc.text and sc.tmt_0n_mm == pytest.approx(30.0)


def test_fewer_than_twenty_accepted_frames_is_indeterminate() -> None:
    few = frames(30.0, -0.5, MIN_FRAMES - 1) + frames(30.0, -0.5, 10, accepted=False)
    sc = screen_anterior(few, m.Sex.MALE, HIDA, force_ref_n=F_REF_N)
    assert sc.result is m.ScreeningResult.INDETERMINATE and sc.reasons == ("too_few_frames",)
    assert f"fewer than {MIN_FRAMES}" in sc.text and f"({MIN_FRAMES - 1})" in sc.text
    assert sc.fit is not None and sc.fit.n_frames == MIN_FRAMES - 1 and sc.fit.n_frames_rejected == 10


def test_a_fit_residual_above_the_bound_is_indeterminate() -> None:
    noisy = frames(30.0, -0.5, 100, noise_mm=0.5, seed=1001)
    sc = screen_anterior(noisy, m.Sex.FEMALE, HIDA, force_ref_n=F_REF_N)
    assert sc.fit is not None and sc.fit.rms_mm is not None and sc.fit.rms_mm > MAX_FIT_RMS_MM
    assert sc.result is m.ScreeningResult.INDETERMINATE and sc.reasons == ("fit_residual",)
    quiet = frames(30.0, -0.5, 100, noise_mm=0.1, seed=1002)
    assert screen_anterior(quiet, m.Sex.FEMALE, HIDA, force_ref_n=F_REF_N).result is m.ScreeningResult.BELOW_CUTOFF


def _jumped(fs: list[IndentationFrame], every: int, to_mm: float) -> list[IndentationFrame]:
    """``fs`` with every ``every``-th frame's thickness replaced by ``to_mm`` (a boundary that jumped)."""
    return [f if i % every else dataclasses.replace(f, thickness_mm=to_mm) for i, f in enumerate(fs)]


def test_a_few_jumped_frames_are_left_out_and_counted_many_withhold_the_verdict() -> None:
    # 2 of 122 frames ~3 mm thin (as seen on the shared test rig): left out, the value is the line's
    stray = _jumped(frames(25.3, -0.47, 122, noise_mm=0.05, seed=1003), 61, 21.7)
    sc = screen_anterior(stray, m.Sex.FEMALE, HIDA, force_ref_n=F_REF_N)
    assert sc.reasons == () and sc.result is m.ScreeningResult.BELOW_CUTOFF
    assert sc.fit is not None and sc.fit.n_frames_outliers == 2 and sc.fit.n_frames == 120
    assert sc.tmt_0n_mm == pytest.approx(25.3, abs=0.05) and sc.fit.rms_mm is not None and sc.fit.rms_mm < 0.1
    # a septum taken for the fascia on a fifth of the frames: no verdict, however many frames agree
    fifth = screen_anterior(_jumped(frames(30.0, -0.5, 100), 5, 16.0), m.Sex.FEMALE, HIDA, force_ref_n=F_REF_N)
    assert fifth.result is m.ScreeningResult.INDETERMINATE and fifth.reasons == ("outliers",)
    assert fifth.fit is not None and fifth.fit.n_frames_outliers == 20
    assert "20 of 100 frames lie 1 mm or more off the thickness–force line" in fifth.text
    # the bound: 0.9 mm off is fitted, 1.1 mm off is left out
    for off_mm, outliers in ((0.9, 0), (1.1, 1)):
        fs = frames(30.0, -0.5, 100)
        fs[50] = dataclasses.replace(fs[50], thickness_mm=(fs[50].thickness_mm or 0.0) + off_mm)
        fit = anterior_tmt(fs, F_REF_N).fit
        assert fit.n_frames_outliers == outliers and fit.n_frames == 100 - outliers


def test_a_record_written_before_outliers_were_counted_reads_with_none() -> None:
    old = {"n_frames": 30, "n_frames_rejected": 1, "slope_mm_per_n": -0.5, "rms_mm": 0.02, "force_min_n": 0.2,
           "force_max_n": 2.5}
    assert from_json_object(m.TmtForceFit, old).n_frames_outliers == 0


def test_no_indentation_and_every_reason_at_once() -> None:
    sc = screen_anterior([], m.Sex.UNKNOWN, HIDA, force_ref_n=F_REF_N)
    assert sc.reasons == ("sex_unknown", "no_indentation") and sc.tmt_0n_mm is None
    assert sc.result is m.ScreeningResult.INDETERMINATE


def test_the_screening_carries_site_protocol_and_versions_and_survives_json() -> None:
    req = m.ScanRequest(rig_id="r", sender="t", z_mm=(90.0, 100.0, 110.0, 120.0), sex=m.Sex.FEMALE,
                        target=m.Target.PHANTOM, leg=m.Leg.LEFT)
    sc = screen_request(frames(26.0, -0.5, 30), req, HIDA)
    assert sc.site == m.ScreeningSite(leg=m.Leg.LEFT, z_mm=100.0, theta_deg=pytest.approx(86.0), imaging_depth_mm=60.0)
    assert sc.target is m.Target.PHANTOM and sc.calibration is None and sc.software_version
    assert sc.protocol_differences[0].startswith("posture: supine") and "sitting" in sc.protocol_differences[0]
    assert any("phantom" in d for d in sc.protocol_differences)
    obj = to_json_object(sc)
    assert "rf_mm" not in obj                # an unset optional field is left out …
    assert obj["calibration"] is None        # … but "uncalibrated" is said (SAY_NULL)
    assert from_json_object(m.Screening, obj) == sc
    # a schema-1 screening line (no indentation fields) still reads
    old = {"criterion": "hida2018_tmt", "cutoff_mm": None, "result": "indeterminate", "text": "…", "citation": "…"}
    assert from_json_object(m.Screening, old).tmt_0n_mm is None


def test_only_indentation_frames_count_and_contact_is_the_control_threshold() -> None:
    pose = m.JointPose(z_mm=105.4, theta_deg=86.0, r_mm=30.0, psi_deg=4.0)
    assert indentation_frame(m.ScanPhase.SWEEP, 1.0, pose, True, 25.0, 0.2) is None
    f = indentation_frame(m.ScanPhase.INDENTATION, 0.2, pose, True, 25.0, 0.2, 60.0)
    assert f is not None and not f.in_contact and f.r_mm == 30.0 and f.depth_mm == 60.0
    g = indentation_frame(m.ScanPhase.INDENTATION, 0.21, pose, True, 25.0, 0.2)
    assert g is not None and g.in_contact


@pytest.mark.parametrize(("z", "requested", "expected"), [
    ((105.4,), None, 105.4),
    ((130.0, 90.0, 110.0), None, 110.0),             # the middle of the sorted values
    ((120.0, 90.0, 100.0, 110.0), None, 100.0),      # even count: the smaller of the two middle ones
    ((95.0, 115.0), None, 95.0),
    ((95.0, 115.0), 115.0, 115.0),
    ((), None, None),
])
def test_the_mid_thigh_slice(z: tuple[float, ...], requested: float | None, expected: float | None) -> None:
    assert m.mid_thigh_z(z, requested) == expected


def test_a_mid_thigh_z_must_be_one_of_the_slices() -> None:
    ok = m.ScanRequest(rig_id="r", sender="t", z_mm=(95.0, 115.0), mid_thigh_z_mm=115.0)
    assert request_problems(ok) == []
    bad = m.ScanRequest(rig_id="r", sender="t", z_mm=(95.0, 115.0), mid_thigh_z_mm=100.0)
    assert request_problems(bad) == ["mid-thigh Z 100 mm must be one of the slices' Z (95, 115 mm)"]
    inf = m.ScanRequest(rig_id="r", sender="t", z_mm=(95.0,), mid_thigh_z_mm=float("inf"))
    assert request_problems(inf) == ["the mid-thigh Z must be a finite number"]


def test_the_scan_flags_build_the_request() -> None:
    p = argparse.ArgumentParser()
    add_arguments(p)
    req = build_request(p.parse_args(["--z", "95,115", "--mid-thigh-z", "115", "--target", "phantom",
                                      "--leg", "right", "--sex", "male"]), "rig0")
    assert req.mid_thigh_z_mm == 115.0 and req.target is m.Target.PHANTOM and req.leg is m.Leg.RIGHT
    default = build_request(p.parse_args([]), "rig0")
    assert default.target is m.Target.THIGH and default.leg is m.Leg.UNKNOWN and default.mid_thigh_z_mm is None
    with pytest.raises(SystemExit):
        p.parse_args(["--target", "ham"])
    assert default.screening and not build_request(p.parse_args(["--no-screening"]), "rig0").screening
    with pytest.raises(InputError, match="names the screening slice, but the request has no screening step"):
        build_request(p.parse_args(["--z", "95,115", "--mid-thigh-z", "115", "--no-screening"]), "rig0")


def test_a_sweep_only_scan_has_no_indentation_slice_and_says_so_in_its_screening() -> None:
    req = m.ScanRequest(rig_id="r", sender="t", z_mm=(95.0, 115.0), sex=m.Sex.FEMALE, screening=False)
    spec = resolve_scan(req, ControlConfig(), load_robot())
    assert spec.mid_thigh_z_mm is None and not spec.screening
    sc = screen_request(frames(26.0, -0.5, 30), req, HIDA)        # frames or not: no verdict was asked for
    assert sc.result is m.ScreeningResult.INDETERMINATE and sc.reasons == ("not_requested",)
    assert "without its screening step" in sc.text and sc.tmt_0n_mm == pytest.approx(26.0)


def test_the_report_shows_what_the_verdict_rests_on(tmp_path: Path) -> None:
    header = _header()
    writer = ScanRecordWriter(tmp_path, header, flush_interval_s=0.05)
    image = np.full((200, 64), 20, dtype=np.uint8)
    image[40:42], image[150:152] = 200, 220                      # two boundaries, 0.117 mm a row
    lines = []
    for seq, f in enumerate(np.linspace(0.3, 2.5, 25)):
        t = 28.0 - 0.5 * float(f)
        line = dataclasses.replace(
            _frame(seq, float(f), m.ScanPhase.INDENTATION),
            thickness=m.FrameThicknessLine(accepted=True, thickness_mm=t, superficial_depth_mm=4.8,
                                           deep_depth_mm=4.8 + t, confidence=0.9, reason=""))
        lines.append(line)
        writer.add_frame(image, line)
    path = writer.close()
    found = [indentation_frame(li.phase, li.force_n, li.pose, True, li.thickness.thickness_mm, 0.2, 23.4)
             for li in lines]
    sc = screen_anterior([f for f in found if f is not None], m.Sex.MALE, HIDA, force_ref_n=2.5, leg=m.Leg.RIGHT,
                         mid_thigh_z_mm=105.4)
    assert sc.result is m.ScreeningResult.BELOW_CUTOFF and sc.tmt_0n_mm == pytest.approx(28.0)
    writer.write_summary(dataclasses.replace(_summary(header), screening=sc))
    page = render_report(read_record(path))
    for text in ("Anterior TMT against force", "Indentation frames with the detected boundaries",
                 "anterior TMT at 0 N (mm)</th><td>28.00", "posture: supine on the rig",
                 "none (uncalibrated: the robot description&#x27;s nominal values)",
                 "right; anterior, Z 105.4 mm", sc.software_version):
        assert text in page, text
    assert page.count("<img src='data:image/png;base64,") == 3    # the two screening figures and the arcs
