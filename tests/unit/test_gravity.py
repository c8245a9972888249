"""Gravity compensation, its calibration and the control config (deterministic, no I/O but tmp files)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from control_host.calibration import (
    MAX_AHRS_BIAS_DEG,
    MAX_RESIDUAL_RMS_N,
    CalibrationRejected,
    GravityCalibration,
    WrenchSample,
    ahrs_bias_from_section,
    ahrs_from_gravity_fit,
    check_ahrs_calibration,
    check_gravity_calibration,
    fit_gravity,
    gravity_from_section,
    run_gravity_calibration,
)
from control_host.clock import ManualClock
from control_host.config import ControlConfig, HomingMode, load_control_config
from control_host.gravity import STANDARD_GRAVITY_M_S2, FeedbackModel, GravityModel
from control_host.rig_io import Measurements
from shared_schema.errors import ConfigError, InputError
from shared_schema.messages import JointPose
from shared_schema.robot import load_robot
from tests.unit.plant import Plant, PlantParams

ROBOT = load_robot()


def _reading(force_n: float, mass_kg: float, bias_n: float, axis_deg: float) -> float:
    """What a sensor reads: contact force minus the weight along the axis plus the offset."""
    return force_n - mass_kg * STANDARD_GRAVITY_M_S2 * math.sin(math.radians(axis_deg)) + bias_n


@pytest.mark.parametrize("axis_deg", [30.0, 58.8, 90.0, 119.3, 150.0])
def test_compensation_recovers_the_contact_force_at_any_orientation(axis_deg: float) -> None:
    model = GravityModel(probe_mass_kg=0.15, bias_n=0.3)
    for force in (0.0, 0.2, 2.5, 6.0):
        assert model.compensate(_reading(force, 0.15, 0.3, axis_deg), axis_deg) == pytest.approx(force, abs=1e-12)


def test_uncompensated_weight_would_be_an_error_of_up_to_m_g() -> None:
    # the reason compensation exists: at 90° the weight hides 1.47 N of a 2.5 N contact
    raw = _reading(2.5, 0.15, 0.0, 90.0)
    assert 2.5 - raw == pytest.approx(0.15 * STANDARD_GRAVITY_M_S2)


def test_tare_in_air_then_compensate_at_another_orientation_reads_zero() -> None:
    tare_axis, other_axis = 90.0, 45.0
    raw_at_tare = _reading(0.0, 0.15, 0.7, tare_axis)
    model = GravityModel(0.15).tared_at(tare_axis)
    tared_reading = _reading(0.0, 0.15, 0.7, other_axis) - raw_at_tare
    assert model.compensate(tared_reading, other_axis) == pytest.approx(0.0, abs=1e-12)
    assert model.compensate(_reading(2.5, 0.15, 0.7, other_axis) - raw_at_tare, other_axis) == pytest.approx(2.5)


H_MM = ROBOT.probe_offset_mm


def _wrench_in_air(alpha_deg: float, mass_kg: float, com_mm: tuple[float, float, float],
                   bias: tuple[float, ...] = (0.0,) * 6) -> tuple[float, float, float, float, float, float]:
    """What the six axes read in air: the weight (world −Y) in the sensor frame of the world
    (x = (−sin α, cos α), z = (cos α, sin α), y out of the plane), its moment about the sensor for a
    centre of mass at ``com_mm`` (sensor frame), plus the biases."""
    a = math.radians(alpha_deg)
    x_axis, z_axis = np.array([-math.sin(a), math.cos(a), 0.0]), np.array([math.cos(a), math.sin(a), 0.0])
    y_axis = np.cross(z_axis, x_axis)
    weight_world = np.array([0.0, -mass_kg * STANDARD_GRAVITY_M_S2, 0.0])
    f = np.array([weight_world @ x_axis, weight_world @ y_axis, weight_world @ z_axis])
    t = np.cross(np.array(com_mm) / 1000.0, f)
    w = np.concatenate([f, t]) + np.array(bias)
    return (float(w[0]), float(w[1]), float(w[2]), float(w[3]), float(w[4]), float(w[5]))


ALPHAS_DEG = (90.0, 35.0, 145.0, 45.0, 135.0, 120.0, 60.0, 90.0)
BIAS = (0.12, -0.05, 0.1, 0.004, -0.003, 0.002)


def _samples(mass_kg: float, com_mm: tuple[float, float, float], bias: tuple[float, ...] = BIAS,
             drift_n_per_min: float = 0.0, step: tuple[int, float] | None = None) -> list[WrenchSample]:
    out = []
    for i, a in enumerate(ALPHAS_DEG):
        t_s = 4.0 * i
        w = list(_wrench_in_air(a, mass_kg, com_mm, bias))
        w[2] += drift_n_per_min * t_s / 60.0 + (step[1] if step is not None and i >= step[0] else 0.0)
        out.append(WrenchSample(a, t_s, (w[0], w[1], w[2], w[3], w[4], w[5])))
    return out


def test_the_six_axis_fit_recovers_mass_centre_of_mass_and_biases_through_a_linear_drift() -> None:
    com = (2.0, -1.5, -(H_MM / 2 + 3.0))
    cal = fit_gravity(_samples(0.171, com, drift_n_per_min=0.05))
    assert cal.probe_mass_kg == pytest.approx(0.171, rel=1e-9)
    assert cal.com_mm == pytest.approx(com, abs=1e-6)
    assert cal.force_bias_n == pytest.approx(BIAS[:3], abs=1e-9) and cal.torque_bias_nm == pytest.approx(BIAS[3:])
    assert cal.bias_n == pytest.approx(BIAS[2]) and cal.drift_n_per_min == pytest.approx(0.05)
    assert cal.residual_rms_n < 1e-9 and cal.axis_misalignment_deg == pytest.approx(0.0, abs=1e-6)
    check_gravity_calibration(dataclasses.replace(cal, probe_mass_kg=ROBOT.probe_mass_kg), ROBOT)   # passes
    # the same readings with the axial axis named the other way round are refused, not fitted
    flipped = fit_gravity(_samples(0.171, com), ft_axis=2, ft_axis_sign=-1.0)
    assert abs(flipped.axis_misalignment_deg) == pytest.approx(180.0)
    with pytest.raises(CalibrationRejected, match="ft_axis"):
        check_gravity_calibration(flipped, ROBOT)
    lateral = fit_gravity(_samples(0.171, com), ft_axis=0)     # the lateral axis is 90° off the probe's
    assert abs(lateral.axis_misalignment_deg) == pytest.approx(90.0)


def test_fit_gravity_recovers_the_mass_from_noisy_samples() -> None:
    # σ 3 mN on each averaged force axis, 0.02 N·mm on torques: the mass to well within the 2 % goal
    rng = np.random.default_rng(7)
    noisy = [WrenchSample(s.alpha_deg, s.t_s, tuple(float(v + rng.normal(0.0, 0.003 if k < 3 else 2e-5))
                                                    for k, v in enumerate(s.wrench)))  # type: ignore[arg-type]
             for s in _samples(0.173, (1.0, 0.0, -H_MM / 2), bias=(0.0, 0.0, -0.42, 0.0, 0.0, 0.0))]
    cal = fit_gravity(noisy)
    assert cal.probe_mass_kg == pytest.approx(0.173, rel=0.02)
    assert cal.bias_n == pytest.approx(-0.42, abs=0.01)
    assert cal.residual_rms_n < 0.01 and cal.n_orientations == len(ALPHAS_DEG)


@pytest.mark.parametrize("bias_deg", [-0.9, 0.0, 0.35, 4.0])
def test_the_ahrs_bias_is_the_phase_of_the_weight_on_the_probe_axis(bias_deg: float) -> None:
    # the AHRS reads every α bias_deg too high; the sensor feels the weight at the true α
    com = (1.0, 0.0, -H_MM / 2)
    samples = [WrenchSample(s.alpha_deg + bias_deg, s.t_s, s.wrench) for s in _samples(0.16, com)]
    cal = fit_gravity(samples)
    assert cal.probe_mass_kg == pytest.approx(0.16, rel=1e-9)   # a common shift of α leaves the mass alone
    ahrs = ahrs_from_gravity_fit(cal)
    assert ahrs.roll_bias_deg == pytest.approx(bias_deg, abs=1e-9) and ahrs.residual_deg < 1e-6
    if abs(bias_deg) <= MAX_AHRS_BIAS_DEG:
        check_ahrs_calibration(ahrs)
        with pytest.raises(CalibrationRejected, match="disagree"):
            check_ahrs_calibration(dataclasses.replace(ahrs, residual_deg=1.0))
    else:
        with pytest.raises(CalibrationRejected, match="mounted turned"):
            check_ahrs_calibration(ahrs)
    assert ahrs_bias_from_section(json.loads(json.dumps(ahrs.to_section())), "f") == ahrs.roll_bias_deg
    assert ahrs_bias_from_section(None, "f") == 0.0


def test_a_fit_that_follows_no_single_mass_and_bias_or_an_implausible_mass_is_not_stored() -> None:
    """Fault-matrix finding: a bias step between the routine's orientations was fitted and stored."""
    nominal = ROBOT.probe_mass_kg
    com = (0.0, 0.0, -H_MM / 2)
    good = fit_gravity(_samples(nominal, com))
    check_gravity_calibration(good, ROBOT)   # passes
    stepped = fit_gravity(_samples(nominal, com, step=(3, 3.0)))
    assert stepped.residual_rms_n > MAX_RESIDUAL_RMS_N
    with pytest.raises(CalibrationRejected, match="do not fit one mass and bias"):
        check_gravity_calibration(stepped, ROBOT)
    for mass in (0.4 * nominal, 1.6 * nominal, 0.0, math.nan):   # the probe not mounted, a wrong axis…
        with pytest.raises(CalibrationRejected, match="mass"):
            check_gravity_calibration(GravityCalibration(probe_mass_kg=mass, bias_n=0.0), ROBOT)
    with pytest.raises(CalibrationRejected, match="residual"):
        check_gravity_calibration(GravityCalibration(probe_mass_kg=nominal, bias_n=0.0, residual_rms_n=math.nan),
                                  ROBOT)
    with pytest.raises(InputError, match="too alike"):     # all near the vertical: cos α barely moves
        fit_gravity([WrenchSample(a, float(i), _wrench_in_air(a, nominal, com)) for i, a in
                     enumerate((80.0, 85.0, 90.0, 95.0, 100.0))])
    with pytest.raises(InputError, match="at least 5"):
        fit_gravity(_samples(nominal, com)[:4])


