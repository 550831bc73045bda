"""Message codec: msgpack payloads validated against the JSON schemas in ``schemas/``.

A message is a dict ``{"header": {...}, <field>: value, ...}``. Numpy arrays travel as
typed binary maps ``{"dtype": "<f8", "shape": [..], "data": bytes}``. ``encode`` checks a
message before it leaves a process and ``decode`` checks it at the boundary: type, version,
required fields, dtypes, shapes (named dimensions must agree within a message) and
finiteness. Anything wrong raises ``MessageError`` with a one-line reason.

Example:
    >>> payload = encode("cmd_vel", {"header": make_header("cmd_vel", 0, 0),
    ...                              "vx": 0.1, "vy": 0.0, "yaw_rate": 0.0})
    >>> decode("cmd_vel", payload)["vx"]
    0.1
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import msgpack
import msgspec
import numpy as np

from sbip.paths import data_dir
from sbip.runtime.message_structs import TypedDecoder, typed_decoder

# Key (relative to the stack namespace) -> message type. Status keys end in "/status".
KEY_TYPES: dict[str, str] = {
    "robot/state": "robot_state",
    "robot/command": "robot_command",
    "sim/truth": "sim_truth",
    "clock": "clock",
    "estimator/terrain": "terrain_estimate",
    "state/estimate": "state_estimate",
    "planner/plan": "plan",
    "operator/cmd_vel": "cmd_vel",
}

_DTYPES = {
    "float64": np.dtype("<f8"),
    "float32": np.dtype("<f4"),
    "bool": np.dtype("bool"),
    "int64": np.dtype("<i8"),
    "int32": np.dtype("<i4"),
}
# The wire spelling of each schema dtype (numpy's ``dtype.str``): the only ones accepted.
_DTYPE_STR = {name: dtype.str for name, dtype in _DTYPES.items()}
_F8 = _DTYPES["float64"]
_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})
_HEADER_KEYS = frozenset({"type", "version", "stamp", "seq", "input_stamp"})
_MAX_NDIM = 8
MAX_STAMP = 2**63 - 1  # stamps and sequence numbers are non-negative int64 [ns]


class MessageError(ValueError):
    """A payload or message does not match its schema."""


def type_for_key(key: str) -> str:
    """Message type carried on ``key`` (relative to the namespace)."""
    if key.endswith("/status"):
        return "status"
    try:
        return KEY_TYPES[key]
    except KeyError:
        raise MessageError(f"no message type for key {key!r}; known: {sorted(KEY_TYPES)}") from None


@dataclass(frozen=True)
class Schema:
    """One message type's schema: fields, which are required, array dtypes and shapes."""

    name: str
    version: int
    text: str
    required: frozenset[str]
    properties: dict[str, dict[str, Any]] = field(hash=False)
    max_bytes: int = 0


@cache
def load_schema(name: str) -> Schema:
    """Load ``schemas/<name>.json``; MessageError for an unknown type."""
    path = data_dir("schemas") / f"{name}.json"
    if not path.is_file():
        known = sorted(p.stem for p in data_dir("schemas").glob("*.json"))
        raise MessageError(f"unknown message type {name!r}; known: {known}")
    text = path.read_text()
    raw = json.loads(text)
    return Schema(
        name=name,
        version=int(raw["x-version"]),
        text=text,
        required=frozenset(raw["required"]),
        properties=raw["properties"],
        max_bytes=int(raw["x-max-bytes"]),
    )


def make_header(msg_type: str, stamp: int, seq: int, input_stamp: int | None = None) -> dict:
    """Header for a new message of ``msg_type`` at ``stamp`` [ns]."""
    return {
        "type": msg_type,
        "version": load_schema(msg_type).version,
        "stamp": int(stamp),
        "seq": int(seq),
        "input_stamp": None if input_stamp is None else int(input_stamp),
    }


