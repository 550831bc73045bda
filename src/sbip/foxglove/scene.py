"""The Foxglove scene of a stack: decoded sbip messages in, Foxglove messages out (pure).

Shared by the live bridge (``sbip foxglove``) and the recording export
(``sbip export --foxglove``), so both show the same thing. No I/O: the robot's meshes
come in as ``LinkVisual`` values (``sbip.foxglove.io.load_link_visuals`` reads them from
the URDF), the caller decides where the output goes.

Topics (Foxglove's well-known schemas, protobuf, from the foxglove-sdk package):

- ``/tf`` ``foxglove.FrameTransforms``: ``world`` -> every link (Pinocchio BODY frame),
  from Pinocchio forward kinematics of ``robot/state`` (base pose and joint angles), and
  ``world`` -> ``robot_base`` (the free-flyer base pose, one name for every robot).
- ``/scene/robot``: the links' visual meshes (binary STL, from the URDF's visual
  geometry) locked to the link frames; static, sent once.
- ``/scene/terrain``: the undeformed terrain surface (the emulator's plane through the
  origin, ``sim/truth.terrain_incline_deg``), semi-transparent.
- ``/scene/contacts``: per foot, the terrain force as an arrow and the sink (penetration
  along the normal) as a red segment from the undeformed surface down to the foot, with
  its depth in mm (``sim/truth``).
- ``/scene/plan``: planned base path, foot paths, footholds and ZMPs (``planner/plan``).
- ``/scene/terrain_estimate``: the estimated plane and the filtered contact points
  (``estimator/terrain``).

Every sbip message is also sent as JSON on ``/<key>`` (arrays as nested number arrays,
JSON schema derived from ``schemas/``) so any field can be plotted, and
``/sbip/base_velocity`` carries the base velocity in the heading frame with the command
(``sbip.analysis.kpi`` definitions) for the velocity plots. Everything is stamped in robot time.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgspec
import numpy as np
from foxglove import messages as fm

from sbip.analysis.kpi import heading_lateral, yaw_from_quaternion
from sbip.model.plane import plane_height, plane_normal
from sbip.runtime.messages import load_schema

FRAME_WORLD = "world"
# The free-flyer base (q[:7]) under one name for every robot: what the layout follows.
FRAME_BASE = "robot_base"
VELOCITY_TOPIC = "/sbip/base_velocity"
# The scene's Foxglove topics and the message each carries (declared up front so a
# viewer can subscribe before the first message: sbip foxglove --wait-viewer).
SCENE_TOPICS = {
    "/tf": "FrameTransforms",
    "/scene/robot": "SceneUpdate",
    "/scene/terrain": "SceneUpdate",
    "/scene/contacts": "SceneUpdate",
    "/scene/plan": "SceneUpdate",
    "/scene/terrain_estimate": "SceneUpdate",
}
# Foot colours (config foot order), also used by the layout's force plot.
FOOT_COLOURS = ((0.90, 0.30, 0.20), (0.20, 0.60, 0.90), (0.30, 0.75, 0.30), (0.85, 0.65, 0.10))


@dataclass(frozen=True)
class LinkVisual:
    """One visual shape of a link: a triangle mesh in the link's frame.

    Attributes:
        link: the link (Pinocchio BODY frame) it is attached to.
        name: geometry name from the URDF.
        pose: 4x4 placement of the mesh in the link frame.
        vertices: [V, 3] mesh vertices [m] (scale applied).
        triangles: [T, 3] vertex indices.
        colour: RGBA.
    """

    link: str
    name: str
    pose: np.ndarray
    vertices: np.ndarray
    triangles: np.ndarray
    colour: tuple[float, float, float, float]


# ---- small geometry helpers -----------------------------------------------------------


def timestamp(ns: int) -> fm.Timestamp:
    """Foxglove timestamp of ``ns`` [ns robot time]."""
    return fm.Timestamp(int(ns) // 1_000_000_000, int(ns) % 1_000_000_000)


def _vec(p: np.ndarray) -> fm.Vector3:
    return fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _point(p: np.ndarray) -> fm.Point3:
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _quat(q_xyzw: np.ndarray) -> fm.Quaternion:
    return fm.Quaternion(
        x=float(q_xyzw[0]), y=float(q_xyzw[1]), z=float(q_xyzw[2]), w=float(q_xyzw[3])
    )


def _pose(position: np.ndarray, q_xyzw: np.ndarray = (0.0, 0.0, 0.0, 1.0)) -> fm.Pose:
    return fm.Pose(position=_vec(position), orientation=_quat(q_xyzw))


def _colour(rgb: tuple[float, ...], a: float = 1.0) -> fm.Color:
    return fm.Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unit quaternion (x y z w) of the shortest rotation taking direction ``a`` to ``b``."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    d = float(a @ b)
    if d < -1.0 + 1e-12:  # opposite: half a turn about any axis normal to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return np.r_[axis, 0.0]
    q = np.r_[np.cross(a, b), 1.0 + d]
    return q / np.linalg.norm(q)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x y z w, w >= 0) of a rotation matrix."""
    import pinocchio as pin

    q = pin.Quaternion(np.asarray(R, float)).coeffs().copy()  # x y z w
    return q if q[3] >= 0 else -q


