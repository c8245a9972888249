"""Contract tests: the Net F/T emulator on its wire protocol, and the production driver against it.

A raw ``struct`` UDP client checks the bytes (PROTOCOLS.md §1); then ``NetFtDriver`` is run
against the emulator. The world is a small in-test ``WorldView`` whose load the test sets.
"""

from __future__ import annotations

import itertools
import socket
import statistics
import struct
import threading
import time
import urllib.request
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from dataclasses import replace

import pytest

from control_host.drivers.netft import NetFtDriver, SequenceTracker, parse_config_xml
from shared_schema.errors import DeviceConnectionError
from shared_schema.robot import Robot, load_robot
from sim_devices.emulators.netft import NetFtEmulator
from sim_devices.world.interfaces import BeamProfile, WorldSnapshot

REQ = struct.Struct(">HHI")
REC = struct.Struct(">3I6i")
CPF = 1_000_000
F_RES = 1.0 / 320.0
T_RES = 1.0 / 64000.0


def snapshot(force_n: tuple[float, float, float] = (0.0, 0.0, 0.0),
             torque_nm: tuple[float, float, float] = (0.0, 0.0, 0.0), tilt_deg: float = 0.0) -> WorldSnapshot:
    """A world state with the given sensor load and frame tilt (everything else neutral)."""
    return WorldSnapshot(t_s=time.time(), z_mm=0.0, theta_deg=90.0, r_mm=60.0, psi_deg=0.0, psi_motor_deg=0.0,
                         contact=False, force_n=0.0, indentation_mm=None, contact_x_mm=None, contact_y_mm=None,
                         normal_error_deg=None, muscle_thickness_mm=None, probe_x_mm=0.0, probe_y_mm=0.0,
                         probe_axis_deg=90.0, sensor_force_n=force_n, sensor_torque_nm=torque_nm,
                         frame_tilt_deg=tilt_deg, faults=())


class SetWorld:
    """A WorldView whose snapshot the test sets (a test input, not a mocked device)."""

    def __init__(self, snap: WorldSnapshot) -> None:
        self._lock = threading.Lock()
        self._snap = snap

    def set(self, snap: WorldSnapshot) -> None:
        with self._lock:
            self._snap = snap

    def snapshot(self) -> WorldSnapshot:
        with self._lock:
            return self._snap

    def beam_profiles(self, n_lines: int, aperture_mm: float, depth_mm: float) -> tuple[BeamProfile, ...]:
        return ()


LOAD_F = (0.5, -1.25, 2.5)
LOAD_T = (0.01, -0.02, 0.003)


@pytest.fixture
def robot() -> Robot:
    return load_robot()


@pytest.fixture
def world() -> SetWorld:
    return SetWorld(snapshot(LOAD_F, LOAD_T))


@pytest.fixture
def emulator(world: SetWorld, robot: Robot) -> Iterator[NetFtEmulator]:
    emu = NetFtEmulator(world, robot, rate_hz=500, buffer_size=5, noise=False)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


@pytest.fixture
def client() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    try:
        yield sock
    finally:
        sock.close()


def send(sock: socket.socket, emu: NetFtEmulator, command: int, count: int = 0, header: int = 0x1234) -> None:
    sock.sendto(REQ.pack(header, command, count), ("127.0.0.1", emu.endpoint().rdt_port))


def recv_records(sock: socket.socket) -> list[tuple[int, ...]]:
    data = sock.recv(65536)
    assert len(data) % 36 == 0 and data
    return [REC.unpack_from(data, i) for i in range(0, len(data), 36)]


def assert_silent(sock: socket.socket, for_s: float = 0.3) -> None:
    sock.settimeout(for_s)
    with pytest.raises(TimeoutError):
        sock.recv(65536)
    sock.settimeout(5.0)


