"""The motion planner core: gait, footstep MPC and trajectories in one pure step.

``MotionPlanner(cfg, kind).step(t, q, v, imu_acc, terrain, cmd_vel)`` returns the fields of
a ``plan`` message (no header). It keeps the state a planner needs between ticks (the gait
start/stop, the integrated yaw command, the filtered acceleration, the swing splines under
way), so calling it with the same inputs in the same order gives the same plans; it does
no I/O.

Soft (SP, ``kind="soft"``, SBIP) and rigid (RP, ``kind="rigid"``, LIP) differ only in the
terrain they plan on:

- SP uses the estimator's contact plane, which moves down as the feet sink: the CoM height
  is measured from it and chosen by (18)-(19) from ``delta_avg``, the step height follows
  (21), touchdown targets lie ``touchdown_depth`` below it. With
  ``vertical_model = "time_varying"`` the pendulum also carries the vertical
  mass-spring-damper (8) of the estimated terrain (kp_est, kd_est).
- RP plans on undeformed ground: the plane through the feet at the first tick
  (``rigid_ground = "initial_plane"``, which also covers an inclined plane) or
  ``z = 0`` (``"zero"``), the nominal CoM height and step height. ``"stance_feet"`` is an
  ablation, not the paper's baseline: the plane under each foot's last stance position
  (latched at the start of each footstep), i.e. a contact plane that sinks with the feet
  but without the estimator's filter (23) or any penetration term.

Both use the same ``touchdown_depth`` below their plane (a swing-trajectory setting, not
a terrain term), so SP fed a rigid terrain estimate plans exactly as RP.

Frames: world z up; the estimator's plane is the contact (ground) plane; foot targets are
foot-sphere centres, ``foot_radius`` above it along the normal.

Each step of a tick lives in the module of what it holds: the settings in
:mod:`sbip_planner.params`, the terrain belief in :mod:`sbip_planner.terrain_belief`, the
current ZMP and the desired velocities in :mod:`sbip_planner.zmp`, the footsteps'
pendulum models in :mod:`sbip_planner.step_models`, the footholds in
:mod:`sbip_planner.footholds`, the stance and swing feet in :mod:`sbip_planner.foot_motion`,
the samples in :mod:`sbip_planner.sampling`; this module holds the gait, the yaw command
and the order of the steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from sbip.model.robot_model import build_robot_model
from sbip_planner import kernels
from sbip_planner.foot_motion import FootMotion
from sbip_planner.footholds import Footholds
from sbip_planner.gait import TrotGait, pair_indices
from sbip_planner.lip import StepModel
from sbip_planner.mpc import FootstepMpc, MpcSettings, MpcSolution
from sbip_planner.params import KINDS, PlannerParams  # noqa: F401 (KINDS re-exported)
from sbip_planner.sampling import SampleInputs, TrajectorySampler
from sbip_planner.step_models import StepModels
from sbip_planner.terrain_belief import TerrainBelief, rigid_plane, terrain_belief
from sbip_planner.trajectory import foot_angles, yaw_of
from sbip_planner.zmp import AccelerationFilter, current_zmp, desired_velocities, mean_rows


@dataclass
class StepInfo:
    """Diagnostics of the last planner step (for status, benchmarks and tests)."""

    mpc: MpcSolution | None = None
    mpc_failures: int = 0
    zmp0: np.ndarray = field(default_factory=lambda: np.zeros(2))
    t_rem: float = 0.0
    pendulum_height: float = 0.0
    plane: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vertical_model: str = "linearised"
    current_model: StepModel | None = None
    future_model: StepModel | None = None


class MotionPlanner:
    """SBIP (soft) or LIP (rigid) motion planner (paper Section IV).

    Args:
        cfg: resolved configuration (``sbip.config.layers.resolve``).
        kind: ``"soft"`` or ``"rigid"``; defaults to ``cfg["planner"]["kind"]``.
        robot_model: a prebuilt ``RobotModel`` (built from ``cfg["robot"]`` if None).
    """

    def __init__(
        self, cfg: dict[str, Any], kind: str | None = None, robot_model: Any = None
    ) -> None:
        self.p = PlannerParams.from_config(cfg, kind)
        self.kind = self.p.kind
        self.robot = robot_model if robot_model is not None else build_robot_model(cfg["robot"])
        self.model = self.robot.model
        self.data = self.model.createData()
        self.foot_ids = list(self.robot.foot_frame_ids)
        self.n_feet = nf = len(self.foot_ids)
        self.mass = float(self.robot.mass)
        self.pairs = pair_indices(self.robot.foot_names, cfg["robot"]["diagonal_pairs"])
        self.gait = TrotGait(self.p.swing_duration, self.pairs, nf)
        self.gait.compiled = kernels.schedule
        self.mpc = FootstepMpc(MpcSettings.from_config(cfg))
        # Foot angles of (20) from the standing pose, so names and order do not matter.
        q0 = self.robot.q_standing
        pin.framesForwardKinematics(self.model, self.data, q0)
        base0 = self.data.oMi[1]
        nominal = np.array([base0.actInv(self.data.oMf[f]).translation[:2] for f in self.foot_ids])
        self.foot_angles = foot_angles(nominal, self.p.foothold_angle)
        self.acceleration = AccelerationFilter(self.p)
        self.step_models = StepModels(self.p, self.mass, nf, nf - len(self.pairs[0]))
        self.footholds = Footholds(self.p, self.gait, self.foot_angles)
        self.feet = FootMotion(self.p, nf)
        self.sampler = TrajectorySampler(self.p, self.gait, self.feet)
        self.info = StepInfo(vertical_model=self.p.vertical_model)
        # Workspaces of the kinematics, reused every tick.
        self._feet = np.empty((nf, 3))
        self._feet_vel = np.empty((nf, 3))
        kernels.warm_up(self.p.n_samples, nf)
        self.reset()

    def reset(self) -> None:
        """Forget everything learnt from previous ticks (a new run)."""
        self.gait.start_index = None
        self.gait.stop_index = None
        self._t_prev: float | None = None
        self._yaw_cmd = 0.0
        self._rigid_plane: np.ndarray | None = None
        self._stepped = False  # the gait has made its first step (rigid_ground stand_plane)
        self._interval: int | None = None
        self.acceleration.reset()
        self.step_models.reset()
        self.footholds.new_footstep()
        self.feet.reset()
        self.info = StepInfo(vertical_model=self.p.vertical_model)

    # ------------------------------------------------------------------ kinematics
    def _kinematics(
        self, q: np.ndarray, v: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Base rotation, foot centres and foot velocities (world) by forward kinematics.

        Only the foot frames are placed (the same product per frame as
        ``updateFramePlacements``); the foot arrays are workspaces, valid until the next
        call.
        """
        model, data = self.model, self.data
        pin.forwardKinematics(model, data, q, v)
        rot = data.oMi[1].rotation.copy()
        feet, vel = self._feet, self._feet_vel
        lwa = pin.LOCAL_WORLD_ALIGNED
        for i, f in enumerate(self.foot_ids):
            feet[i] = pin.updateFramePlacement(model, data, f).translation
            vel[i] = pin.getFrameVelocity(model, data, f, lwa).linear
        return rot, feet, vel

    # ------------------------------------------------------------------ the step
    def step(
        self,
        t: float,
        q: np.ndarray,
        v: np.ndarray,
        imu_acc: np.ndarray,
        terrain: dict[str, Any] | None,
        cmd_vel: np.ndarray,
    ) -> dict[str, Any]:
        """Plan from the measured state.

        Args:
            t: time of the state [s] (sim or robot time).
            q: configuration [19] (Pinocchio order, quaternion xyzw).
            v: velocity [18] (base twist in the base frame, then joints).
            imu_acc: IMU specific force [3] in the base frame (includes gravity).
            terrain: fields of the latest ``terrain_estimate`` (plane, delta_avg,
                penetration, kp_est, kd_est, ...) or None; the rigid planner ignores it.
            cmd_vel: ``[vx, vy, yaw_rate]``, velocities in the heading frame.

        Returns:
            The fields of a ``plan`` message without header.
        """
        p = self.p
        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        cmd = np.asarray(cmd_vel, dtype=float).reshape(3)
        rot, feet, feet_vel = self._kinematics(q, v)
        base_pos = q[:3]
        base_vel = rot @ v[:3]
        if self._t_prev is None:
            self._first_tick(rot, feet)
        moving, yaw_rate = self._gait_and_yaw(t, cmd)
        if p.rigid_ground == "stand_plane" and not self._stepped:
            self._follow_stand(t, feet)
        belief = terrain_belief(p, terrain, base_pos, self.feet.stance, self._rigid_plane)
        self.acceleration.update(t, rot, base_vel, imu_acc)
        acc = self.acceleration.value
        time_varying = (
            self.kind == "soft"
            and p.vertical_model == "time_varying"
            and terrain is not None
            and float(terrain.get("kp_est", 0.0)) > p.min_terrain_stiffness
        )
        contact_now = self.gait.contact_at(t)
        self._footstep_bookkeeping(t, feet, feet_vel, contact_now, terrain, belief, time_varying)
        zmp0 = current_zmp(p, feet, contact_now, base_pos, belief.h_pend, acc, time_varying)
        t_rem = self.gait.remaining(t)
        current, future = self.step_models.models(
            t_rem, belief, terrain, feet_vel, contact_now, time_varying, acc
        )
        t0 = self.gait.step_start(t)
        v_des = desired_velocities(p, cmd, moving, self._yaw_cmd, yaw_rate, t_rem)
        zmp = self._solve_zmp(t, t0, base_pos, base_vel, feet, zmp0, current, future, v_des)
        info = self.info
        info.zmp0, info.t_rem, info.pendulum_height = zmp0, t_rem, belief.h_pend
        info.plane = belief.ground.copy()
        info.current_model, info.future_model = current, future
        swing_now = self.gait.swing_pair_at(t) or ()
        footholds = self.footholds.plan(
            t, t0, zmp, self._yaw_cmd, yaw_rate, belief.centres, swing_now
        )
        self.feet.replan(t, t0, footholds, belief, swing_now)
        out = self.sampler.sample(
            SampleInputs(
                t, base_pos, base_vel, zmp, current, future, t0, t0 + p.swing_duration,
                footholds, belief, self._yaw_cmd, yaw_rate,
            )
        )  # fmt: skip
        out.update(
            footholds=footholds,
            zmp=zmp.copy(),
            step_height=float(belief.h_step),
            base_height=float(belief.h_com),
            cmd_vel=cmd.copy(),
            kind=self.kind,
        )
        return out

    def _first_tick(self, rot: np.ndarray, feet: np.ndarray) -> None:
        """The yaw command starts at the measured heading; the rigid ground is latched."""
        self._yaw_cmd = yaw_of(rot)
        self._rigid_plane = rigid_plane(self.p, feet)
        self.feet.stance[:] = feet

    def _follow_stand(self, t: float, feet: np.ndarray) -> None:
        """Before the first step, the rigid ground is the plane under the feet as they
        settled, not as they were dropped (the first tick's feet differ by 0-15 mm)."""
        self._stepped = self.gait.stepping_at(t)
        if not self._stepped:
            self._rigid_plane = rigid_plane(self.p, feet)

    def _gait_and_yaw(self, t: float, cmd: np.ndarray) -> tuple[bool, float]:
        """Advance the gait's start/stop and integrate the yaw command; returns (moving,
        yaw rate of the heading while stepping)."""
        p = self.p
        moving = bool(np.abs(cmd).max() > p.command_deadband)
        self.gait.update(t, moving)
        if self._t_prev is not None and self.gait.stepping_at(t):
            # Only the part of the tick since the first footstep turns the heading.
            t_first = self.gait.start_index * p.swing_duration
            self._yaw_cmd += cmd[2] * max(t - max(self._t_prev, t_first), 0.0)
        self._t_prev = t
        return moving, (cmd[2] if self.gait.stepping_at(t) else 0.0)

    def _footstep_bookkeeping(
        self,
        t: float,
        feet: np.ndarray,
        feet_vel: np.ndarray,
        contact_now: np.ndarray,
        terrain: dict[str, Any] | None,
        belief: TerrainBelief,
        time_varying: bool,
    ) -> None:
        """At each new grid interval: latch the stance feet, the lift-off positions and
        the touchdown vertical state; forget the swings and frozen footholds."""
        k = self.gait.grid_index(t)
        if k == self._interval:
            return
        self._interval = k
        self.feet.new_footstep(feet, contact_now)
        self.footholds.new_footstep()
        if time_varying and self.gait.stepping_at(t):
            self.step_models.latch_touchdown(
                terrain, feet_vel, contact_now, belief.normal, self.acceleration.value
            )

    def _solve_zmp(
        self,
        t: float,
        t0: float,
        base_pos: np.ndarray,
        base_vel: np.ndarray,
        feet: np.ndarray,
        zmp0: np.ndarray,
        current: StepModel,
        future: StepModel,
        v_des: np.ndarray,
    ) -> np.ndarray:
        """The footstep MPC: the ZMP of the current and the next ``horizon`` footsteps
        ([horizon + 1, 2]); the current ZMP held when it fails."""
        p = self.p
        state_now = np.array([[base_pos[0], base_vel[0]], [base_pos[1], base_vel[1]]])
        # First footstep from standing: its stance pair is already down, so its ZMP is
        # their midpoint rather than a free variable.
        zmp1_fixed = None
        first_pair = self.gait.swing_pair_at(t0 + 1.5 * p.swing_duration)
        if not self.gait.stepping_at(t) and first_pair is not None:
            support = [f for f in range(self.n_feet) if f not in first_pair]
            zmp1_fixed = mean_rows(feet[support, :2])
        sol = self.mpc.solve(state_now, zmp0, current, [future] * p.horizon, v_des, zmp1_fixed)
        self.info.mpc = sol
        if sol.found:
            return sol.zmp
        self.info.mpc_failures += 1
        zmp = np.tile(zmp0, (p.horizon + 1, 1))
        zmp[0] = zmp0
        return zmp
