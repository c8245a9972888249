"""The Astra Mini S depth camera, emulated: the phantom ray-cast from the camera pose, on Zenoh.

Scene: the phantom as its cross-section extruded over its length (side surface plus the two flat
end faces) resting on a table, the plane ``y = phantom.floor_y_mm`` that fills the rest of the
view, and the calibration sphere on the probe clip (``[calibration_target]`` of the robot
description, where the world's true joints and H put it), drawn over each frame. The robot's own
frame and the probe are not rendered (they sit beside the cut plane the imaging host uses, and a
real rig masks them out too).

Pixels: pinhole intrinsics and pose of the camera *as built* (``Build.true_camera``: the
description's pose moved by the drawn error, the focal length off by the drawn scale; the
description's own camera without a build); the depth of a pixel is the camera-frame z (mm) of
the first surface its ray meets. What the camera *reports* (DepthFrame, CameraInfo) are the
factory intrinsics of the description — never the true pose or the true focal length.

No data (0) when the surface is out of range (0.35–1.0 m) or seen at a grazing angle: beyond
``GRAZING_DROP_DEG`` always, between ``GRAZING_START_DEG`` and that with a probability rising
linearly (structured light loses its pattern there); with a build also in the projector's
shadow, and at depth edges (holes, flying pixels: ``sim_devices.world.sensor_models``). Axial noise, Nguyen,
Izadi & Lovell 2012 (docs/protocols.md §5): σ_z(z) = 1.2 + 1.9·((z − 400)/1000)² mm, z in mm,
fresh each frame; with a build, plus the unit's static bias field, which averaging keeps.

The scene only changes with a fault (``patient_move``), so the clean image is rendered once per
scene (at most every ``RERENDER_MIN_S`` while it moves) and each frame adds fresh noise and
fresh dropouts to it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
import zenoh

from shared_schema.codec import encode
from shared_schema.keys import Keys
from shared_schema.messages import CameraInfo, DepthFrame
from shared_schema.robot import CameraSpec, Robot
from shared_schema.threads import Service, Workers, background_realtime
from shared_schema.transport import ENCODING
from sim_devices.world.build import Build
from sim_devices.world.phantom import Phantom, line_ellipse_roots
from sim_devices.world.sensor_models import EDGE_FLY_P, EDGE_HOLE_P, StructuredLightError

log = logging.getLogger(__name__)

DEFAULT_FPS = 30.0
GRAZING_START_DEG = 65.0
GRAZING_DROP_DEG = 78.0
NOISE_BASE_MM = 1.2          # σ_z at 0.4 m
NOISE_QUAD_PER_MM = 1.9e-6   # 0.0019 m⁻¹ → 1.9e-6 mm⁻¹ on (z − 400 mm)²
NOISE_REF_MM = 400.0
INFO_PERIOD_S = 1.0          # CameraInfo is re-sent this often, for late subscribers
RERENDER_MIN_S = 0.5         # a moving scene is re-rendered at most this often (a render is ~0.1 s)
SENDER = "rig.astra"

FloatImage = npt.NDArray[np.float64]
DepthImage = npt.NDArray[np.uint16]


def sigma_z_mm(depth_mm: npt.NDArray[np.float64] | float) -> npt.NDArray[np.float64] | float:
    """Axial noise σ (mm) of a structured-light depth at ``depth_mm`` (mm)."""
    return NOISE_BASE_MM + NOISE_QUAD_PER_MM * (np.asarray(depth_mm) - NOISE_REF_MM) ** 2


@dataclass(frozen=True)
class CleanDepth:
    """A noiseless render: depth (mm, NaN = no surface) and the cosine of the incidence angle."""

    depth_mm: FloatImage
    cos_incidence: FloatImage


def camera_rays(robot: Robot) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Camera centre (3,) and per-pixel ray directions (h, w, 3) in robot coordinates, scaled so
    that the camera-frame z component is 1 (so the ray parameter *is* the depth in mm)."""
    cam = robot.camera
    u = (np.arange(cam.width_px) - cam.cx_px) / cam.fx_px
    v = (np.arange(cam.height_px) - cam.cy_px) / cam.fy_px
    uu, vv = np.meshgrid(u, v)
    rays_cam = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    rot = np.asarray(robot.camera.rotation, dtype=float)  # columns: camera axes in robot coords
    return np.asarray(cam.position_mm, dtype=float), rays_cam @ rot.T


