"""The gravity calibration's own refusal on a rig built with tolerances: a bias step of the sensor in
the middle of the routine, on the production drivers and the rig's real wires, is refused by the fit's
residual, not fitted (the supervisor does not see a 1 N step in air). The estimates against the build
are judged through both hosts in ``test_calibrated_scan.py``.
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
    check_gravity_calibration,
    run_gravity_calibration,
)
from control_host.clock import MonotonicClock
from control_host.hardware import HardwareRig
from control_host.host_config import ControlHostConfig
from control_host.rig_io import Measurements
from shared_schema.robot import load_robot
from sim_devices.launch import RigProcess

VARIATION = 1013
ROBOT = load_robot()


@pytest.fixture(scope="module")
def built_rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RigProcess]:
    proc = RigProcess(tmp_path_factory.mktemp("variation"), rig_id="itest-cal", speed_scale=5.0,
                      extra_args=("--variation", str(VARIATION)))
    with proc:
        yield proc


def _hardware(rig: RigProcess) -> tuple[ControlHostConfig, HardwareRig]:
    config = ControlHostConfig().with_endpoints(rig.endpoints)
    return config, HardwareRig(config, ROBOT)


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

