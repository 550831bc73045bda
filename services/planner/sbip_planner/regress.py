"""``sbip regress --service planner``: the planner's per-tick core as the regression tool
drives it.

The same :class:`sbip_planner.node.PlannerTick` as the node (its rejections logged, no
node to count them) and the same inputs as the node, from its manifest: the terrain estimate due by ``latency.terrain`` for the soft
planner, none for the rigid one; the ``[command]`` profile of the recorded config, or recorded
``operator/cmd_vel`` messages fed as they arrived.
"""

from __future__ import annotations

from typing import Any

from sbip.regress.offline import RegressTarget
from sbip.runtime.tick_result import log_rejections
from sbip_planner.node import PlannerTick


def regress_target(cfg: dict[str, Any]) -> RegressTarget:
    """A fresh planner (state as at the start of a run) for ``cfg``."""
    planner = PlannerTick(cfg)
    return RegressTarget.from_manifest(
        "planner",
        cfg,
        lambda t_ns, state, inputs: log_rejections("planner", planner.tick(t_ns, state, inputs)),
        feed=lambda key, payload: log_rejections("planner", planner.cmd_vel(key, payload)),
        async_inputs=("operator/cmd_vel",),
    )