def render_clean(robot: Robot, phantom: Phantom) -> CleanDepth:
    """Ray-cast the phantom and its table from the camera: depth (mm, NaN = miss) and cos(incidence)."""
    origin, d = camera_rays(robot)
    ox, oy, oz = origin
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    shape = dx.shape
    best = np.full(shape, np.inf)
    nrm = np.zeros((*shape, 3))

    def take(t: npt.NDArray[np.float64], hit: npt.NDArray[np.bool_], normal: npt.NDArray[np.float64]) -> None:
        """Keep the hits ``t`` (mm along the ray) nearer than what was found so far."""
        closer = hit & (t > 0.0) & (t < best)
        best[closer] = t[closer]
        nrm[closer] = normal[closer] if normal.ndim == 3 else normal

    # side surface: the 2-D ray in X-Y against the ellipse, kept where Z lies within the length
    t_in, _ = line_ellipse_roots(np.full(shape, ox - phantom.center_x_mm), np.full(shape, oy - phantom.center_y_mm),
                                 dx, dy, phantom.semi_x_mm, phantom.semi_y_mm)
    t_in = t_in.reshape(shape)
    with np.errstate(invalid="ignore"):
        z_hit = oz + t_in * dz
        on_side = np.isfinite(t_in) & (z_hit >= phantom.z_min_mm) & (z_hit <= phantom.z_max_mm)
    hx = ox + np.nan_to_num(t_in) * dx - phantom.center_x_mm
    hy = oy + np.nan_to_num(t_in) * dy - phantom.center_y_mm
    side_n = np.stack([hx / phantom.semi_x_mm ** 2, hy / phantom.semi_y_mm ** 2, np.zeros(shape)], axis=-1)
    side_n /= np.maximum(np.linalg.norm(side_n, axis=-1, keepdims=True), 1e-12)
    take(np.nan_to_num(t_in, nan=-1.0), on_side, side_n)

    # end faces: the planes z = z_min (normal −Z) and z = z_max (+Z), inside the cross-section
    for z_cap, sign in ((phantom.z_min_mm, -1.0), (phantom.z_max_mm, 1.0)):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z_cap - oz) / dz
        t = np.nan_to_num(t, nan=-1.0, posinf=-1.0, neginf=-1.0)
        cx_ = (ox + t * dx - phantom.center_x_mm) / phantom.semi_x_mm
        cy_ = (oy + t * dy - phantom.center_y_mm) / phantom.semi_y_mm
        take(t, cx_ * cx_ + cy_ * cy_ <= 1.0, np.array([0.0, 0.0, sign]))

    # the table
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = (phantom.floor_y_mm - oy) / dy
    take(np.nan_to_num(t_table, nan=-1.0, posinf=-1.0, neginf=-1.0), np.ones(shape, dtype=bool),
         np.array([0.0, 1.0, 0.0]))

    depth = np.where(np.isfinite(best), best, np.nan)
    ray_len = np.linalg.norm(d, axis=-1)
    cos_inc = np.abs(np.sum(d * nrm, axis=-1)) / ray_len
    return CleanDepth(depth_mm=depth, cos_incidence=cos_inc)


