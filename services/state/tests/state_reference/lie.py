"""SO(3) and SE_K(3) helpers of the invariant EKF (pure numpy, small fixed sizes).

``skew(w) @ x == np.cross(w, x)``. ``so3_exp`` is Rodrigues' formula, ``so3_left_jacobian``
the left Jacobian J_l(theta) that maps the translational part of a twist of SE_K(3) to
the translation of its exponential: exp([theta, t_1..t_K]) = (Exp(theta), J_l t_1, ...).
"""

from __future__ import annotations

import numpy as np

_SMALL = 1e-9  # [rad] below this angle the series' first terms are exact in float64


def skew(w: np.ndarray) -> np.ndarray:
    """The 3 x 3 matrix of ``w x .``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (np.cross costs tens of microseconds on 3-vectors)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def so3_exp(theta: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``theta`` [rad]."""
    angle = float(np.sqrt(theta @ theta))
    k = skew(theta)
    if angle < _SMALL:
        return np.eye(3) + k + 0.5 * k @ k
    return np.eye(3) + (np.sin(angle) / angle) * k + ((1.0 - np.cos(angle)) / angle**2) * k @ k


def so3_log(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] of a rotation matrix (angle in [0, pi])."""
    cos_angle = min(1.0, max(-1.0, 0.5 * (np.trace(rotation) - 1.0)))
    angle = float(np.arccos(cos_angle))
    w = np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    if angle < 1e-6:
        return 0.5 * w
    if angle > np.pi - 1e-6:  # near pi: the axis from the symmetric part
        b = 0.5 * (rotation + np.eye(3))
        axis = b[int(np.argmax(np.diag(b)))]
        axis = axis / np.linalg.norm(axis)
        return angle * axis
    return angle / (2.0 * np.sin(angle)) * w


def so3_left_jacobian(theta: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3) at ``theta``."""
    angle = float(np.sqrt(theta @ theta))
    k = skew(theta)
    if angle < _SMALL:
        return np.eye(3) + 0.5 * k
    return (
        np.eye(3)
        + ((1.0 - np.cos(angle)) / angle**2) * k
        + ((angle - np.sin(angle)) / angle**3) * k @ k
    )


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion x y z w (normalised here)."""
    x, y, z, w = np.asarray(q_xyzw, dtype=float) / np.linalg.norm(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(rotation: np.ndarray) -> np.ndarray:
    """Quaternion x y z w (w >= 0) of a rotation matrix."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array(
            [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array(
            [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array(
            [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        )
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array(
            [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
        )
    q /= np.linalg.norm(q)
    return -q if q[3] < 0.0 else q


def yaw_of(rotation: np.ndarray) -> float:
    """Heading [rad] of a rotation: the angle of its x axis in the world xy plane."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))
