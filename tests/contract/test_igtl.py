"""OpenIGTLink IMAGE on the real wire: the emulator against pyigtl's client, a raw socket and our client."""

from __future__ import annotations

import itertools
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import crcmod  # type: ignore[import-untyped]
import numpy as np
import pyigtl
import pytest

from imaging_host.probe.frame_clock import MIN_STEADY_FRAMES
from imaging_host.probe.igtl import IgtlProbeClient, ProbeFrame
from imaging_host.thickness import measure_thickness
from shared_schema.endpoints import IgtlEndpoint
from shared_schema.errors import DeviceConnectionError
from shared_schema.messages import Target
from shared_schema.robot import Robot, load_robot
from sim_devices.emulators.bmode import DEFAULT_DEPTH_MM, DEFAULT_N_LINES, layered_profiles
from sim_devices.emulators.bmode import no_contact_profiles as no_contact
from sim_devices.emulators.igtl import IgtlEmulator, image_message_bytes
from sim_devices.emulators.scanner import FrameTruthWriter
from sim_devices.truth import TruthLog, read_truth
from sim_devices.world.build import UsTimingBuild
from sim_devices.world.interfaces import FixedScene, Tissue, WorldSnapshot
from sim_devices.world.mechanism import StaticMotors
from sim_devices.world.model import World
from sim_devices.world.sensor_models import UsFrameTiming
from sim_devices.world.subject import TOP_Y_MM, draw_subject
from sim_devices.world.tissue import DISPLAY_SPEED_M_S, SPEED_OF_SOUND_M_S

FAT_MM, MUSCLE_MM = 7.0, 24.0
SHOWN_MUSCLE = DISPLAY_SPEED_M_S / SPEED_OF_SOUND_M_S[Tissue.MUSCLE]  # a scanner shows muscle this much thinner
CRC64 = crcmod.mkCrcFun(0x142F0E1EBA9EA3693, rev=False, initCrc=0, xorOut=0)  # ECMA-182, as the spec says


class LayeredWorld:
    """A WorldView of a probe resting on flat skin/fat/muscle/bone; remembers every snapshot time handed out."""

    def __init__(self) -> None:
        self.contact = True
        self.frame_period_s: float | None = None   # set: snapshots on a steady grid of this period (s)
        self._t0_s: float | None = None
        self.stamps_s: list[float] = []
        self._lock = threading.Lock()

    def snapshot(self) -> WorldSnapshot:
        t = time.time()
        if self.frame_period_s is not None:   # on the slots of a probe's own clock
            # the grid half a period before the first read: a later read is ±half a period as late
            self._t0_s = t - 0.5 * self.frame_period_s if self._t0_s is None else self._t0_s
            t = self._t0_s + math.floor((t - self._t0_s) / self.frame_period_s + 1e-6) * self.frame_period_s
        with self._lock:
            self.stamps_s.append(t)
        return WorldSnapshot(
            t_s=t, z_mm=100.0, theta_deg=90.0, r_mm=10.0, psi_deg=0.0, psi_motor_deg=0.0, contact=self.contact,
            force_n=2.5 if self.contact else 0.0, indentation_mm=1.0 if self.contact else None,
            contact_x_mm=0.0, contact_y_mm=0.0, normal_error_deg=0.0,
            muscle_thickness_mm=MUSCLE_MM if self.contact else None, probe_x_mm=0.0, probe_y_mm=60.0,
            probe_axis_deg=-90.0, sensor_force_n=(0.0, 0.0, 2.5), sensor_torque_nm=(0.0, 0.0, 0.0),
            frame_tilt_deg=0.0, faults=())

    def scan_scene(self) -> tuple[WorldSnapshot, FixedScene]:
        snap = self.snapshot()
        n_lines, aperture_mm = DEFAULT_N_LINES, load_robot().probe_aperture_mm
        if not snap.contact:
            return snap, FixedScene(no_contact(n_lines))
        return snap, FixedScene(layered_profiles(fat_mm=FAT_MM, muscle_mm=MUSCLE_MM, n_lines=n_lines,
                                                 aperture_mm=aperture_mm))

    def stamps_ns(self) -> list[int]:
        with self._lock:
            return [round(t * 1e9) for t in self.stamps_s]


