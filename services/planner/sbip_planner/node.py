"""Motion planner node: ``robot/state`` + ``estimator/terrain`` + ``operator/cmd_vel`` ->
``planner/plan``.

Ticks at ``rates.mpc_hz`` on the robot state (lockstep: every state whose stamp is a
multiple of the MPC period). The soft planner takes the terrain estimate due by
``latency.terrain`` (lockstep waits for it); the rigid planner does not read the terrain
at all. The velocity reference is the ``[command]`` profile of sim time until the first
valid ``operator/cmd_vel`` message arrives; from then on the latest such message is used
(operator input is asynchronous, so it is not waited for). Each plan carries the
``cmd_vel`` it used. The algorithm is :class:`sbip_planner.planner.MotionPlanner`.

Run: ``sbip service planner --robot anymal_c --planner soft`` (``--help`` for the flags).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np

from sbip.cli.args import config_from_args, service_args
from sbip.model.robot_model import build_robot_model
from sbip.runtime.messages import MessageError, decode
from sbip.runtime.node import NS_PER_S, ServiceNode, all_finite, setup_logging
from sbip.runtime.tick_result import Rejection, TickResult, apply_to_node
from sbip_planner.command import command_profile
from sbip_planner.planner import MotionPlanner

log = logging.getLogger("sbip")


class PlannerTick:
    """The node's per-tick logic, pure (no node, no I/O): command selection, core step,
    fallbacks; rejections and the status note are returned as data (:class:`TickResult`).

    A state the core cannot use (wrong robot, wrong sizes, a numerical failure) is
    rejected and a plan is still published for this stamp (the last good one, or a
    standing plan at the measured pose before any), so that consumers waiting in lockstep
    are never left without a message.

    Attributes:
        failures: inputs and ticks rejected so far (``operator/cmd_vel`` included).
        last: the last plan published (None before the first tick).
    """

    def __init__(self, cfg: dict[str, Any]) -> None:
        self.cfg = cfg
        self.robot = cfg["robot"]["name"]
        self.robot_model = build_robot_model(cfg["robot"])
        self.core = MotionPlanner(cfg, cfg["planner"]["kind"], self.robot_model)
        self.kind = self.core.kind
        self._cmd_lock = threading.Lock()
        self._operator_cmd: np.ndarray | None = None
        self.last: dict[str, Any] | None = None
        self.failures = 0

    def cmd_vel(self, rel: str, payload: bytes) -> TickResult:
        """An ``operator/cmd_vel`` payload: validate and keep the latest (no outputs)."""
        try:
            msg = decode("cmd_vel", payload)
        except MessageError as exc:
            return self._rejected(rel, str(exc), {})
        cmd = np.array([msg["vx"], msg["vy"], msg["yaw_rate"]], dtype=float)
        with self._cmd_lock:
            if self._operator_cmd is None:
                log.info("planner: operator/cmd_vel overrides the command profile from now on")
            self._operator_cmd = cmd
        return TickResult({})

    def command(self, t_s: float) -> np.ndarray:
        """The velocity reference at ``t_s``: the operator's if any, else the profile."""
        with self._cmd_lock:
            if self._operator_cmd is not None:
                return self._operator_cmd.copy()
        return command_profile(self.cfg["command"], t_s)

    def _rejected(self, key: str, reason: str, outputs: dict) -> TickResult:
        self.failures += 1
        note = f"{self.failures} inputs or ticks rejected"
        return TickResult(outputs, (Rejection(key, reason),), note)

    def tick(self, t_ns: int, state: dict, inputs: dict[str, dict | None]) -> TickResult:
        """The plan for the state at ``t_ns`` [ns] with the due inputs (``sbip.runtime.node``)."""
        t_s = t_ns / NS_PER_S
        cmd = self.command(t_s)
        if state["robot"] != self.robot:
            reason = f"state of robot {state['robot']!r}, expected {self.robot!r}"
            return self._fallback(reason, t_s, state, cmd)
        terrain = inputs.get("estimator/terrain") if self.kind == "soft" else None
        try:
            out = self.core.step(
                t_s, state["q"], state["v"], state["imu_linear_acceleration"], terrain, cmd
            )
        except (ValueError, np.linalg.LinAlgError) as exc:
            return self._fallback(f"planner step failed: {exc}", t_s, state, cmd)
        if not all_finite(out, skip=("kind", "contact")):
            return self._fallback("plan not finite", t_s, state, cmd)
        mpc_failures = self.core.info.mpc_failures
        self.last = out
        return TickResult(
            {"planner/plan": out}, note=f"MPC failures: {mpc_failures}" if mpc_failures else None
        )

    def _fallback(self, reason: str, t_s: float, state: dict, cmd: np.ndarray) -> TickResult:
        """The state is rejected; the last good plan (or a standing one) goes out."""
        if self.last is None:
            self.last = standing_plan(self.core, t_s, state["q"], cmd)
        return self._rejected("robot/state", reason, {"planner/plan": self.last})


