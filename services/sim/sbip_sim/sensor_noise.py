"""Seeded sensor noise on the emulator's hardware outputs (``sim.noise``, ``sim.*_noise``).

Gaussian noise, one standard deviation per channel: joint encoders, base pose and
velocity (motion capture), gyro and accelerometer. Off by default; the draws come from
one generator seeded by ``sim.seed``, in a fixed order, so a seeded run repeats.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

CHANNELS = (
    "joint_position_noise",
    "joint_velocity_noise",
    "base_position_noise",
    "base_velocity_noise",
    "base_orientation_noise",
    "imu_angular_velocity_noise",
    "imu_linear_acceleration_noise",
)


class SensorNoise:
    """The noise of one emulator's outputs.

    Args:
        sim: the ``sim`` section of the resolved configuration.
        n_joints: number of actuated joints.
    """

    def __init__(self, sim: dict[str, Any], n_joints: int) -> None:
        self.enabled = bool(sim["noise"])
        self.std = {key: float(sim[key]) for key in CHANNELS}
        self.rng = np.random.default_rng(int(sim["seed"]))
        self.n_joints = n_joints

    def apply(
        self, q: np.ndarray, v: np.ndarray, gyro: np.ndarray, specific_force: np.ndarray
    ) -> None:
        """Add the noise in place (Pinocchio q, v; base gyro, specific force)."""
        std, rng, n = self.std, self.rng, self.n_joints
        q[7:] += rng.normal(0.0, std["joint_position_noise"], n)
        v[6:] += rng.normal(0.0, std["joint_velocity_noise"], n)
        q[0:3] += rng.normal(0.0, std["base_position_noise"], 3)
        v[0:3] += rng.normal(0.0, std["base_velocity_noise"], 3)
        q[3:7] = _perturb_quat_xyzw(q[3:7], rng.normal(0.0, std["base_orientation_noise"], 3))
        gyro += rng.normal(0.0, std["imu_angular_velocity_noise"], 3)
        specific_force += rng.normal(0.0, std["imu_linear_acceleration_noise"], 3)
        v[3:6] = gyro


def _perturb_quat_xyzw(quat: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Rotate the quaternion (x y z w) by the small rotation vector ``rotvec`` (body)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-15:
        return quat
    axis = rotvec / angle
    s = math.sin(0.5 * angle)
    dq = np.array([axis[0] * s, axis[1] * s, axis[2] * s, math.cos(0.5 * angle)])
    x1, y1, z1, w1 = quat
    x2, y2, z2, w2 = dq
    out = np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )
    return out / np.linalg.norm(out)
