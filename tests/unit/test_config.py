"""The one config loader (shared_schema.config) and the files built on it, read from real files."""

from __future__ import annotations

import enum
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import pytest

from control_host.config import ControlConfig, load_control_config
from control_host.host_config import load_control_host_config
from imaging_host.config import load_imaging_config
from shared_schema.config import (
    OneOf,
    Port,
    Range,
    check_fields,
    extra_field,
    load_dataclass,
    path_field,
    read_toml,
)
from shared_schema.endpoints import (
    AhrsEndpoint,
    CanEndpoint,
    IgtlEndpoint,
    NetFtEndpoint,
    RigEndpoints,
    load_endpoints,
)
from shared_schema.errors import ConfigError


class Colour(enum.StrEnum):
    RED = "red"
    BLUE = "blue"


@dataclass(frozen=True)
class Inner:
    port: Port = 80
    host: str = "localhost"


@dataclass(frozen=True)
class Outer:
    name: str
    gain: Annotated[float, Range(ge=0)] = 1.0
    count: int = 3
    enabled: bool = False
    colour: Colour = Colour.RED
    mode: Annotated[str, OneOf("fast", "paper")] = "fast"
    limit_mm: float | None = None
    points: tuple[float, ...] = ()
    origin_mm: tuple[float, float] = (0.0, 0.0)
    ids: dict[str, int] = field(default_factory=dict)
    inner: Inner = field(default_factory=Inner)
    data_file: str = field(default="", metadata=path_field())


@dataclass(frozen=True)
class Open:
    name: str
    rest: dict[str, Any] = field(default_factory=dict, metadata=extra_field())


@dataclass(frozen=True)
class Checked:
    speed_mm_s: Annotated[float, Range(gt=0, lt=10)] = 1.0

    def __post_init__(self) -> None:
        check_fields(self, "checked")


def _error(data: dict[str, Any], **kwargs: Any) -> str:
    with pytest.raises(ConfigError) as info:
        load_dataclass(Outer, data, "f.toml", **kwargs)
    text = str(info.value)
    assert "\n" not in text
    return text


def test_defaults_fill_what_the_file_leaves_out() -> None:
    got = load_dataclass(Outer, {"name": "a"}, "f.toml")
    assert got == Outer(name="a")
    assert got.inner == Inner(port=80, host="localhost") and got.ids == {}


def test_every_type_is_converted_from_toml_values() -> None:
    got = load_dataclass(Outer, {"name": "a", "gain": 2, "count": 7, "enabled": True, "colour": "blue",
                                 "mode": "paper", "limit_mm": 4, "points": [1, 2.5], "origin_mm": [1, 2],
                                 "ids": {"z": 1}, "inner": {"port": 8080}}, "f.toml")
    assert got.gain == 2.0 and isinstance(got.gain, float)
    assert got.colour is Colour.BLUE and got.mode == "paper"
    assert got.limit_mm == 4.0 and got.points == (1.0, 2.5) and got.origin_mm == (1.0, 2.0)
    assert got.ids == {"z": 1} and got.inner == Inner(port=8080, host="localhost")


def test_unknown_keys_are_named_with_their_table() -> None:
    assert _error({"name": "a", "gian": 1.0}) == "f.toml: unknown key(s) gian"
    assert _error({"name": "a", "inner": {"prot": 1}}) == "f.toml: unknown key(s) inner.prot"
    assert _error({"name": "a", "gian": 1.0}, unknown_noun="setting(s)") == "f.toml: unknown setting(s) gian"


def test_missing_required_keys_are_named() -> None:
    assert _error({"gain": 1.0}) == "f.toml: missing name"


@pytest.mark.parametrize(("change", "message"), [
    ({"name": 3}, "f.toml: name must be a string, got 3"),
    ({"gain": "high"}, "f.toml: gain must be a number, got 'high'"),
    ({"gain": True}, "f.toml: gain must be a number, got True"),
    ({"gain": math.nan}, "f.toml: gain must be a finite number, got nan"),
    ({"count": 2.5}, "f.toml: count must be an integer, got 2.5"),
    ({"count": True}, "f.toml: count must be an integer, got True"),
    ({"enabled": 1}, "f.toml: enabled must be true or false, got 1"),
    ({"colour": "green"}, "f.toml: colour must be one of red, blue, got 'green'"),
    ({"points": 1.0}, "f.toml: points must be a list, got 1.0"),
    ({"points": [1.0, "x"]}, "f.toml: points[1] must be a number, got 'x'"),
    ({"origin_mm": [1.0]}, "f.toml: origin_mm must have 2 elements, got 1"),
    ({"ids": {"z": "one"}}, "f.toml: ids.z must be an integer, got 'one'"),
    ({"inner": 5}, "f.toml: inner must be a table, got 5"),
    ({"inner": {"host": 1}}, "f.toml: inner.host must be a string, got 1"),
])
def test_wrong_types_name_the_file_and_key(change: dict[str, Any], message: str) -> None:
    assert _error({"name": "a", **change}) == message


