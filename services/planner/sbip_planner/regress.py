"""``sbip regress --service planner``: the planner's per-tick core as the regression tool
drives it.

The same :class:`sbip_planner.node.PlannerTick` (without a node) and the same inputs as
the node, from its manifest: the terrain estimate due by ``latency.terrain`` for the soft
planner, none for the rigid one; the ``[command]`` profile of the recorded config, or recorded
``operator/cmd_vel`` messages fed as they arrived.
"""

from __future__ import annotations

from typing import Any

from sbip.regress.offline import RegressTarget
from sbip_planner.node import PlannerTick


def regress_target(cfg: dict[str, Any]) -> RegressTarget:
    """A fresh planner (state as at the start of a run) for ``cfg``."""
    planner = PlannerTick(None, cfg)
    return RegressTarget.from_manifest(
        "planner",
        cfg,
        planner,
        feed=lambda key, payload: planner.on_cmd_vel(key, payload, 0),
        async_inputs=("operator/cmd_vel",),
    )
