"""The JSON mirror of the scene: every sbip message also goes out as JSON on ``/<key>``
(arrays as nested number arrays) with a standard JSON schema derived from ``schemas/``,
and ``/sbip/base_velocity``'s schema."""

from __future__ import annotations

from typing import Any

import msgspec
import numpy as np

from sbip.runtime.messages import load_schema


def _array_schema(spec: dict[str, Any], description: str) -> dict[str, Any]:
    item: dict[str, Any] = {"type": "boolean" if spec["dtype"] == "bool" else "number"}
    if spec["dtype"] in ("int32", "int64"):
        item = {"type": "integer"}
    for _ in spec["shape"]:
        item = {"type": "array", "items": item}
    item["description"] = description
    return item


def json_schema(msg_type: str) -> dict[str, Any]:
    """A standard JSON schema of ``msg_type`` as JSON: arrays are (nested) number arrays."""
    schema = load_schema(msg_type)
    properties: dict[str, Any] = {}
    for name, spec in schema.properties.items():
        if "x-ndarray" in spec:
            prop = _array_schema(spec["x-ndarray"], spec.get("description", ""))
            if spec.get("x-optional"):
                prop = {"anyOf": [prop, {"type": "null"}], "description": prop["description"]}
        else:
            prop = {k: v for k, v in spec.items() if not k.startswith("x-")}
        properties[name] = prop
    return {
        "title": f"sbip.{msg_type}",
        "description": f"sbip {msg_type} v{schema.version} as JSON (arrays as number arrays)",
        "type": "object",
        "required": sorted(schema.required),
        "properties": properties,
    }


def velocity_schema() -> dict[str, Any]:
    """JSON schema of ``/sbip/base_velocity``."""
    fields = {
        "heading": "base velocity along the heading (yaw) direction [m/s] (60)",
        "lateral": "base velocity along the lateral direction [m/s] (61)",
        "yaw_rate": "base yaw rate [rad/s] (world z)",
        "cmd_vx": "commanded heading velocity the planner used [m/s]",
        "cmd_vy": "commanded lateral velocity the planner used [m/s]",
        "cmd_yaw_rate": "commanded yaw rate the planner used [rad/s]",
    }
    return {
        "title": "sbip.base_velocity",
        "description": "base velocity in the heading frame and the command (robot/state, planner/plan)",
        "type": "object",
        "properties": {
            "stamp": {"type": "integer", "description": "robot time [ns]"},
            **{k: {"type": "number", "description": d} for k, d in fields.items()},
        },
    }


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot encode {type(value).__name__} as JSON")


_JSON = msgspec.json.Encoder(enc_hook=_json_default)


def json_bytes(msg: dict[str, Any]) -> bytes:
    """A decoded message (or a plain dict) as JSON, arrays as nested number arrays."""
    return _JSON.encode(msg)
