"""The message types and their schemas: which type each key carries, the JSON schemas in
``schemas/``, the dtypes arrays may have and a new message's header.

The codec (``sbip.runtime.messages``) and its reference checks
(``sbip.runtime.message_checks``) read every fact about a message type from here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np

from sbip.paths import data_dir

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

DTYPES = {
    "float64": np.dtype("<f8"),
    "float32": np.dtype("<f4"),
    "bool": np.dtype("bool"),
    "int64": np.dtype("<i8"),
    "int32": np.dtype("<i4"),
}
# The wire spelling of each schema dtype (numpy's ``dtype.str``): the only ones accepted.
DTYPE_STR = {name: dtype.str for name, dtype in DTYPES.items()}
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
