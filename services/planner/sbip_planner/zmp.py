"""The footstep MPC's inputs of one step: the current ZMP ``u_0`` (6) from the filtered
base acceleration or the stance feet, and the desired velocity of each footstep."""

from __future__ import annotations

import math

import numpy as np

from sbip_planner.lip import GRAVITY
from sbip_planner.params import PlannerParams


class AccelerationFilter:
    """The measured base acceleration (world) low-passed for the current ZMP (6).

    The IMU's specific force rotated to world plus gravity, or (``zmp0_source =
    "velocity_difference"``) the difference of the measured base velocity between ticks;
    filtered by a fading memory of ``acc_filter_beta`` per tick, from its first sample.

    Attributes:
        value: the filtered acceleration [3] (None before the first :meth:`update`).
    """

    def __init__(self, p: PlannerParams) -> None:
        self.source = p.zmp0_source
        self.beta = p.acc_filter_beta
        self.reset()

    def reset(self) -> None:
        """Forget the samples of a previous run."""
        self.value: np.ndarray | None = None
        self._vel_prev: tuple[float, np.ndarray] | None = None

    def update(self, t: float, rot: np.ndarray, base_vel: np.ndarray, imu_acc: np.ndarray) -> None:
        """Add the measurement at ``t`` [s]: base rotation, base velocity (world), IMU
        specific force (base frame)."""
        if self.source == "velocity_difference":
            if self._vel_prev is None or t <= self._vel_prev[0]:
                acc = np.zeros(3)
            else:
                acc = (base_vel - self._vel_prev[1]) / (t - self._vel_prev[0])
            self._vel_prev = (t, base_vel.copy())
        else:
            acc = rot @ np.asarray(imu_acc, dtype=float) + np.array([0.0, 0.0, -GRAVITY])
        if self.value is None:
            self.value = acc.copy()
        else:
            self.value = self.beta * self.value + (1.0 - self.beta) * acc


def current_zmp(
    p: PlannerParams,
    feet: np.ndarray,
    contact_now: np.ndarray,
    base_pos: np.ndarray,
    h_pend: float,
    acc: np.ndarray | None,
    time_varying: bool,
) -> np.ndarray:
    """The current ZMP [2]: the stance feet's centre, or (6) with the filtered
    acceleration ``acc`` (its denominator ``g + a_z`` with the time-varying model)."""
    if p.zmp0_source == "stance_feet":
        return mean_rows(feet[contact_now, :2])
    g_eff = GRAVITY + (acc[2] if time_varying else 0.0)
    return base_pos[:2] - h_pend * acc[:2] / max(g_eff, 0.1 * GRAVITY)


def desired_velocities(
    p: PlannerParams, cmd: np.ndarray, moving: bool, yaw_cmd: float, yaw_rate: float, t_rem: float
) -> np.ndarray:
    """Desired world velocity per footstep [horizon, 2]: the heading-frame command
    rotated by the yaw command at the end of that footstep (zero when not moving)."""
    v_des = np.zeros((p.horizon, 2))
    if moving:
        # rotate_heading, inlined
        c0, c1 = cmd[0], cmd[1]
        for i in range(1, p.horizon + 1):
            yaw = yaw_cmd + yaw_rate * (t_rem + i * p.swing_duration)
            c, s = math.cos(yaw), math.sin(yaw)
            v_des[i - 1] = (c * c0 - s * c1, s * c0 + c * c1)
    return v_des


def mean_rows(rows: np.ndarray) -> np.ndarray:
    """``rows.mean(axis=0)`` without its Python wrapper: the same sum, divided by the count."""
    return np.add.reduce(rows, axis=0) / rows.shape[0]
