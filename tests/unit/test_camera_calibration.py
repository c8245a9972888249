"""The camera and probe-offset calibration: the sphere located in rendered depth frames, the fit, its bounds.

The frames come from the rig's own renderer (``sim_devices.emulators.astra``) with a drawn build's
camera as built — true pose, true focal length, the unit's static depth-error field — and the sphere
drawn where the world's kinematics put it for that build's H; the hosts' side reads them with the
factory intrinsics only, as the imaging host does. Judging seeds (≥ 1000).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from control_host.calibration import CalibrationRejected
from control_host.camera_calibration import (
    DEFAULT_POSES,
    TargetSample,
    camera_from_section,
    check_sphere_fit,
    fit_camera_and_probe_offset,
    probe_offset_from_section,
    workspace_error_mm,
)
from imaging_host.camera.base import CameraModel, DepthImage
from imaging_host.target import locate_sphere
from shared_schema import messages as m
from shared_schema.errors import ConfigError, InputError, SchemaError
from shared_schema.robot import load_robot
from sim_devices.emulators.astra import DepthNoise, draw_sphere, render_clean
from sim_devices.world.build import draw_build
from sim_devices.world.phantom import load_phantom
from sim_devices.world.sensor_models import StructuredLightError

ROBOT = load_robot()
FACTORY = CameraModel.from_spec(ROBOT.camera)   # what the hosts know: the drawing and the factory intrinsics


def _located(seed: int, moved_pose: int | None = None) -> tuple[list[TargetSample], dict[str, object]]:
    """The routine's samples on build ``seed`` (r retracted, the default poses), the sphere located in
    ten rendered frames per pose; ``moved_pose``: that pose's sphere 3 mm off its post."""
    build = draw_build(seed, ROBOT)
    seen = dataclasses.replace(ROBOT, camera=build.true_camera(ROBOT))
    error = StructuredLightError(build.depth, ROBOT.camera.width_px, ROBOT.camera.height_px)
    noise = DepthNoise(seen, render_clean(seen, load_phantom()), error)
    rng = np.random.default_rng(seed)
    r_mm = ROBOT.joint("r").max
    samples = []
    for i, (z, theta, psi) in enumerate(DEFAULT_POSES):
        centre = np.array(ROBOT.target.centre_mm(z, theta, r_mm, theta + psi, build.probe_offset_mm))
        if i == moved_pose:
            centre += (0.0, 0.0, 3.0)
        frames = []
        for _ in range(10):
            depth = noise.frame(rng)
            assert draw_sphere(depth, seen.camera, tuple(centre), ROBOT.target.radius_mm, rng, error) > 200
            frames.append(DepthImage(depth_mm=depth, camera=FACTORY))
        # expected where the drawing puts it: the nominal H and camera (cm off the truth at most)
        expected = ROBOT.target.centre_mm(z, theta, r_mm, theta + psi, ROBOT.probe_offset_mm)
        predicted = np.linalg.solve(FACTORY.matrix(), [*expected, 1.0])[:3]
        fix = locate_sphere(frames, tuple(predicted), ROBOT.target.radius_mm, 40.0)
        samples.append(TargetSample(z, theta, r_mm, psi, theta + psi, fix.centre_mm))
    truth = {"h_mm": build.probe_offset_mm, "focal": build.camera.focal_scale,
             "camera": np.array(seen.camera.robot_from_camera())}
    return samples, truth


@pytest.mark.parametrize("seed", [1004, 1011])
def test_the_fit_finds_the_drawn_h_focal_length_and_camera_where_the_thigh_is(seed: int) -> None:
    samples, truth = _located(seed)
    fit = fit_camera_and_probe_offset(samples, ROBOT)
    check_sphere_fit(fit, ROBOT)     # within every bound: stored on a real host
    assert fit.probe_offset.probe_offset_mm == pytest.approx(truth["h_mm"], abs=0.3)
    assert fit.probe_offset.probe_offset_sd_mm < 0.2
    assert fit.camera.focal_scale == pytest.approx(truth["focal"], abs=0.002)
    fitted = np.array(fit.camera.robot_from_camera).reshape(4, 4)
    true = truth["camera"]
    assert isinstance(true, np.ndarray)
    nominal = np.array(ROBOT.camera.robot_from_camera())
    assert workspace_error_mm(nominal, true) > 1.5          # the build is off its drawing …
    assert workspace_error_mm(fitted, true) < 0.5           # … and the calibration finds it
    assert math.degrees(Rotation.from_matrix(fitted[:3, :3] @ true[:3, :3].T).magnitude()) < 0.3
    assert fit.camera.residual_rms_mm < 0.4 and fit.camera.n_poses == len(DEFAULT_POSES)
    # as the calibration file stores and the control host reads it back
    section = fit.camera.to_section()
    assert camera_from_section(section, "test") == fit.camera
    assert probe_offset_from_section(fit.probe_offset.to_section(), "test") == fit.probe_offset.probe_offset_mm


