"""What one tick of the whole-body controller takes and returns: the desired motion
(:class:`Reference`) and the result (:class:`WbcOutput`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sbip_wbc.hqp_types import LevelSolution


@dataclass
class Reference:
    """Desired motion at this tick, world frame.

    Attributes:
        base_position: [3] m.
        base_velocity: [3] m/s.
        base_acceleration: [3] m/s^2.
        base_orientation: [4] quaternion x y z w.
        base_angular_velocity: [3] rad/s (world).
        base_angular_acceleration: [3] rad/s^2 (world).
        foot_positions: [4, 3] m, foot frames in the config's foot order (only swing feet
            are tracked).
        foot_velocities: [4, 3] m/s.
        foot_accelerations: [4, 3] m/s^2.
    """

    base_position: np.ndarray
    base_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    base_acceleration: np.ndarray = field(default_factory=lambda: np.zeros(3))
    base_orientation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 0, 1]))
    base_angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    base_angular_acceleration: np.ndarray = field(default_factory=lambda: np.zeros(3))
    foot_positions: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    foot_velocities: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    foot_accelerations: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))


@dataclass
class WbcOutput:
    """Result of one tick.

    Attributes:
        tau: [12] joint torques (39) [N m], Pinocchio joint order; on failure the last
            safe torques (never NaN).
        v_dot: [nv] generalised accelerations (zeros on failure).
        f_c: [4, 3] contact forces in the world frame [N] (zero rows for swing feet).
        delta_d: [4] desired penetrations [m] (zeros for swing feet and for RC).
        found: the hierarchical QP solved every level.
        level_residuals: [5, 2] per level [||A x - b||, ||inequality violation||].
        levels: the HQP's per-level diagnostics.
        solve_time: HQP wall time [s].
        torque_saturated: tau had to be clipped to the limits (only if level 2 was
            infeasible).
    """

    tau: np.ndarray
    v_dot: np.ndarray
    f_c: np.ndarray
    delta_d: np.ndarray
    found: bool
    level_residuals: np.ndarray
    levels: list[LevelSolution]
    solve_time: float
    torque_saturated: bool = False
