"""The simulated rig: one world, every device emulator on its own wire protocol, one Zenoh peer.

Start order: the Zenoh session (a peer listening on ``tcp/<bind>:0``), the CAN bus with its four
drives (the world's motor source), the world and its truth log, the F/T, AHRS and ultrasound
emulators (each bound to ``bind`` on a free port), the depth camera on Zenoh, the fault
queryable — and only then the endpoints file, written atomically, so whoever sees it can
connect to everything. Stop runs in reverse; the Zenoh session is closed last, in ``finally``.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType

import zenoh

from shared_schema.codec import decode, encode
from shared_schema.endpoints import RigEndpoints
from shared_schema.errors import ConfigError, InputError, SchemaError
from shared_schema.keys import DEFAULT_RIG_ID, Keys, check_rig_id
from shared_schema.messages import Ack, FaultInjection
from shared_schema.node import Declarations
from shared_schema.robot import Robot, load_robot
from shared_schema.transport import ENCODING, close_session, listen_endpoints, make_config, open_session
from sim_devices.emulators.astra import AstraEmulator
from sim_devices.emulators.bmode import DEFAULT_DEPTH_MM
from sim_devices.emulators.epos4 import DriveBusEmulator
from sim_devices.emulators.igtl import IgtlEmulator
from sim_devices.emulators.myahrs import AhrsEmulator, AttitudeFault
from sim_devices.emulators.netft import NetFtEmulator
from sim_devices.emulators.scanner import FrameTruthWriter
from sim_devices.faults import ArmedFault, FaultName, FaultSpec, make_fault
from sim_devices.truth import TruthLog, truth_header
from sim_devices.world.build import Build, build_for
from sim_devices.world.interfaces import WorldSnapshot
from sim_devices.world.model import DEFAULT_RATE_HZ, World
from sim_devices.world.phantom import Phantom, load_phantom
from sim_devices.world.seeds import check_seed
from sim_devices.world.sensor_models import AhrsSensorModel, FtSensorModel, UsFrameTiming
from sim_devices.world.subject import Subject, draw_subject
from sim_devices.world.tissue import centre_line_truth

log = logging.getLogger(__name__)

SENDER = "rig"
DEFAULT_BIND = "127.0.0.1"


def zenoh_listen_endpoint(bind: str) -> str:
    """The Zenoh listen endpoint for an address (IPv6 in brackets), port 0 = a free one."""
    return f"tcp/[{bind}]:0" if ":" in bind else f"tcp/{bind}:0"


def _tcp_port(link: str) -> int:
    """The port of a ``tcp://HOST:PORT`` serial link (the AHRS's on the simulated rig)."""
    _host, sep, port = link.rpartition(":")
    if not link.startswith("tcp://") or not sep or not port.isdigit():
        raise ConfigError(f"the AHRS link {link!r} is not tcp://HOST:PORT: a rig restarted in place serves it on TCP")
    return int(port)


@dataclass(frozen=True)
class RigOptions:
    """How to run the rig (all devices bound to ``bind``, free ports)."""

    phantom: Phantom = field(default_factory=load_phantom)
    robot: Robot = field(default_factory=load_robot)
    rig_id: str = DEFAULT_RIG_ID
    bind: str = DEFAULT_BIND
    endpoints_path: Path | None = None
    truth_log_path: Path | None = None
    speed_scale: float = 1.0
    world_rate_hz: float = DEFAULT_RATE_HZ
    astra_fps: float = 30.0
    igtl_fps: float = 30.0
    subject_seed: int | None = None
    """Who lies on the rig (docs/world.md); None: the phantom of ``phantom``."""
    variation: int | None = None
    """How the rig was built (docs/world.md); None: the nominal build."""
    imaging_depth_mm: float = DEFAULT_DEPTH_MM
    """The simulated probe's imaging depth (mm, displayed at 1540 m/s), as a PlusServer is set up."""
    restart_at: RigEndpoints | None = None
    """A restart in place (``sarcoscan rig --restart``): every device, and the Zenoh session with its
    id, bound where this earlier endpoints file says, as a real rig power-cycled keeps its addresses;
    the truth log is appended to. None: free ports, a new session id."""

    def __post_init__(self) -> None:
        check_rig_id(self.rig_id)
        if self.subject_seed is not None:
            check_seed(self.subject_seed, "--subject-seed")
        if self.variation is not None:
            check_seed(self.variation, "--variation")
        if not self.speed_scale > 0.0:
            raise InputError(f"speed scale must be > 0, got {self.speed_scale}")
        if not 10.0 <= self.imaging_depth_mm <= 300.0:
            raise InputError(f"imaging depth must be 10 to 300 mm, got {self.imaging_depth_mm}")

    def subject(self) -> Subject | None:
        """The drawn subject of ``subject_seed`` (None: the phantom of ``phantom`` lies on the rig)."""
        return None if self.subject_seed is None else draw_subject(self.subject_seed)

    def world_phantom(self) -> Phantom:
        """The geometry the world is built from: the drawn subject's, else ``phantom``."""
        subject = self.subject()
        return self.phantom if subject is None else subject.phantom()


