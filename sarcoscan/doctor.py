"""``sarcoscan doctor``: does every configured device answer, with what versions and rates?

Read-only: it reads identities and measures stream rates; it never enables a drive or moves
anything. Each check returns one row (device, ok, detail), so a lab engineer sees at once
which cable or address is wrong.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from contextlib import closing
from dataclasses import dataclass
from typing import Protocol, TypeVar

import canopen

from control_host.drivers.myahrs import AhrsDriver
from control_host.drivers.netft import NetFtDriver
from control_host.host_config import ControlHostConfig
from imaging_host.probe.igtl import IgtlProbeClient
from shared_schema.errors import SarcoscanError
from shared_schema.robot import JOINT_NAMES, Robot

SAMPLE_S = 1.0


@dataclass(frozen=True)
class Check:
    """One device's answer."""

    device: str
    ok: bool
    detail: str


def _guard(device: str, fn: Callable[[], str]) -> Check:
    try:
        return Check(device, True, fn())
    except SarcoscanError as exc:
        return Check(device, False, str(exc))
    except Exception as exc:  # a doctor reports every failure as a row, never a traceback
        return Check(device, False, f"{type(exc).__name__}: {exc}")


def check_drives(config: ControlHostConfig, robot: Robot) -> list[Check]:
    """SDO-read device type, name and firmware of each drive (no state change)."""
    network = canopen.Network()
    rows: list[Check] = []
    try:
        network.connect(**config.can.bus_kwargs())
    except Exception as exc:
        return [Check("CAN bus", False, f"cannot open {config.can.bus_kwargs()}: {exc}")]
    try:
        for joint in JOINT_NAMES:
            node_id = robot.joint(joint).node_id
            node = canopen.RemoteNode(node_id, canopen.ObjectDictionary())  # type: ignore[no-untyped-call]
            network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = 0.5

            def ident(node: canopen.RemoteNode = node) -> str:
                device_type = struct.unpack("<I", node.sdo.upload(0x1000, 0)[:4])[0]
                name = node.sdo.upload(0x1008, 0).decode("latin-1", "replace").strip("\x00 ")
                fw = node.sdo.upload(0x100A, 0).decode("latin-1", "replace").strip("\x00 ")
                return f"node {node.id}: {name or '?'} firmware {fw or '?'} device type 0x{device_type:08X}"

            rows.append(_guard(f"EPOS4 {joint}", ident))
    finally:
        network.disconnect()
    return rows


def _rate_hz(count: Callable[[], int]) -> float:
    """How fast ``count()`` grows over ``SAMPLE_S`` seconds (records per second, Hz)."""
    n0 = count()
    time.sleep(SAMPLE_S)
    return (count() - n0) / SAMPLE_S


class _StreamDriver(Protocol):
    def wait_for_sample(self, timeout_s: float) -> object: ...

    def close(self) -> None: ...


D = TypeVar("D", bound=_StreamDriver)


def _check_stream(device: str, open_driver: Callable[[], D], count: Callable[[D], int],
                  describe: Callable[[D, float], str]) -> Check:
    """Open a streaming driver, wait for its first sample, measure its rate (Hz) and describe it."""

    def run() -> str:
        with closing(open_driver()) as drv:
            drv.wait_for_sample(2.0)
            return describe(drv, _rate_hz(lambda: count(drv)))

    return _guard(device, run)


def check_netft(config: ControlHostConfig) -> Check:
    """Config XML and the achieved RDT rate."""

    def describe(drv: NetFtDriver, rate_hz: float) -> str:
        c = drv.config
        return (f"{config.netft.host}: RDT {rate_hz:.0f} Hz (configured {c.rdt_rate_hz}), "
                f"counts/force {c.counts_per_force}, units {c.force_unit}/{c.torque_unit}")

    return _check_stream("Net F/T", lambda: NetFtDriver.from_endpoint(config.netft),
                         lambda drv: drv.stats.records, describe)


def check_ahrs(config: ControlHostConfig) -> Check:
    """Version and the achieved attitude rate."""

    def describe(drv: AhrsDriver, rate_hz: float) -> str:
        v = drv.version
        return f"{config.ahrs.port}: {v.get('product', '?')} ver {v.get('ver', '?')}, {rate_hz:.0f} Hz"

    return _check_stream("myAHRS+", lambda: AhrsDriver.from_endpoint(config.ahrs),
                         lambda drv: drv.stats.sentences, describe)


def check_probe(host: str, port: int) -> Check:
    """Frames, size and rate from the OpenIGTLink IMAGE server."""

    def run() -> str:
        client = IgtlProbeClient(host, port)
        client.start()
        try:
            first = client.get(timeout_s=3.0)
            if first is None:
                raise SarcoscanError(f"{host}:{port} accepts connections but sends no IMAGE")
            rate = _rate_hz(lambda: client.stats().frames_received)
            h, w = first.image.shape
            return (f"{host}:{port} device {first.device_name!r}: {w}×{h} px, {first.axial_spacing_mm:.3f} × "
                    f"{first.lateral_spacing_mm:.3f} mm/px, {rate:.0f} fps")
        finally:
            client.close()

    return _guard("ultrasound (IGTL)", run)
