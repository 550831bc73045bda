"""The control model of a robot, built with Pinocchio from example-robot-data's URDF.

Used by every service that needs kinematics or dynamics (and by the emulator to build its
MuJoCo model), so that the plant and the controllers share one URDF.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any

import numpy as np

from sbip.paths import robots_share_dir


@dataclass(frozen=True)
class RobotModel:
    """Pinocchio model with named feet and the standing configuration.

    Attributes:
        model: ``pinocchio.Model`` with a free-flyer root (q: pos, quat xyzw, joints).
        foot_frame_ids: frame ids of the feet, in the config's foot order.
        foot_names: the config's foot names.
        joint_names: actuated joint names in Pinocchio order.
        q_standing: standing configuration from the SRDF.
        mass: total mass [kg].
    """

    model: Any
    foot_frame_ids: tuple[int, ...]
    foot_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    q_standing: np.ndarray
    mass: float
    urdf_path: str


def _standing_from_srdf(srdf_path: str, state: str, model: Any) -> np.ndarray:
    root = ET.parse(srdf_path).getroot()
    q = (
        np.array(model.referenceConfigurations["neutral"])
        if "neutral" in model.referenceConfigurations
        else None
    )
    if q is None:
        import pinocchio as pin

        q = pin.neutral(model)
    q = np.array(q, dtype=float)
    for group_state in root.iter("group_state"):
        if group_state.get("name") != state:
            continue
        for joint in group_state.iter("joint"):
            values = [float(x) for x in joint.get("value").split()]
            name = joint.get("name")
            if name == "root_joint":
                q[:7] = values
            elif model.existJointName(name):
                jid = model.getJointId(name)
                q[model.joints[jid].idx_q] = values[0]
        return q
    raise ValueError(f"SRDF {srdf_path} has no group_state {state!r}")


def build_robot_model(robot_cfg: dict[str, Any]) -> RobotModel:
    """Build the Pinocchio model of ``robot_cfg`` (the ``[robot]`` config section)."""
    import pinocchio as pin

    share = robots_share_dir()
    urdf = share / robot_cfg["urdf"]
    if not urdf.is_file():
        raise FileNotFoundError(f"URDF not found: {urdf}")
    model = pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer())
    foot_ids = []
    for name in robot_cfg["feet"]:
        if not model.existFrame(name):
            frames = [f.name for f in model.frames if "FOOT" in f.name.upper()]
            raise ValueError(f"foot frame {name!r} not in {urdf.name}; foot-like frames: {frames}")
        foot_ids.append(model.getFrameId(name))
    q_standing = _standing_from_srdf(
        str(share / robot_cfg["srdf"]), robot_cfg["standing_state"], model
    )
    return RobotModel(
        model=model,
        foot_frame_ids=tuple(foot_ids),
        foot_names=tuple(robot_cfg["feet"]),
        joint_names=tuple(model.names[2:]),
        q_standing=q_standing,
        mass=float(pin.computeTotalMass(model)),
        urdf_path=str(urdf),
    )