class Rig:
    """Every simulated device of one rig, driven by one world (a context manager)."""

    def __init__(self, options: RigOptions) -> None:
        self.options = options
        self.build: Build = build_for(options.variation, options.robot)
        """How this rig was built (the world's truth; docs/world.md): drawn from ``--variation``."""
        self.keys = Keys(options.rig_id)
        self._lock = threading.Lock()
        self._device_faults: dict[str, str] = {}  # what → label, e.g. "ft_stall" → "ft_stall"
        self._armed: list[ArmedFault] = []        # faults waiting for their --when
        self.session: zenoh.Session | None = None
        self.drives: DriveBusEmulator | None = None
        self.world: World | None = None
        self.truth: TruthLog | None = None
        self.netft: NetFtEmulator | None = None
        self.ahrs: AhrsEmulator | None = None
        self.igtl: IgtlEmulator | None = None
        self.astra: AstraEmulator | None = None
        self._decls = Declarations(owner="rig")
        self._subject = options.subject()
        self._phantom = options.phantom if self._subject is None else self._subject.phantom()
        self.endpoints: RigEndpoints | None = None

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> RigEndpoints:
        """Start everything; returns (and writes, if asked) the endpoints once all listen.

        A socket or pty that cannot be opened is a ConfigError naming it; the caller stops the rig.
        """
        try:
            return self._start()
        except OSError as exc:
            raise ConfigError(f"cannot start the rig on {self.options.bind}: {exc}") from exc

    def _start(self) -> RigEndpoints:
        o = self.options
        at = o.restart_at
        # a restart in place takes every port and the session id of the earlier rig; else free ones
        can_port, rdt_port, http_port, ahrs_port, igtl_port = (0, 0, 0, 0, 0) if at is None else (
            at.can.port, at.netft.rdt_port, at.netft.http_port, _tcp_port(at.ahrs.port), at.igtl.port)
        zid = at.extra.get("zid") if at is not None else None
        self.session = open_session(make_config(
            listen=list(at.zenoh_listen) if at is not None else [zenoh_listen_endpoint(o.bind)],
            overrides={"id": zid} if isinstance(zid, str) and zid else None))
        self._decls.session = self.session
        b = self.build
        # the devices are the unit as built: serials, encoder zeros, sensor imperfections; the
        # world's physics uses the true H and mass; what they report is the description's
        self.drives = DriveBusEmulator(o.robot, host=o.bind, port=can_port, speed_scale=o.speed_scale, build=b)
        self.drives.start()
        if o.truth_log_path is not None:
            self.truth = TruthLog(o.truth_log_path, header=truth_header(self._subject_truth(), self._build_truth()),
                                  append=at is not None)
            self.truth.start()
        self.world = World(b.true_robot(o.robot), self._phantom, self.drives, rate_hz=o.world_rate_hz,
                           on_step=self._on_step)
        self.world.start()
        self.netft = NetFtEmulator(self.world, o.robot, host=o.bind, model=FtSensorModel(b),
                                   serial_number=b.serials.netft, rdt_port=rdt_port, http_port=http_port)
        self.netft.start()
        self.ahrs = AhrsEmulator(self.world, o.robot, serial_number=b.serials.ahrs, model=AhrsSensorModel(b.ahrs),
                                 link="tcp", host=o.bind, tcp_port=ahrs_port)
        self.ahrs.start()
        self.igtl = IgtlEmulator(self.world, o.robot, host=o.bind, port=igtl_port, fps=o.igtl_fps,
                                 depth_mm=o.imaging_depth_mm,
                                 timing=UsFrameTiming(b.ultrasound),
                                 on_frame=FrameTruthWriter(self.truth.push_line, self.world.phantom, o.imaging_depth_mm)
                                 if self.truth is not None else None)
        self.igtl.start()
        self.astra = AstraEmulator(o.robot, self.world.phantom, self.session, o.rig_id, fps=o.astra_fps, build=b,
                                   target=self.world.target_centre_mm)
        self.astra.start()
        self._decls.add(self.session.declare_queryable(self.keys.sim_fault, self._on_fault_query))
        listen = tuple(listen_endpoints(self.session))
        self.endpoints = RigEndpoints(
            rig_id=o.rig_id, zenoh_listen=listen, can=self.drives.endpoint(), netft=self.netft.endpoint(),
            ahrs=self.ahrs.endpoint(), igtl=self.igtl.endpoint(), pid=os.getpid(),
            extra={"phantom": self._phantom.name, "zid": str(self.session.info.zid()),
                   "truth_log": str(o.truth_log_path) if o.truth_log_path is not None else None},
        )
        if o.endpoints_path is not None:
            self.endpoints.write(o.endpoints_path)
        log.info("rig %s up: zenoh %s", o.rig_id, ", ".join(listen))
        return self.endpoints

    def _subject_truth(self) -> dict[str, object]:
        """The header's ``subject``: who lies on the rig, as drawn (JSON-ready)."""
        if self._subject is not None:
            return {**self._subject.truth(), "phantom": self._phantom.name}
        p = self._phantom
        out: dict[str, object] = {"seed": None, "phantom": p.name}
        top = p.center_y_mm + p.semi_y_mm
        rest = centre_line_truth(p, p.z_center_mm, p.center_x_mm, top - 1e-9, 90.0)
        if rest is not None:  # the phantom's anterior values at rest, as a subject's header has them
            out.update(tmt_uncompressed_mm=rest.tmt_uncompressed_mm, fat_mm=p.fat_mm, skin_mm=p.skin_mm,
                       bone=p.bone, superficial_depth_mm=rest.superficial_depth_mm, deep_depth_mm=rest.deep_depth_mm,
                       stiffness_n_per_mm=p.stiffness_n_per_mm)
        return out

    def _build_truth(self) -> dict[str, object]:
        """The header's ``build``: how the rig was built, as drawn (JSON-ready, units in the keys)."""
        return self.build.to_json(self.options.robot)

    def stop(self) -> None:
        """Stop everything in reverse order; the Zenoh session is closed last (safe to call twice)."""
        try:
            self._decls.close()
            for name, device in (("astra", self.astra), ("igtl", self.igtl), ("ahrs", self.ahrs),
                                 ("netft", self.netft), ("world", self.world), ("truth log", self.truth),
                                 ("drives", self.drives)):
                if device is not None:
                    _stop_quietly(name, device.close if isinstance(device, TruthLog) else device.stop)
        finally:
            self.astra = self.igtl = self.ahrs = self.netft = None
            self.world = None
            self.drives = None
            self.truth = None
            if self.session is not None:
                close_session(self.session)
                self.session = None

    def _on_step(self, snap: WorldSnapshot) -> None:
        # This step's truth is logged as it was; an armed fault it fires shows from the next step.
        if self.truth is not None:
            self.truth.push(snap)
        self._fire_armed(snap)

    # ------------------------------------------------------------------ faults
    def inject(self, spec: FaultSpec) -> str:
        """Route one fault to the device or the world it concerns, or arm it (``spec.when``) until
        the world meets its trigger; returns what was done."""
        if (self.world is None or self.drives is None or self.netft is None or self.ahrs is None
                or self.igtl is None):
            raise InputError("the rig is not running")
        with self._lock:
            if spec.when is not None:
                self._armed.append(ArmedFault(spec))
                text = f"armed {spec.label} until {spec.when.value}"
            else:
                if spec.name is FaultName.CLEAR:
                    self._armed.clear()
                self._fire(spec)
                text = f"injected {spec.label}" if spec.name is not FaultName.CLEAR else "cleared every fault"
            self._publish_faults()
        log.info("fault %s", text)
        return text

    def _fire(self, spec: FaultSpec) -> None:
        """Put one fault in force now (under ``_lock``): the emulator's or the world's hook."""
        world, drives, netft, ahrs, igtl = self.world, self.drives, self.netft, self.ahrs, self.igtl
        assert world is not None and drives is not None and netft is not None and ahrs is not None
        assert igtl is not None
        name, joint = spec.name, spec.joint
        if name is FaultName.FT_STALL:
            netft.stall(True)
        elif name is FaultName.AHRS_STALL:
            ahrs.stall(True)
        elif name is FaultName.IGTL_STALL:
            igtl.stall(True)
        elif name is FaultName.AHRS_GARBAGE:
            assert spec.garbage is not None
            ahrs.set_attitude_fault(AttitudeFault(spec.garbage, spec.jump_deg))
        elif name is FaultName.FT_SATURATE:
            netft.set_saturated(True)
        elif name is FaultName.FT_STATUS_ERROR:
            netft.set_status_error(True)
        elif name is FaultName.FT_BIAS_STEP:
            assert spec.bias_step_n is not None
            netft.set_bias_step(spec.bias_step_n)
        elif name is FaultName.CAN_BUS_OFF:
            drives.set_bus_off(True)
        elif name in (FaultName.TISSUE_STIFFEN, FaultName.PATIENT_MOVE):
            world.apply_tissue_fault(spec)
        elif name is FaultName.CLEAR:
            netft.clear_faults()
            ahrs.stall(False)
            ahrs.set_attitude_fault(None)
            igtl.stall(False)
            drives.clear_faults()
            world.apply_tissue_fault(spec)
            self._device_faults.clear()
            return
        else:
            assert joint is not None, f"{name} names a joint"
            if name is FaultName.CAN_SILENT:
                drives.set_silent(joint, True)
            elif name is FaultName.DRIVE_FAULT:
                drives.inject_drive_fault(joint)
            elif name is FaultName.DRIVE_IGNORE:
                drives.ignore_motion(joint, True)
            elif name is FaultName.DRIVE_PREOP:
                drives.drop_to_preop(joint, True)
            elif name is FaultName.TPDO_STALL:
                drives.stall_tpdos(joint, True)
        if name not in (FaultName.TISSUE_STIFFEN, FaultName.PATIENT_MOVE):  # the world lists those itself
            # one entry per device and joint: a second ahrs_garbage or ft_bias_step replaces the first
            self._device_faults[f"{name.value}:{joint}" if joint is not None else name.value] = spec.label

    def _publish_faults(self) -> None:
        """Tell the world which device faults are in force and which wait (the truth log's ``faults``)."""
        if self.world is not None:
            self.world.set_device_faults(tuple(self._device_faults.values())
                                         + tuple(a.spec.armed_label for a in self._armed))

    def _fire_armed(self, snap: WorldSnapshot) -> None:
        """Inject every armed fault whose trigger this world step meets (on the world's thread)."""
        with self._lock:
            if not self._armed:
                return
            due = [a for a in self._armed if a.due(snap)]
            if not due:
                return
            for armed in due:
                self._armed.remove(armed)
                self._fire(replace(armed.spec, when=None))
                log.info("armed fault %s fired (%s)", armed.spec.label, armed.trigger.value)
            self._publish_faults()

    def _on_fault_query(self, query: zenoh.Query) -> None:
        with query:
            ack = self._answer(query)
            query.reply(query.key_expr, encode(ack), encoding=ENCODING)

    def _answer(self, query: zenoh.Query) -> Ack:
        rig_id = self.options.rig_id
        payload = query.payload
        if payload is None:
            return Ack(rig_id=rig_id, sender=SENDER, ok=False, text="empty request: send a FaultInjection")
        try:
            request = decode(payload.to_bytes(), FaultInjection)
            spec = make_fault(request.name, request.args, request.when)
            text = self.inject(spec)
        except (SchemaError, InputError) as exc:
            return Ack(rig_id=rig_id, sender=SENDER, ok=False, text=str(exc))
        return Ack(rig_id=rig_id, sender=SENDER, ok=True, text=text)


def _stop_quietly(name: str, stop: Callable[[], object]) -> None:
    """Stop one part; a failure is logged and the others still stop."""
    try:
        stop()
    except Exception:  # one device failing to stop must not leave the others running
        log.exception("stopping %s failed", name)


def run_rig(options: RigOptions, stop: threading.Event, announce: bool = True) -> int:
    """Run the rig until ``stop`` is set; prints the endpoints (one JSON line) when up. Exit status."""
    with Rig(options) as rig:
        endpoints = rig.start()
        if announce:
            sys.stdout.write(json.dumps(endpoints.to_json()) + "\n")
            sys.stdout.flush()
        while not stop.wait(0.5):
            pass
    return 0
