"""``sbip regress --service state``: the state estimator's per-tick function as the
regression tool drives it (the same :class:`sbip_state.node.StateTick`, without a node,
with the inputs the node takes: the plan due by ``latency.plan``, the terrain estimate due
by ``latency.terrain``)."""

from __future__ import annotations

from typing import Any

from sbip.regress import RegressTarget
from sbip_state.node import StateTick


def regress_target(cfg: dict[str, Any]) -> RegressTarget:
    """A fresh state estimator (as at the start of a run) for ``cfg``."""
    control = 1.0 / cfg["rates"]["control_hz"]
    return RegressTarget(
        service="state",
        period=control,
        inputs={
            "planner/plan": (1.0 / cfg["rates"]["mpc_hz"], cfg["latency"]["plan"]),
            "estimator/terrain": (control, cfg["latency"]["terrain"]),
        },
        outputs=("state/estimate",),
        tick=StateTick(None, cfg),
    )
