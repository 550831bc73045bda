"""What the Foxglove bridge and export share besides the scene: the robot's meshes from
its URDF, and the channels that carry ``sbip.foxglove.scene`` outputs to a sink (the
WebSocket server or an MCAP file) through one foxglove-sdk ``Context``."""

from __future__ import annotations

from typing import Any

import numpy as np

from sbip.foxglove.json_mirror import json_bytes, json_schema, velocity_schema
from sbip.foxglove.scene import VELOCITY_TOPIC, Output
from sbip.foxglove.scene_robot import LinkVisual
from sbip.runtime.messages import MessageError, type_for_key


def load_link_visuals(robot_model: Any) -> list[LinkVisual]:
    """Every visual geometry of the robot's URDF as a triangle mesh in its link's frame.

    Meshes are read by Pinocchio (its URDF geometry loader, assimp for STL/DAE/OBJ), so
    the scene shows the shapes the URDF names, as Pinocchio places them; primitive
    shapes (boxes, cylinders, spheres) become meshes too.
    """
    import pinocchio as pin

    from sbip.paths import robots_share_dir

    model = robot_model.model
    share = robots_share_dir()
    geoms = pin.buildGeomFromUrdf(
        model,
        robot_model.urdf_path,
        pin.GeometryType.VISUAL,
        package_dirs=[str(share.parent.parent)],
    )
    out = []
    for go in geoms.geometryObjects:
        mesh = _triangles(go.geometry)
        if mesh is None:
            continue
        vertices, triangles = mesh
        frame = model.frames[go.parentFrame]
        # Both placements are in the parent joint's frame.
        pose = (frame.placement.inverse() * go.placement).homogeneous
        colour = tuple(float(c) for c in go.meshColor)
        out.append(LinkVisual(frame.name, go.name, np.array(pose), vertices, triangles, colour))
    return out


def _triangles(geometry: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and triangles of a coal geometry (a mesh, or a primitive made a mesh)."""
    import pinocchio as pin

    if hasattr(geometry, "num_tris") and geometry.num_tris:
        vertices = np.array(geometry.vertices(), dtype=float)
        triangles = np.array(
            [
                [t[0], t[1], t[2]]
                for t in (geometry.tri_indices(i) for i in range(geometry.num_tris))
            ],
            dtype=np.int64,
        )
        return vertices, triangles
    coal = _coal_module(pin)
    if coal is not None and isinstance(geometry, coal.Box):
        half = np.array(geometry.halfSide, dtype=float)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        vertices = corners * half
        faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        triangles = np.array([t for a, b, c, d in faces for t in ((a, b, c), (a, c, d))])
        return vertices, triangles
    return None


def _coal_module(pin: Any) -> Any:
    for name in ("coal", "hppfcl"):
        try:
            return __import__(name)
        except ImportError:
            continue
    return None


def json_topic_schema(topic: str) -> dict[str, Any] | None:
    """The JSON schema of a JSON topic of the scene (None: not a JSON topic)."""
    if topic == VELOCITY_TOPIC:
        return velocity_schema()
    try:
        return json_schema(type_for_key(topic[1:]))
    except MessageError:
        return None


class FoxgloveChannels:
    """Channels of one foxglove-sdk ``Context``, made on first use, that log scene outputs.

    Foxglove messages go on the SDK's typed channels (protobuf, the SDK's schemas), JSON
    dicts on JSON channels with the schema of their topic. ``log_time`` is robot time.
    """

    def __init__(self, context: Any) -> None:
        self.context = context
        self.channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def channel(self, topic: str, message: Any) -> Any:
        ch = self.channels.get(topic)
        if ch is None:
            ch = self.declare(topic, None if isinstance(message, dict) else type(message).__name__)
        return ch

    def declare(self, topic: str, message_type: str | None) -> Any:
        """The channel of ``topic``: JSON (``message_type`` None) or the SDK's typed channel
        of ``message_type`` (e.g. ``"SceneUpdate"``)."""
        if message_type is None:
            from foxglove import Channel

            schema = json_topic_schema(topic) or {"type": "object", "title": topic}
            ch = Channel(topic, schema=schema, context=self.context)
        else:
            import foxglove.channels as fc

            ch = getattr(fc, f"{message_type}Channel")(topic, context=self.context)
        self.channels[topic] = ch
        return ch

    def declare_stack(self, services: list[str]) -> None:
        """Every topic a stack of ``services`` can send, before its first message."""
        from sbip.foxglove.scene import SCENE_TOPICS, VELOCITY_TOPIC
        from sbip.runtime.messages import KEY_TYPES

        for topic, message_type in SCENE_TOPICS.items():
            self.declare(topic, message_type)
        for topic in [VELOCITY_TOPIC, *("/" + k for k in KEY_TYPES)]:
            self.declare(topic, None)
        for name in services:
            self.declare(f"/{name}/status", None)

    def wanted(self, topic: str) -> bool:
        """Whether a sink listens on ``topic`` (always true before its channel exists)."""
        ch = self.channels.get(topic)
        return ch is None or ch.has_sinks()

    def log(self, out: Output) -> None:
        ch = self.channel(out.topic, out.message)
        if isinstance(out.message, dict):
            ch.log(json_bytes(out.message), log_time=out.log_time)
        else:
            ch.log(out.message, log_time=out.log_time)
        self.counts[out.topic] = self.counts.get(out.topic, 0) + 1
