"""``sbip regress --service estimator``: the estimator's per-tick core as the regression
tool drives it.

The same :class:`sbip_estimator.node.EstimatorTick` as the node (its rejections logged, no
node to count them) and the same input as the node, from its manifest: the plan due by
``latency.plan`` (its contact schedule).
"""

from __future__ import annotations

from typing import Any

from sbip.regress.offline import RegressTarget
from sbip.runtime.tick_result import log_rejections
from sbip_estimator.node import EstimatorTick


def regress_target(cfg: dict[str, Any]) -> RegressTarget:
    """A fresh estimator (state as at the start of a run) for ``cfg``."""
    tick = EstimatorTick(cfg)
    return RegressTarget.from_manifest(
        "estimator",
        cfg,
        lambda t_ns, state, inputs: log_rejections("estimator", tick.tick(t_ns, state, inputs)),
    )
