"""Typed msgspec decoders generated from the JSON schemas: the fast path of ``decode``.

For each message type without free-form (``object``) fields, a msgspec Struct mirrors the
schema: the header with its literal type and version and stamps in [0, 2^63), required
and optional fields, arrays as ``{dtype, shape, data}`` with the dtype a literal, no
unknown fields. msgspec checks all of that in compiled code while it unpacks; what the
types cannot say (array sizes, named dimensions, finiteness) ``sbip.runtime.messages`` checks
after. A payload the typed decoder refuses is handed to the reference validator in
``sbip.runtime.messages``, which either accepts it or gives the one-line reason, so the fast
path can only be stricter than the reference, never looser (the fuzz test in
``tests/test_messages.py`` checks that both agree).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache
from typing import Annotated, Any, Literal

import msgspec
import numpy as np

STAMP_MAX = 2**63 - 1
_Stamp = Annotated[int, msgspec.Meta(ge=0, le=STAMP_MAX)]
_Size = Annotated[int, msgspec.Meta(ge=0, le=STAMP_MAX)]
_SCALARS: dict[str, Any] = {"number": float, "integer": int, "boolean": bool, "string": str}


@dataclass(frozen=True)
class ArrayField:
    """An array field of a typed decoder and what its checks need, computed once.

    Attributes:
        name: field name.
        shape: the schema shape (sizes and dimension names).
        fixed: the shape as the wire list when every dimension is a size, else None.
        numpy_dtype: the field's dtype.
        is_float: float dtype (its values must be finite).
    """

    name: str
    shape: tuple[int | str, ...]
    fixed: list[int] | None
    numpy_dtype: np.dtype
    is_float: bool


@dataclass(frozen=True)
class TypedDecoder:
    """A msgspec decoder for one message type and what is left to check after it.

    ``layout`` holds the ``sbip.runtime.message_layouts.Layout`` of the last accepted
    message (one slot, replaced whole: safe to share between threads).
    """

    decoder: msgspec.msgpack.Decoder
    fields: tuple[str, ...]
    arrays: tuple[ArrayField, ...]
    numbers: tuple[str, ...]
    layout: list[Any] = field(default_factory=lambda: [None], compare=False)


@cache
def _array_struct(wire_dtype: str) -> type:
    return msgspec.defstruct(
        f"Array_{wire_dtype}",
        [("dtype", Literal[wire_dtype]), ("shape", list[_Size]), ("data", bytes)],
        forbid_unknown_fields=True,
    )


def typed_decoder(
    msg_type: str,
    version: int,
    required: frozenset[str],
    properties: dict[str, dict[str, Any]],
    numpy_dtypes: dict[str, np.dtype],
) -> TypedDecoder | None:
    """A typed decoder for a schema, or None if the schema has free-form fields.

    Args:
        msg_type: schema name (the header's literal type).
        version: schema version (the header's literal version).
        required: required field names.
        properties: the schema's properties.
        numpy_dtypes: schema dtype name -> numpy dtype (its ``str`` is the wire spelling).
    """
    header = msgspec.defstruct(
        f"Header_{msg_type}",
        [
            ("type", Literal[msg_type]),
            ("version", Literal[version]),
            ("stamp", _Stamp),
            ("seq", _Stamp),
            ("input_stamp", _Stamp | None | msgspec.UnsetType, msgspec.UNSET),
        ],
        forbid_unknown_fields=True,
    )
    specs: list[tuple] = []
    arrays, numbers = [], []
    for name, spec in properties.items():
        if name == "header":
            continue
        if "x-ndarray" in spec:
            array = spec["x-ndarray"]
            kind: Any = _array_struct(numpy_dtypes[array["dtype"]].str)
            dtype = numpy_dtypes[array["dtype"]]
            shape = tuple(array["shape"])
            fixed = list(shape) if all(isinstance(d, int) for d in shape) else None
            arrays.append(ArrayField(name, shape, fixed, dtype, dtype.kind == "f"))
        elif spec.get("type") in _SCALARS:
            kind = _SCALARS[spec["type"]]
            if spec["type"] == "number":
                numbers.append(name)
        else:
            return None  # free-form maps: the reference validator only
        if spec.get("x-optional"):
            kind = kind | None
        if name in required:
            specs.append((name, kind))
        else:
            specs.append((name, kind | msgspec.UnsetType, msgspec.UNSET))
    # msgspec wants required fields before those with defaults; the order does not reach
    # the wire (msgpack maps are matched by name).
    specs.sort(key=len)
    struct = msgspec.defstruct(
        f"Message_{msg_type}",
        [("header", header), *specs],
        forbid_unknown_fields=True,
    )
    return TypedDecoder(
        msgspec.msgpack.Decoder(struct),
        tuple(s[0] for s in specs),
        tuple(arrays),
        tuple(numbers),
    )
