"""The one codec: round trips of every message type, and SchemaError for every malformed input."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared_schema import codec
from shared_schema import messages as m
from shared_schema.errors import SchemaError

finite = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1e9, max_value=1e9)
text = st.text(max_size=20)
header = {"rig_id": st.just("rig0"), "sender": text, "seq": st.integers(0, 2**62), "stamp_ns": st.integers(0, 2**62)}

poses = st.builds(m.JointPose, z_mm=finite, theta_deg=finite, r_mm=finite, psi_deg=finite)
arcs = st.builds(m.Arc, center_x_mm=finite, center_y_mm=finite,
                 radius_mm=st.floats(min_value=0.1, max_value=1e4), n_points=st.integers(3, 100),
                 first_index=st.integers(0, 100), last_index=st.integers(0, 200), from_deg=finite, to_deg=finite)


def arrays(dtype: Any, max_side: int = 6) -> st.SearchStrategy[np.ndarray]:
    shape = st.tuples(st.integers(0, max_side), st.integers(0, max_side))
    if np.dtype(dtype).kind == "f":
        return shape.flatmap(lambda s: st.lists(finite, min_size=s[0] * s[1], max_size=s[0] * s[1]).map(
            lambda v, s=s: np.asarray(v, dtype=dtype).reshape(s)))
    return shape.flatmap(lambda s: st.lists(st.integers(0, 255), min_size=s[0] * s[1], max_size=s[0] * s[1]).map(
        lambda v, s=s: np.asarray(v, dtype=dtype).reshape(s)))


def vec() -> st.SearchStrategy[np.ndarray]:
    return st.lists(finite, max_size=40).map(lambda v: np.asarray(v, dtype=np.float64))


STRATEGIES: dict[type[m.Message], st.SearchStrategy[Any]] = {
    m.ArcFitRequest: st.builds(m.ArcFitRequest, **header, z_mm=finite, arcs=st.sampled_from(["1", "2", "auto"]),
                               method=st.sampled_from(["fast", "paper"]), n_frames=st.integers(1, 30), band_mm=finite),
    m.ArcFit: st.builds(m.ArcFit, **header, z_mm=finite, method=text, arcs=st.lists(arcs, max_size=3).map(tuple),
                        total_error_mm=finite, average_error_mm=finite, points_x_mm=vec(), points_y_mm=vec(),
                        n_frames=st.integers(0, 10)),
    m.SurfaceSlice: st.builds(m.SurfaceSlice, **header, z_mm=finite, x_mm=vec(), y_mm=vec()),
    m.CameraInfo: st.builds(m.CameraInfo, **header, width_px=st.integers(1, 4096), height_px=st.integers(1, 4096),
                            fx_px=finite, fy_px=finite, cx_px=finite, cy_px=finite, robot_from_camera=arrays("<f8", 4)),
    m.DepthFrame: st.builds(m.DepthFrame, **header, frame_seq=st.integers(0, 10**9), depth_mm=arrays("<u2"),
                            fx_px=finite, fy_px=finite, cx_px=finite, cy_px=finite),
    m.UsFrame: st.builds(m.UsFrame, **header, scan_id=text, frame_seq=st.integers(0, 10**9), image=arrays("|u1"),
                         axial_spacing_mm=finite, lateral_spacing_mm=finite, pose=st.none() | poses,
                         force_n=st.none() | finite, frames_missed=st.integers(0, 100)),
    m.ThicknessMeasurement: st.builds(m.ThicknessMeasurement, **header, scan_id=text, frame_seq=st.integers(0, 10**6),
                                      theta_deg=st.none() | finite, z_mm=st.none() | finite, accepted=st.booleans(),
                                      thickness_mm=st.none() | finite, superficial_depth_mm=st.none() | finite,
                                      deep_depth_mm=st.none() | finite, confidence=finite, reason=text),
    m.ScanResult: st.builds(m.ScanResult, **header, scan_id=text, status=st.sampled_from(["complete", "aborted"]),
                            reason=text, record_dir=text,
                            summary=st.dictionaries(st.text(max_size=5), st.none() | finite | text | st.booleans(),
                                                    max_size=5)),
    m.ScanRequest: st.builds(m.ScanRequest, **header, z_mm=st.lists(finite, min_size=1, max_size=4).map(tuple),
                             theta_from_deg=finite, theta_to_deg=finite, dtheta_deg=finite, force_ref_n=finite,
                             theta_speed_deg_s=finite, arcs=text, fit_method=text, plan_method=text,
                             subject_id=text, sex=st.sampled_from(list(m.Sex)),
                             given_arcs=st.lists(arcs, max_size=2).map(tuple)),
    m.ScanReply: st.builds(m.ScanReply, **header, accepted=st.booleans(), scan_id=text,
                           reasons=st.lists(text, max_size=3).map(tuple)),
    m.ScanStatus: st.builds(m.ScanStatus, **header, scan_id=text, phase=st.sampled_from(list(m.ScanPhase)),
                            progress=finite, slice_index=st.integers(0, 10), message=text),
    m.ScanAbort: st.builds(m.ScanAbort, **header, scan_id=text, reason=text),
    m.StiffnessRequest: st.builds(m.StiffnessRequest, **header, z_mm=st.none() | finite, push_mm=finite),
    m.StiffnessResult: st.builds(m.StiffnessResult, **header, ok=st.booleans(),
                                 stiffness_n_per_mm=st.none() | finite, force_initial_n=st.none() | finite,
                                 force_final_n=st.none() | finite, push_mm=st.none() | finite, reason=text),
    m.ControlState: st.builds(m.ControlState, **header, scan_id=text, cycle=st.integers(0, 10**9),
                              phase=st.sampled_from(list(m.ScanPhase)), commanded=poses, measured=poses,
                              planned=st.none() | poses, psi_ahrs_deg=st.none() | finite,
                              force_raw_n=st.none() | finite, force_comp_n=st.none() | finite,
                              force_ref_n=st.none() | finite, loop_period_ms=finite, overruns=st.integers(0, 10**6),
                              safety=st.sampled_from(list(m.SafetyState)), safety_reason=text),
    m.EStop: st.builds(m.EStop, **header, reason=text),
    m.Fault: st.builds(m.Fault, **header, source=text, code=text, text=text, scan_id=text),
    m.Ack: st.builds(m.Ack, **header, ok=st.booleans(), text=text),
    m.FaultInjection: st.builds(m.FaultInjection, **header, name=text, args=st.lists(text, max_size=3).map(tuple)),
}


def test_every_message_type_has_a_strategy() -> None:
    assert set(STRATEGIES) == set(m.MESSAGE_TYPES)
    assert len(m.REGISTRY) == len(m.MESSAGE_TYPES), "type tags must be unique"


def _equal(a: Any, b: Any) -> bool:
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, tuple):
        return isinstance(b, tuple) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=lambda c: c.TYPE)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_round_trip(cls: type[m.Message], data: st.DataObject) -> None:
    msg = data.draw(STRATEGIES[cls])
    wire = codec.encode(msg)
    assert _equal(codec.decode(wire, cls), msg)
    assert _equal(codec.decode_any(wire, m.REGISTRY), msg)


def test_wire_is_one_plain_msgpack_map_keyed_by_field_names() -> None:
    msg = m.UsFrame(rig_id="rig0", sender="t", seq=3, stamp_ns=7, scan_id="s", frame_seq=1,
                    image=np.arange(6, dtype=np.uint8).reshape(2, 3), axial_spacing_mm=0.1, lateral_spacing_mm=0.3,
                    pose=m.JointPose(z_mm=1, theta_deg=2, r_mm=3, psi_deg=4), force_n=2.5)
    raw = msgpack.unpackb(codec.encode(msg), raw=False)
    assert raw["type"] == "UsFrame" and raw["schema_version"] == codec.SCHEMA_VERSION
    assert raw["image"] == {"dtype": "|u1", "shape": [2, 3], "data": bytes(range(6))}
    assert raw["pose"] == {"z_mm": 1.0, "theta_deg": 2.0, "r_mm": 3.0, "psi_deg": 4.0}
    assert set(raw) == {f.name for f in dataclasses.fields(msg)} | {"type", "schema_version"}


def _good() -> dict[str, Any]:
    msg = m.Fault(rig_id="rig0", sender="t", source="ft", code="stale", text="F/T data stale")
    raw: dict[str, Any] = msgpack.unpackb(codec.encode(msg), raw=False)
    return raw


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)  # type: ignore[no-any-return]


def _mutated(**changes: Any) -> bytes:
    raw = _good()
    for k, v in changes.items():
        if v is KeyError:
            raw.pop(k)
        else:
            raw[k] = v
    return _pack(raw)


MALFORMED = {
    "garbage": b"\xc1\xff\x00garbage",
    "empty": b"",
    "truncated": codec.encode(m.Fault(rig_id="r", sender="s", source="a", code="b", text="c"))[:-3],
    "not a map": _pack([1, 2, 3]),
    "wrong type tag": _mutated(type="EStop"),
    "unknown type tag": _mutated(type="NoSuchMessage"),
    "no type tag": _mutated(type=KeyError),
    "unknown version": _mutated(schema_version=99),
    "no version": _mutated(schema_version=KeyError),
    "missing field": _mutated(code=KeyError),
    "mistyped field": _mutated(code=5),
    "mistyped int": _mutated(seq="3"),
    "bool as int": _mutated(seq=True),
    "extra field": _mutated(surprise=1),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_malformed_payloads_raise_schema_error(name: str) -> None:
    with pytest.raises(SchemaError):
        codec.decode(MALFORMED[name], m.Fault)
    with pytest.raises(SchemaError):  # an EStop tag on Fault fields: unknown fields for EStop
        codec.decode_any(MALFORMED[name], m.REGISTRY)


def _state_raw(**changes: Any) -> bytes:
    pose = m.JointPose(z_mm=0, theta_deg=90, r_mm=40, psi_deg=0)
    msg = m.ControlState(rig_id="r", sender="s", scan_id="x", cycle=1, phase=m.ScanPhase.SWEEP, commanded=pose,
                         measured=pose, planned=None, psi_ahrs_deg=0.1, force_raw_n=2.0, force_comp_n=2.4,
                         force_ref_n=2.5, loop_period_ms=20.0, overruns=0, safety=m.SafetyState.OK)
    raw = msgpack.unpackb(codec.encode(msg), raw=False)
    raw.update(changes)
    return _pack(raw)


@pytest.mark.parametrize("bad", [
    {"force_comp_n": math.nan}, {"force_comp_n": math.inf}, {"loop_period_ms": -math.inf},
    {"commanded": {"z_mm": math.nan, "theta_deg": 90.0, "r_mm": 40.0, "psi_deg": 0.0}},
    {"commanded": {"z_mm": 0.0, "theta_deg": 90.0}},
    {"phase": "dancing"}, {"safety": 3}, {"cycle": 1.5},
])
def test_nonfinite_and_invalid_nested_fields_are_rejected(bad: dict[str, Any]) -> None:
    with pytest.raises(SchemaError):
        codec.decode(_state_raw(**bad), m.ControlState)


@pytest.mark.parametrize("array", [
    {"dtype": "<u2", "shape": [2, 2], "data": b"\x00" * 7},          # wrong byte count
    {"dtype": "object", "shape": [1], "data": b"\x00"},               # not an allowed dtype
    {"dtype": "<f8", "shape": [1], "data": np.array([np.nan]).tobytes()},  # NaN in a float array
    {"dtype": "<u2", "shape": [-1], "data": b""},                     # negative dimension
    {"dtype": "<u2", "shape": [1]},                                   # missing data
    [1, 2, 3],                                                        # not an array map
])
def test_bad_arrays_are_rejected(array: Any) -> None:
    msg = m.SurfaceSlice(rig_id="r", sender="s", z_mm=1.0, x_mm=np.zeros(1), y_mm=np.zeros(1))
    raw = msgpack.unpackb(codec.encode(msg), raw=False)
    raw["x_mm"] = array
    with pytest.raises(SchemaError):
        codec.decode(_pack(raw), m.SurfaceSlice)


def test_constructing_a_message_with_nan_pose_fails() -> None:
    with pytest.raises(SchemaError):
        m.JointPose(z_mm=math.nan, theta_deg=0, r_mm=0, psi_deg=0)


def test_big_endian_arrays_are_sent_little_endian() -> None:
    arr = np.arange(4, dtype=">u2").reshape(2, 2)
    msg = m.DepthFrame(rig_id="r", sender="s", frame_seq=0, depth_mm=arr, fx_px=1, fy_px=1, cx_px=0, cy_px=0)
    out = codec.decode(codec.encode(msg), m.DepthFrame)
    assert out.depth_mm.dtype == np.dtype("<u2") and np.array_equal(out.depth_mm, arr)
