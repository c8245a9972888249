"""The two-machine system across two network namespaces, TLS with mutual authentication on."""

from __future__ import annotations

import concurrent.futures
import json
import time
from pathlib import Path
from typing import Any

import pytest

from shared_schema import messages as m
from shared_schema.codec import decode, encode
from shared_schema.jsonl import read_jsonl
from sim_devices.truth import read_truth
from tests.conftest import wait_until
from tests.system.conftest import PLAIN_ROGUE_PORT, RIG_ID, ROGUE_PORT, LabSystem, parse_probe_report
from tests.system.netns import NsProcess

pytestmark = [pytest.mark.system, pytest.mark.timeout(900)]


def _summary(proc_stdout: str) -> dict[str, object]:
    value = json.loads(proc_stdout)
    assert isinstance(value, dict)
    return value


def _maps_dev_shm(pid: int) -> bool:
    return "/dev/shm/" in Path(f"/proc/{pid}/maps").read_text(encoding="utf-8", errors="replace")


def test_full_scan_across_the_link(lab_system: LabSystem) -> None:
    proc = lab_system.scan()
    assert proc.returncode == 0, f"{proc.stderr[-3000:]}\n{lab_system.host_failure()}"
    summary = _summary(proc.stdout)
    assert summary["status"] == "complete", summary.get("reason")
    # ultrasound frames crossed the link and were tagged with poses that crossed it the other way
    thickness = summary["thickness"]
    # a second of frames at least: under load the rig's probe renders fewer (its render process runs below the hosts)
    assert isinstance(thickness, dict) and thickness["n_frames_measured"] >= 30, thickness
    record = lab_system.records / str(summary["scan_id"])
    frames = read_jsonl(record / "frames.jsonl")
    tagged = [f for f in frames if f["pose"] is not None and f["phase"] == "sweep"]
    assert len(tagged) >= 30, f"{len(tagged)} sweep frames with a pose"
    # the hosts talked over the network only, never through shared memory
    for name, host in lab_system.hosts.items():
        assert not _maps_dev_shm(host.pid), f"the {name} host maps /dev/shm"


CONTROL_STATE = f"sarco/{RIG_ID}/control/state"
ALIVE = f"sarco/{RIG_ID}/alive/*"
SCAN_KEY = f"sarco/{RIG_ID}/control/scan"


def test_operator_certificate_sees_and_commands(lab_system: LabSystem) -> None:
    """The positive control for the refusals below: a valid operator certificate, across the link."""
    r = lab_system.probe(lab_system.lab.imaging, "operator", "--duration", "3", "--sub", f"sarco/{RIG_ID}/**",
                         "--get", SCAN_KEY, "--tokens", ALIVE)
    assert r["opened"], r["error"]
    # TLS links carry the peer's certificate CN; gossip may add a plain-TCP link to the simulated rig
    assert {a for a in r["links"] if a != "None"} == {"control-host", "imaging-host"}, r["links"]
    assert r["samples"].get(CONTROL_STATE, 0) > 0, r["samples"]
    assert sorted(set(r["tokens"])) == [f"sarco/{RIG_ID}/alive/control", f"sarco/{RIG_ID}/alive/imaging"]
    # the control host answered the (malformed) scan request with an error: the query reached it
    assert r["gets"][SCAN_KEY]["err"], r["gets"]