class DepthNoise:
    """Per-frame noise and dropouts for one clean render (precomputed maps, fresh draws per frame).

    With a :class:`~sim_devices.world.sensor_models.StructuredLightError` (the unit as built) the
    render also gets the unit's static bias field (added once, so averaging frames keeps it), its
    projector shadows (no data) and, each frame, holes and flying pixels at depth edges.
    """

    def __init__(self, robot: Robot, clean: CleanDepth, error: StructuredLightError | None = None) -> None:
        cam = robot.camera
        depth = clean.depth_mm
        valid = np.isfinite(depth) & (depth >= cam.min_range_mm) & (depth <= cam.max_range_mm)
        incidence_deg = np.degrees(np.arccos(np.clip(clean.cos_incidence, 0.0, 1.0)))
        valid &= incidence_deg < GRAZING_DROP_DEG
        p_drop = np.clip((incidence_deg - GRAZING_START_DEG) / (GRAZING_DROP_DEG - GRAZING_START_DEG), 0.0, 1.0)
        measured = np.nan_to_num(depth)
        self._edges = np.zeros(0, dtype=np.intp)
        self._edge_other = np.zeros(0, dtype=np.float32)
        if error is not None:
            valid &= ~error.shadow(depth, cam.fx_px)
            measured = measured + np.nan_to_num(error.bias_mm(measured))
            edges, other = error.edges(measured, valid)
            self._edges, self._edge_other = edges, other.astype(np.float32)
        self.valid = valid
        self.clean_f32 = np.where(valid, measured, 0.0).astype(np.float32)
        self.sigma_f32 = np.where(valid, sigma_z_mm(np.nan_to_num(depth)), 0.0).astype(np.float32)
        self._risky = np.flatnonzero(valid & (p_drop > 0.0))   # only these need a dropout draw
        self._risky_p = p_drop.ravel()[self._risky]
        self.clean_u16 = np.rint(self.clean_f32).astype(np.uint16)
        self.clean_half_f32 = self.clean_f32 + np.float32(0.5)

    def frame(self, rng: np.random.Generator) -> DepthImage:
        """One noisy frame (uint16 mm, 0 = no data)."""
        img = rng.standard_normal(self.clean_f32.shape, dtype=np.float32)
        img *= self.sigma_f32
        img += self.clean_half_f32
        # valid depths are 350..1000 mm and σ ≈ 1.2 mm, invalid pixels are exactly 0.5: no clipping
        # is needed, and truncating (clean + 0.5 + noise) rounds to the nearest mm
        out = img.astype(np.uint16)
        if self._risky.size:
            drop = self._risky[rng.random(self._risky.size) < self._risky_p]
            out.ravel()[drop] = 0
        if self._edges.size:
            r = rng.random(self._edges.size)
            fly = (r >= EDGE_HOLE_P) & (r < EDGE_HOLE_P + EDGE_FLY_P)
            own = self.clean_f32.ravel()[self._edges[fly]]
            mix = rng.random(int(fly.sum())).astype(np.float32)
            out.ravel()[self._edges[fly]] = np.rint(own + mix * (self._edge_other[fly] - own)).astype(np.uint16)
            out.ravel()[self._edges[r < EDGE_HOLE_P]] = 0
        return out


def draw_sphere(depth: DepthImage, camera: CameraSpec, centre_mm: tuple[float, float, float], radius_mm: float,
                rng: np.random.Generator | None, error: StructuredLightError | None = None) -> int:
    """Draw a sphere (robot mm) into ``depth`` (uint16 mm, in place) where it is nearer than the scene,
    as ``camera`` (the camera as built: true pose and focal length) sees it, with the axial noise of
    a fresh frame (``rng``; None: none) and the unit's static bias field; the pixels drawn."""
    rot = np.asarray(camera.rotation, dtype=np.float64)        # columns: camera axes in robot coordinates
    c = rot.T @ (np.asarray(centre_mm, dtype=np.float64) - np.asarray(camera.position_mm, dtype=np.float64))
    if not c[2] > radius_mm:
        return 0
    # the sphere's image lies within f·R/(z − R) px of its centre's projection
    u0, v0 = camera.fx_px * c[0] / c[2] + camera.cx_px, camera.fy_px * c[1] / c[2] + camera.cy_px
    reach = max(camera.fx_px, camera.fy_px) * radius_mm / (c[2] - radius_mm) + 2.0
    cols = slice(max(0, int(u0 - reach)), min(camera.width_px, int(u0 + reach) + 2))
    rows = slice(max(0, int(v0 - reach)), min(camera.height_px, int(v0 + reach) + 2))
    if cols.start >= cols.stop or rows.start >= rows.stop:
        return 0
    uu, vv = np.meshgrid((np.arange(cols.start, cols.stop) - camera.cx_px) / camera.fx_px,
                         (np.arange(rows.start, rows.stop) - camera.cy_px) / camera.fy_px)
    # ray t·(u, v, 1): |t·d − c|² = R²; t is the camera-frame depth since d_z = 1
    dd = uu * uu + vv * vv + 1.0
    dc = uu * c[0] + vv * c[1] + c[2]
    disc = dc * dc - dd * (float(c @ c) - radius_mm * radius_mm)
    hit = disc > 0.0
    t = (dc - np.sqrt(np.where(hit, disc, 0.0))) / dd
    if error is not None:
        t = t + error.bias_at_mm(t, rows, cols)
    if rng is not None:
        t = t + rng.standard_normal(t.shape) * sigma_z_mm(t)
    window = depth[rows, cols]
    scene = window.astype(np.float64)
    nearer = hit & ((scene == 0) | (t < scene)) & (t >= camera.min_range_mm) & (t <= camera.max_range_mm)
    window[nearer] = np.rint(t[nearer]).astype(np.uint16)
    return int(nearer.sum())