@pytest.fixture
def robot() -> Robot:
    return load_robot()


@pytest.fixture
def world() -> LayeredWorld:
    return LayeredWorld()


@pytest.fixture
def emulator(world: LayeredWorld, robot: Robot) -> Iterator[IgtlEmulator]:
    with IgtlEmulator(world, robot, fps=30.0, depth_mm=60.0, seed=1) as emu:
        yield emu


@pytest.fixture
def make_client() -> Iterator[Callable[..., IgtlProbeClient]]:
    clients: list[IgtlProbeClient] = []

    def make(port: int, **kw: object) -> IgtlProbeClient:
        client = IgtlProbeClient("127.0.0.1", port, **kw)  # type: ignore[arg-type]
        clients.append(client)
        client.start()
        return client

    yield make
    for c in clients:
        c.close()


def _frames(client: IgtlProbeClient, n: int, timeout_s: float = 20.0) -> list[ProbeFrame]:
    out: list[ProbeFrame] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        f = client.get(timeout_s=0.5)
        if f is not None:
            out.append(f)
    assert len(out) == n, f"only {len(out)} of {n} frames within {timeout_s} s"
    return out


def _wait(cond: Callable[[], bool], timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.02)


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        assert chunk, "server closed the connection"
        buf += chunk
    return bytes(buf)


@pytest.mark.timeout(60)
def test_raw_wire_is_openigtlink_image(emulator: IgtlEmulator, world: LayeredWorld) -> None:
    """Parse the stream by the spec alone: 58-byte big-endian header, CRC-64, IMAGE body header, pixels."""
    with socket.create_connection(("127.0.0.1", emulator.port), timeout=20.0) as sock:
        header = _recv_exact(sock, 58)
        version, mtype, device, sec, frac, body_size, crc = struct.unpack(">H12s20sIIQQ", header)
        body = _recv_exact(sock, body_size)
    assert version == 1
    assert mtype.rstrip(b"\0") == b"IMAGE"
    assert device.rstrip(b"\0") == b"Image_Reference"
    assert CRC64(body) == crc
    (v, comps, scalar, endian, coord, ri, rj, rk, *floats) = struct.unpack(">HBBBBHHH12f", body[:60])
    d0 = struct.unpack(">6H", body[60:72])
    assert (v, comps, scalar, endian, coord) == (1, 1, 3, 2, 2)  # uint8 scalar, little-endian pixels, LPS
    assert (ri, rj, rk) == (127, 512, 1)                          # i = lines, j = axial samples, one slice
    assert d0 == (0, 0, 0, 127, 512, 1)
    t_vec, s_vec = np.array(floats[0:3]), np.array(floats[3:6])
    assert np.linalg.norm(t_vec) == pytest.approx(38.0 / 126, rel=1e-6)
    assert np.linalg.norm(s_vec) == pytest.approx(60.0 / 512, rel=1e-6)
    assert len(body) - 72 == 127 * 512
    stamp_ns = sec * 1_000_000_000 + round(frac * 1e9 / 2**32)
    assert min(abs(stamp_ns - s) for s in world.stamps_ns()) < 1_000  # the snapshot time (sub-µs)


@pytest.mark.timeout(60)
def test_pyigtl_client_receives_images(emulator: IgtlEmulator, world: LayeredWorld) -> None:
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=emulator.port)
    try:
        message = client.wait_for_message("Image_Reference", timeout=20)
    finally:
        client.stop()
    assert message is not None
    assert message.image.shape == (1, 512, 127)
    assert message.image.dtype == np.uint8
    matrix = np.asarray(message.ijk_to_world_matrix)
    assert np.linalg.norm(matrix[:3, 0]) == pytest.approx(emulator.lateral_spacing_mm, rel=1e-6)
    assert np.linalg.norm(matrix[:3, 1]) == pytest.approx(emulator.axial_spacing_mm, rel=1e-6)
    assert min(abs(message.timestamp - s) for s in world.stamps_s) < 1e-5


