"""WBC node: ``robot/state``, ``planner/plan``, ``estimator/terrain`` in; ``robot/command`` out.

Ticks at ``rates.control_hz`` on the state stamps (lockstep) or a wall timer (realtime).
The plan is interpolated at the tick time; the terrain normal and stiffness come from the
estimator's latest due estimate (its online kp, kd when ``wbc.terrain_source`` is
``"estimate"``, else the configured terrain values). Before the first plan the robot holds
its standing posture on four feet. A solver failure keeps the last safe command.

Run: ``sbip service wbc --robot anymal_c --wbc soft`` (``--help`` for flags).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from sbip.args import config_from_args, endpoint_list, service_args
from sbip.node import ServiceNode, setup_logging
from sbip_wbc.controller import WholeBodyController
from sbip_wbc.reference import contact_flags_at, force_scale, reference_at

log = logging.getLogger("sbip")


class WbcTicker:
    """The pure per-tick logic of the node (no I/O): inputs in, command fields out."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        self.cfg = cfg
        self.wbc = WholeBodyController(cfg, cfg["wbc"]["kind"])
        self.dt = 1.0 / cfg["rates"]["control_hz"]
        self.fade = float(cfg["wbc"].get("force_fade_time", 0.0))
        self.swing = float(cfg["gait"]["swing_duration"])
        self.source = cfg["wbc"].get("terrain_source", "estimate")
        self.failures = 0
        self._stand_ref = None

    def tick(self, t_ns: int, state: dict, plan: dict | None, terrain: dict | None) -> dict:
        t = t_ns / 1e9
        q, v = state["q"], state["v"]
        if plan is None:
            if self._stand_ref is None:
                self._stand_ref = self.wbc.standing_reference(q)
            ref, contact, scale = self._stand_ref, np.ones(4, bool), None
        else:
            ref = reference_at(plan, t)
            contact = contact_flags_at(plan, t)
            scale = force_scale(plan, t, contact, self.fade, self.swing)
        if terrain is not None and self.source == "estimate":
            kp, kd, normal = terrain["kp_est"], terrain["kd_est"], terrain["normal"]
        else:
            kp, kd = self.cfg["terrain"]["kp"], self.cfg["terrain"]["kd"]
            normal = terrain["normal"] if terrain is not None else np.array([0.0, 0.0, 1.0])
        out = self.wbc.step(q, v, ref, contact, normal, kp, kd, self.dt,
                            normal_force_scale=scale)
        if not out.found:
            self.failures += 1
        return {"tau": np.ascontiguousarray(out.tau, dtype=np.float64)}


def main(argv: list[str] | None = None) -> int:
    args = service_args("wbc", argv, "Hierarchical-QP whole-body controller (paper V).")
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    ticker = WbcTicker(cfg)
    node = ServiceNode("wbc", cfg, args.namespace, endpoint_list(args.listen),
                       endpoint_list(args.connect))
    node.add_input("planner/plan", 1.0 / cfg["rates"]["mpc_hz"], cfg["latency"]["plan"])
    node.add_input("estimator/terrain", 1.0 / cfg["rates"]["control_hz"],
                   cfg["latency"]["terrain"])
    node.note = f"kind={cfg['wbc']['kind']}"

    def tick(t_ns: int, state: dict, inputs: dict) -> dict:
        fields = ticker.tick(t_ns, state, inputs["planner/plan"], inputs["estimator/terrain"])
        node.note = f"kind={cfg['wbc']['kind']} solver_failures={ticker.failures}"
        return {"robot/command": fields}

    return node.run_ticks(1.0 / cfg["rates"]["control_hz"], tick)
