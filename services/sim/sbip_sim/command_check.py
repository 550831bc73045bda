"""Whether a drive command can be applied: shape, finite values, gains >= 0.

``validate_command`` is the emulator's last check before a command reaches the drives
(the node's ``command_guard`` refuses commands by stamp and range before that). Decoded
commands hold float64 arrays, which one compiled check clears
(``kernels.period_checks.command_finite``); anything else, and every rejection, goes
through the numpy checks, which also word the reason.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sbip_sim.kernels.native import load_error
from sbip_sim.kernels.period_checks import command_finite

# The drive fields of a command, in the compiled check's row order: the feed-forward
# torque, then the joint PD fields (optional).
DRIVE_FIELDS = ("tau", "q_des", "v_des", "kp", "kd")


def validate_command(command: Any, n_joints: int) -> str | None:
    """Return why ``command`` cannot be applied, or None if it can.

    A command needs a finite ``tau`` of ``n_joints`` values; the optional PD fields
    (q_des, v_des, kp, kd) must have the same shape and be finite, and gains >= 0.
    """
    if command is None:
        return "no command"
    if not isinstance(command, dict) or "tau" not in command:
        return "command has no tau"
    if _valid_float_arrays(command, n_joints):
        return None
    # The reference checks, which also word the reason.
    for key in DRIVE_FIELDS:
        value = command.get(key)
        if value is None:
            continue
        array = np.asarray(value, dtype=float)
        if array.shape != (n_joints,):
            return f"command {key} has shape {array.shape}, expected ({n_joints},)"
        if not np.all(np.isfinite(array)):
            return f"command {key} is not finite"
        if key in ("kp", "kd") and np.any(array < 0.0):
            return f"command {key} has negative gains"
    return None


_ABSENT: dict[int, np.ndarray] = {}


def _valid_float_arrays(command: dict[str, Any], n_joints: int) -> bool:
    """True if every field is a float64 array of n_joints finite values (gains >= 0): one
    compiled check. False also for anything else (lists, other dtypes), which
    the reference checks then accept or reject."""
    if load_error() is not None:
        return False
    # One buffer, one compiled signature (decoded arrays are read-only views).
    buffer = _ABSENT.get(n_joints)
    if buffer is None:
        buffer = _ABSENT[n_joints] = np.zeros((5, n_joints))
    for row, key in enumerate(DRIVE_FIELDS):
        value = command.get(key)
        if value is None:
            buffer[row] = 0.0
        elif type(value) is np.ndarray and value.dtype == np.float64 and value.ndim == 1:
            if value.shape[0] != n_joints:
                return False
            buffer[row] = value
        else:
            return False
    return bool(command_finite(buffer))
