"""State estimator node: ``robot/state`` (IMU, encoders, torques) + ``planner/plan`` +
``estimator/terrain`` -> ``state/estimate``.

Ticks at ``rates.control_hz`` on the robot state. It never reads the motion-capture
fields (``q[0:7]``, ``v[0:6]``): only ``q[7:]``, ``v[6:]``, the IMU and ``tau_measured``.
The contact schedule is the plan's ``contact`` sample at the tick (the plan due by
``latency.plan``; all feet before the first plan), the terrain normal and, with
``state.terrain_source = "estimate"``, kp and kd come from the terrain estimate due by
``latency.terrain`` (else ``[terrain]`` of the config, the paper's known terrain). The
filter is :class:`sbip_state.core.ContactEKF`.

Run: ``sbip service state --robot anymal_c`` (``--help`` for the flags).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from sbip.cli.args import config_from_args, service_args
from sbip.model.robot_model import build_robot_model
from sbip.runtime.node import NS_PER_S, ServiceNode, all_finite, setup_logging
from sbip.runtime.tick_result import Rejection, TickResult, apply_to_node
from sbip_state.core import GRAVITY, ContactEKF, Estimate, StateParams
from sbip_state.kernels import quat_to_matrix
from sbip_state.kinematics import LegKinematics
from sbip_state.lie import cross

log = logging.getLogger("sbip")


def contact_at(plan_t: np.ndarray, plan_contact: np.ndarray, t: float) -> np.ndarray:
    """Contact flags of the plan's sample at ``t`` (zero-order hold, clamped to the plan)."""
    k = int(np.asarray(plan_t).searchsorted(t, side="right")) - 1
    k = min(max(k, 0), len(plan_t) - 1)
    return np.asarray(plan_contact[k], dtype=bool).copy()


def estimate_fields(est: Estimate) -> dict[str, Any]:
    """The ``state_estimate`` message fields of one estimate."""
    return {
        "base_position": est.position,
        "base_quaternion": est.quaternion,
        "base_velocity": est.velocity,
        "base_angular_velocity": est.angular_velocity,
        "covariance": est.covariance,
        "contact": est.contact,
        "normal_force": est.normal_force,
        "penetration": est.penetration,
    }


