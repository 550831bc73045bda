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
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import msgpack
import numpy as np

from sbip.paths import data_dir

# Key (relative to the stack namespace) -> message type. Status keys end in "/status".
KEY_TYPES: dict[str, str] = {
    "robot/state": "robot_state",
    "robot/command": "robot_command",
    "sim/truth": "sim_truth",
    "clock": "clock",
    "estimator/terrain": "terrain_estimate",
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
        value = float(value)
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
    if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        raise MessageError(f"field {name!r}: contains NaN or infinite values")


def _check_header(msg_type: str, schema: Schema, header: Any) -> dict:
    if not isinstance(header, dict):
        raise MessageError("header missing or not a map")
    for key in ("type", "version", "stamp", "seq"):
        if key not in header:
            raise MessageError(f"header has no {key!r}")
    if header["type"] != msg_type:
        raise MessageError(f"message type {header['type']!r} where {msg_type!r} is expected")
    if header["version"] != schema.version:
        raise MessageError(
            f"{msg_type} version {header['version']!r}; this build speaks version {schema.version}"
        )
    for key in ("stamp", "seq"):
        if isinstance(header[key], bool) or not isinstance(header[key], int):
            raise MessageError(f"header {key!r} must be an integer")
    if header.get("input_stamp") is not None and not isinstance(header["input_stamp"], int):
        raise MessageError("header 'input_stamp' must be an integer or null")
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
        raise MessageError(f"{msg_type}: unknown field(s) {sorted(unknown)}")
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


def encode(msg_type: str, msg: dict[str, Any], dims: dict[str, int] | None = None) -> bytes:
    """Validate ``msg`` and return its msgpack payload; MessageError if it is invalid."""
    checked = validate(msg_type, msg, dims)
    return msgpack.packb(checked, default=_pack_default, use_bin_type=True)


def _unpack_array(name: str, raw: Any) -> np.ndarray:
    if not isinstance(raw, dict) or set(raw) != {"dtype", "shape", "data"}:
        raise MessageError(f"field {name!r}: expected a typed array map {{dtype, shape, data}}")
    try:
        dtype = np.dtype(raw["dtype"])
        shape = tuple(int(s) for s in raw["shape"])
    except (TypeError, ValueError) as exc:
        raise MessageError(f"field {name!r}: bad dtype or shape ({exc})") from None
    data = raw["data"]
    if not isinstance(data, bytes) or len(data) != dtype.itemsize * math.prod(shape):
        raise MessageError(
            f"field {name!r}: {len(data) if isinstance(data, bytes) else '?'} bytes "
            f"do not fill shape {shape} of {dtype}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def decode(msg_type: str, payload: bytes, dims: dict[str, int] | None = None) -> dict[str, Any]:
    """Decode and validate a payload; MessageError with a one-line reason if it is bad."""
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(
            f"{msg_type}: payload is not valid msgpack ({type(exc).__name__})"
        ) from None
    if not isinstance(raw, dict):
        raise MessageError(f"{msg_type}: payload is not a map")
    schema = load_schema(msg_type)
    msg: dict[str, Any] = {}
    for name, value in raw.items():
        spec = schema.properties.get(name)
        if spec is not None and "x-ndarray" in spec and value is not None:
            msg[name] = _unpack_array(name, value)
        else:
            msg[name] = value
    return validate(msg_type, msg, dims)


def decode_any(key: str, payload: bytes) -> dict[str, Any]:
    """Decode the payload of ``key`` (relative to the namespace) by its key's type."""
    return decode(type_for_key(key), payload)