@pytest.mark.parametrize(("change", "message"), [
    ({"gain": -0.5}, "f.toml: gain must be >= 0, got -0.5"),
    ({"inner": {"port": 0}}, "f.toml: inner.port must be > 0 and <= 65535, got 0"),
    ({"inner": {"port": 70000}}, "f.toml: inner.port must be > 0 and <= 65535, got 70000"),
    ({"mode": "slow"}, "f.toml: mode must be one of 'fast', 'paper', got 'slow'"),
])
def test_out_of_range_values_name_the_file_and_key(change: dict[str, Any], message: str) -> None:
    assert _error({"name": "a", **change}) == message


def test_relative_paths_resolve_against_the_file_folder(tmp_path: Path) -> None:
    got = load_dataclass(Outer, {"name": "a", "data_file": "cal.json"}, "f.toml", base_dir=tmp_path)
    assert got.data_file == str(tmp_path / "cal.json")
    absolute = load_dataclass(Outer, {"name": "a", "data_file": "/etc/cal.json"}, "f.toml", base_dir=tmp_path)
    assert absolute.data_file == "/etc/cal.json"


def test_given_fields_are_not_read_from_the_file() -> None:
    assert load_dataclass(Outer, {"gain": 2.0}, "f.toml", name="given").name == "given"
    assert _error({"name": "from file"}, name="given") == "f.toml: unknown key(s) name"


def test_an_extra_field_collects_the_other_keys() -> None:
    assert load_dataclass(Open, {"name": "a", "phantom": "ham", "n": 2}, "f.json") == \
        Open(name="a", rest={"phantom": "ham", "n": 2})


def test_check_fields_guards_configs_built_in_code() -> None:
    assert Checked(speed_mm_s=5).speed_mm_s == 5
    with pytest.raises(ConfigError, match=r"^checked: speed_mm_s must be > 0 and < 10, got 10.0$"):
        Checked(speed_mm_s=10.0)
    with pytest.raises(ConfigError, match="speed_mm_s must be a finite number"):
        Checked(speed_mm_s=math.inf)
    with pytest.raises(ConfigError, match=re.escape("f.toml: speed_mm_s must be > 0 and < 10, got -1")):
        load_dataclass(Checked, {"speed_mm_s": -1}, "f.toml")


