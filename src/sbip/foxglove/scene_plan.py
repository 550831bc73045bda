"""The plan in the Foxglove scene (``/scene/plan``, from ``planner/plan``): the planned
base path, foot paths, footholds and ZMPs, on the estimated plane (pure)."""

from __future__ import annotations

from typing import Any

import numpy as np
from foxglove import messages as fm

from sbip.foxglove.scene_values import (
    FOOT_COLOURS,
    FRAME_WORLD,
    rotation_between,
    timestamp,
    to_colour,
    to_point3,
    to_pose,
)
from sbip.model.plane import plane_height, plane_normal


def plan_scene(
    plan: dict[str, Any], plane: np.ndarray | None, foot_radius: float
) -> fm.SceneUpdate:
    """Planned base path, foot paths, footholds and ZMPs (on the estimated ``plane``;
    None: the plane z = 0 until the first estimate)."""
    base = np.asarray(plan["base_position"], float)
    feet = np.asarray(plan["foot_positions"], float)
    footholds = np.asarray(plan["footholds"], float)
    zmp = np.asarray(plan["zmp"], float)
    plane = plane if plane is not None else np.zeros(3)
    zmp3 = np.c_[zmp, plane_height(plane, zmp[:, 0], zmp[:, 1])]
    lines = [
        fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip,
            thickness=0.01,
            points=[to_point3(p) for p in base],
            color=to_colour((1.0, 1.0, 0.2)),
        ),
        fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip,
            thickness=0.006,
            points=[to_point3(p) for p in zmp3],
            color=to_colour((0.9, 0.2, 0.9)),
        ),
    ]
    for f in range(feet.shape[1]):
        lines.append(
            fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineStrip,
                thickness=0.004,
                points=[to_point3(p) for p in feet[:, f]],
                color=to_colour(FOOT_COLOURS[f % len(FOOT_COLOURS)], 0.8),
            )
        )
    up = plane_normal(plane)
    q_up = rotation_between([0, 0, 1], up)
    d = 2.0 * foot_radius
    cylinders = [
        fm.CylinderPrimitive(
            pose=to_pose(p, q_up),
            size=fm.Vector3(x=d, y=d, z=0.004),
            bottom_scale=1.0,
            top_scale=1.0,
            color=to_colour(FOOT_COLOURS[f % len(FOOT_COLOURS)], 0.9),
        )
        for f, p in enumerate(footholds)
    ]
    spheres = [
        fm.SpherePrimitive(
            pose=to_pose(p),
            size=fm.Vector3(x=0.03, y=0.03, z=0.03),
            color=to_colour((0.9, 0.2, 0.9)),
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
