"""One interface for every depth camera: the :class:`DepthCamera` protocol and its frame type.

A :class:`DepthImage` is a depth map (uint16 mm along the optical axis, 0 = no data — OpenNI2's
``DEPTH_1_MM``) together with the :class:`CameraModel` it was taken with: pinhole intrinsics in
pixels and the 4×4 transform that takes camera-frame points (mm) into robot coordinates (mm).
The real Astra (:mod:`imaging_host.camera.astra_openni2`) and the simulated rig's stream
(:mod:`imaging_host.camera.rig_stream`) both produce them, so surface extraction never knows
which camera it is looking through.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from types import TracebackType
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from shared_schema.errors import ConfigError, InputError
from shared_schema.robot import CameraSpec

Matrix4 = tuple[tuple[float, float, float, float], ...]
"""A 4×4 homogeneous transform as nested tuples (row-major), hashable so rays can be cached."""

_HOMOGENEOUS_ROW = (0.0, 0.0, 0.0, 1.0)
_ROTATION_TOL = 1e-3  # how far from orthonormal a calibrated rotation may be (rounding in a TOML file)


def as_matrix4(value: Sequence[Sequence[float]] | npt.NDArray[np.float64], where: str) -> Matrix4:
    """A validated 4×4 rigid transform (mm) as nested tuples; ConfigError naming ``where`` if it is not one."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where}: robot_from_camera must be a finite 4x4 matrix, got shape {arr.shape}")
    if not np.allclose(arr[3], _HOMOGENEOUS_ROW):
        raise ConfigError(f"{where}: last row of robot_from_camera must be 0 0 0 1, got {arr[3].tolist()}")
    rot = arr[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=_ROTATION_TOL) or np.linalg.det(rot) <= 0:
        raise ConfigError(f"{where}: the rotation part of robot_from_camera is not a proper rotation")
    rows = tuple(tuple(float(v) for v in row) for row in arr)
    return rows  # type: ignore[return-value]


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics (px) of a depth camera and where it sits (``robot_from_camera``, mm).

    Camera frame: x to the right of the image, y down the image, z along the optical axis (the
    direction depth is measured along). Pixel (u, v) with depth d (mm) is the camera-frame point
    ``d·((u − cx)/fx, (v − cy)/fy, 1)``.
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    robot_from_camera: Matrix4

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ConfigError(f"camera image size must be positive, got {self.width_px}x{self.height_px}")
        for name in ("fx_px", "fy_px"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"camera {name} must be a positive focal length in px, got {value}")
        for name in ("cx_px", "cy_px"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"camera {name} must be finite")
        object.__setattr__(self, "robot_from_camera", as_matrix4(self.robot_from_camera, "CameraModel"))

    @classmethod
    def from_spec(cls, spec: CameraSpec) -> CameraModel:
        """The model the robot description declares (its ``[camera]`` table)."""
        return cls(width_px=spec.width_px, height_px=spec.height_px, fx_px=spec.fx_px, fy_px=spec.fy_px,
                   cx_px=spec.cx_px, cy_px=spec.cy_px,
                   robot_from_camera=as_matrix4(spec.robot_from_camera(), "robot description [camera]"))

    def with_intrinsics(self, fx_px: float, fy_px: float, cx_px: float, cy_px: float,
                        width_px: int | None = None, height_px: int | None = None) -> CameraModel:
        """A copy with other intrinsics (px) and the same camera-to-robot transform."""
        return CameraModel(width_px=self.width_px if width_px is None else width_px,
                           height_px=self.height_px if height_px is None else height_px,
                           fx_px=fx_px, fy_px=fy_px, cx_px=cx_px, cy_px=cy_px,
                           robot_from_camera=self.robot_from_camera)

    def calibrated(self, robot_from_camera: Sequence[float], focal_scale: float) -> CameraModel:
        """This camera as a calibration measured it: ``robot_from_camera`` (16 floats, row-major 4×4,
        mm; empty: this model's) and the true focal length as ``focal_scale`` × the reported one."""
        transform = (self.robot_from_camera if not robot_from_camera
                     else as_matrix4(np.asarray(robot_from_camera, dtype=np.float64).reshape(4, 4), "calibration"))
        return CameraModel(width_px=self.width_px, height_px=self.height_px, fx_px=self.fx_px * focal_scale,
                           fy_px=self.fy_px * focal_scale, cx_px=self.cx_px, cy_px=self.cy_px,
                           robot_from_camera=transform)

    def matrix(self) -> npt.NDArray[np.float64]:
        """``robot_from_camera`` as a 4×4 float64 array (mm)."""
        return np.array(self.robot_from_camera, dtype=np.float64)

    def robot_rays(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Per-pixel ray directions in robot axes, scaled so that depth d (mm) gives the offset.

        Returns (rx, ry, rz), each (height, width) float32: the robot point of pixel (u, v) at depth
        d is ``t + d·(rx, ry, rz)[v, u]`` with ``t`` the camera position. Cached per model, read-only.
        """
        return _rays(self)

    @property
    def position_mm(self) -> tuple[float, float, float]:
        """The camera's optical centre in robot coordinates (mm)."""
        m = self.robot_from_camera
        return (m[0][3], m[1][3], m[2][3])


@lru_cache(maxsize=8)
def _rays(model: CameraModel) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    u = (np.arange(model.width_px, dtype=np.float64) - model.cx_px) / model.fx_px
    v = (np.arange(model.height_px, dtype=np.float64) - model.cy_px) / model.fy_px
    rot = model.matrix()[:3, :3]
    out = []
    for row in rot:
        # R·(a, b, 1) for every pixel, one robot axis at a time
        ray = (row[0] * u[np.newaxis, :] + row[1] * v[:, np.newaxis] + row[2]).astype(np.float32)
        ray.setflags(write=False)
        out.append(ray)
    return out[0], out[1], out[2]


@dataclass(frozen=True, eq=False)
class DepthImage:
    """One depth frame: ``depth_mm`` (height, width) uint16 mm along the optical axis, 0 = no data."""

    depth_mm: npt.NDArray[np.uint16]
    camera: CameraModel
    stamp_ns: int = 0
    frame_seq: int = 0
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        d = self.depth_mm
        if not isinstance(d, np.ndarray) or d.dtype != np.uint16 or d.ndim != 2:
            raise InputError("a depth image must be a 2-D uint16 array of millimetres")
        if d.shape != (self.camera.height_px, self.camera.width_px):
            raise InputError(f"depth image is {d.shape[1]}x{d.shape[0]} px but the camera model is "
                             f"{self.camera.width_px}x{self.camera.height_px} px")


@runtime_checkable
class DepthCamera(Protocol):
    """A source of depth frames (the real Astra, or the simulated rig's stream)."""

    def read(self, timeout_s: float = 2.0) -> DepthImage:
        """The next frame newer than the last one returned; waits up to ``timeout_s`` seconds.

        Raises ``DeviceTimeoutError`` if none arrives in time, ``DeviceConnectionError`` if the
        camera is gone.
        """
        ...

    def close(self) -> None:
        """Stop streaming and release the device; safe to call twice."""
        ...

    def __enter__(self) -> DepthCamera: ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...


def read_frames(camera: DepthCamera, n_frames: int, timeout_s: float = 2.0) -> list[DepthImage]:
    """``n_frames`` consecutive distinct frames from ``camera``, each waited for up to ``timeout_s`` s."""
    if n_frames < 1:
        raise InputError(f"need at least one depth frame, asked for {n_frames}")
    return [camera.read(timeout_s) for _ in range(n_frames)]
