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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from planner_reference.gait import TrotGait, pair_indices
from planner_reference.lip import GRAVITY, StepModel
from planner_reference.mpc import FootstepMpc, MpcSettings, MpcSolution
from planner_reference.trajectory import (
    SwingTrajectory,
    base_height,
    base_rotation,
    foot_angles,
    footholds_xy,
    quaternion_from_matrix,
    rotate_heading,
    step_height,
    yaw_of,
)
from sbip.model.plane import ground_under_spheres, plane_height, plane_normal
from sbip.model.robot_model import build_robot_model

KINDS = ("soft", "rigid")
_CHOICES = {
    "vertical_model": ("linearised", "time_varying"),
    "pendulum_height": ("planned", "measured"),
    "zmp0_source": ("stance_feet", "imu", "velocity_difference"),
    "rigid_ground": ("initial_plane", "zero", "stance_feet"),
    "vertical_state": ("force", "penetration"),
}


@dataclass
class PlannerParams:
    """Planner settings read once from the resolved config."""

    kind: str
    swing_duration: float
    horizon: int
    control_dt: float
    n_samples: int
    base_height: float
    base_height_max: float
    base_thickness: float
    clearance_min: float
    step_height: float
    step_height_gain: float
    step_height_max_increase: float
    touchdown_depth: float
    touchdown_velocity: float
    swing_horizontal_fraction: float
    foothold_radius: float
    foothold_angle: float
    foothold_freeze_phase: float
    foot_radius: float
    vertical_model: str
    vertical_substeps: int
    vertical_state: str
    pendulum_height: str
    zmp0_source: str
    acc_filter_beta: float
    rigid_ground: str
    orient_to_terrain: bool
    command_deadband: float
    min_terrain_stiffness: float

    @classmethod
    def from_config(cls, cfg: dict[str, Any], kind: str | None = None) -> PlannerParams:
        """Read ``[gait]``, ``[planner]``, ``[robot]``, ``[rates]`` and ``[latency]``."""
        p = cfg["planner"]
        kind = kind or p.get("kind", "soft")
        if kind not in KINDS:
            raise ValueError(f"planner kind must be one of {KINDS}, got {kind!r}")
        for key, choices in _CHOICES.items():
            if p.get(key, choices[0]) not in choices:
                raise ValueError(f"planner.{key} must be one of {choices}, got {p[key]!r}")
        control_hz = float(cfg["rates"]["control_hz"])
        mpc_hz = float(cfg["rates"]["mpc_hz"])
        # Cover plan_mpc_periods MPC periods plus the configured plan latency, so a
        # consumer that holds a plan that long can still interpolate.
        span = float(p.get("plan_mpc_periods", 4)) / mpc_hz + float(cfg["latency"]["plan"])
        n_samples = int(math.ceil(span * control_hz - 1e-9)) + 1
        freeze = float(p.get("foothold_freeze_phase", 0.8))
        if not 0.0 < freeze <= 1.0:
            raise ValueError(f"planner.foothold_freeze_phase must be in (0, 1], got {freeze}")
        horizontal = float(p.get("swing_horizontal_fraction", 1.0))
        if not 0.0 < horizontal <= 1.0:
            raise ValueError(
                f"planner.swing_horizontal_fraction must be in (0, 1], got {horizontal}"
            )
        # A foothold stops moving once the foot holds it horizontally.
        freeze = min(freeze, horizontal)
        beta = float(p.get("acc_filter_beta", 0.5))
        if not 0.0 <= beta < 1.0:
            raise ValueError(f"planner.acc_filter_beta must be in [0, 1), got {beta}")
        return cls(
            kind=kind,
            swing_duration=float(cfg["gait"]["swing_duration"]),
            horizon=int(cfg["gait"]["horizon_steps"]),
            control_dt=1.0 / control_hz,
            n_samples=n_samples,
            base_height=float(cfg["robot"]["base_height"]),
            base_height_max=float(p["base_height_max"]),
            base_thickness=float(p["base_thickness"]),
            clearance_min=float(p["clearance_min"]),
            step_height=float(p["step_height"]),
            step_height_gain=float(p["step_height_gain"]),
            step_height_max_increase=float(p["step_height_max_increase"]),
            touchdown_depth=float(p["touchdown_depth"]),
            touchdown_velocity=float(p.get("touchdown_velocity", 0.0)),
            swing_horizontal_fraction=horizontal,
            foothold_radius=float(p["foothold_radius"]),
            foothold_angle=float(p["foothold_angle"]),
            foothold_freeze_phase=freeze,
            foot_radius=float(cfg["robot"]["foot_radius"]),
            vertical_model=p.get("vertical_model", "linearised"),
            vertical_substeps=int(p.get("vertical_substeps", 20)),
            vertical_state=p.get("vertical_state", "force"),
            pendulum_height=p.get("pendulum_height", "planned"),
            zmp0_source=p.get("zmp0_source", "stance_feet"),
            acc_filter_beta=beta,
            rigid_ground=p.get("rigid_ground", "initial_plane"),
            orient_to_terrain=bool(p.get("orient_to_terrain", False)),
            command_deadband=float(p.get("command_deadband", 1e-3)),
            min_terrain_stiffness=float(p.get("min_terrain_stiffness", 1.0)),
        )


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
        self.n_feet = len(self.foot_ids)
        self.mass = float(self.robot.mass)
        self.pairs = pair_indices(self.robot.foot_names, cfg["robot"]["diagonal_pairs"])
        self.gait = TrotGait(self.p.swing_duration, self.pairs, self.n_feet)
        self.mpc = FootstepMpc(MpcSettings.from_config(cfg))
        # Foot angles of (20) from the standing pose, so names and order do not matter.
        q0 = self.robot.q_standing
        pin.framesForwardKinematics(self.model, self.data, q0)
        base0 = self.data.oMi[1]
        nominal = np.array([base0.actInv(self.data.oMf[f]).translation[:2] for f in self.foot_ids])
        self.foot_angles = foot_angles(nominal, self.p.foothold_angle)
        self.info = StepInfo(vertical_model=self.p.vertical_model)
        self.reset()

    def reset(self) -> None:
        """Forget everything learnt from previous ticks (a new run)."""
        self.gait.start_index = None
        self.gait.stop_index = None
        self._t_prev: float | None = None
        self._yaw_cmd = 0.0
        self._acc_filtered: np.ndarray | None = None
        self._vel_prev: tuple[float, np.ndarray] | None = None
        self._rigid_plane: np.ndarray | None = None
        self._interval: int | None = None
        self._stance_latch = np.zeros((self.n_feet, 3))
        self._lift_off = np.zeros((self.n_feet, 3))
        self._swing: dict[int, SwingTrajectory] = {}
        self._frozen_footholds: dict[int, np.ndarray] = {}
        self._touchdown_vertical: tuple[float, float] | None = None
        self._last_zmp: np.ndarray | None = None
        self.info = StepInfo(vertical_model=self.p.vertical_model)

    # ------------------------------------------------------------------ kinematics
    def _kinematics(
        self, q: np.ndarray, v: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Base rotation, foot centres and foot velocities (world) by forward kinematics."""
        pin.forwardKinematics(self.model, self.data, q, v)
        pin.updateFramePlacements(self.model, self.data)
        rot = self.data.oMi[1].rotation.copy()
        feet = np.empty((self.n_feet, 3))
        vel = np.empty((self.n_feet, 3))
        for i, f in enumerate(self.foot_ids):
            feet[i] = self.data.oMf[f].translation
            vel[i] = pin.getFrameVelocity(self.model, self.data, f, pin.LOCAL_WORLD_ALIGNED).linear
        return rot, feet, vel

    def _centre_plane(self, ground: np.ndarray) -> np.ndarray:
        """Plane of the foot-sphere centres standing on ``ground``."""
        out = np.array(ground, dtype=float)
        out[2] += self.p.foot_radius * math.sqrt(1.0 + ground[0] ** 2 + ground[1] ** 2)
        return out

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
            self._yaw_cmd = yaw_of(rot)
            if p.rigid_ground == "initial_plane":
                self._rigid_plane = ground_under_spheres(feet, p.foot_radius)
            else:
                self._rigid_plane = np.zeros(3)
            self._stance_latch[:] = feet
        # Gait and yaw command.
        moving = bool(np.max(np.abs(cmd)) > p.command_deadband)
        self.gait.update(t, moving)
        if self._t_prev is not None and self.gait.stepping_at(t):
            # Only the part of the tick since the first footstep turns the heading.
            t_first = self.gait.start_index * p.swing_duration
            self._yaw_cmd += cmd[2] * max(t - max(self._t_prev, t_first), 0.0)
        self._t_prev = t
        yaw_rate = cmd[2] if self.gait.stepping_at(t) else 0.0

        # Terrain this planner believes in.
        delta = 0.0
        if self.kind == "soft" and terrain is not None:
            ground = np.asarray(terrain["plane"], dtype=float)
            delta = max(float(terrain["delta_avg"]), 0.0)
        elif p.rigid_ground == "stance_feet":
            ground = ground_under_spheres(self._stance_latch, p.foot_radius)
        else:
            ground = self._rigid_plane
        centres = self._centre_plane(ground)
        normal = plane_normal(ground)

        if self.kind == "soft":
            h_com = base_height(
                p.base_height, p.base_height_max, delta, p.base_thickness, p.clearance_min
            )
            h_step = step_height(
                p.step_height, delta, p.step_height_gain, p.step_height_max_increase
            )
        else:
            h_com, h_step = p.base_height, p.step_height
        if p.pendulum_height == "measured":
            h_pend = max(
                float(base_pos[2] - plane_height(ground, base_pos[0], base_pos[1])), 0.25 * h_com
            )
        else:
            h_pend = h_com

        # Current ZMP from (6) with the measured (filtered) acceleration: the IMU's
        # specific force in world plus gravity, or the difference of the measured base
        # velocity between ticks.
        if p.zmp0_source == "velocity_difference":
            if self._vel_prev is None or t <= self._vel_prev[0]:
                acc = np.zeros(3)
            else:
                acc = (base_vel - self._vel_prev[1]) / (t - self._vel_prev[0])
            self._vel_prev = (t, base_vel.copy())
        else:
            acc = rot @ np.asarray(imu_acc, dtype=float) + np.array([0.0, 0.0, -GRAVITY])
        if self._acc_filtered is None:
            self._acc_filtered = acc.copy()
        else:
            self._acc_filtered = (
                p.acc_filter_beta * self._acc_filtered + (1.0 - p.acc_filter_beta) * acc
            )
        time_varying = (
            self.kind == "soft"
            and p.vertical_model == "time_varying"
            and terrain is not None
            and float(terrain.get("kp_est", 0.0)) > p.min_terrain_stiffness
        )

        # Footstep bookkeeping at each new grid interval: latch stance feet, lift-offs.
        contact_now = self.gait.contact_at(t)
        k = self.gait.grid_index(t)
        if k != self._interval:
            self._interval = k
            self._stance_latch[contact_now] = feet[contact_now]
            self._swing.clear()
            self._frozen_footholds.clear()
            self._lift_off = feet.copy()
            if time_varying and self.gait.stepping_at(t):
                self._touchdown_vertical = self._vertical_state(
                    terrain, feet_vel, contact_now, normal
                )

        if p.zmp0_source == "stance_feet":
            zmp0 = feet[contact_now, :2].mean(axis=0)
        else:
            g_eff = GRAVITY + (self._acc_filtered[2] if time_varying else 0.0)
            zmp0 = base_pos[:2] - h_pend * self._acc_filtered[:2] / max(g_eff, 0.1 * GRAVITY)

        # Step models: the rest of the current footstep, then N footsteps.
        t_rem = self.gait.remaining(t)
        if time_varying:
            kp, kd = float(terrain["kp_est"]), max(float(terrain.get("kd_est", 0.0)), 0.0)
            n_now = int(contact_now.sum())
            d_now, dd_now = self._vertical_state(terrain, feet_vel, contact_now, normal)
            current = StepModel.time_varying(
                t_rem, h_pend, n_now * kp, n_now * kd, self.mass, d_now, dd_now, p.vertical_substeps
            )
            n_step = self.n_feet - len(self.pairs[0])
            if self._touchdown_vertical is None:
                td = (self.mass * GRAVITY / (n_step * kp), 0.0)  # equilibrium until seen
            else:
                td = self._touchdown_vertical
            future = StepModel.time_varying(
                p.swing_duration,
                h_pend,
                n_step * kp,
                n_step * kd,
                self.mass,
                td[0],
                td[1],
                p.vertical_substeps,
            )
        else:
            current = StepModel.linear(t_rem, h_pend)
            future = StepModel.linear(p.swing_duration, h_pend)
        futures = [future] * p.horizon

        # Desired velocity per footstep: the heading-frame command rotated by the yaw
        # command at the end of that footstep.
        v_des = np.array(
            [
                rotate_heading(cmd[:2], self._yaw_cmd + yaw_rate * (t_rem + i * p.swing_duration))
                for i in range(1, p.horizon + 1)
            ]
        )
        if not moving:
            v_des[:] = 0.0
        state_now = np.array([[base_pos[0], base_vel[0]], [base_pos[1], base_vel[1]]])
        # First footstep from standing: its stance pair is already down, so its ZMP is
        # their midpoint rather than a free variable.
        zmp1_fixed = None
        t0 = self.gait.step_start(t)
        first_pair = self.gait.swing_pair_at(t0 + 1.5 * p.swing_duration)
        if not self.gait.stepping_at(t) and first_pair is not None:
            support = [f for f in range(self.n_feet) if f not in first_pair]
            zmp1_fixed = feet[support, :2].mean(axis=0)
        sol = self.mpc.solve(state_now, zmp0, current, futures, v_des, zmp1_fixed)
        if sol.found:
            zmp = sol.zmp
            self._last_zmp = zmp.copy()
        else:
            self.info.mpc_failures += 1
            zmp = np.tile(zmp0, (p.horizon + 1, 1))
            zmp[0] = zmp0
        self.info.mpc = sol
        self.info.zmp0 = zmp0
        self.info.t_rem = t_rem
        self.info.pendulum_height = h_pend
        self.info.plane = ground.copy()
        self.info.current_model = current
        self.info.future_model = future

        # Footholds (20): each foot lands at the end of the footstep in which it next
        # swings, around the ZMP of the footstep after it.
        next_swing = np.full(self.n_feet, -1)
        for j in range(p.horizon + 1):
            pair = self.gait.swing_pair_at(t0 + (j + 0.5) * p.swing_duration)
            if pair is None:
                continue
            for f in pair:
                if next_swing[f] < 0:
                    next_swing[f] = j
        footholds = np.empty((self.n_feet, 3))
        for f in range(self.n_feet):
            j = int(next_swing[f])
            if j < 0:  # standing with no step scheduled: the stance (20) around u_1
                i_zmp, t_land = 1, t
            else:
                i_zmp, t_land = min(j + 1, p.horizon), t0 + (j + 1) * p.swing_duration
            yaw_land = self._yaw_cmd + yaw_rate * (t_land - t)
            xy = footholds_xy(zmp[i_zmp], yaw_land, p.foothold_radius, self.foot_angles[f : f + 1])[
                0
            ]
            footholds[f, :2] = xy
            footholds[f, 2] = plane_height(centres, xy[0], xy[1]) - p.touchdown_depth
        phase_now = self.gait.phase(t)
        swing_now = self.gait.swing_pair_at(t) or ()
        for f in swing_now:
            if phase_now >= p.foothold_freeze_phase and f in self._frozen_footholds:
                footholds[f] = self._frozen_footholds[f]
            else:
                self._frozen_footholds[f] = footholds[f].copy()

        # Swing splines of the feet in the air now, re-planned from the reference state.
        t_end = t0 + p.swing_duration
        for f in swing_now:
            if f in self._swing:
                pos, vel, _ = self._swing[f].evaluate(t)
            else:
                pos, vel = self._lift_off[f], np.zeros(3)
            self._swing[f] = self._make_swing(t, t0, pos, vel, footholds[f], centres, h_step)

        out = self._sample(
            t,
            base_pos,
            base_vel,
            zmp,
            current,
            future,
            t0,
            t_end,
            footholds,
            centres,
            ground,
            normal,
            h_com,
            h_step,
            feet,
            yaw_rate,
        )
        out.update(
            footholds=footholds,
            zmp=zmp.copy(),
            step_height=float(h_step),
            base_height=float(h_com),
            cmd_vel=cmd.copy(),
            kind=self.kind,
        )
        return out

    # ------------------------------------------------------------------ helpers
    def _vertical_state(
        self, terrain: dict[str, Any], feet_vel: np.ndarray, contact: np.ndarray, normal: np.ndarray
    ) -> tuple[float, float]:
        """SBIP vertical state (delta, deltadot) of the stance feet.

        The rate is ``-n . v_foot`` (forward kinematics) averaged over the stance feet. The
        penetration is, with ``vertical_state = "penetration"``, the estimator's mean
        stance penetration (measured from each foot's scheduled touchdown, so it starts at
        0 even for a foot that landed early); with ``"force"`` (default) the one that makes
        the model's force ``k delta + d deltadot`` equal the measured total normal force
        ``m n . (a + g)`` (filtered IMU), which is what enters (6).
        """
        if not contact.any():
            return 0.0, 0.0
        dd = float(-(feet_vel[contact] @ normal).mean())
        if self.p.vertical_state == "force" and self._acc_filtered is not None:
            n = int(contact.sum())
            kp = float(terrain["kp_est"])
            kd = max(float(terrain.get("kd_est", 0.0)), 0.0)
            force = self.mass * float(normal @ (self._acc_filtered + np.array([0.0, 0.0, GRAVITY])))
            return max((force - n * kd * dd) / (n * kp), 0.0), dd
        pen = np.asarray(terrain.get("penetration", np.zeros(self.n_feet)), dtype=float)
        return float(pen[contact].mean()), dd

    def _make_swing(
        self,
        t: float,
        t_lift: float,
        pos: np.ndarray,
        vel: np.ndarray,
        foothold: np.ndarray,
        centres: np.ndarray,
        h_step: float,
    ) -> SwingTrajectory:
        p = self.p
        mid = 0.5 * (np.asarray(pos[:2]) + foothold[:2])
        z_apex = plane_height(centres, mid[0], mid[1]) + h_step
        return SwingTrajectory(
            t,
            t_lift,
            p.swing_duration,
            pos,
            vel,
            foothold[:2],
            z_apex,
            foothold[2],
            -p.touchdown_velocity,
            p.swing_horizontal_fraction,
        )

    def _sample(
        self,
        t: float,
        base_pos: np.ndarray,
        base_vel: np.ndarray,
        zmp: np.ndarray,
        current: StepModel,
        future: StepModel,
        t0: float,
        t_end: float,
        footholds: np.ndarray,
        centres: np.ndarray,
        ground: np.ndarray,
        normal: np.ndarray,
        h_com: float,
        h_step: float,
        feet: np.ndarray,
        yaw_rate: float,
    ) -> dict[str, Any]:
        """Sample the generalized trajectory at 1/control_hz from ``t``."""
        p = self.p
        n, nf = p.n_samples, self.n_feet
        ts = t + p.control_dt * np.arange(n)
        bp = np.empty((n, 3))
        bv = np.empty((n, 3))
        ba = np.empty((n, 3))
        quat = np.empty((n, 4))
        omega = np.zeros((n, 3))
        fp = np.empty((n, nf, 3))
        fv = np.zeros((n, nf, 3))
        fa = np.zeros((n, nf, 3))
        contact = np.empty((n, nf), dtype=bool)
        phase = np.empty(n)
        s_now = np.array([[base_pos[0], base_vel[0]], [base_pos[1], base_vel[1]]])
        # CoM state at the end of the current footstep and after each later one.
        ends = [None] * (p.horizon + 1)
        a0, b0 = current.matrices()
        ends[0] = s_now @ a0.T + np.outer(zmp[0], b0)
        af, bf = future.matrices()
        for j in range(1, p.horizon + 1):
            ends[j] = ends[j - 1] @ af.T + np.outer(zmp[j], bf)
        next_swings: dict[int, SwingTrajectory] = {}
        orient = self.kind == "soft" and p.orient_to_terrain
        z_axis = normal if orient else np.array([0.0, 0.0, 1.0])
        for k, tk in enumerate(ts):
            j = self.gait.grid_index(tk) - self.gait.grid_index(t)
            c = self.gait.contact_at(tk)
            contact[k] = c
            phase[k] = self.gait.phase(tk)
            stepping = self.gait.stepping_at(tk)
            # Feet.
            for f in range(nf):
                if j == 0:
                    if c[f]:
                        fp[k, f] = self._stance_latch[f]
                    else:
                        fp[k, f], fv[k, f], fa[k, f] = self._swing[f].evaluate(tk)
                else:
                    landed = f in self._swing  # swinging now: on its foothold afterwards
                    if c[f]:
                        fp[k, f] = footholds[f] if landed else self._stance_latch[f]
                    else:
                        if f not in next_swings:
                            start = footholds[f] if landed else self._stance_latch[f]
                            t_lift = t0 + j * p.swing_duration
                            next_swings[f] = self._make_swing(
                                t_lift, t_lift, start, np.zeros(3), footholds[f], centres, h_step
                            )
                        fp[k, f], fv[k, f], fa[k, f] = next_swings[f].evaluate(tk)
            # Base.
            if stepping:
                jj = min(j, p.horizon)
                if jj == 0:
                    model, tau, s_start = current, tk - t, s_now
                else:
                    model, tau, s_start = future, tk - (t0 + jj * p.swing_duration), ends[jj - 1]
                am, bm = model.matrices(tau)
                s = s_start @ am.T + np.outer(zmp[jj], bm)
                bp[k, :2] = s[:, 0]
                bv[k, :2] = s[:, 1]
                ba[k, :2] = model.omega2_at(tau) * (s[:, 0] - zmp[jj])
                yaw = self._yaw_cmd + yaw_rate * (tk - t)
                omega[k] = yaw_rate * z_axis
            else:
                bp[k, :2] = fp[k, c, :2].mean(axis=0)
                bv[k, :2] = 0.0
                ba[k, :2] = 0.0
                yaw = self._yaw_cmd + yaw_rate * max(min(tk, t_end) - t, 0.0)
            bp[k, 2] = plane_height(ground, bp[k, 0], bp[k, 1]) + h_com
            bv[k, 2] = ground[0] * bv[k, 0] + ground[1] * bv[k, 1]
            ba[k, 2] = ground[0] * ba[k, 0] + ground[1] * ba[k, 1]
            if orient:
                quat[k] = quaternion_from_matrix(base_rotation(yaw, normal))
            else:  # level base: a rotation about world z
                quat[k] = (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))
        return {
            "t": ts,
            "base_position": bp,
            "base_velocity": bv,
            "base_acceleration": ba,
            "base_orientation": quat,
            "base_angular_velocity": omega,
            "foot_positions": fp,
            "foot_velocities": fv,
            "foot_accelerations": fa,
            "contact": contact,
            "phase": phase,
        }