@pytest.mark.timeout(60)
def test_calibration_routine_on_the_plant_finds_its_mass_and_offset() -> None:
    clock = ManualClock()
    plant = Plant(clock, ROBOT, PlantParams(probe_mass_kg=0.162, ft_offset_n=0.31, ft_noise_n=0.004))
    cal = run_gravity_calibration(plant, clock, ControlConfig(), ROBOT, settle_s=0.2, average_s=0.3)
    assert cal.probe_mass_kg == pytest.approx(0.162, rel=0.02)
    assert cal.bias_n == pytest.approx(0.31, abs=0.02)
    assert cal.com_mm is not None and cal.com_mm[2] == pytest.approx(-H_MM / 2, abs=1.0)
    check_gravity_calibration(cal, ROBOT)
    assert plant.indentation_mm() == 0.0  # all in air
    assert all(p.r_mm == ROBOT.joint("r").max for _, p in plant.moves)


def test_the_gravity_section_or_else_the_robot_description_mass_is_used() -> None:
    assert gravity_from_section(None, ROBOT, "x") == GravityModel(ROBOT.probe_mass_kg, 0.0)
    cal = fit_gravity(_samples(0.155, (0.0, 0.0, -H_MM / 2)))
    assert gravity_from_section(json.loads(json.dumps(cal.to_section())), ROBOT, "f") == cal.model()
    assert gravity_from_section({"probe_mass_kg": 0.155, "bias_n": 0.12}, ROBOT, "f") == GravityModel(0.155, 0.12)
    with pytest.raises(ConfigError, match="bad gravity section"):
        gravity_from_section({"probe_mass_kg": "heavy", "bias_n": 0.0}, ROBOT, "f")


