"""Contract tests: the myAHRS+ emulator on its ASCII protocol over a pty, and the production driver.

pyserial opens the emulator's pty slave and the tests compare exact frames (PROTOCOLS.md §2);
then ``AhrsDriver`` runs against it. The world is a small in-test ``WorldView`` whose frame
tilt the test sets.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections.abc import Iterator

import pytest
import serial

from control_host.drivers.myahrs import AhrsDriver, encode_request, psi_from_roll, split_frame
from shared_schema.errors import DeviceConnectionError, DeviceTimeoutError
from shared_schema.robot import Robot, load_robot
from sim_devices.emulators.myahrs import AhrsEmulator, checksum, encode_frame
from sim_devices.world.interfaces import BeamProfile, WorldSnapshot

RES_DEG = 0.005493


def xor(text: str) -> int:
    """The checksum, written out independently of both implementations."""
    value = 0
    for ch in text:
        value ^= ord(ch)
    return value


def snapshot(tilt_deg: float) -> WorldSnapshot:
    return WorldSnapshot(t_s=time.time(), z_mm=0.0, theta_deg=90.0, r_mm=60.0, psi_deg=0.0, psi_motor_deg=0.0,
                         contact=False, force_n=0.0, indentation_mm=None, contact_x_mm=None, contact_y_mm=None,
                         normal_error_deg=None, muscle_thickness_mm=None, probe_x_mm=0.0, probe_y_mm=0.0,
                         probe_axis_deg=90.0, sensor_force_n=(0.0, 0.0, 0.0), sensor_torque_nm=(0.0, 0.0, 0.0),
                         frame_tilt_deg=tilt_deg, faults=())


class TiltWorld:
    """A WorldView whose frame tilt the test sets (a test input, not a mocked device)."""

    def __init__(self, tilt_deg: float) -> None:
        self._lock = threading.Lock()
        self._snap = snapshot(tilt_deg)

    def set_tilt(self, tilt_deg: float) -> None:
        with self._lock:
            self._snap = snapshot(tilt_deg)

    def snapshot(self) -> WorldSnapshot:
        with self._lock:
            return self._snap

    def beam_profiles(self, n_lines: int, aperture_mm: float, depth_mm: float) -> tuple[BeamProfile, ...]:
        return ()


TILT = 12.34


@pytest.fixture
def robot() -> Robot:
    return load_robot()


@pytest.fixture
def world() -> TiltWorld:
    return TiltWorld(TILT)


@pytest.fixture
def emulator(world: TiltWorld, robot: Robot) -> Iterator[AhrsEmulator]:
    emu = AhrsEmulator(world, robot, yaw_deg=96.94, seed=3)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


@pytest.fixture
def port(emulator: AhrsEmulator) -> Iterator[serial.Serial]:
    ser = serial.Serial(emulator.port, 115200, timeout=2.0)
    try:
        ser.reset_input_buffer()
        yield ser
    finally:
        ser.close()


def ask(ser: serial.Serial, raw: bytes) -> bytes:
    """Send raw bytes, return the next response line (``~…``), skipping data sentences."""
    ser.write(raw)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        line = ser.readline()
        if line.startswith(b"~"):
            return bytes(line)
    raise AssertionError(f"no response to {raw!r}")


def framed(body: str) -> bytes:
    return f"{body}*{xor(body):02X}\r\n".encode()


def quiet(ser: serial.Serial) -> None:
    """Put the sensor in trigger mode and drain what it already sent."""
    assert ask(ser, b"@mode,AT*%02X\r\n" % xor("@mode,AT")) == framed("~mode,OK,mode=AT")
    time.sleep(0.1)
    ser.reset_input_buffer()


# ---------------------------------------------------------------------------------- checksum


def test_checksum_of_known_frames() -> None:
    assert checksum("@version") == 0x3A                      # the user guide's "@version*3A"
    assert checksum("$RPY,04,-1.55,-1.25,96.94") == 0x50     # the SDK's comment
    assert encode_frame("@version") == b"@version*3A\r\n"
    assert encode_request("version") == b"@version*3A\r\n"
    assert split_frame(b"$RPY,04,-1.55,-1.25,96.94*50") == ["$RPY", "04", "-1.55", "-1.25", "96.94"]
    assert split_frame(b"$RPY,04,-1.55,-1.25,96.94*51") is None
    assert split_frame(b"$RPY,04,-1.55,-1.25,96.94") is None


def test_psi_from_roll() -> None:
    # frame tilt = θ + ψ − 90  ⇒  ψ = roll + 90 − θ
    assert psi_from_roll(roll_deg=0.0, theta_deg=90.0) == 0.0
    assert psi_from_roll(roll_deg=-30.0, theta_deg=45.0) == pytest.approx(15.0)
    theta, psi = 127.0, -12.5
    assert psi_from_roll(theta + psi - 90.0, theta) == pytest.approx(psi)


# ---------------------------------------------------------------------------------- transcripts


@pytest.mark.timeout(30)
def test_command_transcripts(port: serial.Serial) -> None:
    quiet(port)
    assert ask(port, b"@ping*%02X\r\n" % xor("@ping")) == framed("~ping,OK")
    version = ask(port, b"@version*3A\r\n")
    assert version.startswith(b"~version,OK,product=myAHRS+,platform=myAHRS+m3,sn=464432970808430886,ver=")
    assert split_frame(version.rstrip(b"\r\n")) is not None
    assert ask(port, framed("@sn")) == framed("~sn,OK,sn=464432970808430886")
    assert ask(port, framed("@id,42")) == framed("~id,OK,id=42")
    assert ask(port, framed("@id")) == framed("~id,OK,id=42")
    assert ask(port, framed("@sensitivity")) == framed(
        "~sensitivity,OK,acc_range=16,gyro_range=2000,acc_sensitivity=4.882813e-04,gyro_sensitivity=6.097561e-02")
    assert ask(port, framed("@asc_out,QUAT")) == framed("~asc_out,OK,fmt=QUAT")
    assert ask(port, framed("@asc_out,RPY")) == framed("~asc_out,OK,fmt=RPY")
    assert ask(port, framed("@bin_out,EULER, IMU")) == framed("~bin_out,OK,fmt=EULER IMU")
    assert ask(port, framed("@divider,4")) == framed("~divider,OK,divider=4,max_rate=100")
    assert ask(port, framed("@divider")) == framed("~divider,OK,divider=4,max_rate=100")
    assert ask(port, framed("@baudrate,115200")) == framed("~baudrate,OK,baudrate=115200")
    assert ask(port, framed("@baudrate,1234")) == framed("~baudrate,ERROR")
    assert ask(port, framed("@calib,A")).startswith(b"~calib,OK,sensor=A,param=1.000000e+00,0.000000e+00")
    assert ask(port, framed("@set_offset")) == framed("~set_offset,OK")
    assert ask(port, framed("@save")) == framed("~save,OK")
    assert ask(port, framed("@stat")).startswith(b"~stat,OK,mode=AT,fmt=RPY,divider=4")
    assert ask(port, framed("@mode")) == framed("~mode,OK,mode=AT")
    assert ask(port, framed("@factory")) == framed("~factory,OK")
    assert ask(port, framed("@mode")) == framed("~mode,OK,mode=AC")
    quiet(port)
    assert ask(port, b"@ping\r\n") == framed("~ping,OK")              # no checksum: accepted


@pytest.mark.timeout(30)
def test_errors_bad_checksum_unknown_and_binary(port: serial.Serial, emulator: AhrsEmulator) -> None:
    quiet(port)
    assert ask(port, b"@ping*00\r\n") == framed("~ping,ERROR")       # bad checksum → error answer
    assert ask(port, framed("@frobnicate")) == framed("~frobnicate,ERROR")
    assert ask(port, framed("@mode,BC")) == framed("~mode,ERROR")     # binary not emulated
    assert ask(port, framed("@asc_out,XYZ")) == framed("~asc_out,ERROR")
    assert ask(port, framed("@divider,0")) == framed("~divider,ERROR")
    port.write(b"garbage line\r\n")
    assert ask(port, framed("@ping")) == framed("~ping,OK")
    counters = emulator.counters
    assert counters.bad_checksum == 1 and counters.garbage_lines == 1 and counters.errors == 5


@pytest.mark.timeout(30)
def test_trigger_mode_one_sentence_per_trig(port: serial.Serial) -> None:
    quiet(port)
    port.timeout = 0.3
    assert port.readline() == b""                       # trigger mode: silent
    lines = []
    for _ in range(3):
        port.write(framed("@trig"))
        lines.append(port.readline())
    assert port.readline() == b""
    seqs = []
    for line in lines:
        fields = split_frame(line.rstrip(b"\r\n"))
        assert fields is not None and fields[0] == "$RPY" and len(fields) == 5
        assert len(fields[1]) == 2
        seqs.append(int(fields[1]))
        roll, pitch, yaw = (float(f) for f in fields[2:])
        assert abs(roll - TILT) <= 0.01 + 6 * RES_DEG
        assert abs(pitch) <= 0.01 + 6 * RES_DEG and abs(yaw - 96.94) <= 0.01 + 6 * RES_DEG
        assert fields[2] == f"{roll:.2f}"
    assert [(s - seqs[0]) % 100 for s in seqs] == [0, 1, 2]
    port.timeout = 2.0
    assert ask(port, framed("@mode,C")) == framed("~mode,OK,mode=AC")
    assert ask(port, framed("@trig")) == framed("~trig,ERROR")      # not in continuous mode


@pytest.mark.timeout(30)
def test_continuous_stream_rate_seq_and_formats(port: serial.Serial) -> None:
    assert ask(port, framed("@divider,1")) == framed("~divider,OK,divider=1,max_rate=100")
    port.reset_input_buffer()
    t0 = time.monotonic()
    seqs: list[int] = []
    while len(seqs) < 120:
        fields = split_frame(port.readline().rstrip(b"\r\n"))
        assert fields is not None
        if fields[0] == "$RPY":
            seqs.append(int(fields[1]))
    elapsed = time.monotonic() - t0
    assert 0.6 < elapsed < 20.0                                      # ~1.2 s at 100 Hz: never faster
    steps = {(b - a) % 100 for a, b in itertools.pairwise(seqs)}
    assert 1 in steps and 0 not in steps                              # wraps 99 → 00
    assert any(b < a for a, b in itertools.pairwise(seqs))
    for fmt, n_fields in (("QUAT", 6), ("IMU", 12), ("RPYIMU", 15), ("QUATIMU", 16), ("RIIMU", 12)):
        assert ask(port, framed(f"@asc_out,{fmt}")) == framed(f"~asc_out,OK,fmt={fmt}")
        while True:
            fields = split_frame(port.readline().rstrip(b"\r\n"))
            assert fields is not None
            if fields[0] == f"${fmt}":
                break
        assert len(fields) == n_fields
        if fmt == "IMU":
            ax, ay, az = (float(f) for f in fields[2:5])
            # level in pitch, rolled by TILT: gravity splits between −y·sin and −z·cos (z down)
            assert abs(ay + 0.2137) < 0.005 and abs(az + 0.9769) < 0.005 and abs(ax) < 0.005
        if fmt == "QUAT":
            x, y, z, w = (float(f) for f in fields[2:6])
            assert abs(x * x + y * y + z * z + w * w - 1.0) < 1e-3


@pytest.mark.timeout(30)
def test_divider_sets_rate(port: serial.Serial) -> None:
    assert ask(port, framed("@divider,10")) == framed("~divider,OK,divider=10,max_rate=100")
    time.sleep(0.1)
    port.reset_input_buffer()
    port.readline()
    t0 = time.monotonic()
    for _ in range(5):
        port.readline()
    period = (time.monotonic() - t0) / 5
    assert 0.05 < period < 1.0                                       # 0.1 s nominal; loose on a busy box


@pytest.mark.timeout(30)
def test_stall_silences_sensor(port: serial.Serial, emulator: AhrsEmulator) -> None:
    port.readline()
    emulator.stall(True)
    time.sleep(0.1)
    port.reset_input_buffer()
    port.timeout = 0.3
    assert port.readline() == b""
    port.write(framed("@ping"))
    assert port.readline() == b""                                    # no answers either
    emulator.stall(False)
    port.timeout = 2.0
    assert port.readline().startswith(b"$RPY,")


@pytest.mark.timeout(30)
def test_stop_closes_the_pty(world: TiltWorld, robot: Robot) -> None:
    emu = AhrsEmulator(world, robot)
    emu.start()
    path = emu.port
    assert os.path.exists(path)
    emu.stop()
    emu.stop()
    with pytest.raises(serial.SerialException):
        serial.Serial(path, 115200, timeout=0.5)


# ---------------------------------------------------------------------------------- driver


@pytest.fixture
def driver(emulator: AhrsEmulator) -> Iterator[AhrsDriver]:
    drv = AhrsDriver.from_endpoint(emulator.endpoint(), rate_hz=50)
    try:
        yield drv
    finally:
        drv.close()


@pytest.mark.timeout(30)
def test_driver_startup_and_roll(driver: AhrsDriver, emulator: AhrsEmulator, world: TiltWorld) -> None:
    assert driver.version["product"] == "myAHRS+" and driver.version["ver"]
    assert driver.divider == 2 and driver.rate_hz == 50
    assert emulator.mode == "AC"
    sample = driver.wait_for_sample(5.0)
    assert abs(sample.roll_deg - TILT) <= 0.005 + 6 * RES_DEG
    world.set_tilt(-20.0)
    deadline = time.monotonic() + 5.0
    while abs(sample.roll_deg + 20.0) > 0.005 + 6 * RES_DEG and time.monotonic() < deadline:
        sample = driver.wait_for_sample(5.0)   # sentences sent before the change may still be queued
    assert abs(sample.roll_deg + 20.0) <= 0.005 + 6 * RES_DEG
    assert abs(psi_from_roll(sample.roll_deg, 60.0) - 10.0) <= 0.05
    assert sample.recv_epoch_ns > 0


@pytest.mark.timeout(30)
def test_driver_detects_stall(driver: AhrsDriver, emulator: AhrsEmulator) -> None:
    driver.wait_for_sample(5.0)
    assert not driver.stale(1.0)
    emulator.stall(True)
    time.sleep(0.6)
    assert driver.stale(0.3)
    emulator.stall(False)
    driver.wait_for_sample(5.0)
    assert not driver.stale(1.0)


@pytest.mark.timeout(30)
def test_driver_counts_bad_checksums(driver: AhrsDriver, emulator: AhrsEmulator) -> None:
    driver.wait_for_sample(5.0)
    before = driver.stats
    emulator.corrupt(3)
    deadline = time.monotonic() + 5.0
    while driver.stats.bad_checksum - before.bad_checksum < 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    driver.wait_for_sample(5.0)                      # good sentences follow the corrupted ones
    after = driver.stats
    assert after.bad_checksum - before.bad_checksum == 3
    assert after.sentences > before.sentences and after.malformed == 0


@pytest.mark.timeout(30)
def test_driver_times_out_on_silent_sensor(emulator: AhrsEmulator) -> None:
    emulator.stall(True)
    with pytest.raises(DeviceTimeoutError, match="@ping"):
        AhrsDriver(emulator.port, timeout_s=0.8)


def test_driver_missing_port_is_connection_error() -> None:
    with pytest.raises(DeviceConnectionError, match="cannot open"):
        AhrsDriver("/dev/does-not-exist-sarcoscan")


@pytest.mark.timeout(30)
def test_sdk_resync_sequence_then_driver_takes_over(port: serial.Serial, emulator: AhrsEmulator) -> None:
    """The vendor SDK's start-up requests (PROTOCOLS.md §2.3) all answer OK; the sensor is left in
    trigger mode, and the production driver still brings it to continuous $RPY."""
    sdk = ["@mode", "@mode,T", "@divider", "@asc_out", "@bin_out", "@set_offset", "@calib,A", "@calib,G",
           "@calib,M", "@version", "@id", "@sensitivity", "@baudrate", "@bin_out,EULER, IMU"]
    for request in sdk:
        name = request[1:].split(",")[0]
        reply = ask(port, framed(request))
        assert reply.startswith(f"~{name},OK".encode()), (request, reply)
        assert split_frame(reply.rstrip(b"\r\n")) is not None
    assert emulator.mode == "AT"
    port.close()
    drv = AhrsDriver(emulator.port, rate_hz=100)
    try:
        assert emulator.mode == "AC" and drv.divider == 1
        assert abs(drv.wait_for_sample(5.0).roll_deg - TILT) <= 0.005 + 6 * RES_DEG
    finally:
        drv.close()


@pytest.mark.timeout(30)
def test_driver_survives_sensor_unplugged(world: TiltWorld, robot: Robot) -> None:
    """The pty vanishing (an unplugged USB cable) ends the reader quietly; stale() then says so."""
    emu = AhrsEmulator(world, robot)
    emu.start()
    drv = AhrsDriver(emu.port)
    try:
        drv.wait_for_sample(5.0)
        emu.stop()
        deadline = time.monotonic() + 5.0
        while drv.stats.read_errors == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert drv.stats.read_errors == 1
        time.sleep(0.3)
        assert drv.stale(0.2) and drv.latest() is not None
    finally:
        drv.close()
        emu.stop()