def test_peers_without_a_valid_certificate_get_nothing(lab_system: LabSystem) -> None:
    """No certificate, one from another CA, or plain TCP to the TLS ports: no session, nothing. The three
    peers listen at once (each for 4 s): what one of them is refused says nothing of the others."""
    lab = lab_system.lab

    def probe(config: str) -> dict[str, Any]:
        extra: list[str] = []
        if config == "plain-tcp":
            extra = ["--connect", f"tcp/{lab.control.address}:7447", "--connect", f"tcp/{lab.imaging.address}:7447"]
        return lab_system.probe(lab.imaging, "operator" if config == "plain-tcp" else config, *extra,
                                "--duration", "4", "--sub", f"sarco/{RIG_ID}/**", "--get", SCAN_KEY, "--tokens", ALIVE)

    configs = ("no-cert", "rogue-ca", "plain-tcp")
    with concurrent.futures.ThreadPoolExecutor(max_workers=len(configs)) as pool:
        reports = dict(zip(configs, pool.map(probe, configs), strict=True))
    for config, r in reports.items():
        if r["opened"]:  # the session opens (it retries in the background) but no link is ever made
            assert r["links"] == [], (config, r)
        else:
            assert r["error"], (config, r)
        assert r["samples"] == {}, f"a peer without a valid certificate ({config}) received data"
        assert r.get("gets", {}).get(SCAN_KEY, {"ok": [], "err": []}) == {"ok": [], "err": []}, config
        assert r["tokens"] == [], config


ROGUE_CONTROL_KEY = f"sarco/{RIG_ID}/control/rogue"   # nobody else serves it (control/calibrate is real now)
ROGUE_IMAGING_KEY = f"sarco/{RIG_ID}/imaging/rogue"
MARK = "probe-payload"


def test_imaging_certificate_cannot_serve_control_keys(lab_system: LabSystem) -> None:
    """A peer holding the imaging host's certificate serves and publishes control keys: nobody takes them."""
    lab = lab_system.lab
    rogue_ep = lab_system.endpoint(lab.imaging, ROGUE_PORT)
    stop_file = lab_system.tmp / "rogue-stop"
    rogue = NsProcess("rogue-imaging", lab.imaging.netns, lab_system.probe_argv(
        "imaging-host", "--no-acl", "--listen", rogue_ep, "--connect", lab_system.endpoint(lab.control),
        "--connect", lab_system.endpoint(lab.imaging), "--duration", "240", "--until-file", str(stop_file),
        "--serve", SCAN_KEY, "--serve", ROGUE_CONTROL_KEY, "--serve", ROGUE_IMAGING_KEY,
        "--put", CONTROL_STATE, "--put", ROGUE_IMAGING_KEY, "--token", f"sarco/{RIG_ID}/alive/control",
        "--get", SCAN_KEY), lab_system.tmp / "logs")
    try:
        wait_until(lambda: "probe ready" in rogue.log_path.read_text(encoding="utf-8", errors="replace"), 60,
                   "the rogue peer to be up", lab_system.host_failure)
        time.sleep(1.0)
        op = lab_system.probe(lab.control, "operator", "--connect", lab_system.endpoint(lab.control),
                              "--connect", lab_system.endpoint(lab.imaging), "--connect", rogue_ep,
                              "--duration", "3", "--sub", f"sarco/{RIG_ID}/**",
                              "--get", SCAN_KEY, "--get", ROGUE_CONTROL_KEY, "--get", ROGUE_IMAGING_KEY,
                              "--tokens", ALIVE)
        stop_file.touch()
        rogue.proc.wait(timeout=60)
        rogue_report = parse_probe_report(rogue.log_path.read_text(encoding="utf-8"))
    finally:
        rogue.stop()
    # the operator is linked to the rogue, and takes what an imaging certificate may send ...
    assert op["links"].count("imaging-host") == 2, op["links"]
    assert op["marked"].get(ROGUE_IMAGING_KEY, 0) > 0, op["marked"]
    assert op["gets"][ROGUE_IMAGING_KEY]["ok"] == [MARK]
    # ... but not its control/** publications, queryables, or a control host liveliness token
    assert op["marked"].get(CONTROL_STATE, 0) == 0
    assert op["samples"].get(CONTROL_STATE, 0) > 0, "the real control host's states must still arrive"
    assert op["gets"][ROGUE_CONTROL_KEY] == {"ok": [], "err": []}
    assert MARK not in op["gets"][SCAN_KEY]["ok"], "the operator took a scan reply from the imaging certificate"
    assert op["gets"][SCAN_KEY]["err"], "the real control host must still answer"
    assert op["tokens"].count(f"sarco/{RIG_ID}/alive/control") == 1, op["tokens"]
    # and the control host does not take scan requests from an imaging certificate
    assert "control-host" in rogue_report["links"], rogue_report
    # (the control host answers a malformed request with an error; the rogue's only reply is its own)
    assert rogue_report["gets"][SCAN_KEY] == {"ok": [MARK], "err": []}, rogue_report


