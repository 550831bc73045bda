"""The reference checks of the codec: ``validate`` a message dict against its schema, and
``decode_reference``, plain msgpack followed by those checks.

They are the oracle the typed fast path of ``sbip.runtime.messages.decode`` is tested
against, and the path that words the reason for a rejected payload: type, version,
required fields, dtypes, shapes (named dimensions must agree within a message) and
finiteness. Anything wrong raises ``MessageError`` with a one-line reason.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import msgpack
import numpy as np

from sbip.runtime.message_schemas import (
    DTYPE_STR,
    DTYPES,
    MAX_STAMP,
    MessageError,
    Schema,
    load_schema,
)

_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})
_HEADER_KEYS = frozenset({"type", "version", "stamp", "seq", "input_stamp"})
_MAX_NDIM = 8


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
    want = DTYPES[spec["dtype"]]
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
    if value.dtype.kind == "f" and value.size and math.isnan(zero_dot(value)):
        raise MessageError(f"field {name!r}: contains NaN or infinite values")


_ZEROS: dict[int, np.ndarray] = {}
# 0 * inf is NaN by design here (that is the test), not a numerical accident.
warnings.filterwarnings("ignore", "invalid value encountered in dot", RuntimeWarning, __name__)


def zero_dot(value: np.ndarray) -> float:
    """``value`` (flattened) dot zeros: NaN exactly when an element is NaN or infinite
    (the finiteness test of the reference checks and of the typed fast path)."""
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


def _unpack_array(name: str, spec: dict[str, Any], raw: Any) -> np.ndarray:
    if not isinstance(raw, dict) or raw.keys() != _ARRAY_KEYS:
        raise MessageError(f"field {name!r}: expected a typed array map {{dtype, shape, data}}")
    dtype_str, shape, data = raw["dtype"], raw["shape"], raw["data"]
    want = DTYPE_STR[spec["dtype"]]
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
    dtype = DTYPES[spec["dtype"]]
    if not isinstance(data, bytes) or len(data) != dtype.itemsize * math.prod(shape):
        raise MessageError(
            f"field {name!r}: {len(data) if isinstance(data, bytes) else '?'} bytes "
            f"do not fill shape {tuple(shape)} of {dtype}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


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