@pytest.mark.timeout(60)
def test_production_client_frames(emulator: IgtlEmulator, world: LayeredWorld,
                                  make_client: Callable[..., IgtlProbeClient]) -> None:
    seen: list[ProbeFrame] = []
    client = make_client(emulator.port, device_name="Image_Reference", on_frame=seen.append, queue_size=64)
    frames = _frames(client, 10)
    stamps = world.stamps_ns()
    for f in frames:
        assert f.image.shape == (512, 127) and f.image.dtype == np.uint8
        assert f.axial_spacing_mm == pytest.approx(60.0 / 512, rel=1e-6)
        assert f.lateral_spacing_mm == pytest.approx(38.0 / 126, rel=1e-6)
        assert f.device_name == "Image_Reference"
        assert min(abs(f.stamp_ns - s) for s in stamps) < 1_000
        assert f.received_ns >= f.stamp_ns
    assert [f.seq for f in frames] == list(range(10))
    assert all(b.stamp_ns > a.stamp_ns for a, b in itertools.pairwise(frames))
    assert len(seen) >= 10 and seen[0] is frames[0]
    # end to end: the thickness in a received frame is the world's
    est = measure_thickness(frames[-1].image, frames[-1].axial_spacing_mm, frames[-1].lateral_spacing_mm,
                            target=Target.PHANTOM)   # a layered world with no femur: a phantom's deep boundary
    assert est.accepted, est.reason
    assert est.thickness_mm == pytest.approx(MUSCLE_MM * SHOWN_MUSCLE, abs=0.5)  # displayed at 1540 m/s
    stats = client.stats()
    assert stats.connected and stats.frames_received >= 10 and stats.decode_errors == 0


@pytest.mark.timeout(60)
def test_no_contact_frames_arrive_dark_and_are_rejected(emulator: IgtlEmulator, world: LayeredWorld,
                                                        make_client: Callable[..., IgtlProbeClient]) -> None:
    world.contact = False
    client = make_client(emulator.port)
    frame = _frames(client, 3)[-1]
    assert float(frame.image.mean()) < 25.0
    assert not measure_thickness(frame.image, frame.axial_spacing_mm, frame.lateral_spacing_mm).accepted


@pytest.mark.timeout(60)
def test_every_client_gets_the_stream(emulator: IgtlEmulator, make_client: Callable[..., IgtlProbeClient]) -> None:
    a, b = make_client(emulator.port), make_client(emulator.port)
    _frames(a, 2)
    _frames(b, 2)
    _wait(lambda: emulator.counters().clients_connected == 2)
    # once both are connected, both get the same frames (same acquisition stamps)
    fa, fb = _frames(a, 10), _frames(b, 10)
    common = {f.stamp_ns for f in fa} & {f.stamp_ns for f in fb}
    assert len(common) >= 5
    assert emulator.counters().clients_total == 2


@pytest.mark.timeout(60)
def test_stall_is_counted_as_missed_frames(emulator: IgtlEmulator, make_client: Callable[..., IgtlProbeClient]) -> None:
    client = make_client(emulator.port, expected_fps=30.0)
    _frames(client, 5)
    stall_ns = time.time_ns()
    emulator.stall(True)
    time.sleep(1.0)
    _wait(lambda: emulator.counters().frames_stalled >= 20)
    emulator.stall(False)
    stalled = emulator.counters().frames_stalled
    # the first frame stamped after the stall began is the first one rendered after it: its gap covers
    # the stall (frames queued before it may carry the small gaps of a loaded machine; they are older)
    gap: ProbeFrame | None = None
    deadline = time.monotonic() + 20.0
    while gap is None and time.monotonic() < deadline:
        f = client.get(timeout_s=0.5)
        if f is not None and f.stamp_ns > stall_ns:
            gap = f
    assert gap is not None, "no frame after the stall"
    # the gap in the header timestamps covers the stalled slots (± scheduling slack of the loaded machine)
    assert gap.frames_missed >= stalled - 2
    assert client.stats().frames_missed >= gap.frames_missed
    counters = emulator.counters()
    assert gap.frames_missed <= counters.frames_stalled + counters.slots_skipped + 5