def test_every_authenticated_peer_may_stop_the_rig(lab_system: LabSystem) -> None:
    """An EStop from a peer holding the imaging certificate reaches the control host, which says so."""
    lab = lab_system.lab
    sender = "estop-from-imaging-cert"
    estop = encode(m.EStop(rig_id=RIG_ID, sender=sender, reason="system test"))
    fault_log = lab_system.tmp / "fault-watch.jsonl"
    stop_file = lab_system.tmp / "fault-watch-stop"
    watcher = NsProcess("fault-watch", lab.control.netns, lab_system.probe_argv(
        "operator", "--connect", lab_system.endpoint(lab.control), "--duration", "120", "--until-file",
        str(stop_file), "--sub", f"sarco/{RIG_ID}/fault", "--record", str(fault_log)), lab_system.tmp / "logs")
    try:
        wait_until(lambda: "probe ready" in watcher.log_path.read_text(encoding="utf-8", errors="replace"), 60,
                   "the fault watcher to be up", lab_system.host_failure)
        r = lab_system.probe(lab.imaging, "imaging-host", "--no-acl", "--listen", f"tls/{lab.imaging.address}:0",
                             "--connect", lab_system.endpoint(lab.control), "--duration", "2",
                             "--put-hex", f"sarco/{RIG_ID}/estop={estop.hex()}")
        assert "control-host" in r["links"], r

        def reported() -> bool:
            return any(f.code == "estop" and sender in f.text for _, f in _decoded(fault_log, "/fault", m.Fault))

        wait_until(reported, 30, "the control host to report the EStop", lab_system.host_failure)
    finally:
        stop_file.touch()
        watcher.stop()
    lab_system.reset()   # an EStop latches: the operator resets before the next test scans


ROGUE_SEQ = 987_654_321
"""The frame number of the rogue's fake depth frames: the imaging host's preview republishes the
frame number of every frame its camera returns, so one of these there means the rogue got in."""


def test_a_rogue_without_a_certificate_on_the_rigs_open_session_gets_no_sim_data_into_the_hosts(
        lab_system: LabSystem) -> None:
    """A plain peer joins the simulated rig's plain-TCP session and streams fake depth frames.

    Gossip tells the hosts of it; they must not dial it (they dial only what their configuration
    names), and no plain-TCP peer but the rig's own session may put sim/** into them.
    """
    import numpy as np

    lab = lab_system.lab
    rig_tcp = next(e for e in lab_system.rig.endpoints.zenoh_listen if e.startswith("tcp/"))
    fake = encode(m.DepthFrame(rig_id=RIG_ID, sender="rig", frame_seq=ROGUE_SEQ,
                               depth_mm=np.full((48, 64), 300, dtype=np.uint16), fx_px=50.0, fy_px=50.0,
                               cx_px=32.0, cy_px=24.0, stamp_ns=time.time_ns()))
    stop_file = lab_system.tmp / "plain-rogue-stop"
    preview_log = lab_system.tmp / "preview.jsonl"
    rogue = NsProcess("plain-rogue", lab.imaging.netns, lab_system.probe_argv(
        "plain", "--listen", f"tcp/{lab.imaging.address}:{PLAIN_ROGUE_PORT}", "--connect", rig_tcp,
        "--duration", "120", "--until-file", str(stop_file), "--period", "0.02", "--repeat-hex",
        "--put-hex", f"sim/{RIG_ID}/astra/depth={fake.hex()}", "--put-hex", f"sim/{RIG_ID}/astra/info=00"),
        lab_system.tmp / "logs")
    try:
        wait_until(lambda: "probe ready" in rogue.log_path.read_text(encoding="utf-8", errors="replace"), 60,
                   "the plain rogue to be up", lab_system.host_failure)
        time.sleep(3.0)  # gossip has long told the hosts of it by now
        watch = lab_system.probe(lab.control, "operator", "--duration", "6",
                                 "--sub", f"sarco/{RIG_ID}/imaging/depth", "--record", str(preview_log))
        stop_file.touch()
        rogue.proc.wait(timeout=60)
        rogue_report = parse_probe_report(rogue.log_path.read_text(encoding="utf-8"))
    finally:
        rogue.stop()
    # the rogue is linked to the rig only (plain TCP, no certificate): no host dialled it
    assert rogue_report["links"] == ["None"], rogue_report["links"]
    previews = [f for _, f in _decoded(preview_log, "/imaging/depth", m.DepthFrame)]
    assert len(previews) >= 10, f"only {len(previews)} preview frames (the positive control): {watch}"
    assert not [f for f in previews if f.frame_seq == ROGUE_SEQ], "the rogue's depth frames reached the imaging host"