def _check_scalar(name: str, spec: dict[str, Any], value: Any) -> Any:
    kind = spec.get("type")
    if kind == "number":
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise MessageError(f"field {name!r}: expected a number, got {type(value).__name__}")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond float range
            raise MessageError(f"field {name!r}: not finite ({value})") from None
        if not math.isfinite(value):
            raise MessageError(f"field {name!r}: not finite ({value})")
        return value
    if kind == "integer":
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise MessageError(f"field {name!r}: expected an integer, got {type(value).__name__}")
        return int(value)
    if kind == "boolean":
        if not isinstance(value, (bool, np.bool_)):
            raise MessageError(f"field {name!r}: expected a boolean, got {type(value).__name__}")
        return bool(value)
    if kind == "string":
        if not isinstance(value, str):
            raise MessageError(f"field {name!r}: expected a string, got {type(value).__name__}")
        return value
    if kind == "object":
        if not isinstance(value, dict):
            raise MessageError(f"field {name!r}: expected a map, got {type(value).__name__}")
        return value
    raise MessageError(f"field {name!r}: schema has unsupported type {kind!r}")


def _check_array(name: str, spec: dict[str, Any], value: np.ndarray, dims: dict[str, int]) -> None:
    want = _DTYPES[spec["dtype"]]
    if value.dtype != want:
        raise MessageError(f"field {name!r}: dtype {value.dtype} where {spec['dtype']} is required")
    shape = spec["shape"]
    if value.ndim != len(shape):
        raise MessageError(f"field {name!r}: {value.ndim}-d array where shape {shape} is required")
    for axis, (size, dim) in enumerate(zip(value.shape, shape, strict=True)):
        if isinstance(dim, int):
            if size != dim:
                raise MessageError(
                    f"field {name!r}: axis {axis} has size {size}, schema says {dim}"
                )
        elif dims.setdefault(dim, size) != size:
            raise MessageError(
                f"field {name!r}: axis {axis} has size {size} but dimension {dim!r} is "
                f"{dims[dim]} elsewhere in the message"
            )
    # One reduction instead of isfinite + all: 0 * x is 0 for every finite x and NaN for
    # NaN and +-inf, so the dot product is NaN exactly when an element is not finite.
    if value.dtype.kind == "f" and value.size and math.isnan(_zero_dot(value)):
        raise MessageError(f"field {name!r}: contains NaN or infinite values")


_ZEROS: dict[int, np.ndarray] = {}
# 0 * inf is NaN by design here (that is the test), not a numerical accident.
warnings.filterwarnings("ignore", "invalid value encountered in dot", RuntimeWarning, __name__)


def _zero_dot(value: np.ndarray) -> float:
    zeros = _ZEROS.get(value.size)
    if zeros is None:
        zeros = _ZEROS[value.size] = np.zeros(value.size)
    return float(value.reshape(-1).dot(zeros))


def _check_stamp(key: str, value: Any, optional: bool = False) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageError(f"header {key!r} must be an integer")
    if not 0 <= value <= MAX_STAMP:
        raise MessageError(f"header {key!r} = {value} is outside [0, 2^63) ns")


def _check_header(msg_type: str, schema: Schema, header: Any) -> dict:
    if not isinstance(header, dict):
        raise MessageError("header missing or not a map")
    for key in ("type", "version", "stamp", "seq"):
        if key not in header:
            raise MessageError(f"header has no {key!r}")
    extra = header.keys() - _HEADER_KEYS
    if extra:
        raise MessageError(f"header has unknown field(s) {sorted(map(str, extra))}")
    if header["type"] != msg_type:
        raise MessageError(f"message type {header['type']!r} where {msg_type!r} is expected")
    if header["version"] != schema.version:
        raise MessageError(
            f"{msg_type} version {header['version']!r}; this build speaks version {schema.version}"
        )
    _check_stamp("stamp", header["stamp"])
    _check_stamp("seq", header["seq"])
    _check_stamp("input_stamp", header.get("input_stamp"), optional=True)
    return header