def render_depth_mm(robot: Robot, phantom: Phantom, rng: np.random.Generator | None = None,
                    noise: bool = True, error: StructuredLightError | None = None) -> DepthImage:
    """One 640×480 depth frame (uint16 mm, 0 = no data) of ``phantom`` seen by ``robot.camera``.

    With ``noise=False`` the image is the clean render rounded to mm (deterministic dropouts only:
    out of range, beyond the grazing limit, and with ``error`` its shadows, plus its bias field).
    """
    model = DepthNoise(robot, render_clean(robot, phantom), error)
    if not noise:
        return model.clean_u16
    return model.frame(rng if rng is not None else np.random.default_rng())


def camera_info(robot: Robot, rig_id: str, seq: int = 0) -> CameraInfo:
    """The CameraInfo message of the robot's camera: factory intrinsics and the *nominal* mount.

    ``robot`` is the robot description (never the build): a depth camera knows its factory
    intrinsics, not where it was mounted, so ``robot_from_camera`` is the drawing's pose; the
    imaging host takes the pose from its own configuration or calibration, never from here.
    """
    cam = robot.camera
    return CameraInfo(rig_id=rig_id, sender=SENDER, seq=seq, stamp_ns=time.time_ns(),
                      width_px=cam.width_px, height_px=cam.height_px, fx_px=cam.fx_px, fy_px=cam.fy_px,
                      cx_px=cam.cx_px, cy_px=cam.cy_px,
                      robot_from_camera=np.asarray(cam.robot_from_camera(), dtype=np.float64))


def _geometry_key(p: Phantom) -> tuple[float, ...]:
    return (p.center_x_mm, p.center_y_mm, p.semi_x_mm, p.semi_y_mm, p.length_mm, p.z_center_mm, p.floor_y_mm)


