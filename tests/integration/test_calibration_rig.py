"""The gravity calibration on a rig built with tolerances, judged by what the world drew.

A rig process with ``--variation`` (a judgement seed, ≥ 1000) and the production drivers on its
real wires: the routine's mass and centre of mass against the truth log's header, the devices'
identities read over CANopen (0x1018) and the Net F/T page against the serials the build drew, and
a bias step of the sensor in the middle of the routine refused, not fitted.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator

import pytest

from control_host.calibration import (
    MAX_RESIDUAL_RMS_N,
    CalibrationRejected,
    ahrs_from_gravity_fit,
    check_ahrs_calibration,
    check_gravity_calibration,
    run_gravity_calibration,
)
from control_host.clock import MonotonicClock
from control_host.hardware import HardwareRig, open_hardware_rig
from control_host.host_config import ControlHostConfig
from control_host.rig_io import Measurements
from shared_schema.robot import load_robot
from sim_devices.launch import RigProcess
from sim_devices.truth import read_truth

VARIATION = 1013
ROBOT = load_robot()


@pytest.fixture(scope="module")
def built_rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RigProcess]:
    proc = RigProcess(tmp_path_factory.mktemp("variation"), rig_id="itest-cal", speed_scale=5.0,
                      extra_args=("--variation", str(VARIATION)))
    with proc:
        yield proc


def _build(rig: RigProcess) -> dict[str, object]:
    assert rig.truth_log_path is not None
    build = read_truth(rig.truth_log_path).header["build"]
    assert build["variation"] == VARIATION
    return dict(build)


def _hardware(rig: RigProcess) -> tuple[ControlHostConfig, HardwareRig]:
    config = ControlHostConfig().with_endpoints(rig.endpoints)
    return config, HardwareRig(config, ROBOT)


@pytest.mark.timeout(180)
def test_the_gravity_calibration_finds_the_drawn_mass_and_centre_of_mass(built_rig: RigProcess) -> None:
    build = _build(built_rig)
    true_mass = float(build["probe_mass_kg"])   # type: ignore[arg-type]
    assert abs(true_mass / ROBOT.probe_mass_kg - 1.0) > 0.02, "this build's mass is the nominal one: pick another seed"
    config = ControlHostConfig().with_endpoints(built_rig.endpoints)
    with open_hardware_rig(config, ROBOT) as hw:
        identity = hw.identity()
        cal = run_gravity_calibration(hw, MonotonicClock(), config.control, ROBOT)
    # the identities a calibration file is bound to, as the wire says them, are the ones the build drew
    serials = build["serials"]
    assert isinstance(serials, dict)
    assert dict(identity.drive_serials) == serials["epos4"] and identity.netft_serial == serials["netft"]
    check_gravity_calibration(cal, ROBOT)      # stored on a real host: within every bound
    assert cal.probe_mass_kg == pytest.approx(true_mass, rel=0.02)   # the goal: within 2 %
    # the drawn centre of mass, in the sensor frame: across the axis, and H/2 + its offset below the sensor
    true_com = (float(build["com_lateral_mm"]), 0.0,                 # type: ignore[arg-type]
                -(float(build["probe_offset_mm"]) / 2 + float(build["com_axial_offset_mm"])))  # type: ignore[arg-type]
    assert cal.com_mm is not None and cal.com_mm == pytest.approx(true_com, abs=0.5)
    assert cal.residual_rms_n < 0.01 and cal.n_orientations == 8
    # the AHRS roll bias from the same poses: the weight's phase against the AHRS (issue goal: 0.1°)
    ahrs = ahrs_from_gravity_fit(cal)
    check_ahrs_calibration(ahrs)
    drawn = build["ahrs"]
    assert isinstance(drawn, dict) and abs(drawn["roll_bias_deg"]) >= 0.3    # a real bias to find
    assert ahrs.roll_bias_deg == pytest.approx(drawn["roll_bias_deg"], abs=0.1)


@pytest.mark.timeout(180)
def test_a_bias_step_during_the_routine_is_refused_not_fitted(built_rig: RigProcess) -> None:
    config, hw = _hardware(built_rig)
    injected = threading.Event()
    seen_theta: list[float] = []

    def inject() -> None:
        subprocess.run([sys.executable, "-m", "sarcoscan", "rig-fault", "ft_bias_step:1",
                        "--endpoints", str(built_rig.endpoints_path)], check=True, capture_output=True, timeout=60)

    def watch(meas: Measurements) -> None:
        # at the third orientation (θ 120°, after the first two were sampled) the sensor's bias jumps 1 N
        if meas.joints is not None:
            seen_theta.append(meas.joints.theta_deg)
        if not injected.is_set() and seen_theta and seen_theta[-1] > 115.0 and min(seen_theta) < 65.0:
            injected.set()
            threading.Thread(target=inject, daemon=True).start()

    try:
        hw.enable()
        cal = run_gravity_calibration(hw, MonotonicClock(), config.control, ROBOT, watch=watch)
    finally:
        hw.close()
        subprocess.run([sys.executable, "-m", "sarcoscan", "rig-fault", "clear",
                        "--endpoints", str(built_rig.endpoints_path)], check=False, capture_output=True, timeout=60)
    assert injected.is_set()
    assert cal.residual_rms_n > MAX_RESIDUAL_RMS_N, cal
    with pytest.raises(CalibrationRejected, match="do not fit one mass and bias"):
        check_gravity_calibration(cal, ROBOT)

