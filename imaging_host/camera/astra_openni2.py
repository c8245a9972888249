"""The real Orbbec Astra Mini S through OpenNI2 (the optional ``openni`` package: ``pip install sarcoscan[astra]``).

Depth is read as ``DEPTH_1_MM`` at 640×480 (uint16 mm along the optical axis, 0 = no data),
the format the rest of sarcoscan assumes. The camera model — intrinsics and the camera-to-robot
transform — is not read from the device: it is the rig's calibration (``docs/calibration.md, The camera``),
normally the robot description's ``[camera]`` table, passed in as a :class:`CameraModel`.

``openni`` is imported only when a camera is opened, so nothing else needs it installed. Every
failure to get a stream (package missing, OpenNI2 runtime missing, no device, mode refused)
is a :class:`DeviceConnectionError` that says what to do.
"""

from __future__ import annotations

import importlib
import logging
import time
from types import ModuleType, TracebackType
from typing import Any

import numpy as np

from imaging_host.camera.base import CameraModel, DepthImage
from shared_schema.errors import DeviceConnectionError, DeviceTimeoutError

log = logging.getLogger(__name__)

DEPTH_FPS = 30
_US_TO_NS = 1000


def _import_openni() -> tuple[ModuleType, ModuleType]:
    try:
        openni2 = importlib.import_module("openni.openni2")
        c_api = importlib.import_module("openni._openni2")
    except ImportError as exc:
        raise DeviceConnectionError(
            f"the Astra needs the OpenNI2 Python bindings: pip install 'sarcoscan[astra]' ({exc})") from None
    return openni2, c_api


class AstraOpenNI2:
    """A :class:`~imaging_host.camera.base.DepthCamera` on an Astra via OpenNI2.

    ``redist_dir`` is the folder holding the OpenNI2 runtime (``libOpenNI2.so`` / ``OpenNI2.dll``
    and its ``OpenNI2/Drivers``) from Orbbec's OpenNI SDK; ``oni_file`` plays a recorded ``.oni``
    file instead of opening the first device found.
    """

    def __init__(self, camera: CameraModel, *, redist_dir: str | None = None,
                 oni_file: str | None = None) -> None:
        self.camera = camera
        self._openni2, c_api = _import_openni()
        self._device: Any = None
        self._stream: Any = None
        self._last_index: int | None = None
        self._initialized = False
        # OpenNI2 is a C library behind ctypes: any of its failures arrives as its own exception
        # type (OpenNIError) or as OSError from the loader, so each step converts what it raises.
        try:
            if redist_dir is None:
                self._openni2.initialize()
            else:
                self._openni2.initialize(redist_dir)
            self._initialized = True
        except Exception as exc:
            raise DeviceConnectionError(
                f"cannot load the OpenNI2 runtime{'' if redist_dir is None else ' from ' + redist_dir}: {exc}; "
                f"install Orbbec's OpenNI SDK and pass its Redist folder") from None
        try:
            device_cls = self._openni2.Device
            self._device = device_cls.open_any() if oni_file is None else device_cls.open_file(oni_file.encode())
        except Exception as exc:
            self.close()
            raise DeviceConnectionError(
                f"no Astra found by OpenNI2 ({exc}): is it plugged in, and do the udev rules allow access?") from None
        try:
            stream = self._device.create_depth_stream()
            stream.set_video_mode(c_api.OniVideoMode(
                pixelFormat=c_api.OniPixelFormat.ONI_PIXEL_FORMAT_DEPTH_1_MM,
                resolutionX=camera.width_px, resolutionY=camera.height_px, fps=DEPTH_FPS))
            stream.start()
            self._stream = stream
        except Exception as exc:
            self.close()
            raise DeviceConnectionError(
                f"the Astra refused a {camera.width_px}x{camera.height_px} DEPTH_1_MM stream at {DEPTH_FPS} fps: "
                f"{exc}") from None

    def read(self, timeout_s: float = 2.0) -> DepthImage:
        """The next depth frame (uint16 mm); DeviceTimeoutError if none within ``timeout_s`` s."""
        if self._stream is None:
            raise DeviceConnectionError("the Astra depth stream is closed")
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeoutError(f"the Astra sent no depth frame within {timeout_s:g} s")
            try:
                ready = self._openni2.wait_for_any_stream([self._stream], remaining)
                if ready is None:
                    continue
                frame = self._stream.read_frame()
                index = int(frame.frameIndex)
                if index == self._last_index:
                    continue
                depth = np.frombuffer(frame.get_buffer_as_uint16(), dtype=np.uint16).copy()
                width, height = int(frame.width), int(frame.height)
            except Exception as exc:  # OpenNIError: device unplugged, stream stopped
                raise DeviceConnectionError(f"reading the Astra failed: {exc}") from None
            self._last_index = index
            if depth.size != width * height:
                raise DeviceConnectionError(f"the Astra sent {depth.size} pixels for a {width}x{height} frame")
            # stamp with the host's clock: the device's own timestamp is not on the epoch clock
            return DepthImage(depth_mm=depth.reshape(height, width), camera=self.camera,
                              stamp_ns=time.time_ns(), frame_seq=index, source="astra")

    def close(self) -> None:
        """Stop the stream, close the device and unload OpenNI2; safe to call twice."""
        stream, device = self._stream, self._device
        unload = self._openni2.unload if self._initialized else None
        self._stream = self._device = None
        self._initialized = False
        for what, action in (("stop stream", getattr(stream, "stop", None)),
                             ("close device", getattr(device, "close", None)),
                             ("unload OpenNI2", unload)):
            if action is None:
                continue
            try:
                action()
            except Exception as exc:  # already gone (unplugged): nothing left to release
                log.warning("Astra %s: %s", what, exc)

    def __enter__(self) -> AstraOpenNI2:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