def test_a_target_that_moved_on_its_post_is_refused_by_the_residual() -> None:
    samples, _ = _located(1004, moved_pose=3)
    fit = fit_camera_and_probe_offset(samples, ROBOT)
    with pytest.raises(CalibrationRejected, match="do not fit one camera and H"):
        check_sphere_fit(fit, ROBOT)


def test_implausible_fits_are_refused() -> None:
    samples, _ = _located(1004)
    fit = fit_camera_and_probe_offset(samples, ROBOT)
    far = dataclasses.replace(fit, probe_offset=dataclasses.replace(fit.probe_offset, probe_offset_mm=45.0))
    with pytest.raises(CalibrationRejected, match="probe offset H"):
        check_sphere_fit(far, ROBOT)
    zoomed = dataclasses.replace(fit, camera=dataclasses.replace(fit.camera, focal_scale=1.08))
    with pytest.raises(CalibrationRejected, match="focal length"):
        check_sphere_fit(zoomed, ROBOT)
    nan = dataclasses.replace(fit, camera=dataclasses.replace(fit.camera, residual_rms_mm=math.nan))
    with pytest.raises(CalibrationRejected):
        check_sphere_fit(nan, ROBOT)
    with pytest.raises(InputError, match="at 10 poses at least"):
        fit_camera_and_probe_offset(samples[:9], ROBOT)


def test_no_sphere_where_it_is_expected_is_no_fix() -> None:
    noise = DepthNoise(ROBOT, render_clean(ROBOT, load_phantom()))
    rng = np.random.default_rng(3)
    frames = [DepthImage(depth_mm=noise.frame(rng), camera=FACTORY) for _ in range(3)]
    # over the phantom's top and over the table: surfaces, no sphere of 8 mm
    for robot_mm in ((0.0, 80.0, 60.0), (150.0, 40.0, 60.0)):
        predicted = np.linalg.solve(FACTORY.matrix(), [*robot_mm, 1.0])[:3]
        with pytest.raises(InputError, match="no target"):
            locate_sphere(frames, tuple(predicted), ROBOT.target.radius_mm, 40.0)
    with pytest.raises(InputError, match="outside the image"):
        locate_sphere(frames, (5000.0, 0.0, 400.0), ROBOT.target.radius_mm, 40.0)


def test_a_bad_camera_section_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="camera"):
        camera_from_section({"robot_from_camera": [1.0] * 15, "focal_scale": 1.0}, "calibration file x")
    with pytest.raises(ConfigError, match="camera"):
        camera_from_section({"robot_from_camera": [0.0] * 16, "focal_scale": 1.5}, "calibration file x")
    assert camera_from_section(None, "x") is None and probe_offset_from_section(None, "x") is None


def test_the_messages_bound_what_they_carry() -> None:
    me = {"rig_id": "rig0", "sender": "test"}
    with pytest.raises(SchemaError, match="16 finite floats"):
        m.ArcFitRequest(**me, z_mm=100.0, camera_robot_from_camera=(1.0,) * 12)
    with pytest.raises(SchemaError, match="16 finite floats"):
        m.ArcFitRequest(**me, z_mm=100.0, camera_robot_from_camera=(math.nan,) * 16)
    with pytest.raises(SchemaError, match="focal_scale"):
        m.ArcFitRequest(**me, z_mm=100.0, camera_focal_scale=2.0)
    with pytest.raises(SchemaError, match="radius_mm"):
        m.TargetRequest(**me, predicted_x_mm=0.0, predicted_y_mm=80.0, predicted_z_mm=0.0, radius_mm=0.0)
    with pytest.raises(SchemaError, match="n_frames"):
        m.TargetRequest(**me, predicted_x_mm=0.0, predicted_y_mm=80.0, predicted_z_mm=0.0, radius_mm=8.0,
                        n_frames=10_000)
    with pytest.raises(SchemaError, match="finite"):
        m.TargetRequest(**me, predicted_x_mm=math.inf, predicted_y_mm=80.0, predicted_z_mm=0.0, radius_mm=8.0)


def test_the_calibrated_camera_model_takes_the_pose_and_the_focal_length() -> None:
    turned = np.eye(4)
    turned[:3, :3] = Rotation.from_euler("x", 0.5, degrees=True).as_matrix() @ FACTORY.matrix()[:3, :3]
    turned[:3, 3] = (1.0, 455.0, -2.0)
    cal = FACTORY.calibrated(tuple(float(v) for v in turned.ravel()), 1.01)
    assert cal.fx_px == pytest.approx(FACTORY.fx_px * 1.01) and cal.cy_px == FACTORY.cy_px
    assert np.allclose(cal.matrix(), turned)
    assert FACTORY.calibrated((), 1.0) == FACTORY
