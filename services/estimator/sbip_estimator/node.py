"""Terrain estimator node: ``robot/state`` + ``planner/plan`` -> ``estimator/terrain``.

Ticks at ``rates.control_hz`` on the robot state (lockstep: every state whose stamp is a
multiple of the period). The contact schedule is the plan's ``contact`` sample at the
tick's time (the plan due by ``latency.plan``); before the first plan, all four feet are
taken as in contact. The algorithm is :class:`sbip_estimator.core.TerrainEstimator`.

Run: ``sbip service estimator --robot anymal_c`` (``--help`` for the flags).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from sbip.cli.args import config_from_args, service_args
from sbip.model.robot_model import build_robot_model
from sbip.runtime.node import NS_PER_S, ServiceNode, all_finite, setup_logging
from sbip_estimator.core import EstimatorParams, TerrainEstimator, contact_at

log = logging.getLogger("sbip")


class EstimatorTick:
    """The node's per-tick function: schedule lookup, core step, fallbacks.

    A state that the core cannot use (wrong robot, wrong sizes, a numerical failure) is
    counted on the node and the last good estimate is published again, so that consumers
    waiting in lockstep for this tick's stamp are never left without a message.
    """

    def __init__(self, node: ServiceNode | None, cfg: dict[str, Any]) -> None:
        self.node = node
        self.robot = cfg["robot"]["name"]
        self.robot_model = build_robot_model(cfg["robot"])
        self.params = EstimatorParams.from_config(cfg, self.robot_model.mass)
        self.core = TerrainEstimator(self.params, self.robot_model)
        self.n_feet = len(self.robot_model.foot_frame_ids)
        self.all_contact = np.ones(self.n_feet, dtype=bool)
        self.last: dict[str, Any] | None = None
        self.failures = 0

    def schedule(self, plan: dict | None, t_s: float) -> np.ndarray:
        """Contact flags at ``t_s`` from ``plan``; all feet before a plan exists."""
        if plan is None:
            return self.all_contact
        contact = plan["contact"]
        if contact.ndim != 2 or contact.shape[1] != self.n_feet or len(plan["t"]) == 0:
            self._fail("planner/plan", f"plan contact shape {contact.shape} unusable")
            return self.all_contact
        return contact_at(plan["t"], contact, t_s)

    def _fail(self, key: str, reason: str) -> None:
        self.failures += 1
        if self.node is not None:
            self.node.reject(key, reason)
            self.node.note = f"{self.failures} ticks fell back to the last estimate"
        else:
            log.warning("estimator: %s: %s", key, reason)

    def __call__(self, t_ns: int, state: dict, inputs: dict[str, dict | None]) -> dict:
        contact = self.schedule(inputs.get("planner/plan"), t_ns / NS_PER_S)
        if state["robot"] != self.robot:
            self._fail("robot/state", f"state of robot {state['robot']!r}, expected {self.robot!r}")
            return self._fallback(contact)
        try:
            out = self.core.step(state["q"], state["v"], state["imu_linear_acceleration"], contact)
        except (ValueError, np.linalg.LinAlgError) as exc:
            self._fail("robot/state", f"estimator step failed: {exc}")
            return self._fallback(contact)
        if not all_finite(out, skip=("contact",)):
            self._fail("robot/state", "estimate not finite")
            return self._fallback(contact)
        self.last = out
        return {"estimator/terrain": out}

    def _fallback(self, contact: np.ndarray) -> dict:
        if self.last is None:  # nothing good yet: a flat plane at z = 0, the prior terrain
            p = self.params
            self.last = {
                "plane": np.zeros(3),
                "normal": np.array([0.0, 0.0, 1.0]),
                "filtered_points": np.zeros((self.n_feet, 3)),
                "penetration": np.zeros(self.n_feet),
                "delta_avg": 0.0,
                "contact": contact.copy(),
                "kp_est": p.kp_prior,
                "kd_est": p.kd_prior,
                "kp_std": p.kp_prior_std,
                "kd_std": p.kd_prior_std,
            }
        # The previous estimate as it was (its contact field names the schedule it used).
        return {"estimator/terrain": self.last}


def main(argv: list[str] | None = None) -> int:
    """Run the terrain estimator service until stopped; return the exit code."""
    args = service_args("estimator", argv, __doc__.splitlines()[0])
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    node = ServiceNode.from_args("estimator", cfg, args)
    tick = EstimatorTick(node, cfg)
    log.info(
        "estimator: %s, filter beta %.4f at %.0f Hz, prior kp %.0f N/m kd %.1f N s/m",
        cfg["robot"]["name"],
        tick.params.beta,
        cfg["rates"]["control_hz"],
        tick.params.kp_prior,
        tick.params.kd_prior,
    )
    node.add_manifest_inputs()
    node.use_state_source()  # state.source: mocap (robot/state) or state/estimate
    return node.run_ticks(period=1.0 / cfg["rates"]["control_hz"], tick=tick)
