"""``sbip regress --service wbc``: the WBC's per-tick core as the regression tool drives it.

The same :class:`sbip_wbc.node.WbcTicker` and the same inputs (period, latency: its
manifest) as the node, so a recording's ``robot/command`` can be reproduced in process from its
``robot/state``, ``planner/plan`` and ``estimator/terrain``.
"""

from __future__ import annotations

from typing import Any

from sbip.regress.offline import RegressTarget
from sbip_wbc.node import WbcTicker


def regress_target(cfg: dict[str, Any]) -> RegressTarget:
    """A fresh WBC (state as at the start of a run) for ``cfg``."""
    ticker = WbcTicker(cfg)

    def tick(t_ns: int, state: dict, inputs: dict[str, dict | None]) -> dict:
        fields = ticker.tick(t_ns, state, inputs["planner/plan"], inputs["estimator/terrain"])
        return {"robot/command": fields}

    return RegressTarget.from_manifest("wbc", cfg, tick)
