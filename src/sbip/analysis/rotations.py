"""Quaternion helpers of the analysis side, on SciPy's ``Rotation`` (x y z w order, as
Pinocchio and the messages use).

The controllers' and the emulator's own per-tick rotations are not here: the planner's
``quaternion_from_matrix`` (every horizon knot of every MPC step), the estimator's inlined
rotation and the emulator's terrain and noise quaternions stay hand-written on purpose,
because SciPy's arithmetic differs from theirs in the last bits (the golden recordings must
reproduce bit for bit) and a ``Rotation`` costs microseconds per call on the hot path.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def yaw_from_quaternion(quat_xyzw: np.ndarray) -> np.ndarray:
    """Yaw [rad] (ZYX: the rotation about world z) of quaternions [..., 4] x y z w."""
    q = np.asarray(quat_xyzw, dtype=float)
    yaw = Rotation.from_quat(q.reshape(-1, 4)).as_euler("ZYX")[:, 0]
    return yaw.reshape(q.shape[:-1])


def rotate_by_quaternion(quat_xyzw: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectors ``v`` [N, 3] rotated by unit quaternions [N, 4] (x y z w)."""
    return Rotation.from_quat(np.asarray(quat_xyzw, dtype=float)).apply(v)


def quaternion_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] of a quaternion (x y z w; normalised first)."""
    return Rotation.from_quat(np.asarray(quat_xyzw, dtype=float)).as_matrix()
