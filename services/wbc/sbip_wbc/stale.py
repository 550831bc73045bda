"""The WBC's rule for stale inputs (issue 13): its mode from the ages of its plan and
terrain estimate (robot time: the state's stamp minus the input's header stamp).

A plan older than ``wbc.plan_max_age`` or a terrain estimate older than
``wbc.terrain_max_age`` makes the WBC hold the stance; an input older than
``wbc.damp_after`` makes it send joint damping. The rule is the same in lockstep and
realtime.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# Input modes of the WBC (the node's status state; "running" is the normal one).
RUNNING, STALE_PLAN, STALE_TERRAIN, DAMPING = "running", "stale_plan", "stale_terrain", "damping"


@dataclass(frozen=True)
class StaleLimits:
    """Ages [s] past which an input is stale (``wbc.plan_max_age``, ``terrain_max_age``)
    and past which the WBC damps the joints (``wbc.damp_after``)."""

    plan_max_age: float
    terrain_max_age: float
    damp_after: float

    def __post_init__(self) -> None:
        if not (0.0 < self.plan_max_age <= self.damp_after):
            raise ValueError("need 0 < wbc.plan_max_age <= wbc.damp_after")
        if not (0.0 < self.terrain_max_age <= self.damp_after):
            raise ValueError("need 0 < wbc.terrain_max_age <= wbc.damp_after")

    @classmethod
    def from_config(cls, wcfg: dict[str, Any]) -> StaleLimits:
        """The limits of the ``wbc`` config section (config/stack.toml)."""
        return cls(
            float(wcfg["plan_max_age"]), float(wcfg["terrain_max_age"]), float(wcfg["damp_after"])
        )


def input_mode(plan_age: float | None, terrain_age: float | None, limits: StaleLimits) -> str:
    """The WBC's mode for the ages [s] of its plan and terrain estimate (None: none
    received yet, the start-up stand; not stale). A negative age (the state older than
    the input: a late state on a loaded host) is fresh, unless the input is stamped more
    than ``damp_after`` ahead: a wrong clock, which never gets old, so damping. Damping
    wins over the holds, a stale plan over a stale terrain."""

    ahead = -limits.damp_after
    if _over(plan_age, ahead, limits.damp_after) or _over(terrain_age, ahead, limits.damp_after):
        return DAMPING
    if _over(plan_age, ahead, limits.plan_max_age):
        return STALE_PLAN
    if _over(terrain_age, ahead, limits.terrain_max_age):
        return STALE_TERRAIN
    return RUNNING


def _over(age: float | None, ahead: float, limit: float) -> bool:
    return age is not None and not (ahead <= age <= limit)  # NaN: stale


def input_age(t_ns: int, msg: dict | None) -> float | None:
    """Robot-time age [s] of a decoded input at the state stamp ``t_ns`` (None: no input or
    no header, e.g. a plan built in process)."""
    header = None if msg is None else msg.get("header")
    return None if header is None else (t_ns - header["stamp"]) / 1e9
