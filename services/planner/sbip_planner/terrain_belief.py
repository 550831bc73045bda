"""The ground a planner step plans on and the heights it plans with (pure functions).

SP plans on the estimator's contact plane and chooses its heights from ``delta_avg``;
RP on undeformed ground with the nominal heights (the rules: :mod:`sbip_planner.planner`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sbip.model.plane import ground_under_spheres, plane_height
from sbip_planner.params import PlannerParams
from sbip_planner.trajectory import base_height, step_height


@dataclass(slots=True)
class TerrainBelief:
    """The ground a planner step plans on, and the heights it plans with.

    Attributes:
        ground: contact plane [a, b, c] (z = a x + b y + c, world).
        centres: the plane of the foot-sphere centres standing on it.
        normal: its unit normal [3].
        h_com: CoM height above it (18)-(19) [m].
        h_step: swing apex above it (21) [m].
        h_pend: the pendulum's height [m] (h_com, or measured).
    """

    ground: np.ndarray
    centres: np.ndarray
    normal: np.ndarray
    h_com: float
    h_step: float
    h_pend: float


def rigid_plane(p: PlannerParams, feet: np.ndarray) -> np.ndarray:
    """RP's undeformed ground, latched at the first tick from the feet there [n_feet, 3]:
    the plane under them (``rigid_ground = "initial_plane"``; ``"stand_plane"`` starts from
    it and follows the feet until the first step) or ``z = 0``."""
    if p.rigid_ground in ("initial_plane", "stand_plane"):
        return ground_under_spheres(feet, p.foot_radius)
    return np.zeros(3)


def terrain_belief(
    p: PlannerParams,
    terrain: dict[str, Any] | None,
    base_pos: np.ndarray,
    stance_feet: np.ndarray,
    initial_ground: np.ndarray,
) -> TerrainBelief:
    """The ground this planner believes in and the heights it plans with: CoM (18)-(19)
    and step height (21) for SP, nominal for RP.

    Args:
        p: the planner's settings (``p.kind`` says SP or RP).
        terrain: the terrain estimate's fields, or None (SP then plans as RP).
        base_pos: measured base position (world) [3].
        stance_feet: each foot's last stance position [n_feet, 3] (``"stance_feet"``).
        initial_ground: the plane of :func:`rigid_plane` at the first tick.
    """
    delta = 0.0
    soft = p.kind == "soft"
    if soft and terrain is not None:
        ground = np.ascontiguousarray(terrain["plane"], dtype=float)
        delta = max(float(terrain["delta_avg"]), 0.0)
    elif p.rigid_ground == "stance_feet":
        ground = ground_under_spheres(stance_feet, p.foot_radius)
    else:
        ground = initial_ground
    if soft:
        h_com = base_height(
            p.base_height, p.base_height_max, delta, p.base_thickness, p.clearance_min
        )
        h_step = step_height(p.step_height, delta, p.step_height_gain, p.step_height_max_increase)
    else:
        h_com, h_step = p.base_height, p.step_height
    if p.pendulum_height == "measured":
        h_pend = max(
            float(base_pos[2] - plane_height(ground, base_pos[0], base_pos[1])), 0.25 * h_com
        )
    else:
        h_pend = h_com
    return TerrainBelief(
        ground, centre_plane(ground, p.foot_radius), plane_normal(ground), h_com, h_step, h_pend
    )


def centre_plane(ground: np.ndarray, foot_radius: float) -> np.ndarray:
    """Plane of the foot-sphere centres standing on ``ground``."""
    out = np.array(ground, dtype=float)
    out[2] += foot_radius * math.sqrt(1.0 + ground[0] ** 2 + ground[1] ** 2)
    return out


def plane_normal(plane: np.ndarray) -> np.ndarray:
    """``sbip.model.plane.plane_normal`` without ``np.linalg.norm``'s checks (the same dot and
    square root, so the same value)."""
    n = np.array([-plane[0], -plane[1], 1.0])
    return n / math.sqrt(n.dot(n))
