"""``sbip regress --service state``: the state estimator's per-tick function as the
regression tool drives it (the same :class:`sbip_state.node.StateTick` as the node, its
rejections logged, no node to count them; with the inputs the node takes: its manifest)."""

from __future__ import annotations

from typing import Any

from sbip.regress.offline import RegressTarget
from sbip.runtime.tick_result import log_rejections
from sbip_state.node import StateTick


def regress_target(cfg: dict[str, Any]) -> RegressTarget:
    """A fresh state estimator (as at the start of a run) for ``cfg``."""
    tick = StateTick(cfg)
    return RegressTarget.from_manifest(
        "state",
        cfg,
        lambda t_ns, state, inputs: log_rejections("state", tick.tick(t_ns, state, inputs)),
    )