def test_a_lab_certificate_on_no_list_may_stop_the_rig_but_not_scan(lab_system: LabSystem) -> None:
    """operator-9 (lab CA, on no list of the ACL): its EStop is taken, its scan request never arrives."""
    lab = lab_system.lab
    sender = "estop-from-unlisted-cert"
    estop = encode(m.EStop(rig_id=RIG_ID, sender=sender, reason="system test, unlisted"))
    fault_log = lab_system.tmp / "fault-watch-unlisted.jsonl"
    stop_file = lab_system.tmp / "fault-watch-unlisted-stop"
    watcher = NsProcess("fault-watch-unlisted", lab.control.netns, lab_system.probe_argv(
        "operator", "--connect", lab_system.endpoint(lab.control), "--duration", "120", "--until-file",
        str(stop_file), "--sub", f"sarco/{RIG_ID}/fault", "--record", str(fault_log)), lab_system.tmp / "logs")
    try:
        wait_until(lambda: "probe ready" in watcher.log_path.read_text(encoding="utf-8", errors="replace"), 60,
                   "the fault watcher to be up", lab_system.host_failure)
        scan = lab_system.probe(lab.imaging, "unlisted", "--connect", lab_system.endpoint(lab.control),
                                "--duration", "2", "--get", SCAN_KEY)
        assert "control-host" in scan["links"], scan
        # the control host answers every request it receives (a malformed one with an error): none came
        assert scan["gets"][SCAN_KEY] == {"ok": [], "err": []}, scan["gets"]
        r = lab_system.probe(lab.imaging, "unlisted", "--connect", lab_system.endpoint(lab.control),
                             "--duration", "2", "--put-hex", f"sarco/{RIG_ID}/estop={estop.hex()}")
        assert "control-host" in r["links"], r

        def reported() -> bool:
            return any(f.code == "estop" and sender in f.text for _, f in _decoded(fault_log, "/fault", m.Fault))

        wait_until(reported, 30, "the control host to report the unlisted certificate's EStop",
                   lab_system.host_failure)
    finally:
        stop_file.touch()
        watcher.stop()
    lab_system.reset()   # an EStop latches: the operator resets before the next test scans


LINK_LOSS_BOUND_S = 4.0
"""Link down → the control host reacts (retract, reason: imaging host lost): the lease is 1 s
(a drop is seen after ~0.75-1 s); with Zenoh's default 10 s lease this bound fails."""


def _decoded(path: Path, key_suffix: str, cls: type[Any]) -> list[tuple[float, Any]]:
    """(arrival time, message) of every recorded sample whose key ends with ``key_suffix``."""
    rows = read_jsonl(path) if path.exists() else []
    return [(float(r["t_s"]), decode(bytes.fromhex(r["payload"]), cls)) for r in rows
            if r["key"].endswith(key_suffix)]