def _meas(ft_age_s: float, ahrs_age_s: float, roll_deg: float = -5.0) -> Measurements:
    return Measurements(joints=JointPose(z_mm=0.0, theta_deg=80.0, r_mm=40.0, psi_deg=4.0), positions_valid=True,
                        ft=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0), ft_age_s=ft_age_s, ahrs_roll_deg=roll_deg,
                        ahrs_age_s=ahrs_age_s)


def test_feedback_takes_psi_from_the_ahrs_and_drops_stale_streams() -> None:
    model = GravityModel(0.15)
    feedback = FeedbackModel.from_config(ControlConfig(), model)     # F/T z, +1, stale at 60 ms / 100 ms
    fb = feedback.derive(_meas(0.001, 0.005))
    assert fb.psi_ahrs_deg == pytest.approx(-5.0 + 90.0 - 80.0)   # roll + 90 − θ
    assert fb.axis_deg == pytest.approx(85.0)                     # the AHRS's tilt, not the encoders' 84°
    assert fb.force_comp_n == pytest.approx(model.compensate(1.0, 85.0))
    stale = feedback.derive(_meas(0.061, 0.101))
    assert stale.force_comp_n is None and stale.force_axial_n is None and stale.psi_ahrs_deg is None
    assert stale.axis_deg == pytest.approx(84.0)                  # falls back to θ + ψ of the encoders
    flipped = FeedbackModel.from_config(ControlConfig(ft_axis_sign=-1.0), model).derive(_meas(0.001, 0.005))
    assert flipped.force_axial_n == -1.0
    tared = feedback.tared_at(85.0)
    assert tared.gravity == model.tared_at(85.0) and tared.ft_stale_s == feedback.ft_stale_s


