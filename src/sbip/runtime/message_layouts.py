"""The checks of a typed decode that msgspec's types cannot express, and the arrays they give.

After msgspec has decoded a payload into a Struct (``sbip.runtime.message_structs``), each
array's shape must match its schema (sizes, and named dimensions agreeing within the
message and with the caller's ``dims``), its byte count must match its shape, and float
values must be finite. Which shapes pass depends only on the shapes and ``dims``, so the
outcome for the last accepted message of a type is kept as a ``Layout``: a message with
the same shapes and ``dims`` (every message of a running stack) skips straight to the byte
counts and the finiteness check. float64 arrays become views of one buffer holding all
their bytes: one ``frombuffer`` and one finiteness check per message, not one per array.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgspec
import numpy as np

from sbip.runtime.message_checks import zero_dot
from sbip.runtime.message_structs import TypedDecoder

_F8 = np.dtype("<f8")
_UNSET = msgspec.UNSET


@dataclass(frozen=True)
class Layout:
    """The arrays of an accepted message, by position in ``TypedDecoder.arrays``.

    Attributes:
        dims: the caller's ``dims`` it was checked against.
        shapes: each array field's wire shape, or the field's None / UNSET.
        lengths: the byte counts of the fields holding an array, in field order.
        f8: (name, position in ``lengths``, start, stop, shape or None when 1-D) of each
            float64 array, start and stop in the joined float64 buffer.
        others: (name, position in ``lengths``, dtype, shape or None, is_float) of the rest.
        f8_zeros: zeros as long as the joined float64 buffer (its dot with them is NaN
            exactly when a value is NaN or infinite).
    """

    dims: dict[str, int] | None
    shapes: list[Any]
    lengths: list[int]
    f8: tuple[tuple[str, int, int, int, tuple[int, ...] | None], ...]
    others: tuple[tuple[str, int, np.dtype, tuple[int, ...] | None, bool], ...]
    f8_zeros: np.ndarray


def _shape_fits(field_: Any, shape: list[int], seen: dict[str, int]) -> bool:
    if field_.fixed is not None:
        return shape == field_.fixed
    if len(shape) != len(field_.shape):
        return False
    for size, dim in zip(shape, field_.shape, strict=True):
        if size != (dim if isinstance(dim, int) else seen.setdefault(dim, size)):
            return False
    return True


def layout_of(typed: TypedDecoder, shapes: list[Any], dims: dict[str, int] | None) -> Layout | None:
    """The layout of a message with these array shapes, or None if a shape is wrong."""
    seen: dict[str, int] = dict(dims or {})
    lengths, f8, others = [], [], []
    offset = 0
    for field_, shape in zip(typed.arrays, shapes, strict=True):
        if shape is None or shape is _UNSET:
            continue
        if not _shape_fits(field_, shape, seen):
            return None
        count = math.prod(shape)
        view_shape = None if len(shape) == 1 else tuple(shape)
        slot = len(lengths)
        lengths.append(field_.numpy_dtype.itemsize * count)
        if field_.numpy_dtype == _F8:
            f8.append((field_.name, slot, offset, offset + count, view_shape))
            offset += count
        else:
            others.append((field_.name, slot, field_.numpy_dtype, view_shape, field_.is_float))
    return Layout(
        None if dims is None else dict(dims),
        list(shapes),
        lengths,
        tuple(f8),
        tuple(others),
        np.zeros(offset),
    )


def fill_arrays(
    typed: TypedDecoder, obj: Any, msg: dict[str, Any], dims: dict[str, int] | None
) -> bool:
    """Put the numpy arrays of the typed decode ``obj`` into ``msg``; False if a check fails
    (``msg`` is then incomplete and the caller hands the payload to the reference checks)."""
    raws = [getattr(obj, field_.name) for field_ in typed.arrays]
    shapes = [raw if raw is None or raw is _UNSET else raw.shape for raw in raws]
    datas = [raw.data for raw in raws if raw is not None and raw is not _UNSET]
    layout = typed.layout[0]
    if layout is None or layout.shapes != shapes or layout.dims != dims:
        layout = layout_of(typed, shapes, dims)
        if layout is None:
            return False
        typed.layout[0] = layout
    if list(map(len, datas)) != layout.lengths:
        return False
    if layout.f8:
        if len(layout.f8) == len(datas):
            joined = b"".join(datas)
        else:
            joined = b"".join([datas[slot] for _, slot, _, _, _ in layout.f8])
        values = np.frombuffer(joined, dtype=_F8)
        if math.isnan(values.dot(layout.f8_zeros)):
            return False
        for name, _, start, stop, view_shape in layout.f8:
            view = values[start:stop]
            msg[name] = view if view_shape is None else view.reshape(view_shape)
    for name, slot, dtype, view_shape, is_float in layout.others:
        array = np.frombuffer(datas[slot], dtype=dtype)
        if view_shape is not None:
            array = array.reshape(view_shape)
        if is_float and array.size and math.isnan(zero_dot(array)):
            return False
        msg[name] = array
    return True