class StateTick:
    """The node's per-tick logic, pure (no node, no I/O): schedule and terrain lookup,
    kinematics, filter; rejections and the status note are returned as data
    (:class:`TickResult`).

    A state the filter cannot use (wrong robot, a numerical failure) is rejected and the
    last good estimate is published again, so that lockstep consumers always get this
    tick's stamp. An unusable plan is rejected too, and all feet are scheduled in contact.

    Attributes:
        failures: plans and states rejected so far.
        last: the last estimate published (None before the first tick).
    """

    def __init__(self, cfg: dict[str, Any]) -> None:
        self.cfg = cfg
        self.robot = cfg["robot"]["name"]
        robot_model = build_robot_model(cfg["robot"])
        self.params = StateParams.from_config(cfg, robot_model.mass)
        self.kinematics = LegKinematics(
            robot_model, self.params.encoder_std, self.params.encoder_velocity_std,
            self.params.gyro_std,
        )  # fmt: skip
        self.n_feet = len(robot_model.foot_frame_ids)
        self.filter = ContactEKF(self.params, self.n_feet)
        self.terrain_source = cfg["state"]["terrain_source"]
        self.kp = float(cfg["terrain"]["kp"])
        self.kd = float(cfg["terrain"]["kd"])
        self.base_xy = np.asarray(cfg["state"]["initial_base_xy"], dtype=float)
        self.foot_height = float(cfg["robot"]["foot_radius"])
        self.period_s = 1.0 / float(cfg["rates"]["control_hz"])
        self.all_contact = np.ones(self.n_feet, dtype=bool)
        nj = robot_model.model.nv - 6
        self._gyro, self._accel = np.zeros(3), np.zeros(3)
        self._normal = np.zeros(3)  # the terrain normal, copied: a decoded one is read-only
        self._quat = np.zeros(4)
        self._joint_q, self._joint_v, self._tau = np.zeros(nj), np.zeros(nj), np.zeros(nj)
        self.last_stamp: int | None = None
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

    def terrain(self, terrain: dict | None) -> tuple[np.ndarray, float, float]:
        """Normal, kp, kd to use this tick."""
        if terrain is None:
            return np.array([0.0, 0.0, 1.0]), self.kp, self.kd
        if self.terrain_source == "estimate":
            return terrain["normal"], max(terrain["kp_est"], 1.0), max(terrain["kd_est"], 0.0)
        return terrain["normal"], self.kp, self.kd

    def tick(self, t_ns: int, state: dict, inputs: dict[str, dict | None]) -> TickResult:
        """The estimate for the state at ``t_ns`` [ns] with the due plan and terrain
        (``sbip.runtime.node``)."""
        if state["robot"] != self.robot:
            reason = f"state of robot {state['robot']!r}, expected {self.robot!r}"
            return self._fallback(None, reason)
        scheduled, bad_plan = self.schedule(inputs.get("planner/plan"), t_ns / NS_PER_S)
        normal, kp, kd = self.terrain(inputs.get("estimator/terrain"))
        # The decoded state is checked at the boundary (sbip.runtime.messages): copy it into the
        # tick's own float64 buffers (the kernels' argument types), no second check.
        gyro, accel = self._gyro, self._accel
        joint_q, joint_v, tau = self._joint_q, self._joint_v, self._tau
        gyro[:] = state["imu_angular_velocity"]
        accel[:] = state["imu_linear_acceleration"]
        joint_q[:] = state["q"][7:]
        joint_v[:] = state["v"][6:]
        tau[:] = state["tau_measured"]
        self._quat[:] = state["imu_orientation"]  # (writable: one kernel signature)
        imu_rotation = quat_to_matrix(self._quat)
        scheduled = np.ascontiguousarray(scheduled, dtype=bool)
        ekf = self.filter
        try:
            if not ekf.initialised:
                feet = self.kinematics.measure(
                    imu_rotation, np.zeros(3), gyro, joint_q, joint_v, tau
                )
                ekf.initialise(imu_rotation, feet, self.base_xy, self.foot_height)
                est = ekf.current(gyro, feet.force @ normal)
            else:
                dt = (t_ns - self.last_stamp) / NS_PER_S
                # A realtime gap (missed states) is integrated as it is, up to 5 periods.
                dt = min(max(dt, 0.0), 5.0 * self.period_s)
                x = ekf.x
                feet = self.kinematics.measure(
                    x.rotation, x.rotation.T @ x.velocity, gyro, joint_q, joint_v, tau,
                    self._acceleration(state, x.rotation, x.rotation.T @ x.velocity, dt),
                )  # fmt: skip
                # (one argument type per kernel: a read-only array would compile a second
                # signature at the first tick with a terrain estimate, seconds long)
                self._normal[:] = normal
                est = ekf.step(
                    dt, gyro, accel, imu_rotation, feet, scheduled, self._normal, kp, kd,
                )  # fmt: skip
        except (ValueError, np.linalg.LinAlgError) as exc:
            return self._fallback(bad_plan, f"state filter step failed: {exc}")
        self.last_stamp = t_ns
        self._last_gyro = gyro.copy()
        self._last_joint_v = joint_v.copy()
        out = estimate_fields(est)
        if not all_finite(out, skip=("contact",)):
            return self._fallback(bad_plan, "estimate not finite")
        self.last = out
        if bad_plan is None:  # the common tick
            return TickResult({"state/estimate": out})
        self.failures += 1
        return TickResult({"state/estimate": out}, (bad_plan,), self._note())

    def _note(self) -> str:
        return f"{self.failures} ticks fell back to the last estimate"

    def _acceleration(
        self, state: dict, rotation: np.ndarray, velocity_in_base: np.ndarray, dt: float
    ) -> np.ndarray | None:
        """Generalized acceleration for the force estimate (``state.force_model``):
        base linear from the accelerometer, angular and joints by finite differences
        of the gyro and joint velocities. None for the quasi-static model."""
        if self.cfg["state"]["force_model"] == "quasi_static" or dt <= 0.0:
            return None
        gyro = state["imu_angular_velocity"]
        acc = np.empty(6 + len(self._last_joint_v))
        # Spatial acceleration of the free flyer: classical acceleration minus omega x v.
        classical = state["imu_linear_acceleration"] + rotation.T @ np.array([0.0, 0.0, -GRAVITY])
        acc[0:3] = classical - cross(gyro, velocity_in_base)
        acc[3:6] = (gyro - self._last_gyro) / dt
        acc[6:] = (state["v"][6:] - self._last_joint_v) / dt
        return acc

    def _fallback(self, bad_plan: Rejection | None, reason: str) -> TickResult:
        """The state is rejected (after ``bad_plan``, if the plan was too); the last good
        estimate (or the standing pose) goes out."""
        rejected = Rejection("robot/state", reason)
        rejections = (rejected,) if bad_plan is None else (bad_plan, rejected)
        self.failures += len(rejections)
        if self.last is None:  # nothing yet: the standing pose at the configured start
            n = self.n_feet
            self.last = {
                "base_position": np.array([*self.base_xy, 0.0]),
                "base_quaternion": np.array([0.0, 0.0, 0.0, 1.0]),
                "base_velocity": np.zeros(3),
                "base_angular_velocity": np.zeros(3),
                "covariance": np.eye(9),
                "contact": np.ones(n, dtype=bool),
                "normal_force": np.zeros(n),
                "penetration": np.zeros(n),
            }
        return TickResult({"state/estimate": self.last}, rejections, self._note())


def main(argv: list[str] | None = None) -> int:
    """Run the state estimator service until stopped; return the exit code."""
    args = service_args("state", argv, __doc__.splitlines()[0])
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    node = ServiceNode.from_args("state", cfg, args)
    tick = StateTick(cfg)
    log.info(
        "state: %s, %s contact model, terrain kp, kd from %s, at %.0f Hz",
        cfg["robot"]["name"],
        tick.params.contact_model,
        tick.terrain_source,
        cfg["rates"]["control_hz"],
    )
    node.add_manifest_inputs()
    return node.run_ticks(
        period=1.0 / cfg["rates"]["control_hz"],
        tick=lambda t_ns, state, inputs: apply_to_node(node, tick.tick(t_ns, state, inputs)),
    )