@pytest.mark.timeout(60)
def test_client_reconnects_after_the_server_restarts(world: LayeredWorld, robot: Robot,
                                                     make_client: Callable[..., IgtlProbeClient]) -> None:
    first = IgtlEmulator(world, robot, seed=2)
    first.start()
    port = first.port
    second: IgtlEmulator | None = None
    try:
        client = make_client(port, retry_s=0.05)
        _frames(client, 3)
        first.stop()
        _wait(lambda: not client.connected)
        second = IgtlEmulator(world, robot, port=port, seed=3)
        second.start()
        _wait(lambda: client.connected)
        while client.get(timeout_s=0.0) is not None:
            pass  # drain frames from the first server
        frames = _frames(client, 3)
        # ≥: a reconnect can land in the old listener's backlog in the instant it closes (then reset)
        assert client.stats().connects >= 2
        assert frames[-1].stamp_ns > 0
    finally:
        first.stop()
        if second is not None:
            second.stop()


@pytest.mark.timeout(30)
def test_nothing_listening_is_a_connection_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # free, and nobody listens once closed
    client = IgtlProbeClient("127.0.0.1", port, connect_timeout_s=0.3)
    try:
        with pytest.raises(DeviceConnectionError, match=f"127.0.0.1:{port}"):
            client.start()
    finally:
        client.close()
        client.close()  # idempotent


@pytest.fixture
def raw_server() -> Iterator[Callable[[bytes], int]]:
    """A TCP server that sends given bytes to its one client and then holds the connection open."""
    stop = threading.Event()
    threads: list[threading.Thread] = []
    socks: list[socket.socket] = []

    def serve(payload: bytes) -> int:
        listener = socket.create_server(("127.0.0.1", 0))
        socks.append(listener)

        def run() -> None:
            conn, _ = listener.accept()
            socks.append(conn)
            conn.sendall(payload)
            stop.wait(30.0)

        t = threading.Thread(target=run, daemon=True)
        threads.append(t)
        t.start()
        return int(listener.getsockname()[1])

    yield serve
    stop.set()
    for t in threads:
        t.join(timeout=5.0)
    for s in socks:
        s.close()


@pytest.mark.timeout(60)
def test_corrupt_and_foreign_messages_are_counted_not_delivered(
        raw_server: Callable[[bytes], int], make_client: Callable[..., IgtlProbeClient]) -> None:
    image = np.full((64, 31), 100, np.uint8)
    good = image_message_bytes(image, 0.2, 0.5, 1_700_000_000.25)
    corrupt = bytearray(good)
    corrupt[-1] ^= 0xFF  # last pixel: CRC no longer matches
    other = pyigtl.TransformMessage(np.eye(4), device_name="Probe").pack()
    port = raw_server(bytes(corrupt) + other + good)
    client = make_client(port)
    frame = _frames(client, 1)[0]
    assert frame.image.shape == (64, 31) and int(frame.image[-1, -1]) == 100
    assert frame.axial_spacing_mm == pytest.approx(0.2, rel=1e-6)
    assert frame.lateral_spacing_mm == pytest.approx(0.5, rel=1e-6)
    assert frame.stamp_ns == pytest.approx(1_700_000_000_250_000_000, abs=1_000)
    _wait(lambda: client.stats().other_messages == 1)
    stats = client.stats()
    assert stats.decode_errors == 1 and stats.frames_received == 1


@pytest.mark.timeout(60)
def test_a_failing_callback_does_not_stop_the_stream(emulator: IgtlEmulator,
                                                     make_client: Callable[..., IgtlProbeClient]) -> None:
    def bad(_: ProbeFrame) -> None:
        raise RuntimeError("consumer bug")

    client = make_client(emulator.port, on_frame=bad, queue_size=2)
    _wait(lambda: client.stats().callback_errors >= 6)
    stats = client.stats()
    assert stats.frames_received >= 6
    assert stats.frames_dropped >= 1  # nobody read the queue of 2: oldest frames pushed out
    assert len(_frames(client, 2)) == 2


@pytest.mark.timeout(60)
def test_callback_only_client_has_no_queue(emulator: IgtlEmulator, make_client: Callable[..., IgtlProbeClient]) -> None:
    seen: list[ProbeFrame] = []
    client = make_client(emulator.port, on_frame=seen.append)
    _wait(lambda: len(seen) >= 3)
    assert client.stats().frames_dropped == 0
    with pytest.raises(RuntimeError):
        client.get(timeout_s=0.0)


