"""One generic codec: frozen message dataclasses ↔ MessagePack.

Each payload is exactly one MessagePack map keyed by the dataclass field names, plus ``type``
(the class's tag) and ``schema_version``. numpy arrays travel as a map
``{"dtype": "<u2", "shape": [h, w], "data": <bytes>}``; nested dataclasses as maps; enums by
value; tuples as arrays. Any MessagePack reader can therefore read the wire without this code.

The same codec gives the JSON form of the scan summary and the record's lines
(:func:`to_json_object`, :func:`from_json_object`): the same maps, except that an optional field
left at its default None is omitted, so a JSON object carries only what is known — unless the field
is declared with ``metadata=SAY_NULL``: then None is itself the news (``calibration: null`` says
"uncalibrated") and the JSON object says it.

Anything undecodable — garbage, truncation, a wrong type tag or version, a missing, extra or
mistyped field, a non-finite float where a finite one is required — raises :class:`SchemaError`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Callable, Mapping
from functools import cache
from typing import Any, TypeVar, Union, get_args, get_origin

import msgpack
import numpy as np
import numpy.typing as npt

from shared_schema.errors import SchemaError

SCHEMA_VERSION = 2
"""Version of the wire schema; a receiver rejects any other (2: typed scan summary in ScanStatus/ScanResult)."""

_ALLOWED_DTYPES = frozenset({"|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<f4", "<f8", "|b1", "<i8", "<u8"})
_MAX_ARRAY_BYTES = 64 * 1024 * 1024

M = TypeVar("M")


def _array_to_wire(arr: npt.NDArray[Any]) -> dict[str, Any]:
    a = np.ascontiguousarray(arr)
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    a = a.astype(dt, copy=False)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def _array_from_wire(value: Any, where: str) -> npt.NDArray[Any]:
    if not isinstance(value, Mapping) or set(value) != {"dtype", "shape", "data"}:
        raise SchemaError(f"{where}: expected an array map with dtype, shape, data")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(dtype, str) or dtype not in _ALLOWED_DTYPES:
        raise SchemaError(f"{where}: unsupported array dtype {dtype!r}")
    if not isinstance(shape, list | tuple) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise SchemaError(f"{where}: bad array shape {shape!r}")
    if not isinstance(data, bytes):
        raise SchemaError(f"{where}: array data must be bytes")
    dt = np.dtype(dtype)
    count = math.prod(shape)
    if count * dt.itemsize != len(data) or len(data) > _MAX_ARRAY_BYTES:
        raise SchemaError(f"{where}: array of shape {shape} {dtype} needs {count * dt.itemsize} bytes, got {len(data)}")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise SchemaError(f"{where}: array holds non-finite values")
    return arr


def _to_wire(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_wire(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, np.ndarray):
        return _array_to_wire(value)
    if isinstance(value, tuple | list):
        return [_to_wire(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _to_wire(v) for k, v in value.items()}
    return value


KEEP_NULL = "sarcoscan.keep_null"
"""Field metadata: write None as null in the JSON form instead of leaving the key out
(``field(default=None, metadata=SAY_NULL)``)."""
SAY_NULL: Mapping[str, bool] = types.MappingProxyType({KEEP_NULL: True})


def _to_json(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out: dict[str, Any] = {}
        for f in dataclasses.fields(value):
            v = getattr(value, f.name)
            if v is None and f.default is None and not f.metadata.get(KEEP_NULL):
                continue  # an optional field nobody set: absent from the JSON object
            out[f.name] = _to_json(v)
        return out
    if isinstance(value, np.ndarray):
        raise TypeError("numpy arrays have no JSON form here (record images go to PNG files)")
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, tuple | list):
        return [_to_json(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _to_json(v) for k, v in value.items()}
    return value


def to_json_object(obj: Any) -> dict[str, Any]:
    """The JSON object of a dataclass (summary, record line): field names as keys, enums by value,
    tuples as lists, optional fields left at None omitted. Non-finite floats stay as they are:
    ``json.dumps(..., allow_nan=False)`` refuses them, as it should."""
    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        raise TypeError(f"to_json_object takes a dataclass instance, not {type(obj).__name__}")
    out: dict[str, Any] = _to_json(obj)
    return out


def from_json_object(cls: type[M], value: Any, where: str | None = None) -> M:
    """Validate a JSON object (or any plain map) and build ``cls`` from it, like :func:`decode`.

    Missing fields take their defaults; a missing required, unknown or mistyped field, or a
    non-finite number, raises :class:`SchemaError` naming the field (``where`` prefixes it).
    """
    return _decode_fields(cls, value, where or cls.__name__)


def _is_ndarray_hint(hint: Any) -> bool:
    return hint is np.ndarray or get_origin(hint) is np.ndarray


Decoder = Callable[[Any, str], Any]

_PLAIN_WANTED: dict[type, str] = {bool: "a bool", int: "an int", str: "a string", bytes: "bytes"}
"""The wire types taken as they come, checked only for their type (and how an error names each)."""


@cache
def _decoder_for(hint: Any) -> Decoder:
    """A function that validates and converts one wire value to the Python type ``hint``."""
    origin = get_origin(hint)
    if hint is Any:
        return _decode_json_like
    if origin in (Union, types.UnionType):
        args = get_args(hint)
        non_none = [a for a in args if a is not type(None)]
        inner = _decoder_for(non_none[0]) if len(non_none) == 1 else None
        if inner is None or len(args) != 2:
            raise TypeError(f"unsupported union {hint}")

        def optional(value: Any, where: str) -> Any:
            return None if value is None else inner(value, where)

        return optional
    if _is_ndarray_hint(hint):
        return _array_from_wire
    if origin is tuple:
        args = get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            item = _decoder_for(args[0])

            def tuple_of(value: Any, where: str) -> Any:
                if not isinstance(value, list | tuple):
                    raise SchemaError(f"{where}: expected an array")
                return tuple(item(v, f"{where}[{i}]") for i, v in enumerate(value))

            return tuple_of
        items = [_decoder_for(a) for a in args]

        def fixed_tuple(value: Any, where: str) -> Any:
            if not isinstance(value, list | tuple) or len(value) != len(items):
                raise SchemaError(f"{where}: expected an array of {len(items)}")
            return tuple(d(v, f"{where}[{i}]") for i, (d, v) in enumerate(zip(items, value, strict=True)))

        return fixed_tuple
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        enum_type = hint

        def enum_value(value: Any, where: str) -> Any:
            try:
                return enum_type(value)
            except ValueError:
                raise SchemaError(f"{where}: {value!r} is not a {enum_type.__name__}") from None

        return enum_value
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return lambda value, where: _decode_fields(hint, value, where)
    if hint in _PLAIN_WANTED:
        wanted = _PLAIN_WANTED[hint]
        bool_ok = hint is bool  # bool is an int subclass: a true/false is never an int on the wire

        def plain(value: Any, where: str) -> Any:
            if not isinstance(value, hint) or (isinstance(value, bool) and not bool_ok):
                raise SchemaError(f"{where}: expected {wanted}, got {type(value).__name__}")
            return value

        return plain
    if hint is float:
        def real(value: Any, where: str) -> Any:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise SchemaError(f"{where}: expected a number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise SchemaError(f"{where}: expected a finite number, got {value}")
            return float(value)

        return real
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        return _decode_json_like
    raise TypeError(f"unsupported field type {hint!r}")


def _decode_json_like(value: Any, where: str) -> Any:
    """A JSON-compatible tree (maps with string keys, arrays, str, finite numbers, bool, None)."""
    if value is None or isinstance(value, bool | str | int):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise SchemaError(f"{where}: non-finite number")
        return value
    if isinstance(value, list | tuple):
        return [_decode_json_like(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        if not all(isinstance(k, str) for k in value):
            raise SchemaError(f"{where}: map keys must be strings")
        return {k: _decode_json_like(v, f"{where}.{k}") for k, v in value.items()}
    raise SchemaError(f"{where}: unsupported value of type {type(value).__name__}")


@cache
def _field_decoders(cls: type[Any]) -> tuple[tuple[str, Decoder, bool], ...]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        out.append((f.name, _decoder_for(hints[f.name]), has_default))
    return tuple(out)


_HEADER_KEYS = frozenset({"type", "schema_version"})


def _decode_fields(cls: type[M], value: Any, where: str, header: bool = False) -> M:
    if not isinstance(value, Mapping):
        raise SchemaError(f"{where}: expected a map, got {type(value).__name__}")
    decoders = _field_decoders(cls)  # type: ignore[arg-type]  # classes are hashable
    known = {name for name, _, _ in decoders} | (_HEADER_KEYS if header else set())
    extra = [k for k in value if k not in known]
    if extra:
        raise SchemaError(f"{where}: unknown field(s) {', '.join(map(str, extra))}")
    kwargs: dict[str, Any] = {}
    for name, decode, has_default in decoders:
        if name not in value:
            if has_default:
                continue
            raise SchemaError(f"{where}: missing field {name!r}")
        kwargs[name] = decode(value[name], f"{where}.{name}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"{where}: {exc}") from exc


def type_tag(cls: type[Any]) -> str:
    """The wire type tag of a message class (its ``TYPE`` attribute)."""
    tag = getattr(cls, "TYPE", None)
    if not isinstance(tag, str):
        raise TypeError(f"{cls.__name__} has no TYPE tag")
    return tag


def encode(message: Any) -> bytes:
    """Serialise one message dataclass to a MessagePack map (bytes)."""
    if not (dataclasses.is_dataclass(message) and not isinstance(message, type)):
        raise TypeError(f"encode takes a message dataclass, not {type(message).__name__}")
    body = _to_wire(message)
    body["type"] = type_tag(type(message))
    body["schema_version"] = SCHEMA_VERSION
    return msgpack.packb(body, use_bin_type=True)  # type: ignore[no-any-return]


def _unpack(data: bytes | bytearray | memoryview) -> Mapping[str, Any]:
    try:
        value = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for bad input
        raise SchemaError(f"not a MessagePack payload ({type(exc).__name__}: {exc})") from exc
    if not isinstance(value, Mapping):
        raise SchemaError(f"payload is a {type(value).__name__}, not a map")
    if value.get("schema_version") != SCHEMA_VERSION:
        raise SchemaError(f"schema version {value.get('schema_version')!r} is not {SCHEMA_VERSION}")
    if not isinstance(value.get("type"), str):
        raise SchemaError("payload has no type tag")
    return value


def check_size(expected: type[Any], n_bytes: int) -> None:
    """SchemaError if a payload of ``n_bytes`` is over ``expected.MAX_WIRE_BYTES`` (checked before
    the payload is copied or unpacked)."""
    limit = getattr(expected, "MAX_WIRE_BYTES", None)
    if limit is not None and n_bytes > limit:
        raise SchemaError(f"a {type_tag(expected)} payload of {n_bytes} bytes is over its {limit}-byte limit")


def decode(data: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """Decode a payload that must be a message of class ``expected`` (at most its ``MAX_WIRE_BYTES``)."""
    check_size(expected, len(data))
    value = _unpack(data)
    tag = type_tag(expected)
    if value["type"] != tag:
        raise SchemaError(f"expected a {tag} message, got {value['type']!r}")
    return _decode_fields(expected, value, tag, header=True)


def decode_any(data: bytes | bytearray | memoryview, registry: Mapping[str, type[Any]]) -> Any:
    """Decode a payload of any type named in ``registry`` (tag → class)."""
    value = _unpack(data)
    cls = registry.get(value["type"])
    if cls is None:
        raise SchemaError(f"unknown message type {value['type']!r}")
    return _decode_fields(cls, value, value["type"], header=True)
