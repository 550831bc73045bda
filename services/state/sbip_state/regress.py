"""``sbip regress --service state``: the state estimator's per-tick function as the
regression tool drives it (the same :class:`sbip_state.node.StateTick`, without a node,
with the inputs the node takes: its manifest)."""

from __future__ import annotations

from typing import Any

from sbip.manifest import service_manifest
from sbip.regress import RegressTarget
from sbip_state.node import StateTick


def regress_target(cfg: dict[str, Any]) -> RegressTarget:
    """A fresh state estimator (as at the start of a run) for ``cfg``."""
    manifest = service_manifest("state")
    return RegressTarget(
        service="state",
        period=manifest.period(cfg),
        inputs=manifest.lockstep_inputs(cfg),
        outputs=manifest.output_keys,
        tick=StateTick(None, cfg),
    )
