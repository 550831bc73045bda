"""The ground in the Foxglove scene: the undeformed terrain surface (``/scene/terrain``),
the feet's contact forces and sinks (``/scene/contacts``, from ``sim/truth``) and the
estimated plane with its filtered contact points (``/scene/terrain_estimate``) (pure)."""

from __future__ import annotations

from typing import Any

import numpy as np
from foxglove import messages as fm

from sbip.foxglove.scene_values import (
    FOOT_COLOURS,
    FRAME_WORLD,
    incline_normal,
    rotation_between,
    timestamp,
    to_colour,
    to_point3,
    to_pose,
)
from sbip.model.plane import plane_height, plane_normal


def terrain_scene(
    incline_deg: float | None, size: float, alpha: float, stamp: int
) -> fm.SceneUpdate:
    """The undeformed surface: a thin semi-transparent slab (side ``size``, opacity
    ``alpha``) whose top face is the plane through the origin with the run's incline."""
    n = incline_normal(incline_deg if incline_deg is not None else 0.0)
    thickness = 0.002
    return fm.SceneUpdate(
        entities=[
            fm.SceneEntity(
                timestamp=timestamp(stamp),
                frame_id=FRAME_WORLD,
                id="terrain/surface",
                metadata=[fm.KeyValuePair(key="incline_deg", value=f"{incline_deg:g}")],
                cubes=[
                    fm.CubePrimitive(
                        pose=to_pose(-0.5 * thickness * n, rotation_between([0, 0, 1], n)),
                        size=fm.Vector3(x=size, y=size, z=thickness),
                        color=to_colour((0.55, 0.45, 0.35), alpha),
                    )
                ],
            )
        ]
    )


def contact_scene(
    truth: dict[str, Any], feet: list[str], foot_radius: float, force_scale: float
) -> fm.SceneUpdate:
    """Per foot: terrain force arrow at the contact point (``force_scale`` [m/N]) and the
    sink segment with its depth."""
    n = incline_normal(float(truth["terrain_incline_deg"]))
    centres = np.asarray(truth["foot_positions"], float)
    forces = np.asarray(truth["contact_forces"], float)
    sink = np.asarray(truth["penetration"], float)
    arrows, lines, texts = [], [], []
    for f, name in enumerate(feet):
        lowest = centres[f] - foot_radius * n
        force = forces[f]
        magnitude = float(np.linalg.norm(force))
        rgb = FOOT_COLOURS[f % len(FOOT_COLOURS)]
        if magnitude > 1e-6:
            length = magnitude * force_scale
            arrows.append(
                fm.ArrowPrimitive(
                    pose=to_pose(lowest, rotation_between([1, 0, 0], force)),
                    shaft_length=0.8 * length,
                    shaft_diameter=0.012,
                    head_length=0.2 * length,
                    head_diameter=0.03,
                    color=to_colour(rgb),
                )
            )
        if sink[f] > 0.0:
            surface = lowest + sink[f] * n
            lines.append(
                fm.LinePrimitive(
                    type=fm.LinePrimitiveLineType.LineList,
                    thickness=0.006,
                    points=[to_point3(surface), to_point3(lowest)],
                    color=to_colour((0.9, 0.1, 0.1)),
                )
            )
            texts.append(
                fm.TextPrimitive(
                    pose=to_pose(surface + 0.05 * n),
                    billboard=True,
                    font_size=14.0,
                    scale_invariant=True,
                    color=to_colour((1.0, 1.0, 1.0)),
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


def estimate_scene(est: dict[str, Any], size: float) -> fm.SceneUpdate:
    """The estimated plane as a semi-transparent patch (side ``size``) under the filtered
    contact points, and the points themselves."""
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
                        pose=to_pose(centre, rotation_between([0, 0, 1], n)),
                        size=fm.Vector3(x=size, y=size, z=0.001),
                        color=to_colour((0.2, 0.5, 1.0), 0.3),
                    )
                ],
                spheres=[
                    fm.SpherePrimitive(
                        pose=to_pose(p),
                        size=fm.Vector3(x=0.02, y=0.02, z=0.02),
                        color=to_colour((0.2, 0.5, 1.0)),
                    )
                    for p in points
                ],
            )
        ]
    )