def test_link_down_mid_scan_aborts_then_reconnects(lab_system: LabSystem) -> None:
    lab = lab_system.lab
    pids = {name: h.pid for name, h in lab_system.hosts.items()}
    watch_log = lab_system.tmp / "control-watch.jsonl"
    watcher = NsProcess("control-watch", lab.control.netns, lab_system.probe_argv(
        "operator", "--connect", lab_system.endpoint(lab.control), "--duration", "600",
        "--sub", f"sarco/{RIG_ID}/control/scan/status", "--sub", CONTROL_STATE, "--record", str(watch_log)),
        lab_system.tmp / "logs")
    scan = NsProcess("scan-cut", lab.control.netns, lab_system.scan_argv(), lab_system.tmp / "logs")
    link_down = False
    try:
        sweeping: dict[str, str] = {}

        def in_sweep() -> bool:
            for _, st in _decoded(watch_log, "/scan/status", m.ScanStatus):
                if st.phase is m.ScanPhase.SWEEP:
                    sweeping["scan_id"] = st.scan_id
                    return True
            return False

        wait_until(in_sweep, 120, "the scan to reach the sweep", lab_system.host_failure)
        time.sleep(1.0)  # well into the sweep, in contact
        t_down = time.time()
        lab.set_link(lab.imaging, up=False)
        link_down = True

        def final_status() -> m.ScanStatus | None:
            for _, st in _decoded(watch_log, "/scan/status", m.ScanStatus):
                if st.scan_id == sweeping["scan_id"] and st.phase in (m.ScanPhase.ABORTED, m.ScanPhase.COMPLETE):
                    status: m.ScanStatus = st
                    return status
            return None

        # the scan is marked aborted once the probe is off the skin and the axes are home
        wait_until(lambda: final_status() is not None, 90, "the control host to end the scan", lab_system.host_failure)
        final = final_status()
        assert final is not None and final.phase is m.ScanPhase.ABORTED, final
        assert "imaging" in final.message.lower(), final.message
        # how soon the control host acted: its first ControlState naming the lost imaging host
        reacted = [t for t, cs in _decoded(watch_log, "/control/state", m.ControlState)
                   if cs.scan_id == sweeping["scan_id"] and "imaging" in cs.safety_reason.lower()]
        assert reacted, "no ControlState named the lost imaging host"
        reaction_s = min(reacted) - t_down
        print(f"link down -> control host retracting: {reaction_s:.2f} s")
        assert reaction_s <= LINK_LOSS_BOUND_S, f"the control host reacted {reaction_s:.2f} s after the link went down"

        # the probe was lifted off the skin: the world's own force, from the rig's truth log
        truth = lab_system.rig.truth_log_path
        assert truth is not None

        def released() -> bool:
            now = time.time()
            last = [r for r in read_truth(truth).steps if now - 0.5 <= r["t_s"] <= now]
            return bool(last) and all(r["force_n"] < 0.2 for r in last)

        wait_until(released, 20, "the probe to be released (true force < 0.2 N)", lab_system.host_failure)
        peak = max(r["force_n"] for r in read_truth(truth).steps if r["t_s"] >= t_down - 0.1)
        assert peak <= 6.5, f"true force reached {peak:.2f} N after the link went down"
    finally:
        if link_down:
            lab.set_link(lab.imaging, up=True)
        scan.stop()
        watcher.stop()
    # link back: the same processes find each other again, and the next scan completes
    assert {name: h.pid for name, h in lab_system.hosts.items()} == pids
    assert all(h.alive() for h in lab_system.hosts.values()), lab_system.host_failure()
    lab_system.wait_ready(timeout_s=60)
    proc = lab_system.scan()
    assert proc.returncode == 0, f"{proc.stderr[-3000:]}\n{lab_system.host_failure()}"
    assert _summary(proc.stdout)["status"] == "complete"