def validate(msg_type: str, msg: dict[str, Any], dims: dict[str, int] | None = None) -> dict:
    """Check ``msg`` against its schema and return it with scalars normalised.

    Args:
        msg_type: schema name, e.g. ``"robot_state"``.
        msg: the message dict (arrays as numpy arrays).
        dims: expected sizes of named dimensions (e.g. ``{"nj": 12}``), optional.
    """
    schema = load_schema(msg_type)
    if not isinstance(msg, dict):
        raise MessageError(f"{msg_type}: message is not a map")
    _check_header(msg_type, schema, msg.get("header"))
    missing = schema.required - msg.keys()
    if missing:
        raise MessageError(f"{msg_type}: missing field(s) {sorted(missing)}")
    unknown = msg.keys() - schema.properties.keys()
    if unknown:
        raise MessageError(f"{msg_type}: unknown field(s) {sorted(map(str, unknown))}")
    seen: dict[str, int] = dict(dims or {})
    out = {"header": msg["header"]}
    for name, value in msg.items():
        if name == "header":
            continue
        spec = schema.properties[name]
        if value is None and spec.get("x-optional"):
            out[name] = None
        elif "x-ndarray" in spec:
            if not isinstance(value, np.ndarray):
                raise MessageError(f"field {name!r}: expected an array, got {type(value).__name__}")
            _check_array(name, spec["x-ndarray"], value, seen)
            out[name] = value
        else:
            out[name] = _check_scalar(name, spec, value)
    return out


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


# Encoding: msgpack is a stream format, so a map is its header followed by its packed keys
# and values. The framing of a field (its packed name, and for an array the packed
# {dtype, shape, data} map up to the raw bytes) depends only on the name, dtype and shape,
# so it is packed once by msgpack and cached; a message is then one join of cached framing
# and array bytes. The output is byte for byte what ``msgpack.packb`` gives
# (tests/test_messages.py checks it on every recorded golden message).
_KEY_BYTES: dict[str, bytes] = {}
_ARRAY_PREFIX: dict[tuple[str, tuple[int, ...]], bytes] = {}
_SCALAR_KIND = {"number": float, "integer": int, "boolean": bool}


def _key_bytes(name: str) -> bytes:
    packed = _KEY_BYTES.get(name)
    if packed is None:
        packed = _KEY_BYTES[name] = msgpack.packb(name, use_bin_type=True)
    return packed


def _array_prefix(dtype: str, shape: tuple[int, ...], nbytes: int) -> bytes:
    key = (dtype, shape)
    prefix = _ARRAY_PREFIX.get(key)
    if prefix is None:
        whole = msgpack.packb(
            {"dtype": dtype, "shape": list(shape), "data": bytes(nbytes)}, use_bin_type=True
        )
        prefix = _ARRAY_PREFIX[key] = whole[: len(whole) - nbytes]
    return prefix


def _map_header(n: int) -> bytes:
    # msgpack spec: fixmap up to 15 entries, else map16.
    return bytes((0x80 | n,)) if n < 16 else b"\xde" + n.to_bytes(2, "big")


def _pack(schema: Schema, msg: dict[str, Any]) -> bytes:
    parts = [_map_header(len(msg))]
    properties = schema.properties
    for name, value in msg.items():
        parts.append(_key_bytes(name))
        if isinstance(value, np.ndarray):
            if not value.flags.c_contiguous:
                value = np.ascontiguousarray(value)
            parts.append(_array_prefix(value.dtype.str, value.shape, value.nbytes))
            parts.append(value.tobytes())
            continue
        spec = properties.get(name)
        cast = _SCALAR_KIND.get(spec.get("type")) if spec is not None else None
        if cast is not None and value is not None:
            value = cast(value)
        parts.append(msgpack.packb(value, default=_pack_default, use_bin_type=True))
    return b"".join(parts)


