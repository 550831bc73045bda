"""The backend's command sanity rules (hardware contract, docs/hardware.md): which
decoded ``robot_command`` may reach the drives at all.

A command passes only if it answers a state the backend has already published (its
``input_stamp`` is not ahead of robot time), is younger than ``timeouts.command``, and has
gains and torques within the robot's configured range. Everything else is refused with a
reason; the refusal is counted on status under ``robot/command:<reason>``. With these
rules no command, however stamped, can keep itself fresh forever or outlive the watchdog.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

REASONS = ("ahead_of_robot_time", "stale", "gain_range", "torque_range")


@dataclass(frozen=True)
class CommandLimits:
    """What a command may ask of the drives.

    Attributes:
        timeout_ns: oldest acceptable command, robot time since the state it answers [ns].
        kp_max: largest joint stiffness gain [N m/rad].
        kd_max: largest joint damping gain [N m s/rad].
        tau_max: largest feed-forward torque [N m] (beyond the torque limit a command is
            clamped; beyond this it is refused as broken).
    """

    timeout_ns: int
    kp_max: float
    kd_max: float
    tau_max: float

    @classmethod
    def from_config(cls, cfg: dict[str, Any], timeout_ns: int) -> CommandLimits:
        sim = cfg["sim"]
        return cls(
            timeout_ns=timeout_ns,
            kp_max=float(sim["command_kp_max"]),
            kd_max=float(sim["command_kd_max"]),
            tau_max=float(sim["command_tau_factor"]) * float(cfg["robot"]["torque_limit"]),
        )


def refusal(
    msg: dict[str, Any], answers_ns: int, now_ns: int | None, limits: CommandLimits
) -> tuple[str, str] | None:
    """(reason, detail) why the decoded command ``msg`` must not be applied, or None.

    Args:
        msg: a decoded, schema-valid robot_command.
        answers_ns: the stamp of the state it answers (its input_stamp, else its stamp).
        now_ns: the stamp of the newest state published (None: none yet).
        limits: the robot's command limits.
    """
    if now_ns is None or answers_ns > now_ns:
        return "ahead_of_robot_time", (
            f"answers the state at {answers_ns} ns, the newest published is {now_ns} ns"
        )
    if now_ns - answers_ns > limits.timeout_ns:
        return "stale", f"{(now_ns - answers_ns) / 1e6:.0f} ms old on arrival"
    for key, top in (("kp", limits.kp_max), ("kd", limits.kd_max)):
        gains = msg.get(key)
        if gains is not None and float(np.max(gains)) > top:
            return "gain_range", f"{key} up to {float(np.max(gains)):g} (> {top:g})"
    tau = float(np.max(np.abs(msg["tau"])))
    if tau > limits.tau_max:
        return "torque_range", f"|tau| up to {tau:g} N m (> {limits.tau_max:g})"
    return None