def test_the_ahrs_is_set_against_the_encoders_at_its_own_instant() -> None:
    """The drives' positions are a cycle older than a fresh AHRS sample: θ moving at 25 °/s is moved on to
    the AHRS's instant before ψ_ahrs = roll + 90° − θ, so a 20 ms age difference is no 0.5° error in ψ."""
    rate = JointPose(z_mm=0.0, theta_deg=25.0, r_mm=-2.0, psi_deg=5.0)
    meas = dataclasses.replace(_meas(0.001, 0.002), joints_rate=rate, joints_age_s=0.022)
    fb = FeedbackModel.from_config(ControlConfig(), GravityModel(0.15)).derive(meas)
    assert fb.joints_at_ahrs is not None
    assert fb.joints_at_ahrs.joints() == pytest.approx({"z": 0.0, "theta": 80.5, "r": 39.96, "psi": 4.1})
    assert fb.psi_ahrs_deg == pytest.approx(-5.0 + 90.0 - 80.5)
    # no rate known: the encoders as they are; a stalled drive's rate carries them 50 ms at most
    assert dataclasses.replace(meas, joints_rate=None).joints_at_age(0.002) == meas.joints
    far = dataclasses.replace(meas, joints_age_s=0.5).joints_at_age(0.0)
    assert far is not None
    assert far.joints() == pytest.approx({"z": 0.0, "theta": 81.25, "r": 39.9, "psi": 4.25})


def test_control_config_loads_a_control_table_and_validates(tmp_path: Path) -> None:
    path = tmp_path / "control.toml"
    path.write_text('[control]\nloop_rate_hz = 200\nforce_limit_n = 7.0\nhoming = "always"\n'
                    'calibration_file = "cal.json"\n', encoding="utf-8")
    cfg = load_control_config(path)
    assert cfg.loop_rate_hz == 200.0 and cfg.period_s == pytest.approx(0.005)
    assert cfg.force_limit_n == 7.0 and cfg.homing is HomingMode.ALWAYS
    assert cfg.calibration_file == str(tmp_path.resolve() / "cal.json")
    assert load_control_config(None) == ControlConfig()
    for text, match in [("force_contact_n = 7.0\n", "force_contact_n < force_limit_n"),
                        ("force_ref_n = 2.5\n", "unknown control setting"),   # F_ref is the scan request's
                        ("loop_rate_hz = 0\n", "loop_rate_hz must be > 0"),
                        ("loop_rate_hz = true\n", "must be a number"),
                        ("forse_ref_n = 2.0\n", "unknown control setting"),
                        ('homing = "sometimes"\n', "homing must be one of"),
                        ("ft_axis = 3\n", "ft_axis"),
                        ("force_limit_n = \n", "not valid TOML")]:
        path.write_text(text, encoding="utf-8")
        with pytest.raises(ConfigError, match=match):
            load_control_config(path)
