"""The robot in the Foxglove scene: its links' meshes (``/scene/robot``, static, locked
to the link frames) and the transforms of those frames (``/tf``) (pure)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove import messages as fm

from sbip.foxglove.scene_values import (
    FRAME_BASE,
    FRAME_WORLD,
    matrix_to_quaternion,
    stl_bytes,
    timestamp,
    to_colour,
    to_pose,
    to_quaternion,
    to_vector3,
)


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


def frame_transforms(q: np.ndarray, stamp: int, link_poses: dict[str, Any]) -> fm.FrameTransforms:
    """``world`` -> ``robot_base`` (the free-flyer base of configuration ``q``) and
    ``world`` -> every link, placed at ``link_poses`` (name -> ``pinocchio.SE3``)."""
    ts = timestamp(stamp)
    q = np.asarray(q, float)
    base = fm.FrameTransform(
        timestamp=ts,
        parent_frame_id=FRAME_WORLD,
        child_frame_id=FRAME_BASE,
        translation=to_vector3(q[:3]),
        rotation=to_quaternion(q[3:7] / np.linalg.norm(q[3:7])),
    )
    return fm.FrameTransforms(
        transforms=[base]
        + [
            fm.FrameTransform(
                timestamp=ts,
                parent_frame_id=FRAME_WORLD,
                child_frame_id=name,
                translation=to_vector3(pose.translation),
                rotation=to_quaternion(matrix_to_quaternion(pose.rotation)),
            )
            for name, pose in link_poses.items()
        ]
    )


def robot_scene(visuals: list[LinkVisual], stamp: int) -> fm.SceneUpdate:
    """One entity per link holding its meshes, locked to the link's frame."""
    by_link: dict[str, list[fm.ModelPrimitive]] = {}
    for vis in visuals:
        by_link.setdefault(vis.link, []).append(
            fm.ModelPrimitive(
                pose=to_pose(vis.pose[:3, 3], matrix_to_quaternion(vis.pose[:3, :3])),
                scale=fm.Vector3(x=1.0, y=1.0, z=1.0),
                color=to_colour(vis.colour[:3], vis.colour[3]),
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
