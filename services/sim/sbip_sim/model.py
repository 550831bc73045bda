"""The MuJoCo plant, built from the same Pinocchio model the controllers use.

The URDF is read once, by Pinocchio (``sbip.model.robot_model``). Pinocchio folds fixed links
into the body of their joint, so every body it builds has a valid inertia; the raw URDF
(ANYmal C) has fixed links whose inertias MuJoCo's compiler rejects. One MuJoCo body is
made per Pinocchio joint, with the same placement, axis, mass, centre of mass, full
inertia matrix, limits, damping and friction, so both models have the same dynamics
(checked in ``tests/test_model.py``).

Collision shapes: a sphere per foot (``robot.foot_radius`` at the foot frame), a base
box (``robot.base_box``) and a capsule per leg segment (``robot.leg_radius``). The feet
do not take part in MuJoCo's contacts (the terrain force is ours, ``terrain.py``); the
base box collides with a MuJoCo floor plane so that a fallen robot lies on the ground;
leg capsules are only checked geometrically (they would otherwise prop the robot up on
soft ground where the feet sink in).

Conventions:
    MuJoCo free joint: qpos = [p (world), quat w x y z], qvel = [v of the base origin in
    WORLD, angular velocity in BASE]. Pinocchio: q = [p (world), quat x y z w],
    v = [linear velocity in BASE, angular velocity in BASE].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import pinocchio as pin

from sbip.model.robot_model import RobotModel, build_robot_model

FLOOR_NAME = "floor"
BASE_BODY_NAME = "base"


def incline_normal(incline_deg: float) -> np.ndarray:
    """Unit normal of the terrain plane through the origin.

    A positive incline rises along +x: the plane is z = tan(incline) x, a pitch of the
    ground about the lateral y axis.
    """
    a = np.deg2rad(incline_deg)
    return np.array([-np.sin(a), 0.0, np.cos(a)])


def incline_quat_wxyz(incline_deg: float) -> np.ndarray:
    """Quaternion (w x y z) turning world z onto the terrain normal (rotation about y)."""
    half = -0.5 * np.deg2rad(incline_deg)
    return np.array([np.cos(half), 0.0, np.sin(half), 0.0])


def _rotation_to_quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=float).ravel())
    return quat


def _joint_axis(joint: Any) -> np.ndarray:
    kind = joint.shortname()
    fixed_axes = {"JointModelRX": [1, 0, 0], "JointModelRY": [0, 1, 0], "JointModelRZ": [0, 0, 1]}
    if kind in fixed_axes:
        return np.array(fixed_axes[kind], dtype=float)
    if kind == "JointModelRevoluteUnaligned":
        return np.array(joint.extract().axis, dtype=float)
    raise ValueError(f"joint type {kind} is not supported by the emulator (revolute joints only)")


def _set_inertia(body: Any, inertia: Any) -> None:
    body.explicitinertial = True
    body.mass = float(inertia.mass)
    body.ipos = np.array(inertia.lever, dtype=float)
    inertia_matrix = np.array(inertia.inertia, dtype=float)
    body.fullinertia = np.array(
        [
            inertia_matrix[0, 0],
            inertia_matrix[1, 1],
            inertia_matrix[2, 2],
            inertia_matrix[0, 1],
            inertia_matrix[0, 2],
            inertia_matrix[1, 2],
        ]
    )


@dataclass(frozen=True)
class SimModel:
    """The compiled MuJoCo model and the name maps to Pinocchio.

    Attributes:
        robot: the Pinocchio robot model the plant was built from.
        mj_model: compiled ``mujoco.MjModel``.
        joint_names: actuated joints in Pinocchio order.
        qpos_index: MuJoCo qpos index of each joint, Pinocchio order.
        dof_index: MuJoCo dof index of each joint, Pinocchio order.
        base_body: MuJoCo id of the base body.
        foot_bodies: MuJoCo body of each foot, config foot order.
        foot_sites: MuJoCo site at each foot sphere centre, config foot order.
        foot_radius: foot sphere radius [m].
        base_geom: id of the base box geom.
        leg_geoms: ids of the leg capsules.
        floor_geom: id of the floor plane geom.
        normal: terrain plane normal (world).
    """

    robot: RobotModel
    mj_model: mujoco.MjModel
    joint_names: tuple[str, ...]
    qpos_index: np.ndarray
    dof_index: np.ndarray
    base_body: int
    foot_bodies: np.ndarray
    foot_sites: np.ndarray
    foot_radius: float
    base_geom: int
    leg_geoms: np.ndarray
    floor_geom: int
    normal: np.ndarray

    def mj_to_pin(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Convert MuJoCo (qpos, qvel) to Pinocchio (q, v)."""
        q = np.empty(7 + len(self.qpos_index))
        v = np.empty(6 + len(self.dof_index))
        q[0:3] = qpos[0:3]
        q[3:6] = qpos[4:7]
        q[6] = qpos[3]
        q[7:] = qpos[self.qpos_index]
        rotation = np.empty(9)
        mujoco.mju_quat2Mat(rotation, qpos[3:7])
        v[0:3] = rotation.reshape(3, 3).T @ qvel[0:3]
        v[3:6] = qvel[3:6]
        v[6:] = qvel[self.dof_index]
        return q, v

    def pin_to_mj(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Convert Pinocchio (q, v) to MuJoCo (qpos, qvel)."""
        qpos = np.zeros(self.mj_model.nq)
        qvel = np.zeros(self.mj_model.nv)
        qpos[0:3] = q[0:3]
        quat = np.array([q[6], q[3], q[4], q[5]])
        qpos[3:7] = quat / np.linalg.norm(quat)
        qpos[self.qpos_index] = q[7:]
        rotation = np.empty(9)
        mujoco.mju_quat2Mat(rotation, qpos[3:7])
        qvel[0:3] = rotation.reshape(3, 3) @ v[0:3]
        qvel[3:6] = v[3:6]
        qvel[self.dof_index] = v[6:]
        return qpos, qvel


def build_sim_model(cfg: dict[str, Any], robot: RobotModel | None = None) -> SimModel:
    """Build the MuJoCo model of ``cfg["robot"]`` on the terrain of ``cfg["terrain"]``.

    Args:
        cfg: resolved configuration (sections robot, terrain, rates).
        robot: the Pinocchio model, if already built.

    Returns:
        The compiled model with its Pinocchio name maps.
    """
    robot_cfg = cfg["robot"]
    robot = robot if robot is not None else build_robot_model(robot_cfg)
    model = robot.model
    spec = mujoco.MjSpec()
    spec.modelname = robot_cfg["name"]
    spec.compiler.degree = False
    spec.compiler.autolimits = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.option.timestep = 1.0 / float(cfg["rates"]["physics_hz"])
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    spec.option.gravity = np.array(model.gravity.linear, dtype=float)
    incline = float(cfg["terrain"]["incline_deg"])
    _add_floor(spec, incline)

    bodies: dict[int, Any] = {1: _add_base(spec, model, robot_cfg["base_box"])}
    foot_frames = [model.frames[fid] for fid in robot.foot_frame_ids]
    foot_of_joint = {frame.parentJoint: frame for frame in foot_frames}
    children: dict[int, list[int]] = {}
    for jid in range(2, model.njoints):
        children.setdefault(model.parents[jid], []).append(jid)
    for jid in range(2, model.njoints):
        bodies[jid] = body = _add_joint_body(bodies[model.parents[jid]], model, jid)
        # Leg capsule from this joint to the next joint (or towards the foot).
        foot = foot_of_joint.get(jid)
        if foot is not None:
            foot = np.array(foot.placement.translation, dtype=float)
        nxt = children[jid][0] if jid in children else None
        _add_leg_geoms(body, model, jid, foot, nxt, robot_cfg)
    foot_radius = float(robot_cfg["foot_radius"])
    for name, frame in zip(robot.foot_names, foot_frames, strict=True):
        _add_foot(bodies[frame.parentJoint], name, frame, foot_radius)
    return _sim_model(robot, spec.compile(), foot_radius, incline)


def _add_floor(spec: Any, incline: float) -> None:
    """The terrain plane (inclined by ``incline`` degrees) and a light."""
    floor = spec.worldbody.add_geom()
    floor.name = FLOOR_NAME
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = np.array([0.0, 0.0, 0.05])
    floor.quat = incline_quat_wxyz(incline)
    floor.contype = 1
    floor.conaffinity = 0
    # Checker texture: only for rendering (it makes motion over the plane visible).
    texture = spec.add_texture()
    texture.name = "floor_checker"
    texture.type = mujoco.mjtTexture.mjTEXTURE_2D
    texture.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER
    texture.width = texture.height = 256
    texture.rgb1 = np.array([0.75, 0.7, 0.6])
    texture.rgb2 = np.array([0.6, 0.55, 0.45])
    material = spec.add_material()
    material.name = "floor_material"
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor_checker"
    material.texrepeat = np.array([4.0, 4.0])
    material.texuniform = True
    floor.material = "floor_material"
    light = spec.worldbody.add_light()
    light.pos = np.array([0.0, 0.0, 5.0])
    light.dir = np.array([0.3, 0.3, -1.0])
    light.diffuse = np.array([0.8, 0.8, 0.8])


def _add_base(spec: Any, model: pin.Model, base_box: Any) -> Any:
    """The free-flying base body with Pinocchio's inertia and its collision box."""
    base = spec.worldbody.add_body()
    base.name = BASE_BODY_NAME
    base.add_freejoint()
    _set_inertia(base, model.inertias[1])
    box = base.add_geom()
    box.name = "base_box"
    box.type = mujoco.mjtGeom.mjGEOM_BOX
    box.size = 0.5 * np.array(base_box, dtype=float)
    box.contype = 0
    box.conaffinity = 1
    box.rgba = np.array([0.2, 0.3, 0.8, 1.0])
    return base


def _add_joint_body(parent: Any, model: pin.Model, jid: int) -> Any:
    """The body of Pinocchio joint ``jid`` under ``parent``, with its hinge (limits,
    damping, friction loss, armature from the Pinocchio model)."""
    placement = model.jointPlacements[jid]
    body = parent.add_body()
    body.name = model.names[jid]
    body.pos = np.array(placement.translation, dtype=float)
    body.quat = _rotation_to_quat_wxyz(placement.rotation)
    _set_inertia(body, model.inertias[jid])
    joint = body.add_joint()
    joint.name = model.names[jid]
    joint.type = mujoco.mjtJoint.mjJNT_HINGE
    joint.axis = _joint_axis(model.joints[jid])
    iq, iv = model.joints[jid].idx_q, model.joints[jid].idx_v
    lower, upper = model.lowerPositionLimit[iq], model.upperPositionLimit[iq]
    if np.isfinite(lower) and np.isfinite(upper) and upper > lower and upper < 1e10:
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.range = np.array([lower, upper])
    else:
        joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    joint.damping = np.array([float(model.damping[iv]), 0.0, 0.0])  # linear term only
    joint.frictionloss = float(model.friction[iv])
    joint.armature = float(model.armature[iv])
    return body


def _add_leg_geoms(
    body: Any,
    model: pin.Model,
    jid: int,
    foot: np.ndarray | None,
    child: int | None,
    robot_cfg: dict[str, Any],
) -> None:
    """The leg capsule of joint ``jid``'s body, to its child joint or (the shank, with
    ``foot`` its foot frame's position) a fraction of the way to the foot, whose rest is
    visual only."""
    leg_radius = float(robot_cfg["leg_radius"])
    shank_fraction = float(robot_cfg["shank_collision_fraction"])
    if foot is not None:
        end = foot * shank_fraction
    elif child is not None:
        end = np.array(model.jointPlacements[child].translation, dtype=float)
    else:
        end = None
    if foot is not None and shank_fraction < 1.0:
        # Visual-only rest of the shank (no collision, no mass: inertia is explicit).
        visual = body.add_geom()
        visual.name = f"{model.names[jid]}_shank_visual"
        visual.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        visual.fromto = np.concatenate([foot * shank_fraction, foot])
        visual.size = np.array([0.6 * leg_radius, 0.0, 0.0])
        visual.contype = 0
        visual.conaffinity = 0
        visual.group = 1
        visual.rgba = np.array([0.5, 0.5, 0.5, 1.0])
    if end is not None and np.linalg.norm(end) > 1e-6:
        capsule = body.add_geom()
        capsule.name = f"{model.names[jid]}_leg"
        capsule.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        capsule.fromto = np.concatenate([np.zeros(3), end])
        capsule.size = np.array([leg_radius, 0.0, 0.0])
        capsule.contype = 0
        capsule.conaffinity = 0
        capsule.rgba = np.array([0.6, 0.6, 0.6, 1.0])


def _add_foot(body: Any, name: str, frame: Any, foot_radius: float) -> None:
    """The foot sphere (visual: contact is the emulator's soft model) and its site."""
    sphere = body.add_geom()
    sphere.name = name
    sphere.type = mujoco.mjtGeom.mjGEOM_SPHERE
    sphere.size = np.array([foot_radius, 0.0, 0.0])
    sphere.pos = np.array(frame.placement.translation, dtype=float)
    sphere.contype = 0
    sphere.conaffinity = 0
    sphere.rgba = np.array([0.1, 0.1, 0.1, 1.0])
    site = body.add_site()
    site.name = name
    site.pos = np.array(frame.placement.translation, dtype=float)


def _sim_model(
    robot: RobotModel, mj_model: mujoco.MjModel, foot_radius: float, incline: float
) -> SimModel:
    """The compiled model with its name maps to Pinocchio."""
    joint_names = robot.joint_names
    qpos_index = np.array([mj_model.joint(n).qposadr[0] for n in joint_names], dtype=int)
    dof_index = np.array([mj_model.joint(n).dofadr[0] for n in joint_names], dtype=int)
    leg_geoms = np.array(
        [g for g in range(mj_model.ngeom) if mj_model.geom(g).name.endswith("_leg")], dtype=int
    )
    return SimModel(
        robot=robot,
        mj_model=mj_model,
        joint_names=joint_names,
        qpos_index=qpos_index,
        dof_index=dof_index,
        base_body=mj_model.body(BASE_BODY_NAME).id,
        foot_bodies=np.array([mj_model.site(n).bodyid[0] for n in robot.foot_names], dtype=int),
        foot_sites=np.array([mj_model.site(n).id for n in robot.foot_names], dtype=int),
        foot_radius=foot_radius,
        base_geom=mj_model.geom("base_box").id,
        leg_geoms=leg_geoms,
        floor_geom=mj_model.geom(FLOOR_NAME).id,
        normal=incline_normal(incline),
    )


def pin_mass_matrix_and_bias(
    robot: RobotModel, q: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio's M(q) and nonlinear effects h(q, v) (for tests and diagnostics)."""
    data = robot.model.createData()
    mass_matrix = pin.crba(robot.model, data, q)
    mass_matrix = np.triu(mass_matrix) + np.triu(mass_matrix, 1).T
    bias = pin.nonLinearEffects(robot.model, data, q, v)
    return mass_matrix, np.array(bias)
