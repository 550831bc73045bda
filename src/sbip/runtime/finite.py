"""Finiteness checks a node makes on its own outputs before it publishes them."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

_FLOATS = (float, np.floating)


def all_finite(fields: dict[str, Any], skip: tuple[str, ...] = ()) -> bool:
    """Every number in ``fields`` (but the ``skip`` keys) is finite: the check of
    ``np.all(np.isfinite(v))`` per field, with math.isfinite for scalars and one
    ``isfinite`` over all the arrays' elements together (a node's check of its own
    outputs before it publishes them)."""
    arrays = []
    for key, value in fields.items():
        if key in skip:
            continue
        if isinstance(value, _FLOATS):
            if not math.isfinite(value):
                return False
        else:
            arrays.append(value.ravel() if isinstance(value, np.ndarray) else np.ravel(value))
    return not arrays or bool(np.isfinite(np.concatenate(arrays)).all())


def finite_or_none(x: float) -> float | None:
    """``x`` if finite, else None (for optional numeric fields)."""
    return x if math.isfinite(x) else None
