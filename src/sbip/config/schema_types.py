"""The building blocks of the config schema: number types with their bounds, a field's
description, and the base of every section (unknown keys refused)."""

from __future__ import annotations

from typing import Annotated

import msgspec
from msgspec import Meta

# Annotated number types with their units in the description.
Pos = Annotated[float, Meta(gt=0)]
NonNeg = Annotated[float, Meta(ge=0)]
Fraction = Annotated[float, Meta(ge=0, le=1)]
PosInt = Annotated[int, Meta(gt=0)]
NonNegInt = Annotated[int, Meta(ge=0)]
Vec3 = Annotated[list[float], Meta(min_length=3, max_length=3)]


def doc(text: str) -> Meta:
    """A field's description for the generated reference."""
    return Meta(description=text)


class Section(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """A config table: unknown keys are refused."""
