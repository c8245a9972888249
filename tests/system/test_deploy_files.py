"""deploy/ as shipped: the Zenoh configs through the hosts' own loaders, the host TOML files,
the certificate script's output (checked by openssl), the systemd units and udev rules.

These need no namespaces and run everywhere; the two-namespace test runs the same files live.
"""

from __future__ import annotations

import configparser
import json
import shutil
import stat
import subprocess
from pathlib import Path
from typing import Any

import pytest
import zenoh

from control_host.host_config import load_control_host_config
from imaging_host.config import load_imaging_config
from shared_schema.transport import make_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
ZENOH_FILES = ("imaging-host", "control-host", "operator")
pytestmark = pytest.mark.timeout(120)


def _get(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


@pytest.mark.parametrize("name", ZENOH_FILES)
def test_zenoh_config_as_a_host_loads_it(name: str) -> None:
    """What make_config makes of the file (as a host with no listen/connect of its own)."""
    conf = make_config(listen=(), connect=(), config_file=DEPLOY / "zenoh" / f"{name}.json5")
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "transport/shared_memory/enabled") is False
    assert _get(conf, "transport/link/tx/lease") == 1000
    tls = _get(conf, "transport/link/tls")
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert tls["root_ca_certificate"] == "/etc/sarcoscan/tls/ca.pem"
    assert tls["connect_certificate"].endswith(".pem") and tls["connect_private_key"].endswith(".key")
    listen, connect = _get(conf, "listen/endpoints"), _get(conf, "connect/endpoints")
    assert connect and all(e.startswith("tls/") for e in listen + connect), (listen, connect)
    if name == "operator":
        assert listen == []
    else:
        assert len(listen) == 1 and tls["listen_certificate"] == f"/etc/sarcoscan/tls/{name}.pem"
    acl = _get(conf, "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"


def test_host_overrides_replace_endpoints_and_keep_security() -> None:
    """--endpoints/[zenoh] connect replace the file's connect list; TLS, ACL, lease stay."""
    conf = make_config(listen=("tls/10.0.0.1:7447",), connect=("tls/10.0.0.2:7447", "tcp/10.0.0.2:4000"),
                       config_file=DEPLOY / "zenoh" / "imaging-host.json5")
    assert _get(conf, "listen/endpoints") == ["tls/10.0.0.1:7447"]
    assert _get(conf, "connect/endpoints") == ["tls/10.0.0.2:7447", "tcp/10.0.0.2:4000"]
    assert _get(conf, "access_control/enabled") is True
    assert _get(conf, "transport/link/tls/enable_mtls") is True
    assert _get(conf, "transport/link/tx/lease") == 1000


def test_the_three_files_share_one_access_control_list() -> None:
    acls = [zenoh.Config.from_json5((DEPLOY / "zenoh" / f"{n}.json5").read_text(encoding="utf-8"))
            .get_json("access_control") for n in ZENOH_FILES]
    assert acls[0] == acls[1] == acls[2]
    acl = json.loads(acls[0])
    rules = {r["id"] for r in acl["rules"]}
    subjects = {s["id"] for s in acl["subjects"]}
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= rules and set(policy["subjects"]) <= subjects, policy
    # only the control host's certificate may publish or serve control/**
    granted = {p["id"]: p for p in acl["policies"]}
    control_rules = {r["id"] for r in acl["rules"] if "sarco/*/control/**" in r["key_exprs"]
                     and "ingress" in r["flows"] and {"put", "declare_queryable"} & set(r["messages"])}
    for policy in granted.values():
        if control_rules & set(policy["rules"]):
            assert policy["subjects"] == ["control-host"], policy


def test_host_toml_examples_load() -> None:
    img = load_imaging_config(DEPLOY / "hosts" / "imaging-host.toml")
    assert img.camera_source == "astra" and img.probe_port == 18944
    assert img.zenoh.config_file == "/etc/sarcoscan/zenoh/imaging-host.json5"
    assert img.zenoh.listen == () and img.zenoh.connect == ()   # the file's lists are used
    ctl = load_control_host_config(DEPLOY / "hosts" / "control-host.toml")
    assert ctl.zenoh.config_file == "/etc/sarcoscan/zenoh/control-host.json5"
    assert ctl.zenoh.listen == () and ctl.zenoh.connect == ()
    assert (ctl.can.interface, ctl.can.channel, ctl.can.bitrate) == ("socketcan", "can0", 1_000_000)
    assert ctl.netft.host == "192.168.1.1" and ctl.ahrs.port == "/dev/myahrs"
    assert ctl.realtime_priority > 0 and ctl.lock_memory


def _openssl(*args: str) -> str:
    proc = subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_make_certs(tmp_path: Path) -> None:
    script = ["bash", str(DEPLOY / "make-certs.sh"), "-d", str(tmp_path)]

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*script, *args], capture_output=True, text=True, timeout=60)

    assert run("host", "imaging-host", "10.0.0.1").returncode == 1    # no CA yet
    assert run("ca").returncode == 0
    assert run("ca").returncode == 1                                  # never replaces the lab CA
    assert run("host", "imaging-host", "10.0.0.1", "imaging-pc.lab").returncode == 0
    assert run("operator", "alice").returncode == 0
    assert run("operator", "bad name").returncode == 2
    ca = str(tmp_path / "ca.pem")
    for cn, usage in (("imaging-host", "TLS Web Server Authentication, TLS Web Client Authentication"),
                      ("operator-alice", "TLS Web Client Authentication")):
        pem = str(tmp_path / f"{cn}.pem")
        assert _openssl("verify", "-CAfile", ca, pem).strip().endswith("OK")
        text = _openssl("x509", "-in", pem, "-noout", "-text")
        assert f"CN = {cn}" in text or f"CN={cn}" in text
        assert usage in text
        key = tmp_path / f"{cn}.key"
        assert "BEGIN PRIVATE KEY" in key.read_text(encoding="utf-8")    # PKCS#8, what rustls reads
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
    host_text = _openssl("x509", "-in", str(tmp_path / "imaging-host.pem"), "-noout", "-ext", "subjectAltName")
    assert "IP Address:10.0.0.1" in host_text and "DNS:imaging-pc.lab" in host_text


@pytest.mark.parametrize("unit", ["sarcoscan-imaging-host.service", "sarcoscan-control-host.service"])
def test_systemd_units(unit: str) -> None:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(DEPLOY / "systemd" / unit, encoding="utf-8")
    svc = parser["Service"]
    assert svc["Restart"] == "on-failure"
    host = "control-host" if "control" in unit else "imaging-host"
    assert svc["ExecStart"].split()[1:] == [host, "--config", f"/etc/sarcoscan/{host}.toml"]
    if host == "control-host":
        assert "CAP_SYS_NICE" in svc["AmbientCapabilities"] and "CAP_IPC_LOCK" in svc["AmbientCapabilities"]
        assert svc["LimitMEMLOCK"] == "infinity" and int(svc["LimitRTPRIO"]) >= 50


def test_udev_rules_name_the_devices() -> None:
    rules = [line for line in (DEPLOY / "udev" / "99-sarcoscan.rules").read_text(encoding="utf-8").splitlines()
             if line.strip() and not line.startswith("#")]
    assert any('ATTR{idVendor}=="2bc5"' in r and 'ATTR{idProduct}=="0407"' in r for r in rules)
    assert any('SYMLINK+="myahrs"' in r and 'GROUP="dialout"' in r for r in rules)