class AstraEmulator(Service):
    """Publishes depth frames of the current scene on ``Keys(rig).sim_depth`` at ``fps``."""

    def __init__(self, robot: Robot, scene: Callable[[], Phantom], session: zenoh.Session, rig_id: str,
                 fps: float = DEFAULT_FPS, seed: int | None = None, build: Build | None = None,
                 target: Callable[[], tuple[float, float, float]] | None = None) -> None:
        if not fps > 0.0:
            raise ValueError(f"fps must be > 0, got {fps}")
        super().__init__("astra")
        self.robot = robot  # the description: what the camera reports (factory intrinsics)
        # the camera as built renders the scene: its true pose and focal length, its error field
        self._true_robot = robot if build is None else replace(robot, camera=build.true_camera(robot))
        self._error = (None if build is None
                       else StructuredLightError(build.depth, robot.camera.width_px, robot.camera.height_px))
        self.scene = scene
        self.target = target   # where the calibration sphere is now (robot mm), None: not drawn
        self.session = session
        self.keys = Keys(rig_id)
        self.rig_id = rig_id
        self.fps = fps
        self._rng = np.random.default_rng(seed)
        self._stalled = threading.Event()
        self._noise: DepthNoise | None = None
        self._key: tuple[float, ...] | None = None
        self._rendered_at = -math.inf
        self._pub_depth: zenoh.Publisher | None = None
        self._pub_info: zenoh.Publisher | None = None
        self.frames_published = 0
        self.frames_skipped = 0   # no subscriber: the frame was not even noised
        self.info_sent = 0
        self.renders = 0
        self.overruns = 0

    def start(self) -> None:
        """Render the scene and start publishing (daemon thread); after stop() it may start again."""
        if self._workers.stopping:
            self._workers = Workers("astra")  # workers run once; a restart gets fresh ones
        self._check_startable()
        self._refresh()
        self._pub_depth = self.session.declare_publisher(self.keys.sim_depth, encoding=ENCODING)
        self._pub_info = self.session.declare_publisher(self.keys.sim_info, encoding=ENCODING)
        self._workers.start(self._run, "frames", self._workers)

    def _release(self) -> None:
        for pub in (self._pub_depth, self._pub_info):
            if pub is not None:
                pub.undeclare()  # type: ignore[no-untyped-call]
        self._pub_depth = self._pub_info = None

    def stall(self, stalled: bool) -> None:
        """Stop (True) or resume (False) publishing frames, as a hung USB camera would."""
        if stalled:
            self._stalled.set()
        else:
            self._stalled.clear()

    def _refresh(self) -> DepthNoise:
        phantom = self.scene()
        key = _geometry_key(phantom)
        now = time.monotonic()
        if self._noise is None or (key != self._key and now - self._rendered_at >= RERENDER_MIN_S):
            self._noise = DepthNoise(self._true_robot, render_clean(self._true_robot, phantom), self._error)
            self._key = key
            self._rendered_at = now
            self.renders += 1
        return self._noise

    def _run(self, workers: Workers) -> None:
        background_realtime()   # rendering depth is bulk work, not a device's timing (threads.py)
        period = 1.0 / self.fps
        start = time.monotonic()
        next_info = start
        k = 0
        while not workers.stopping:
            k += 1
            delay = start + k * period - time.monotonic()
            if delay > 0.0:
                if workers.stop_event.wait(delay):
                    break
            elif delay < -period:
                self.overruns += 1
            if self._stalled.is_set():
                continue
            try:
                self._publish(next_info)
            except Exception:  # a publishing error must not end the camera silently: log, go on
                log.exception("astra emulator frame failed")
            if time.monotonic() >= next_info:
                next_info = time.monotonic() + INFO_PERIOD_S

    def _publish(self, next_info: float) -> None:
        stamp_ns = time.time_ns()
        pub_depth, pub_info = self._pub_depth, self._pub_info
        assert pub_depth is not None and pub_info is not None
        if time.monotonic() >= next_info:
            pub_info.put(encode(camera_info(self.robot, self.rig_id, seq=self.info_sent)))
            self.info_sent += 1
        # zenoh 1.10's stub says bool, but the property returns a MatchingStatus (always truthy)
        status: object = pub_depth.matching_status
        if not bool(getattr(status, "matching", status)):  # nobody listens: spare noising 300 k pixels
            self.frames_skipped += 1
            return
        noise = self._refresh()
        cam = self.robot.camera
        depth = noise.frame(self._rng)
        if self.target is not None:
            draw_sphere(depth, self._true_robot.camera, self.target(), self.robot.target.radius_mm, self._rng,
                        self._error)
        frame = DepthFrame(rig_id=self.rig_id, sender=SENDER, seq=self.frames_published, stamp_ns=stamp_ns,
                           frame_seq=self.frames_published, depth_mm=depth,
                           fx_px=cam.fx_px, fy_px=cam.fy_px, cx_px=cam.cx_px, cy_px=cam.cy_px)
        pub_depth.put(encode(frame))
        self.frames_published += 1
