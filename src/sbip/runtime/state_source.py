"""Where the controllers take the base pose and twist from (``state.source``).

``mocap``: ``robot/state`` as it comes (``q[0:7]``, ``v[0:6]`` from motion capture).
``estimate``: the ``state/estimate`` of the state service answering the same robot state
(lockstep: the one stamped at the tick, ``latency.state`` = 0), written over those fields
before the controller's tick sees the state, so that no controller reads motion capture.
"""

from __future__ import annotations

from typing import Any

import numpy as np

ESTIMATE_KEY = "state/estimate"
SOURCES = ("mocap", "estimate")


def _rotation(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = q_xyzw / np.linalg.norm(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def with_estimate(state: dict[str, Any], estimate: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``state`` whose base pose and twist (Pinocchio order: ``q[0:3]`` world
    position, ``q[3:7]`` quaternion x y z w, ``v[0:6]`` base-frame twist) are those of
    ``estimate`` (world-frame velocities, as ``sim/truth``)."""
    rotation = _rotation(estimate["base_quaternion"])
    q = np.array(state["q"], dtype=float)
    v = np.array(state["v"], dtype=float)
    q[0:3] = estimate["base_position"]
    q[3:7] = estimate["base_quaternion"]
    v[0:3] = rotation.T @ estimate["base_velocity"]
    v[3:6] = rotation.T @ estimate["base_angular_velocity"]
    return {**state, "q": q, "v": v}