def test_read_toml_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"cannot read host config .*missing.toml"):
        read_toml(tmp_path / "missing.toml", "host config")
    bad = tmp_path / "bad.toml"
    bad.write_text("a = = 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"host config .*bad.toml is not valid TOML"):
        read_toml(bad, "host config")


# ---------------------------------------------------------------------- the real files


@pytest.mark.parametrize(("load", "text", "message"), [
    (load_control_host_config, '[can]\nbitrate = "1M"\n', "{path}: can.bitrate must be an integer, got '1M'"),
    (load_control_host_config, "[netft]\nrdt_port = 0\n", "{path}: netft.rdt_port must be > 0 and <= 65535, got 0"),
    (load_control_host_config, "[control]\nforce_limit_n = -1.0\n",
     "{path}: control.force_limit_n must be > 0, got -1.0"),
    (load_control_host_config, "[control]\nforce_ref_n = 2.0\n", "{path}: unknown key(s) control.force_ref_n"),
    (load_control_host_config, '[zenoh]\nlisten = "tcp/127.0.0.1:0"\n',
     "{path}: zenoh.listen must be a list, got 'tcp/127.0.0.1:0'"),
    (load_control_host_config, "realtime_priority = 100\n",
     "{path}: realtime_priority must be >= 0 and <= 99, got 100"),
    (load_control_host_config, "rig_pid = 5\n", "{path}: unknown key(s) rig_pid"),
    (load_control_host_config, '[can]\ninterface = "socketcand"\n',
     "{path}: CAN bus: the socketcand interface needs a host and a port"),
    (load_control_config, "ft_axis = 3\n", "{path}: ft_axis must be one of 0, 1, 2, got 3"),
    (load_control_config, "forse_ref_n = 2.0\n", "{path}: unknown control setting(s) forse_ref_n"),
    (load_imaging_config, 'camera_source = "kinect"\n',
     "imaging config {path}: camera_source must be one of 'rig', 'astra', got 'kinect'"),
    (load_imaging_config, "band_mm = 25\n", "imaging config {path}: band_mm must be > 0 and <= 20, got 25.0"),
])
def test_host_file_errors_name_the_file_and_dotted_key(tmp_path: Path, load: Any, text: str, message: str) -> None:
    path = tmp_path / "host.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load(path)
    assert str(info.value) == message.format(path=path)


def test_control_host_file_resolves_relative_paths(tmp_path: Path) -> None:
    path = tmp_path / "host.toml"
    path.write_text('robot_file = "robot.toml"\n[zenoh]\nconfig_file = "z.json5"\n'
                    '[control]\ncalibration_file = "cal.json"\nforce_limit_n = 7.0\n', encoding="utf-8")
    cfg = load_control_host_config(path)
    base = tmp_path.resolve()
    assert cfg.robot_file == str(base / "robot.toml")
    assert cfg.zenoh.config_file == str(base / "z.json5") and cfg.zenoh.listen == ()
    assert cfg.control.calibration_file == str(base / "cal.json") and cfg.control.force_limit_n == 7.0
    assert cfg.can == CanEndpoint() and cfg.netft == NetFtEndpoint() and cfg.ahrs == AhrsEndpoint()


def test_control_config_ranges_hold_for_overrides_too() -> None:
    with pytest.raises(ConfigError, match=re.escape("control config: settle_s must be >= 0, got -0.1")):
        ControlConfig().with_overrides(settle_s=-0.1)
    with pytest.raises(ConfigError, match=re.escape("control config: stiffness_limit_fraction must be > 0 and <= 1")):
        ControlConfig(stiffness_limit_fraction=1.5)
    with pytest.raises(ConfigError, match=re.escape("ft_axis_sign must be one of 1.0, -1.0")):
        ControlConfig(ft_axis_sign=0.5)


def test_imaging_file_gives_the_probe_address(tmp_path: Path) -> None:
    path = tmp_path / "imaging.toml"
    path.write_text('probe_host = "10.0.0.2"\nprobe_port = 18945\n', encoding="utf-8")
    assert load_imaging_config(path).probe == IgtlEndpoint(host="10.0.0.2", port=18945)


def _endpoints() -> RigEndpoints:
    return RigEndpoints(
        rig_id="rig3", zenoh_listen=("tcp/127.0.0.1:7447",),
        can=CanEndpoint(interface="socketcand", host="127.0.0.1", port=29536, channel="can0",
                        node_ids={"z": 1, "theta": 2, "r": 3, "psi": 4}),
        netft=NetFtEndpoint(host="127.0.0.1", rdt_port=40001, http_port=40002),
        ahrs=AhrsEndpoint(port="/dev/pts/7", baudrate=115200), igtl=IgtlEndpoint(host="127.0.0.1", port=40003),
        pid=1234, extra={"phantom": "ham_gelatin", "truth_log": None})


def test_endpoints_file_round_trips_with_its_extra_keys(tmp_path: Path) -> None:
    path = tmp_path / "ep.json"
    _endpoints().write(path)
    data = json.loads(path.read_text(encoding="utf-8"))
    assert data["zenoh"] == {"listen": ["tcp/127.0.0.1:7447"]} and data["phantom"] == "ham_gelatin"
    assert data["can"]["node_ids"] == {"z": 1, "theta": 2, "r": 3, "psi": 4}
    assert load_endpoints(path) == _endpoints()
    assert [p.name for p in tmp_path.iterdir()] == ["ep.json"]   # no temporary file left behind


def test_endpoints_file_errors_name_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "ep.json"
    good = _endpoints().to_json()
    for change, message in [
        ({"netft": {**good["netft"], "rdt_port": "x"}}, "netft.rdt_port must be an integer, got 'x'"),
        ({"zenoh": {}}, "missing zenoh.listen"),
        ({"igtl": None}, "igtl must be a table, got None"),
        ({"can": {**good["can"], "bitrat": 1}}, "unknown key(s) can.bitrat"),
    ]:
        path.write_text(json.dumps({**good, **change}), encoding="utf-8")
        with pytest.raises(ConfigError) as info:
            load_endpoints(path)
        assert str(info.value) == f"endpoints file {path}: {message}"
    path.write_text("[1, 2]", encoding="utf-8")
    with pytest.raises(ConfigError, match="expected a JSON object"):
        load_endpoints(path)
    with pytest.raises(ConfigError, match="cannot read endpoints file"):
        load_endpoints(tmp_path / "missing.json")


def test_one_can_argument_builder_for_both_interfaces() -> None:
    assert CanEndpoint().bus_kwargs() == {"interface": "socketcan", "channel": "can0", "bitrate": 1_000_000}
    assert _endpoints().can.bus_kwargs() == {"interface": "socketcand", "channel": "can0", "host": "127.0.0.1",
                                             "port": 29536, "tcp_tune": True}


def test_host_configs_take_the_rigs_addresses(tmp_path: Path) -> None:
    path = tmp_path / "host.toml"
    path.write_text("[can]\nbitrate = 500000\n", encoding="utf-8")
    ep = _endpoints()
    ctl = load_control_host_config(path).with_endpoints(ep)
    assert ctl.can.host == "127.0.0.1" and ctl.can.port == 29536 and ctl.can.bitrate == 500000
    assert ctl.netft is ep.netft and ctl.ahrs is ep.ahrs and ctl.rig_pid == 1234 and ctl.rig_id == "rig3"
    assert ctl.zenoh.connect == ep.zenoh_listen
    img = load_imaging_config(None).with_endpoints(ep)
    assert img.probe == ep.igtl