def wait_until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` passes (generous: the box may be loaded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def expected_counts(force: tuple[float, ...], torque: tuple[float, ...]) -> list[int]:
    return [round(round(f / F_RES) * F_RES * CPF) for f in force] + \
           [round(round(t / T_RES) * T_RES * CPF) for t in torque]


# ---------------------------------------------------------------------------------- raw wire


@pytest.mark.timeout(30)
def test_n_records_then_stop_exact_records(emulator: NetFtEmulator, client: socket.socket) -> None:
    send(client, emulator, 0x0002, 7)
    datagrams = [client.recv(65536) for _ in range(7)]
    assert all(len(d) == 36 for d in datagrams)
    records = [REC.unpack(d) for d in datagrams]
    assert [r[0] for r in records] == list(range(1, 8))
    ft_seqs = [r[1] for r in records]
    # 500 Hz records, ft_sequence at 7000/s: 14 internal ticks between records (±1 for rounding;
    # more only where a starved emulator gave up slots).
    steps = [b - a for a, b in itertools.pairwise(ft_seqs)]
    assert all(s >= 13 for s in steps) and 13 <= statistics.median(steps) <= 15
    assert all(r[2] == 0 for r in records)
    assert list(records[0][3:]) == expected_counts(LOAD_F, LOAD_T)
    assert_silent(client)
    # A new request restarts rdt_sequence at 1; ft_sequence keeps running.
    send(client, emulator, 0x0001, 1)
    again = REC.unpack(client.recv(65536))
    assert again[0] == 1 and again[1] > ft_seqs[-1]
    assert_silent(client)


@pytest.mark.timeout(30)
def test_stream_and_stop(emulator: NetFtEmulator, client: socket.socket) -> None:
    send(client, emulator, 0x0002, 0)
    seqs = [REC.unpack(client.recv(65536))[0] for _ in range(50)]
    assert seqs == list(range(1, 51))
    send(client, emulator, 0x0000, 0)
    time.sleep(0.2)  # records already in flight before the stop
    client.settimeout(0.05)
    try:
        while client.recv(65536):
            pass
    except TimeoutError:
        pass
    assert_silent(client)


@pytest.mark.timeout(30)
def test_buffered_mode_packs_buffer_size_records(emulator: NetFtEmulator, client: socket.socket) -> None:
    send(client, emulator, 0x0003, 12)
    sizes, seqs = [], []
    for _ in range(3):
        recs = recv_records(client)
        sizes.append(len(recs))
        seqs += [r[0] for r in recs]
    assert sizes == [5, 5, 2]  # comrdtbsiz = 5; the last datagram holds what is left of N = 12
    assert seqs == list(range(1, 13))
    assert_silent(client)


@pytest.mark.timeout(30)
def test_bias_subtracts_current_load(emulator: NetFtEmulator, client: socket.socket, world: SetWorld) -> None:
    send(client, emulator, 0x0042, 0)
    send(client, emulator, 0x0002, 1)
    assert list(REC.unpack(client.recv(65536))[3:]) == [0] * 6
    world.set(snapshot((LOAD_F[0] + 1.0, LOAD_F[1], LOAD_F[2]), LOAD_T))
    send(client, emulator, 0x0002, 1)
    assert list(REC.unpack(client.recv(65536))[3:]) == [CPF, 0, 0, 0, 0, 0]
    bias = ET.fromstring(_get(emulator, "/netftapi2.xml")).findtext("setbias")
    assert bias == ";".join(str(c) for c in expected_counts(LOAD_F, LOAD_T))


@pytest.mark.timeout(30)
def test_new_client_redirects_stream(emulator: NetFtEmulator, client: socket.socket) -> None:
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    other.settimeout(5.0)
    try:
        send(client, emulator, 0x0002, 0)
        assert REC.unpack(client.recv(65536))[0] == 1
        send(other, emulator, 0x0002, 0)
        assert REC.unpack(other.recv(65536))[0] == 1
        time.sleep(0.1)
        client.settimeout(0.05)
        try:
            while client.recv(65536):
                pass
        except TimeoutError:
            pass
        assert_silent(client)           # the stream now goes to the other client only
        assert REC.unpack(other.recv(65536))[0] > 1
        send(other, emulator, 0x0000)
    finally:
        other.close()


@pytest.mark.timeout(30)
def test_malformed_datagrams_ignored_and_counted(emulator: NetFtEmulator, client: socket.socket) -> None:
    port = emulator.endpoint().rdt_port
    client.sendto(b"\x12\x34\x00", ("127.0.0.1", port))                  # too short
    client.sendto(REQ.pack(0x1234, 2, 0) + b"\0", ("127.0.0.1", port))   # too long
    send(client, emulator, 0x0002, 1, header=0x4321)                      # wrong header
    send(client, emulator, 0x0077, 1)                                     # unknown command
    assert_silent(client)
    send(client, emulator, 0x0002, 1)                                     # still answers
    assert REC.unpack(client.recv(65536))[0] == 1
    counters = emulator.counters
    assert counters.malformed == 4 and counters.requests == 1


@pytest.mark.timeout(30)
def test_stall_stops_records_keeps_socket(emulator: NetFtEmulator, client: socket.socket) -> None:
    send(client, emulator, 0x0002, 0)
    client.recv(65536)
    emulator.stall(True)
    time.sleep(0.1)
    client.settimeout(0.05)
    try:
        while client.recv(65536):
            pass
    except TimeoutError:
        pass
    assert_silent(client)
    emulator.stall(False)
    assert len(client.recv(65536)) == 36
    send(client, emulator, 0x0000)


def _get(emu: NetFtEmulator, path: str) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{emu.endpoint().http_port}{path}", timeout=5) as resp:
        return str(resp.read().decode())


@pytest.mark.timeout(30)
def test_netftapi2_xml_fields(emulator: NetFtEmulator) -> None:
    root = ET.fromstring(_get(emulator, "/netftapi2.xml"))
    tags = {el.tag: el.text for el in root}
    assert tags["cfgcpf"] == "1000000" and tags["cfgcpt"] == "1000000"
    assert tags["scfgfu"] == "N" and tags["scfgtu"] == "N-m" and tags["comrdte"] == "Enabled"
    assert tags["comrdtrate"] == "500" and tags["comrdtbsiz"] == "5"
    assert tags["runstat"] == "0x00000000"
    assert [float(v) for v in (tags["cfgmr"] or "").split(";")] == [12, 12, 12, 0.12, 0.12, 0.12]
    assert [int(v) for v in (tags["runft"] or "").split(";")] == expected_counts(LOAD_F, LOAD_T)
    assert "setbias" in tags
    # comm.cgi changes the rate for the next request.
    root = ET.fromstring(_get(emulator, "/comm.cgi?comrdtrate=250&comrdtbsiz=3"))
    assert root.findtext("comrdtrate") == "250" and root.findtext("comrdtbsiz") == "3"


# ---------------------------------------------------------------------------------- driver


@pytest.fixture
def noisy_emulator(world: SetWorld, robot: Robot) -> Iterator[NetFtEmulator]:
    emu = NetFtEmulator(world, robot, seed=1)  # the robot's 1000 Hz, with noise
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


@pytest.fixture
def driver(noisy_emulator: NetFtEmulator) -> Iterator[NetFtDriver]:
    drv = NetFtDriver.from_endpoint(noisy_emulator.endpoint())
    try:
        yield drv
    finally:
        drv.close()


@pytest.mark.timeout(30)
def test_driver_reads_config_and_world_force(driver: NetFtDriver, world: SetWorld) -> None:
    assert driver.config.counts_per_force == CPF and driver.config.rdt_rate_hz == 1000
    sample = driver.wait_for_sample(5.0)
    # Noise σ = 1 LSB, so 6 LSB is > 5σ; quantisation adds half an LSB.
    for got, want in zip(sample.wrench[:3], LOAD_F, strict=True):
        assert abs(got - want) <= 6.5 * F_RES
    for got, want in zip(sample.wrench[3:], LOAD_T, strict=True):
        assert abs(got - want) <= 6.5 * T_RES
    world.set(snapshot((0.0, 0.0, -3.0), (0.0, 0.0, 0.0)))
    assert wait_until(lambda: abs(driver.wait_for_sample(5.0).fz_n + 3.0) <= 6.5 * F_RES)
    latest = driver.latest()
    assert latest is not None
    assert latest.rdt_sequence > sample.rdt_sequence
    assert latest.recv_epoch_ns > 0 and latest.recv_monotonic_ns >= sample.recv_monotonic_ns


@pytest.mark.timeout(30)
def test_driver_bias(driver: NetFtDriver) -> None:
    driver.wait_for_sample(5.0)
    driver.bias()
    time.sleep(0.1)
    sample = driver.wait_for_sample(5.0)
    assert all(abs(f) <= 6.5 * F_RES for f in sample.wrench[:3])
    assert all(abs(t) <= 6.5 * T_RES for t in sample.wrench[3:])


@pytest.mark.timeout(30)
def test_driver_detects_stall(driver: NetFtDriver, noisy_emulator: NetFtEmulator) -> None:
    driver.wait_for_sample(5.0)
    assert not driver.stale(1.0)
    noisy_emulator.stall(True)
    time.sleep(0.6)
    assert driver.stale(0.3)
    assert driver.latest() is not None  # the last sample is kept, just old
    noisy_emulator.stall(False)
    driver.wait_for_sample(5.0)
    assert not driver.stale(1.0)


@pytest.mark.timeout(30)
def test_driver_counts_lost_records(driver: NetFtDriver, noisy_emulator: NetFtEmulator) -> None:
    driver.wait_for_sample(5.0)
    before = driver.stats
    noisy_emulator.drop(5)
    assert wait_until(lambda: noisy_emulator.counters.records_dropped == 5)
    # Once a record after the gap has arrived, the gap is counted.
    assert wait_until(lambda: driver.stats.lost - before.lost >= 5)
    after = driver.stats
    # Loopback UDP may itself drop on a loaded box; the five injected losses are always seen.
    assert after.lost - before.lost >= 5
    assert after.records > before.records and after.out_of_order == 0


@pytest.mark.timeout(30)
def test_driver_close_stops_stream(noisy_emulator: NetFtEmulator) -> None:
    drv = NetFtDriver.from_endpoint(noisy_emulator.endpoint())
    drv.wait_for_sample(5.0)
    drv.close()
    drv.close()  # idempotent
    time.sleep(0.2)
    sent = noisy_emulator.counters.records_sent
    time.sleep(0.2)
    assert noisy_emulator.counters.records_sent == sent


def test_sequence_tracker_lost_and_out_of_order() -> None:
    tr = SequenceTracker()
    assert tr.accept(1) and tr.accept(2) and tr.accept(5)
    assert tr.lost == 2
    assert not tr.accept(4) and not tr.accept(5)
    assert tr.out_of_order == 2
    tr2 = SequenceTracker()
    assert tr2.accept(0xFFFFFFFF) and tr2.accept(1)   # wraps: 0 was lost
    assert tr2.lost == 1 and tr2.out_of_order == 0


def test_driver_refuses_wrong_units_or_disabled_rdt() -> None:
    good = ("<netft><cfgcpf>1000000</cfgcpf><cfgcpt>1000</cfgcpt><scfgfu>{fu}</scfgfu>"
            "<scfgtu>N-m</scfgtu><comrdte>{en}</comrdte><comrdtrate>1000</comrdtrate></netft>")
    cfg = parse_config_xml(good.format(fu="N", en="Enabled"))
    assert cfg.counts_per_torque == 1000 and cfg.rdt_enabled and cfg.force_unit == "N"
    assert not parse_config_xml(good.format(fu="N", en="Disabled")).rdt_enabled
    with pytest.raises(DeviceConnectionError, match="lacks"):
        parse_config_xml("<netft><cfgcpf>1</cfgcpf></netft>")
    with pytest.raises(DeviceConnectionError, match="not XML"):
        parse_config_xml("<html>")


@pytest.mark.timeout(30)
def test_driver_refuses_lbf_or_disabled_box(world: SetWorld, robot: Robot) -> None:
    """A box configured in lbf, or with RDT off, is refused at open with a message saying why."""
    for kwargs, message in (({"force_unit": "lbf"}, "lbf"), ({"rdt_enabled": False}, "disabled")):
        emu = NetFtEmulator(world, robot, **kwargs)  # type: ignore[arg-type]
        emu.start()
        try:
            with pytest.raises(DeviceConnectionError, match=message):
                NetFtDriver.from_endpoint(emu.endpoint())
        finally:
            emu.stop()


@pytest.mark.timeout(30)
def test_driver_unreachable_box_is_connection_error() -> None:
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()
    with pytest.raises(DeviceConnectionError, match="cannot read Net F/T configuration"):
        NetFtDriver("127.0.0.1", rdt_port=port, http_port=port, timeout_s=1.0)


def test_emulator_uses_robot_counts(world: SetWorld, robot: Robot) -> None:
    other = replace(robot, netft=replace(robot.netft, counts_per_force=2000))
    emu = NetFtEmulator(world, other)
    assert emu.counts_per_force == 2000
    emu.stop()  # never started: stop is still safe