def encode(
    msg_type: str, msg: dict[str, Any], dims: dict[str, int] | None = None, trusted: bool = False
) -> bytes:
    """Return the msgpack payload of ``msg``; MessageError if it is invalid.

    Args:
        msg_type: schema name.
        msg: the message dict (arrays as numpy arrays).
        dims: expected sizes of named dimensions, optional.
        trusted: skip validation, for a message a node built itself from a contract it
            has already checked (``ServiceNode.publish`` validates the first message of
            every key and trusts the rest); consumers validate every message anyway.
    """
    schema = load_schema(msg_type)
    if not trusted:
        msg = validate(msg_type, msg, dims)
    return _pack(schema, msg)


def _unpack_array(name: str, spec: dict[str, Any], raw: Any) -> np.ndarray:
    if not isinstance(raw, dict) or raw.keys() != _ARRAY_KEYS:
        raise MessageError(f"field {name!r}: expected a typed array map {{dtype, shape, data}}")
    dtype_str, shape, data = raw["dtype"], raw["shape"], raw["data"]
    want = _DTYPE_STR[spec["dtype"]]
    if dtype_str != want:
        # An allow-list, never np.dtype() of what the sender wrote: object or structured
        # dtypes must not get near numpy.
        raise MessageError(f"field {name!r}: dtype {dtype_str!r} where {want!r} is required")
    if (
        not isinstance(shape, list)
        or len(shape) > _MAX_NDIM
        or not all(type(s) is int and 0 <= s <= MAX_STAMP for s in shape)
    ):
        raise MessageError(f"field {name!r}: shape {shape!r} is not a list of sizes")
    dtype = _DTYPES[spec["dtype"]]
    if not isinstance(data, bytes) or len(data) != dtype.itemsize * math.prod(shape):
        raise MessageError(
            f"field {name!r}: {len(data) if isinstance(data, bytes) else '?'} bytes "
            f"do not fill shape {tuple(shape)} of {dtype}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def decode(msg_type: str, payload: bytes, dims: dict[str, int] | None = None) -> dict[str, Any]:
    """Decode and validate a payload; MessageError with a one-line reason if it is bad.

    Any input raises MessageError and nothing else: the size is checked against the
    schema's ``x-max-bytes`` before unpacking, array dtypes against an allow-list, stamps
    are non-negative int64 nanoseconds. Valid payloads take the typed msgspec decoder
    (``sbip.runtime.message_structs``); anything it refuses goes through the reference checks
    below, which accept it or say why not.
    """
    schema = load_schema(msg_type)
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError(f"{msg_type}: payload is {type(payload).__name__}, not bytes")
    if len(payload) > schema.max_bytes:
        raise MessageError(
            f"{msg_type}: payload of {len(payload)} bytes exceeds the limit of "
            f"{schema.max_bytes} (schema x-max-bytes)"
        )
    typed = _typed_decoder(msg_type)
    if typed is not None:
        try:
            obj = typed.decoder.decode(payload)
        except Exception:  # msgspec's decode and validation errors: the reference says why
            obj = None
        if obj is not None:
            msg = _from_struct(typed, obj, dims)
            if msg is not None:
                return msg
    return decode_reference(msg_type, payload, dims)


@cache
def _typed_decoder(msg_type: str) -> TypedDecoder | None:
    schema = load_schema(msg_type)
    return typed_decoder(msg_type, schema.version, schema.required, schema.properties, _DTYPES)


def _from_struct(typed: TypedDecoder, obj: Any, dims: dict[str, int] | None) -> dict | None:
    """The message dict of a typed decode, or None if a check the types cannot express
    fails (the reference path then gives the reason)."""
    header = msgspec.structs.asdict(obj.header)
    if header["input_stamp"] is msgspec.UNSET:
        del header["input_stamp"]
    msg: dict[str, Any] = {"header": header}
    for name in typed.fields:
        value = getattr(obj, name)
        if value is not msgspec.UNSET:
            msg[name] = value
    seen: dict[str, int] = dict(dims or {})
    # float64 arrays become views of one buffer holding all their bytes: one frombuffer
    # and one finiteness check per message instead of one of each per array.
    f8_fields: list[tuple[str, Any, int]] = []
    f8_data: list[bytes] = []
    for field_ in typed.arrays:
        raw = msg.get(field_.name)
        if raw is None:
            continue
        shape = raw.shape
        if field_.fixed is not None:
            if shape != field_.fixed:
                return None
        else:
            if len(shape) != len(field_.shape):
                return None
            for size, dim in zip(shape, field_.shape, strict=True):
                if size != (dim if isinstance(dim, int) else seen.setdefault(dim, size)):
                    return None
        dtype = field_.numpy_dtype
        count = math.prod(shape)
        if len(raw.data) != dtype.itemsize * count:
            return None
        if dtype is _F8:
            f8_fields.append((field_.name, shape, count))
            f8_data.append(raw.data)
            continue
        array = np.frombuffer(raw.data, dtype=dtype)
        if len(shape) != 1:
            array = array.reshape(shape)
        if field_.is_float and array.size and math.isnan(_zero_dot(array)):
            return None
        msg[field_.name] = array
    if f8_fields:
        values = np.frombuffer(b"".join(f8_data), dtype=_F8)
        if values.size and math.isnan(_zero_dot(values)):
            return None
        offset = 0
        for name, shape, count in f8_fields:
            view = values[offset : offset + count]
            msg[name] = view if len(shape) == 1 else view.reshape(shape)
            offset += count
    for name in typed.numbers:
        value = msg.get(name)
        if value is not None and not math.isfinite(value):
            return None
    return msg


def decode_reference(
    msg_type: str, payload: bytes, dims: dict[str, int] | None = None
) -> dict[str, Any]:
    """The reference decoder: plain msgpack and the checks of ``validate`` in Python.

    Slower than ``decode``; it is the oracle the fast path is tested against, and the
    path that words the reason for a rejected payload.
    """
    schema = load_schema(msg_type)
    if len(payload) > schema.max_bytes:
        raise MessageError(
            f"{msg_type}: payload of {len(payload)} bytes exceeds the limit of "
            f"{schema.max_bytes} (schema x-max-bytes)"
        )
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(
            f"{msg_type}: payload is not valid msgpack ({type(exc).__name__})"
        ) from None
    if not isinstance(raw, dict):
        raise MessageError(f"{msg_type}: payload is not a map")
    properties = schema.properties
    for name, value in raw.items():
        spec = properties.get(name)
        if spec is not None and value is not None:
            array = spec.get("x-ndarray")
            if array is not None:
                raw[name] = _unpack_array(name, array, value)
    return validate(msg_type, raw, dims)


def decode_any(key: str, payload: bytes) -> dict[str, Any]:
    """Decode the payload of ``key`` (relative to the namespace) by its key's type."""
    return decode(type_for_key(key), payload)


class _Header(msgspec.Struct):
    stamp: Any
    seq: Any


class _Headed(msgspec.Struct):
    header: _Header


_PEEK = msgspec.msgpack.Decoder(_Headed)


def peek_header(payload: bytes) -> tuple[int | None, int] | None:
    """(stamp, seq) of a payload's header without decoding the rest, or None when there is
    no map with a header holding both. The rest of the payload is only skipped over, in
    compiled code (the recorder never builds or validates a message; a service skips the
    states it does not tick on). A stamp that is not an integer in [0, 2^63) comes back
    as None."""
    try:
        header = _PEEK.decode(payload).header
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    stamp, seq = header.stamp, header.seq
    if type(seq) is not int or seq < 0:
        return None
    if type(stamp) is not int or not 0 <= stamp <= MAX_STAMP:
        stamp = None
    return stamp, seq