def incline_normal(incline_deg: float) -> np.ndarray:
    """Normal of the emulator's terrain plane ``z = tan(incline) x`` (pitch about y)."""
    t = math.radians(incline_deg)
    return np.array([-math.sin(t), 0.0, math.cos(t)])


def stl_bytes(vertices: np.ndarray, triangles: np.ndarray) -> bytes:
    """Binary STL of a triangle mesh (80-byte header, count, 50 bytes per triangle)."""
    v = np.asarray(vertices, dtype=np.float32)
    tri = np.asarray(triangles, dtype=np.int64)
    p0, p1, p2 = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    n = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 0, n / np.where(norm > 0, norm, 1.0), 0.0).astype(np.float32)
    record = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    record["n"] = n
    record["v"] = np.stack([p0, p1, p2], axis=1)
    header = b"sbip link mesh".ljust(80, b" ")
    return header + struct.pack("<I", len(tri)) + record.tobytes()


# ---- JSON mirror of every message ------------------------------------------------------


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


# ---- the scene -------------------------------------------------------------------------


@dataclass(frozen=True)
class Output:
    """One message for Foxglove: topic, a Foxglove message or a dict (sent as JSON,
    ``json_bytes``), log time [ns]."""

    topic: str
    message: Any
    log_time: int


class SceneBuilder:
    """Turns decoded sbip messages into Foxglove messages (one instance per stream).

    Args:
        cfg: the run's resolved configuration (``[robot]``, ``[view]``, ``[terrain]``).
        model: the Pinocchio model of the robot (``sbip.model.robot_model``).
        visuals: the links' meshes (``sbip.foxglove.io.load_link_visuals``).
    """

    def __init__(self, cfg: dict[str, Any], model: Any, visuals: list[LinkVisual]) -> None:
        import pinocchio as pin

        self.pin = pin
        self.model = model
        self.data = model.createData()
        self.visuals = visuals
        view = cfg["view"]
        self.scene_period_ns = round(1e9 / float(view["scene_hz"]))
        self.force_scale = float(view["force_scale"])
        self.surface_size = float(view["surface_size"])
        self.surface_alpha = float(view["surface_alpha"])
        self.estimate_size = float(view["estimate_size"])
        self.foot_radius = float(cfg["robot"]["foot_radius"])
        self.feet = list(cfg["robot"]["feet"])
        self.incline_deg: float | None = None
        self.config_incline = float(cfg["terrain"]["incline_deg"])
        self.links = [
            (i, f.name)
            for i, f in enumerate(model.frames)
            if f.type == pin.FrameType.BODY and f.name != "universe"
        ]
        self.plane: np.ndarray | None = None  # the latest estimated plane
        self.cmd = np.zeros(3)  # the latest plan's cmd_vel
        self._next: dict[str, int] = {}  # throttled topic -> next robot time [ns] due
        self.static_sent = False

    # -- throttling
    def _due(self, topic: str, stamp: int) -> bool:
        due = self._next.get(topic)
        if due is not None and stamp < due:
            return False
        self._next[topic] = stamp + self.scene_period_ns
        return True

    # -- entry point
    def on_message(
        self,
        key: str,
        msg: dict[str, Any],
        log_time: int,
        wanted: Callable[[str], bool] = lambda topic: True,
    ) -> list[Output]:
        """The Foxglove messages for one decoded sbip message on ``key`` at ``log_time``
        [ns robot time]: its JSON mirror, and scene messages when due. ``wanted(topic)``
        False skips building what nobody listens to (the scene's state is kept up)."""
        out = [Output("/" + key, msg, log_time)] if wanted("/" + key) else []
        stamp = msg["header"]["stamp"] if not key.endswith("/status") else log_time
        if not self.static_sent:
            self.static_sent = True
            out.append(Output("/scene/robot", self.robot_scene(log_time), log_time))
        if key == "robot/state":
            if self._due("/tf", stamp) and wanted("/tf"):
                out.append(Output("/tf", self.transforms(msg["q"], stamp), stamp))
            if wanted(VELOCITY_TOPIC):
                out.append(Output(VELOCITY_TOPIC, self.base_velocity(msg), stamp))
            if self.incline_deg is None:  # no emulator truth (hardware): the configured plane
                self.incline_deg = self.config_incline
                out.append(Output("/scene/terrain", self.terrain_scene(stamp), stamp))
        elif key == "sim/truth":
            incline = float(msg["terrain_incline_deg"])
            if incline != self.incline_deg:
                self.incline_deg = incline
                out.append(Output("/scene/terrain", self.terrain_scene(stamp), stamp))
            if self._due("/scene/contacts", stamp) and wanted("/scene/contacts"):
                out.append(Output("/scene/contacts", self.contact_scene(msg), stamp))
        elif key == "planner/plan":
            self.cmd = np.asarray(msg["cmd_vel"], float)
            if self._due("/scene/plan", stamp) and wanted("/scene/plan"):
                out.append(Output("/scene/plan", self.plan_scene(msg), stamp))
        elif key == "estimator/terrain":
            self.plane = np.asarray(msg["plane"], float)
            if self._due("/scene/terrain_estimate", stamp) and wanted("/scene/terrain_estimate"):
                out.append(Output("/scene/terrain_estimate", self.estimate_scene(msg), stamp))
        return out

    def static_outputs(self, log_time: int) -> list[Output]:
        """The static scene (robot meshes, terrain surface) again, e.g. for a new viewer."""
        out = [Output("/scene/robot", self.robot_scene(log_time), log_time)]
        if self.incline_deg is not None:
            out.append(Output("/scene/terrain", self.terrain_scene(log_time), log_time))
        return out

    # -- robot
    def link_poses(self, q: np.ndarray) -> dict[str, Any]:
        """Link name -> its placement in the world (``pinocchio.SE3``) at configuration
        ``q`` (base position, quaternion x y z w, joint angles: Pinocchio order)."""
        self.pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        return {name: self.data.oMf[i] for i, name in self.links}

    def transforms(self, q: np.ndarray, stamp: int) -> fm.FrameTransforms:
        """``world`` -> every link at configuration ``q``."""
        ts = timestamp(stamp)
        q = np.asarray(q, float)
        base = fm.FrameTransform(
            timestamp=ts,
            parent_frame_id=FRAME_WORLD,
            child_frame_id=FRAME_BASE,
            translation=_vec(q[:3]),
            rotation=_quat(q[3:7] / np.linalg.norm(q[3:7])),
        )
        return fm.FrameTransforms(
            transforms=[base]
            + [
                fm.FrameTransform(
                    timestamp=ts,
                    parent_frame_id=FRAME_WORLD,
                    child_frame_id=name,
                    translation=_vec(pose.translation),
                    rotation=_quat(matrix_to_quaternion(pose.rotation)),
                )
                for name, pose in self.link_poses(q).items()
            ]
        )

    def robot_scene(self, stamp: int) -> fm.SceneUpdate:
        """One entity per link holding its meshes, locked to the link's frame."""
        by_link: dict[str, list[fm.ModelPrimitive]] = {}
        for vis in self.visuals:
            by_link.setdefault(vis.link, []).append(
                fm.ModelPrimitive(
                    pose=_pose(vis.pose[:3, 3], matrix_to_quaternion(vis.pose[:3, :3])),
                    scale=fm.Vector3(x=1.0, y=1.0, z=1.0),
                    color=_colour(vis.colour[:3], vis.colour[3]),
                    override_color=True,
                    media_type="model/stl",
                    data=stl_bytes(vis.vertices, vis.triangles),
                )
            )
        ts = timestamp(stamp)
        return fm.SceneUpdate(
            entities=[
                fm.SceneEntity(
                    timestamp=ts,
                    frame_id=link,
                    id=f"robot/{link}",
                    frame_locked=True,
                    models=models,
                )
                for link, models in by_link.items()
            ]
        )

    # -- terrain
    def terrain_scene(self, stamp: int) -> fm.SceneUpdate:
        """The undeformed surface: a thin semi-transparent slab whose top face is the
        plane through the origin with the run's incline."""
        n = incline_normal(self.incline_deg if self.incline_deg is not None else 0.0)
        thickness = 0.002
        return fm.SceneUpdate(
            entities=[
                fm.SceneEntity(
                    timestamp=timestamp(stamp),
                    frame_id=FRAME_WORLD,
                    id="terrain/surface",
                    metadata=[fm.KeyValuePair(key="incline_deg", value=f"{self.incline_deg:g}")],
                    cubes=[
                        fm.CubePrimitive(
                            pose=_pose(-0.5 * thickness * n, rotation_between([0, 0, 1], n)),
                            size=fm.Vector3(x=self.surface_size, y=self.surface_size, z=thickness),
                            color=_colour((0.55, 0.45, 0.35), self.surface_alpha),
                        )
                    ],
                )
            ]
        )

    def contact_scene(self, truth: dict[str, Any]) -> fm.SceneUpdate:
        """Per foot: terrain force arrow at the contact point and the sink segment."""
        n = incline_normal(float(truth["terrain_incline_deg"]))
        centres = np.asarray(truth["foot_positions"], float)
        forces = np.asarray(truth["contact_forces"], float)
        sink = np.asarray(truth["penetration"], float)
        arrows, lines, texts = [], [], []
        for f, name in enumerate(self.feet):
            lowest = centres[f] - self.foot_radius * n
            force = forces[f]
            magnitude = float(np.linalg.norm(force))
            colour = FOOT_COLOURS[f % len(FOOT_COLOURS)]
            if magnitude > 1e-6:
                length = magnitude * self.force_scale
                arrows.append(
                    fm.ArrowPrimitive(
                        pose=_pose(lowest, rotation_between([1, 0, 0], force)),
                        shaft_length=0.8 * length,
                        shaft_diameter=0.012,
                        head_length=0.2 * length,
                        head_diameter=0.03,
                        color=_colour(colour),
                    )
                )
            if sink[f] > 0.0:
                surface = lowest + sink[f] * n
                lines.append(
                    fm.LinePrimitive(
                        type=fm.LinePrimitiveLineType.LineList,
                        thickness=0.006,
                        points=[_point(surface), _point(lowest)],
                        color=_colour((0.9, 0.1, 0.1)),
                    )
                )
                texts.append(
                    fm.TextPrimitive(
                        pose=_pose(surface + 0.05 * n),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=_colour((1.0, 1.0, 1.0)),
                        text=f"{name} {1e3 * sink[f]:.1f} mm",
                    )
                )
        return fm.SceneUpdate(
            entities=[
                fm.SceneEntity(
                    timestamp=timestamp(truth["header"]["stamp"]),
                    frame_id=FRAME_WORLD,
                    id="contacts",
                    arrows=arrows,
                    lines=lines,
                    texts=texts,
                )
            ]
        )

    # -- plan and estimate
    def plan_scene(self, plan: dict[str, Any]) -> fm.SceneUpdate:
        """Planned base path, foot paths, footholds and ZMPs (on the estimated plane)."""
        base = np.asarray(plan["base_position"], float)
        feet = np.asarray(plan["foot_positions"], float)
        footholds = np.asarray(plan["footholds"], float)
        zmp = np.asarray(plan["zmp"], float)
        plane = self.plane if self.plane is not None else np.zeros(3)
        zmp3 = np.c_[zmp, plane_height(plane, zmp[:, 0], zmp[:, 1])]
        lines = [
            fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineStrip,
                thickness=0.01,
                points=[_point(p) for p in base],
                color=_colour((1.0, 1.0, 0.2)),
            ),
            fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineStrip,
                thickness=0.006,
                points=[_point(p) for p in zmp3],
                color=_colour((0.9, 0.2, 0.9)),
            ),
        ]
        for f in range(feet.shape[1]):
            lines.append(
                fm.LinePrimitive(
                    type=fm.LinePrimitiveLineType.LineStrip,
                    thickness=0.004,
                    points=[_point(p) for p in feet[:, f]],
                    color=_colour(FOOT_COLOURS[f % len(FOOT_COLOURS)], 0.8),
                )
            )
        up = plane_normal(plane)
        q_up = rotation_between([0, 0, 1], up)
        d = 2.0 * self.foot_radius
        cylinders = [
            fm.CylinderPrimitive(
                pose=_pose(p, q_up),
                size=fm.Vector3(x=d, y=d, z=0.004),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_colour(FOOT_COLOURS[f % len(FOOT_COLOURS)], 0.9),
            )
            for f, p in enumerate(footholds)
        ]
        spheres = [
            fm.SpherePrimitive(
                pose=_pose(p),
                size=fm.Vector3(x=0.03, y=0.03, z=0.03),
                color=_colour((0.9, 0.2, 0.9)),
            )
            for p in zmp3
        ]
        return fm.SceneUpdate(
            entities=[
                fm.SceneEntity(
                    timestamp=timestamp(plan["header"]["stamp"]),
                    frame_id=FRAME_WORLD,
                    id="plan",
                    metadata=[fm.KeyValuePair(key="kind", value=str(plan["kind"]))],
                    lines=lines,
                    cylinders=cylinders,
                    spheres=spheres,
                )
            ]
        )

    def estimate_scene(self, est: dict[str, Any]) -> fm.SceneUpdate:
        """The estimated plane as a semi-transparent patch under the filtered contact
        points, and the points themselves."""
        plane = np.asarray(est["plane"], float)
        points = np.asarray(est["filtered_points"], float)
        centre_xy = points[:, :2].mean(axis=0)
        centre = np.r_[centre_xy, plane_height(plane, centre_xy[0], centre_xy[1])]
        n = plane_normal(plane)
        return fm.SceneUpdate(
            entities=[
                fm.SceneEntity(
                    timestamp=timestamp(est["header"]["stamp"]),
                    frame_id=FRAME_WORLD,
                    id="terrain/estimate",
                    cubes=[
                        fm.CubePrimitive(
                            pose=_pose(centre, rotation_between([0, 0, 1], n)),
                            size=fm.Vector3(x=self.estimate_size, y=self.estimate_size, z=0.001),
                            color=_colour((0.2, 0.5, 1.0), 0.3),
                        )
                    ],
                    spheres=[
                        fm.SpherePrimitive(
                            pose=_pose(p),
                            size=fm.Vector3(x=0.02, y=0.02, z=0.02),
                            color=_colour((0.2, 0.5, 1.0)),
                        )
                        for p in points
                    ],
                )
            ]
        )

    def base_velocity(self, state: dict[str, Any]) -> dict[str, Any]:
        """Base velocity in the heading frame (``sbip.analysis.kpi``) and the latest command."""
        q = np.asarray(state["q"], float)
        v = np.asarray(state["v"], float)
        R = self.pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix()
        v_world = R @ v[:3]  # v is in the base frame (Pinocchio free flyer)
        yaw = yaw_from_quaternion(q[3:7][None, :])
        v_h, v_l = heading_lateral(v_world[None, :], yaw)
        return {
            "stamp": int(state["header"]["stamp"]),
            "heading": float(v_h[0]),
            "lateral": float(v_l[0]),
            "yaw_rate": float((R @ v[3:6])[2]),
            "cmd_vx": float(self.cmd[0]),
            "cmd_vy": float(self.cmd[1]),
            "cmd_yaw_rate": float(self.cmd[2]),
        }
