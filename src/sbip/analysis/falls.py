"""Falls from what a robot records (``robot/state`` alone), pure numpy.

A recording from hardware has no ``sim/truth`` (no contact flags of the base and legs),
so ``sbip kpi`` decides from the measured pose and joint angles instead. A sample counts
as fallen when any of these holds (limits in ``[falls]`` of the config, see
``config/stack.toml`` and ``config/robots/*.toml``):

- **tilt**: the base's roll or pitch (ZYX, world) beyond ``roll_max_deg`` /
  ``pitch_max_deg``: past the angle where a rigid-legged robot's centre of mass leaves
  its stance (tip-over);
- **low**: the base origin closer to the estimated ground than ``base_height_min``: the
  ground is the plane through the feet of the first state (the robot starts standing on
  it, as the planner's ``initial_plane`` and the WBC's undeformed ground), lowered by the
  foot radius;
- **legs**: the base closer to its two lowest feet (a trot's stance pair) than
  ``leg_height_min``, along the ground normal: the legs folded under it (a collapse),
  whatever the terrain's sink.

The thresholds in metres come from the robot model (standing height) and the terrain's
expected sink; see ``fall_limits``. Arrays in, flags out: kinematics (foot positions from
joint angles) is the caller's job.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

GRAVITY = 9.81  # [m/s^2]
# Feet carrying the weight in a trot: the expected sink of the base is m g / (2 kp).
TROT_STANCE_FEET = 2


@dataclass(frozen=True)
class FallLimits:
    """Limits of a standing or walking robot, beyond which a sample counts as fallen."""

    roll_max: float  # [rad]
    pitch_max: float  # [rad]
    base_height_min: float  # [m] base origin above the estimated ground
    leg_height_min: float  # [m] base origin above its two lowest feet' contact points


@dataclass(frozen=True)
class GroundPlane:
    """The plane ``normal . p = offset`` (unit normal pointing up)."""

    normal: np.ndarray  # [3]
    offset: float  # [m]

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed distance [...] of points [..., 3] above the plane [m]."""
        return np.asarray(points, dtype=float) @ self.normal - self.offset


def fall_limits(
    falls_cfg: dict[str, Any],
    standing_height: float,
    mass: float,
    terrain_kp: float,
    gravity: float = GRAVITY,
) -> FallLimits:
    """Limits in metres and radians from the ``[falls]`` config section.

    Args:
        falls_cfg: ``roll_max_deg``, ``pitch_max_deg``, ``height_fraction``,
            ``leg_fraction``.
        standing_height: [m] base origin above the ground in the standing pose (model).
        mass: robot mass [kg].
        terrain_kp: the terrain's stiffness [N/m] (config): the base walks
            ``m g / (2 kp)`` lower than it stands on rigid ground.
        gravity: [m/s^2].
    """
    sink = mass * gravity / (TROT_STANCE_FEET * terrain_kp) if terrain_kp > 0 else 0.0
    return FallLimits(
        roll_max=math.radians(float(falls_cfg["roll_max_deg"])),
        pitch_max=math.radians(float(falls_cfg["pitch_max_deg"])),
        base_height_min=float(falls_cfg["height_fraction"]) * max(standing_height - sink, 0.0),
        leg_height_min=float(falls_cfg["leg_fraction"]) * standing_height,
    )


def ground_from_feet(foot_positions: np.ndarray, foot_radius: float) -> GroundPlane:
    """The plane ``z = a x + b y + c`` through (least squares) the foot centres [F, 3],
    lowered by ``foot_radius`` along its normal: the surface the feet stand on."""
    p = np.asarray(foot_positions, dtype=float)
    if p.shape[0] < 3:
        raise ValueError(f"a ground plane needs 3 feet or more, got {p.shape[0]}")
    (a, b, c), *_ = np.linalg.lstsq(np.column_stack([p[:, :2], np.ones(len(p))]), p[:, 2])
    normal = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1.0)
    # z = a x + b y + c  <=>  normal . p = c / |(-a, -b, 1)|
    return GroundPlane(normal, float(c * normal[2]) - foot_radius)


def roll_pitch(quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch [rad] (ZYX: R = Rz(yaw) Ry(pitch) Rx(roll)) of quaternions [N, 4]."""
    q = np.asarray(quat_xyzw, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    return roll, pitch


def fallen_from_state(
    base_position: np.ndarray,
    base_quaternion: np.ndarray,
    foot_positions: np.ndarray,
    ground: GroundPlane,
    limits: FallLimits,
    foot_radius: float,
) -> dict[str, np.ndarray]:
    """Per-sample fall flags from the measured state.

    Args:
        base_position: [N, 3] base origin, world [m].
        base_quaternion: [N, 4] base orientation x y z w (world).
        foot_positions: [N, F, 3] foot centres, world [m] (forward kinematics of q).
        ground: the estimated ground (``ground_from_feet`` of the first state).
        limits: ``fall_limits``.
        foot_radius: [m].

    Returns:
        ``tilt``, ``low``, ``legs`` [N] bool (the three criteria of the module
        docstring) and ``fallen`` [N], their union.
    """
    base = np.asarray(base_position, dtype=float)
    roll, pitch = roll_pitch(base_quaternion)
    tilt = (np.abs(roll) > limits.roll_max) | (np.abs(pitch) > limits.pitch_max)
    base_height = ground.height(base)
    low = base_height < limits.base_height_min
    feet = np.sort(ground.height(foot_positions), axis=1)  # [N, F], lowest first
    leg_height = base_height - (feet[:, :TROT_STANCE_FEET].mean(axis=1) - foot_radius)
    legs = leg_height < limits.leg_height_min
    return {"tilt": tilt, "low": low, "legs": legs, "fallen": tilt | low | legs}
