"""The operator velocity reference as a function of sim time (config ``[command]``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def command_profile(command_cfg: dict[str, Any], t: float) -> np.ndarray:
    """``[vx, vy, yaw_rate]`` (heading frame) at time ``t``.

    Zero before ``start_time``; from then on ``vx + ramp_step * n`` with ``n`` the number of
    whole ``ramp_period`` elapsed since ``start_time`` (Table IV's rising velocity), and the
    constant ``vy`` and ``yaw_rate``.
    """
    t0 = float(command_cfg["start_time"])
    if t < t0 - 1e-9:
        return np.zeros(3)
    n = math.floor((t - t0) / float(command_cfg["ramp_period"]) + 1e-9)
    vx = float(command_cfg["vx"]) + float(command_cfg["ramp_step"]) * n
    return np.array([vx, float(command_cfg["vy"]), float(command_cfg["yaw_rate"])])
