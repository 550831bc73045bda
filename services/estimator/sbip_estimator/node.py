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
from sbip.runtime.tick_result import Rejection, TickResult, apply_to_node
from sbip_estimator.core import TerrainEstimator, contact_at
from sbip_estimator.params import EstimatorParams

log = logging.getLogger("sbip")


class EstimatorTick:
    """The node's per-tick logic, pure (no node, no I/O): schedule lookup, core step,
    fallbacks; rejections and the status note are returned as data (:class:`TickResult`).

    A state that the core cannot use (wrong robot, wrong sizes, a numerical failure) is
    rejected and the last good estimate is published again, so that consumers waiting in
    lockstep for this tick's stamp are never left without a message. An unusable plan is
    rejected too, and all feet are taken as in contact.

    Attributes:
        failures: plans and states rejected so far.
        last: the last estimate published (None before the first tick).
    """

    def __init__(self, cfg: dict[str, Any]) -> None:
        self.robot = cfg["robot"]["name"]
        self.robot_model = build_robot_model(cfg["robot"])
        self.params = EstimatorParams.from_config(cfg, self.robot_model.mass)
        self.core = TerrainEstimator(self.params, self.robot_model)
        self.n_feet = len(self.robot_model.foot_frame_ids)
        self.all_contact = np.ones(self.n_feet, dtype=bool)
        self.last: dict[str, Any] | None = None
        self.failures = 0

    def schedule(self, plan: dict | None, t_s: float) -> tuple[np.ndarray, Rejection | None]:
        """Contact flags at ``t_s`` from ``plan``; all feet before a plan exists or when
        its contact array is unusable (then with the plan's rejection)."""
        if plan is None:
            return self.all_contact, None
        contact = plan["contact"]
        if contact.ndim != 2 or contact.shape[1] != self.n_feet or len(plan["t"]) == 0:
            reason = f"plan contact shape {contact.shape} unusable"
            return self.all_contact, Rejection("planner/plan", reason)
        return contact_at(plan["t"], contact, t_s), None

    def tick(self, t_ns: int, state: dict, inputs: dict[str, dict | None]) -> TickResult:
        """The estimate for the state at ``t_ns`` [ns] with the due plan (``sbip.runtime.node``)."""
        contact, bad_plan = self.schedule(inputs.get("planner/plan"), t_ns / NS_PER_S)
        if state["robot"] != self.robot:
            reason = f"state of robot {state['robot']!r}, expected {self.robot!r}"
            return self._fallback(bad_plan, reason, contact)
        try:
            out = self.core.step(state["q"], state["v"], state["imu_linear_acceleration"], contact)
        except (ValueError, np.linalg.LinAlgError) as exc:
            return self._fallback(bad_plan, f"estimator step failed: {exc}", contact)
        if not all_finite(out, skip=("contact",)):
            return self._fallback(bad_plan, "estimate not finite", contact)
        self.last = out
        if bad_plan is None:  # the common tick
            return TickResult({"estimator/terrain": out})
        self.failures += 1
        return TickResult({"estimator/terrain": out}, (bad_plan,), self._note())

    def _note(self) -> str:
        return f"{self.failures} ticks fell back to the last estimate"

    def _fallback(self, bad_plan: Rejection | None, reason: str, contact: np.ndarray) -> TickResult:
        """The state is rejected (after ``bad_plan``, if the plan was too); the last good
        estimate (or the prior) goes out."""
        rejected = Rejection("robot/state", reason)
        rejections = (rejected,) if bad_plan is None else (bad_plan, rejected)
        self.failures += len(rejections)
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
        return TickResult({"estimator/terrain": self.last}, rejections, self._note())


def main(argv: list[str] | None = None) -> int:
    """Run the terrain estimator service until stopped; return the exit code."""
    args = service_args("estimator", argv, __doc__.splitlines()[0])
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    node = ServiceNode.from_args("estimator", cfg, args)
    tick = EstimatorTick(cfg)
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
    return node.run_ticks(
        period=1.0 / cfg["rates"]["control_hz"],
        tick=lambda t_ns, state, inputs: apply_to_node(node, tick.tick(t_ns, state, inputs)),
    )
