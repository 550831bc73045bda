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

This module holds the builder (what is due when, and the state it keeps between
messages); each kind of entity is drawn by its own module: ``scene_robot`` (links and
transforms), ``scene_ground`` (terrain surface, contacts, estimated plane),
``scene_plan`` (the plan), from the values of ``scene_values``; ``json_mirror`` writes
the JSON topics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove import messages as fm

from sbip.analysis.kpi import heading_lateral, yaw_from_quaternion
from sbip.foxglove.scene_ground import contact_scene, estimate_scene, terrain_scene
from sbip.foxglove.scene_plan import plan_scene
from sbip.foxglove.scene_robot import LinkVisual, frame_transforms, robot_scene
from sbip.foxglove.scene_values import FOOT_COLOURS

# FOOT_COLOURS is re-exported: the emulator's --render video (services/sim) takes it from here.
__all__ = ["FOOT_COLOURS", "SCENE_TOPICS", "VELOCITY_TOPIC", "Output", "SceneBuilder"]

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

    # -- the entities, drawn by their modules from the builder's settings and state
    def link_poses(self, q: np.ndarray) -> dict[str, Any]:
        """Link name -> its placement in the world (``pinocchio.SE3``) at configuration
        ``q`` (base position, quaternion x y z w, joint angles: Pinocchio order)."""
        self.pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        return {name: self.data.oMf[i] for i, name in self.links}

    def transforms(self, q: np.ndarray, stamp: int) -> fm.FrameTransforms:
        """``world`` -> every link at configuration ``q``."""
        return frame_transforms(q, stamp, self.link_poses(q))

    def robot_scene(self, stamp: int) -> fm.SceneUpdate:
        """The links' meshes (``scene_robot.robot_scene``)."""
        return robot_scene(self.visuals, stamp)

    def terrain_scene(self, stamp: int) -> fm.SceneUpdate:
        """The undeformed surface at the run's incline (``scene_ground.terrain_scene``)."""
        return terrain_scene(self.incline_deg, self.surface_size, self.surface_alpha, stamp)

    def contact_scene(self, truth: dict[str, Any]) -> fm.SceneUpdate:
        """Forces and sinks of one ``sim/truth`` (``scene_ground.contact_scene``)."""
        return contact_scene(truth, self.feet, self.foot_radius, self.force_scale)

    def plan_scene(self, plan: dict[str, Any]) -> fm.SceneUpdate:
        """One plan on the latest estimated plane (``scene_plan.plan_scene``)."""
        return plan_scene(plan, self.plane, self.foot_radius)

    def estimate_scene(self, est: dict[str, Any]) -> fm.SceneUpdate:
        """One terrain estimate (``scene_ground.estimate_scene``)."""
        return estimate_scene(est, self.estimate_size)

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