def standing_plan(planner: MotionPlanner, t_s: float, q: np.ndarray, cmd: np.ndarray) -> dict:
    """Hold the measured pose: every foot in contact where it is, base still."""
    import pinocchio as pin

    model, data = planner.model, planner.data
    q = np.asarray(q, dtype=float)
    if q.shape != (model.nq,) or not np.all(np.isfinite(q)):
        q = planner.robot.q_standing
    pin.framesForwardKinematics(model, data, q)
    feet = np.array([data.oMf[f].translation for f in planner.foot_ids])
    p = planner.p
    n, nf = p.n_samples, planner.n_feet
    quat = q[3:7] / np.linalg.norm(q[3:7])
    return {
        "t": t_s + p.control_dt * np.arange(n),
        "base_position": np.tile(q[:3], (n, 1)),
        "base_velocity": np.zeros((n, 3)),
        "base_acceleration": np.zeros((n, 3)),
        "base_orientation": np.tile(quat, (n, 1)),
        "base_angular_velocity": np.zeros((n, 3)),
        "foot_positions": np.tile(feet, (n, 1, 1)),
        "foot_velocities": np.zeros((n, nf, 3)),
        "foot_accelerations": np.zeros((n, nf, 3)),
        "contact": np.ones((n, nf), dtype=bool),
        "phase": np.zeros(n),
        "footholds": feet.copy(),
        "zmp": np.tile(q[:2], (p.horizon + 1, 1)),
        "step_height": p.step_height,
        "base_height": p.base_height,
        "cmd_vel": np.asarray(cmd, dtype=float).copy(),
        "kind": planner.kind,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the motion planner service until stopped; return the exit code."""
    args = service_args("planner", argv, __doc__.splitlines()[0])
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    node = ServiceNode.from_args("planner", cfg, args)
    tick = PlannerTick(cfg)
    p = tick.core.p
    log.info(
        "planner: %s, %s (%s), T_s %.3f s, N %d, %.0f Hz, %d samples at %.0f Hz, %s dynamics",
        cfg["robot"]["name"],
        tick.kind,
        p.vertical_model if tick.kind == "soft" else "LIP",
        p.swing_duration,
        p.horizon,
        cfg["rates"]["mpc_hz"],
        p.n_samples,
        cfg["rates"]["control_hz"],
        cfg["planner"]["mpc_dynamics"],
    )
    node.add_manifest_inputs()  # the terrain estimate for the soft planner only
    node.bus.subscribe(
        "operator/cmd_vel", lambda rel, payload, _t: apply_to_node(node, tick.cmd_vel(rel, payload))
    )
    node.use_state_source()  # state.source: mocap (robot/state) or state/estimate
    return node.run_ticks(
        period=1.0 / cfg["rates"]["mpc_hz"],
        tick=lambda t_ns, state, inputs: apply_to_node(node, tick.tick(t_ns, state, inputs)),
    )