def test_emulator_lifecycle(world: LayeredWorld, robot: Robot) -> None:
    emu = IgtlEmulator(world, robot)
    emu.stop()  # before start: harmless
    emu = IgtlEmulator(world, robot)
    emu.start()
    try:
        assert emu.endpoint() == IgtlEndpoint(host="127.0.0.1", port=emu.port)
        with pytest.raises(RuntimeError):
            emu.start()
    finally:
        emu.stop()
        emu.stop()
    with pytest.raises(ValueError):
        IgtlEmulator(world, robot, fps=0.0)


class _BrokenWorld(LayeredWorld):
    """A world whose scene the render process cannot render (no scan lines at all)."""

    def scan_scene(self) -> tuple[WorldSnapshot, FixedScene]:
        return self.snapshot(), FixedScene(())


@pytest.mark.timeout(60)
def test_render_errors_are_counted_and_the_server_keeps_serving(
        robot: Robot, make_client: Callable[..., IgtlProbeClient]) -> None:
    with IgtlEmulator(_BrokenWorld(), robot) as emu:
        client = make_client(emu.port)
        _wait(lambda: emu.counters().render_errors >= 3)
        assert "the scene has 0 scan lines" in emu.last_error   # raised in the render process, told here
        assert client.connected and client.stats().frames_received == 0


@pytest.mark.timeout(60)
def test_header_version_2_with_metadata_is_read(raw_server: Callable[[bytes], int],
                                                make_client: Callable[..., IgtlProbeClient]) -> None:
    """PlusServer (OpenIGTLink 3) sends version-2 headers: extended header + metadata after the content."""
    image = np.arange(40 * 20, dtype=np.uint8).reshape(1, 40, 20)
    message = pyigtl.ImageMessage(image, ijk_to_world_matrix=np.diag([0.3, 0.1, 1.0, 1.0]),
                                  timestamp=1_700_000_001.5, device_name="Image_Reference")
    message.header_version = 2
    message.metadata = {"ProbeId": "SP-L01", "DepthMm": "60"}
    port = raw_server(message.pack())
    frame = _frames(make_client(port, device_name="Image_Reference"), 1)[0]
    assert np.array_equal(frame.image, image[0])
    assert frame.axial_spacing_mm == pytest.approx(0.1, rel=1e-6)
    assert frame.lateral_spacing_mm == pytest.approx(0.3, rel=1e-6)
    assert frame.stamp_ns == pytest.approx(1_700_000_001_500_000_000, abs=1_000)


@pytest.mark.timeout(60)
def test_end_to_end_with_the_simulated_world(robot: Robot, make_client: Callable[..., IgtlProbeClient]) -> None:
    """The rig's world (ham-gelatin phantom, probe pressed on near the normal) → IMAGE → client → thickness."""
    from sim_devices.world.mechanism import StaticMotors
    from sim_devices.world.model import World
    from sim_devices.world.phantom import load_phantom

    clock_s = [1.8e9]
    world = World(robot, load_phantom("ham_gelatin"), StaticMotors(robot, z=105.4, theta=90.0, r=29.5, psi=0.0),
                  clock=lambda: clock_s[0])
    for _ in range(6):  # settle the indentation-rate estimate (the world is not running its own thread)
        clock_s[0] += 1.0
        world.step()
    snap = world.snapshot()
    assert snap.contact and snap.muscle_thickness_mm is not None
    with IgtlEmulator(world, robot, seed=4) as emu:
        frames = _frames(make_client(emu.port), 3)
    for f in frames:
        assert f.stamp_ns == round(snap.t_s * 1e9) or abs(f.stamp_ns - snap.t_s * 1e9) < 1_000
        est = measure_thickness(f.image, f.axial_spacing_mm, f.lateral_spacing_mm, target=Target.PHANTOM)  # the ham
        assert est.accepted, est.reason
        assert est.thickness_mm == pytest.approx(snap.muscle_thickness_mm, abs=0.3)


