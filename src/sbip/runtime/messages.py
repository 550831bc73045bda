"""Message codec: msgpack payloads validated against the JSON schemas in ``schemas/``.

A message is a dict ``{"header": {...}, <field>: value, ...}``. Numpy arrays travel as
typed binary maps ``{"dtype": "<f8", "shape": [..], "data": bytes}``. ``encode`` checks a
message before it leaves a process and ``decode`` checks it at the boundary: type, version,
required fields, dtypes, shapes (named dimensions must agree within a message) and
finiteness. Anything wrong raises ``MessageError`` with a one-line reason.

This module holds the per-message paths (encode, the typed decode, ``peek_header``); the
key types and schemas are ``sbip.runtime.message_schemas``, the reference checks that
word every reason ``sbip.runtime.message_checks``. Their public names are importable from
here too.

Example:
    >>> payload = encode("cmd_vel", {"header": make_header("cmd_vel", 0, 0),
    ...                              "vx": 0.1, "vy": 0.0, "yaw_rate": 0.0})
    >>> decode("cmd_vel", payload)["vx"]
    0.1
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import msgpack
import msgspec
import numpy as np

from sbip.runtime.message_checks import decode_reference, validate
from sbip.runtime.message_layouts import fill_arrays
from sbip.runtime.message_schemas import (
    DTYPES,
    KEY_TYPES,
    MAX_STAMP,
    MessageError,
    Schema,
    load_schema,
    make_header,
    type_for_key,
)
from sbip.runtime.message_structs import TypedDecoder, typed_decoder

__all__ = [
    "KEY_TYPES",
    "MAX_STAMP",
    "MessageError",
    "Schema",
    "decode",
    "decode_any",
    "decode_reference",
    "encode",
    "load_schema",
    "make_header",
    "peek_header",
    "type_for_key",
    "validate",
]


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


# Encoding: msgspec packs the message map in compiled code. An array's wire map
# ({dtype, shape, data}) depends only on its dtype and shape up to the raw bytes, so its
# framing is packed once by msgpack and cached, and each array travels as ``msgspec.Raw``
# (framing + bytes) that msgspec copies into place. Anything else numpy (scalars, arrays in
# free-form maps) goes through ``_pack_default``. The output is byte for byte what
# ``msgpack.packb`` gives (tests/test_messages.py checks it on every recorded golden
# message and on numpy scalars).
_ARRAY_PREFIX: dict[tuple[np.dtype, tuple[int, ...]], bytes] = {}
_SCALAR_KIND = {"number": float, "integer": int, "boolean": bool}
_ENCODER = msgspec.msgpack.Encoder(enc_hook=_pack_default)
_NDARRAY = np.ndarray
_RAW = msgspec.Raw


def _array_prefix(value: np.ndarray) -> bytes:
    key = (value.dtype, value.shape)
    prefix = _ARRAY_PREFIX.get(key)
    if prefix is None:
        nbytes = value.nbytes
        whole = msgpack.packb(
            {"dtype": value.dtype.str, "shape": list(value.shape), "data": bytes(nbytes)},
            use_bin_type=True,
        )
        prefix = _ARRAY_PREFIX[key] = whole[: len(whole) - nbytes]
    return prefix


@cache
def _scalar_casts(msg_type: str) -> dict[str, type]:
    """Top-level scalar fields and the Python type each travels as (an int given for a
    number is packed as a float, as the schema says)."""
    properties = load_schema(msg_type).properties
    kinds = {name: _SCALAR_KIND.get(spec.get("type")) for name, spec in properties.items()}
    return {name: kind for name, kind in kinds.items() if kind is not None}


def _pack(msg_type: str, msg: dict[str, Any]) -> bytes:
    casts = _scalar_casts(msg_type)
    wire: dict[str, Any] = {}
    for name, value in msg.items():
        if type(value) is _NDARRAY:
            prefix = _ARRAY_PREFIX.get((value.dtype, value.shape)) or _array_prefix(value)
            wire[name] = _RAW(prefix + value.tobytes())
        elif value is not None and name in casts:
            wire[name] = casts[name](value)
        else:
            wire[name] = value
    return _ENCODER.encode(wire)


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
    if not trusted:
        msg = validate(msg_type, msg, dims)
    return _pack(msg_type, msg)


def decode(msg_type: str, payload: bytes, dims: dict[str, int] | None = None) -> dict[str, Any]:
    """Decode and validate a payload; MessageError with a one-line reason if it is bad.

    Any input raises MessageError and nothing else: the size is checked against the
    schema's ``x-max-bytes`` before unpacking, array dtypes against an allow-list, stamps
    are non-negative int64 nanoseconds. Valid payloads take the typed msgspec decoder
    (``sbip.runtime.message_structs``); anything it refuses goes through the reference checks
    (``decode_reference``, ``sbip.runtime.message_checks``), which accept it or say why not.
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
    return typed_decoder(msg_type, schema.version, schema.required, schema.properties, DTYPES)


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
    if typed.arrays and not fill_arrays(typed, obj, msg, dims):
        return None
    for name in typed.numbers:
        value = msg.get(name)
        if value is not None and not math.isfinite(value):
            return None
    return msg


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