@pytest.mark.timeout(240)
def test_every_received_frame_joins_its_truth_line(robot: Robot, tmp_path: Path,
                                                   make_client: Callable[..., IgtlProbeClient]) -> None:
    """A drawn subject under the probe: each frame the client decodes has one truth line (by its stamp),
    and the image shows the two boundaries where that line says."""
    subject = draw_subject(1234)
    world = World(robot, subject.phantom(), StaticMotors(robot, z=95.0, theta=90.0, r=TOP_Y_MM - 2.0, psi=0.0))
    log = TruthLog(tmp_path / "truth.jsonl")
    log.start()
    world.start()
    try:
        writer = FrameTruthWriter(log.push_line, world.phantom, DEFAULT_DEPTH_MM)
        with IgtlEmulator(world, robot, fps=30.0, seed=5, on_frame=writer) as emu:
            frames = _frames(make_client(emu.port), 4, timeout_s=90.0)  # a loaded machine renders slowly
    finally:
        world.stop()
        log.close()
    lines: dict[int, list[dict[str, object]]] = {}
    for line in read_truth(tmp_path / "truth.jsonl").frames:
        lines.setdefault(int(line["stamp_ns"]), []).append(line)
    numbers = []
    for f in frames:
        assert f.axial_spacing_mm == pytest.approx(DEFAULT_DEPTH_MM / 512)  # the probe's depth, in the message
        (line,) = lines[f.stamp_ns]
        numbers.append(int(line["frame"]))  # type: ignore[call-overload]
        assert line["contact"] is True and line["femur_in_view"] is True
        sup, deep = float(line["superficial_depth_mm"]), float(line["deep_depth_mm"])  # type: ignore[arg-type]
        assert line["muscle_thickness_mm"] == pytest.approx(deep - sup)
        profile = f.image[:, 58:69].astype(float).mean(axis=1)
        dz = f.axial_spacing_mm
        muscle = float(np.median(profile[round((sup + 2.0) / dz):round((deep - 2.0) / dz)]))
        for depth in (sup, deep):
            window = profile[round((depth - 0.4) / dz):round((depth + 0.4) / dz) + 1]
            assert window.max() > muscle + 40.0, depth
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)


@pytest.mark.timeout(60)
def test_the_probe_pcs_scattered_stamps_come_out_steady(world: LayeredWorld, robot: Robot,
                                                        make_client: Callable[..., IgtlProbeClient]) -> None:
    """A probe PC that stamps frames 40 ± 4 ms after acquisition, 2 ms off: the client's steady stamps are
    the acquisition times plus the mean delay, the scatter fitted out (frame_clock.py)."""
    latency_s, jitter_s, offset_s = 0.040, 0.004, 0.002
    timing = UsFrameTiming(UsTimingBuild(latency_s=latency_s, jitter_s=jitter_s, clock_offset_s=offset_s), seed=5)
    # the probe acquires on its own clock: its acquisition instant is the frame slot, however late this
    # test process's frame thread reads the world on a loaded machine
    world.frame_period_s = 1 / 30
    with IgtlEmulator(world, robot, fps=30.0, depth_mm=60.0, seed=1, timing=timing) as emu:
        client = make_client(emu.port)
        frames = _frames(client, 120)
    acquired = np.array(world.stamps_ns())
    delay_ns = (latency_s + offset_s) * 1e9
    raw, steady = [], []
    for f in frames[MIN_STEADY_FRAMES + 10:]:
        # each frame's own acquisition: the snapshot nearest its stamp less the mean delay (±4 ms of a 33 ms period)
        t = acquired[np.argmin(np.abs(acquired - (f.stamp_ns - delay_ns)))]
        raw.append((f.stamp_ns - t - delay_ns) / 1e6)
        steady.append((f.steady_stamp_ns - t - delay_ns) / 1e6)
    raw_rms, steady_rms = float(np.sqrt(np.mean(np.square(raw)))), float(np.sqrt(np.mean(np.square(steady))))
    assert raw_rms > 2.5, f"the emulator's stamps scatter by {raw_rms:.2f} ms RMS: the timing model is not in effect"
    # what is left is the fit's own error (~1 ms) and the emulator's scheduling of its frames on a loaded machine
    assert steady_rms < 0.6 * raw_rms, f"steady stamps {steady_rms:.2f} ms RMS against the probe's {raw_rms:.2f} ms"
    assert sum(f.frames_missed for f in frames[1:]) <= emu.counters().slots_skipped + 1
