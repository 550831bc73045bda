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
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from sbip.model.plane import ground_under_spheres, plane_height
from sbip.model.robot_model import build_robot_model
from sbip_planner import kernels
from sbip_planner.gait import TrotGait, pair_indices
from sbip_planner.lip import GRAVITY, StepModel
from sbip_planner.mpc import FootstepMpc, MpcSettings, MpcSolution
from sbip_planner.trajectory import (
    SWING_SIZE,
    SwingTrajectory,
    base_height,
    base_rotation,
    foot_angles,
    quaternion_from_matrix,
    step_height,
    yaw_of,
)

KINDS = ("soft", "rigid")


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
        kind = kind or p["kind"]
        if kind not in KINDS:
            raise ValueError(f"planner kind must be one of {KINDS}, got {kind!r}")
        control_hz = float(cfg["rates"]["control_hz"])
        mpc_hz = float(cfg["rates"]["mpc_hz"])
        # Cover plan_mpc_periods MPC periods plus the configured plan latency, so a
        # consumer that holds a plan that long can still interpolate.
        span = float(p["plan_mpc_periods"]) / mpc_hz + float(cfg["latency"]["plan"])
        n_samples = int(math.ceil(span * control_hz - 1e-9)) + 1
        # Ranges and choices are checked once, when the config is resolved.
        freeze = float(p["foothold_freeze_phase"])
        horizontal = float(p["swing_horizontal_fraction"])
        # A foothold stops moving once the foot holds it horizontally.
        freeze = min(freeze, horizontal)
        beta = float(p["acc_filter_beta"])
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
            touchdown_velocity=float(p["touchdown_velocity"]),
            swing_horizontal_fraction=horizontal,
            foothold_radius=float(p["foothold_radius"]),
            foothold_angle=float(p["foothold_angle"]),
            foothold_freeze_phase=freeze,
            foot_radius=float(cfg["robot"]["foot_radius"]),
            vertical_model=p["vertical_model"],
            vertical_substeps=int(p["vertical_substeps"]),
            vertical_state=p["vertical_state"],
            pendulum_height=p["pendulum_height"],
            zmp0_source=p["zmp0_source"],
            acc_filter_beta=beta,
            rigid_ground=p["rigid_ground"],
            orient_to_terrain=bool(p["orient_to_terrain"]),
            command_deadband=float(p["command_deadband"]),
            min_terrain_stiffness=float(p["min_terrain_stiffness"]),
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


@dataclass(slots=True)
class TerrainBelief:
    """The ground a planner step plans on, and the heights it plans with.

    Attributes:
        ground: contact plane [a, b, c] (z = a x + b y + c, world).
        centres: the plane of the foot-sphere centres standing on it.
        normal: its unit normal [3].
        h_com: CoM height above it (18)-(19) [m].
        h_step: swing apex above it (21) [m].
        h_pend: the pendulum's height [m] (h_com, or measured).
    """

    ground: np.ndarray
    centres: np.ndarray
    normal: np.ndarray
    h_com: float
    h_step: float
    h_pend: float


@dataclass(slots=True)
class SampleInputs:
    """What the trajectory sampling of one step reads (besides the planner's state).

    Attributes:
        t: time of the state [s].
        base_pos, base_vel: measured base position and velocity (world) [3].
        zmp: the MPC's ZMPs of the current and the next footsteps [horizon + 1, 2].
        current, future: the pendulum models of the current and the later footsteps.
        t0, t_end: start and end of the current footstep [s].
        footholds: [n_feet, 3] touchdown targets.
        terrain: the step's terrain belief.
        yaw_rate: the heading's rate while stepping [rad/s].
    """

    t: float
    base_pos: np.ndarray
    base_vel: np.ndarray
    zmp: np.ndarray
    current: StepModel
    future: StepModel
    t0: float
    t_end: float
    footholds: np.ndarray
    terrain: TerrainBelief
    yaw_rate: float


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
        self.gait.compiled = kernels.schedule
        self.mpc = FootstepMpc(MpcSettings.from_config(cfg))
        # Foot angles of (20) from the standing pose, so names and order do not matter.
        q0 = self.robot.q_standing
        pin.framesForwardKinematics(self.model, self.data, q0)
        base0 = self.data.oMi[1]
        nominal = np.array([base0.actInv(self.data.oMf[f]).translation[:2] for f in self.foot_ids])
        self.foot_angles = foot_angles(nominal, self.p.foothold_angle)
        self.info = StepInfo(vertical_model=self.p.vertical_model)
        # Workspaces reused every tick (nothing returned or kept refers to them).
        nf = self.n_feet
        self._feet = np.empty((nf, 3))
        self._feet_vel = np.empty((nf, 3))
        self._swing_table = np.zeros((nf, SWING_SIZE))  # the swings under way, packed
        self._next_table = np.zeros((nf, SWING_SIZE))  # the next footstep's, per plan
        self._stance_later = np.empty((nf, 3))
        self._sample_steps = np.arange(self.p.n_samples)
        self._future: tuple[tuple, StepModel] | None = None
        self._z_axis = np.array([0.0, 0.0, 1.0])
        self._no_states = np.zeros((0, 2, 2))
        self._no_zmp = np.zeros((0, 2))
        self._no_rates = np.zeros(0)
        kernels.warm_up(self.p.n_samples, nf)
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
            self._first_tick(rot, feet)
        moving, yaw_rate = self._gait_and_yaw(t, cmd)
        belief = self._terrain_belief(terrain, base_pos)
        self._filter_acceleration(t, rot, base_vel, imu_acc)
        time_varying = (
            self.kind == "soft"
            and p.vertical_model == "time_varying"
            and terrain is not None
            and float(terrain.get("kp_est", 0.0)) > p.min_terrain_stiffness
        )
        contact_now = self.gait.contact_at(t)
        self._footstep_bookkeeping(t, feet, feet_vel, contact_now, terrain, belief, time_varying)
        zmp0 = self._zmp0(feet, contact_now, base_pos, belief.h_pend, time_varying)
        t_rem = self.gait.remaining(t)
        current, future = self._step_models(
            t_rem, belief, terrain, feet_vel, contact_now, time_varying
        )
        t0 = self.gait.step_start(t)
        zmp = self._solve_zmp(
            t, t0, t_rem, cmd, moving, yaw_rate, base_pos, base_vel, feet, zmp0, current, future
        )
        self.info.zmp0 = zmp0
        self.info.t_rem = t_rem
        self.info.pendulum_height = belief.h_pend
        self.info.plane = belief.ground.copy()
        self.info.current_model = current
        self.info.future_model = future
        swing_now = self.gait.swing_pair_at(t) or ()
        footholds = self._footholds(t, t0, zmp, yaw_rate, belief.centres, swing_now)
        self._replan_swings(t, t0, footholds, belief, swing_now)
        out = self._sample(
            SampleInputs(
                t, base_pos, base_vel, zmp, current, future, t0, t0 + p.swing_duration,
                footholds, belief, yaw_rate,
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
        p = self.p
        self._yaw_cmd = yaw_of(rot)
        if p.rigid_ground == "initial_plane":
            self._rigid_plane = ground_under_spheres(feet, p.foot_radius)
        else:
            self._rigid_plane = np.zeros(3)
        self._stance_latch[:] = feet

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

    def _terrain_belief(
        self, terrain: dict[str, Any] | None, base_pos: np.ndarray
    ) -> TerrainBelief:
        """The ground this planner believes in (see the module doc) and the heights it
        plans with: CoM (18)-(19) and step height (21) for SP, nominal for RP."""
        p = self.p
        delta = 0.0
        if self.kind == "soft" and terrain is not None:
            ground = np.ascontiguousarray(terrain["plane"], dtype=float)
            delta = max(float(terrain["delta_avg"]), 0.0)
        elif p.rigid_ground == "stance_feet":
            ground = ground_under_spheres(self._stance_latch, p.foot_radius)
        else:
            ground = self._rigid_plane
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
        return TerrainBelief(
            ground, self._centre_plane(ground), _plane_normal(ground), h_com, h_step, h_pend
        )

    def _filter_acceleration(
        self, t: float, rot: np.ndarray, base_vel: np.ndarray, imu_acc: np.ndarray
    ) -> None:
        """Filter the measured base acceleration (for the current ZMP (6)): the IMU's
        specific force in world plus gravity, or the difference of the measured base
        velocity between ticks."""
        p = self.p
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
        self._stance_latch[contact_now] = feet[contact_now]
        self._swing.clear()
        self._frozen_footholds.clear()
        self._lift_off = feet.copy()
        if time_varying and self.gait.stepping_at(t):
            self._touchdown_vertical = self._vertical_state(
                terrain, feet_vel, contact_now, belief.normal
            )

    def _zmp0(
        self,
        feet: np.ndarray,
        contact_now: np.ndarray,
        base_pos: np.ndarray,
        h_pend: float,
        time_varying: bool,
    ) -> np.ndarray:
        """The current ZMP: the stance feet's centre, or (6) with the filtered
        acceleration."""
        if self.p.zmp0_source == "stance_feet":
            return _mean_rows(feet[contact_now, :2])
        acc = self._acc_filtered
        g_eff = GRAVITY + (acc[2] if time_varying else 0.0)
        return base_pos[:2] - h_pend * acc[:2] / max(g_eff, 0.1 * GRAVITY)

    def _step_models(
        self,
        t_rem: float,
        belief: TerrainBelief,
        terrain: dict[str, Any] | None,
        feet_vel: np.ndarray,
        contact_now: np.ndarray,
        time_varying: bool,
    ) -> tuple[StepModel, StepModel]:
        """The pendulum of the rest of the current footstep and of the future ones:
        linearised, or with the terrain's vertical mass-spring-damper (8)."""
        p, h_pend = self.p, belief.h_pend
        if not time_varying:
            return StepModel.linear(t_rem, h_pend), self._future_model((p.swing_duration, h_pend))
        kp, kd = float(terrain["kp_est"]), max(float(terrain.get("kd_est", 0.0)), 0.0)
        n_now = int(contact_now.sum())
        d_now, dd_now = self._vertical_state(terrain, feet_vel, contact_now, belief.normal)
        current = StepModel.time_varying(
            t_rem, h_pend, n_now * kp, n_now * kd, self.mass, d_now, dd_now, p.vertical_substeps
        )
        n_step = self.n_feet - len(self.pairs[0])
        if self._touchdown_vertical is None:
            td = (self.mass * GRAVITY / (n_step * kp), 0.0)  # equilibrium until seen
        else:
            td = self._touchdown_vertical
        future = self._future_model(
            (
                p.swing_duration,
                h_pend,
                n_step * kp,
                n_step * kd,
                self.mass,
                td[0],
                td[1],
                p.vertical_substeps,
            )
        )
        return current, future

    def _solve_zmp(
        self,
        t: float,
        t0: float,
        t_rem: float,
        cmd: np.ndarray,
        moving: bool,
        yaw_rate: float,
        base_pos: np.ndarray,
        base_vel: np.ndarray,
        feet: np.ndarray,
        zmp0: np.ndarray,
        current: StepModel,
        future: StepModel,
    ) -> np.ndarray:
        """The footstep MPC: the ZMP of the current and the next ``horizon`` footsteps
        ([horizon + 1, 2]); the current ZMP held when it fails."""
        p = self.p
        # Desired velocity per footstep: the heading-frame command rotated by the yaw
        # command at the end of that footstep (rotate_heading, inlined).
        v_des = np.zeros((p.horizon, 2))
        if moving:
            c0, c1 = cmd[0], cmd[1]
            for i in range(1, p.horizon + 1):
                yaw = self._yaw_cmd + yaw_rate * (t_rem + i * p.swing_duration)
                c, s = math.cos(yaw), math.sin(yaw)
                v_des[i - 1] = (c * c0 - s * c1, s * c0 + c * c1)
        state_now = np.array([[base_pos[0], base_vel[0]], [base_pos[1], base_vel[1]]])
        # First footstep from standing: its stance pair is already down, so its ZMP is
        # their midpoint rather than a free variable.
        zmp1_fixed = None
        first_pair = self.gait.swing_pair_at(t0 + 1.5 * p.swing_duration)
        if not self.gait.stepping_at(t) and first_pair is not None:
            support = [f for f in range(self.n_feet) if f not in first_pair]
            zmp1_fixed = _mean_rows(feet[support, :2])
        sol = self.mpc.solve(state_now, zmp0, current, [future] * p.horizon, v_des, zmp1_fixed)
        self.info.mpc = sol
        if sol.found:
            self._last_zmp = sol.zmp.copy()
            return sol.zmp
        self.info.mpc_failures += 1
        zmp = np.tile(zmp0, (p.horizon + 1, 1))
        zmp[0] = zmp0
        return zmp

    def _footholds(
        self,
        t: float,
        t0: float,
        zmp: np.ndarray,
        yaw_rate: float,
        centres: np.ndarray,
        swing_now: tuple[int, ...],
    ) -> np.ndarray:
        """Footholds (20) [n_feet, 3]: each foot lands at the end of the footstep in which
        it next swings, around the ZMP of the footstep after it; a swinging foot's is
        frozen late in its swing."""
        p, nf = self.p, self.n_feet
        next_swing = [-1] * nf
        for j in range(p.horizon + 1):
            pair = self.gait.swing_pair_at(t0 + (j + 0.5) * p.swing_duration)
            if pair is None:
                continue
            for f in pair:
                if next_swing[f] < 0:
                    next_swing[f] = j
        i_zmp = [1] * nf
        yaw_land = np.empty(nf)
        for f in range(nf):
            j = next_swing[f]
            if j < 0:  # standing with no step scheduled: the stance (20) around u_1
                t_land = t
            else:
                i_zmp[f], t_land = min(j + 1, p.horizon), t0 + (j + 1) * p.swing_duration
            yaw_land[f] = self._yaw_cmd + yaw_rate * (t_land - t)
        ang = yaw_land + self.foot_angles
        circle = np.empty((nf, 2))
        circle[:, 0] = np.cos(ang)
        circle[:, 1] = np.sin(ang)
        xy = zmp[i_zmp] + p.foothold_radius * circle
        footholds = np.empty((nf, 3))
        footholds[:, :2] = xy
        footholds[:, 2] = (
            centres[0] * xy[:, 0] + centres[1] * xy[:, 1] + centres[2] - p.touchdown_depth
        )
        phase_now = self.gait.phase(t)
        for f in swing_now:
            if phase_now >= p.foothold_freeze_phase and f in self._frozen_footholds:
                footholds[f] = self._frozen_footholds[f]
            else:
                self._frozen_footholds[f] = footholds[f].copy()
        return footholds

    def _replan_swings(
        self,
        t: float,
        t0: float,
        footholds: np.ndarray,
        belief: TerrainBelief,
        swing_now: tuple[int, ...],
    ) -> None:
        """Swing splines of the feet in the air now, re-planned from the reference state."""
        for f in swing_now:
            if f in self._swing:
                pos, vel = np.empty(3), np.empty(3)
                kernels.evaluate_swing_compiled(
                    self._swing_table[f], float(t), pos, vel, np.empty(3)
                )
            else:
                pos, vel = self._lift_off[f], np.zeros(3)
            self._swing[f] = self._make_swing(
                t, t0, pos, vel, footholds[f], belief.centres, belief.h_step,
                self._swing_table[f],
            )  # fmt: skip

    def _future_model(self, args: tuple) -> StepModel:
        """The future footsteps' model, rebuilt only when its arguments change.

        ``(duration, height)`` is the linearised model, a longer tuple the time-varying
        one; the cache compares the arguments bit for bit, so a hit is the same model.
        """
        key = struct.pack(f"{len(args)}d", *args)
        if self._future is None or self._future[0] != key:
            if len(args) == 2:
                model = StepModel.linear(*args)
            else:
                model = StepModel.time_varying(*args[:-1], int(args[-1]))
            self._future = (key, model)
        return self._future[1]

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
        params: np.ndarray | None = None,
    ) -> SwingTrajectory:
        p = self.p
        mid_x = 0.5 * (pos[0] + foothold[0])
        mid_y = 0.5 * (pos[1] + foothold[1])
        z_apex = centres[0] * mid_x + centres[1] * mid_y + centres[2] + h_step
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
            params,
        )

    def _sample(self, inp: SampleInputs) -> dict[str, Any]:
        """Sample the generalized trajectory at 1/control_hz from ``inp.t``.

        Vectorised over the samples (feet by the compiled kernel, base by stacked numpy);
        element by element the same operations as the per-sample loop it replaces.
        """
        p, t, belief = self.p, inp.t, inp.terrain
        n = p.n_samples
        ts = t + p.control_dt * self._sample_steps
        k_idx, stepping, contact, phase = self.gait.schedule(ts)
        j = k_idx - self.gait.grid_index(t)
        fp, fv, fa = self._sample_feet(inp, ts, j, contact)
        s, u, w2 = self._pendulum_states(inp, ts, j, stepping)
        bp = np.empty((n, 3))
        bv = np.empty((n, 3))
        ba = np.empty((n, 3))
        quat = np.empty((n, 4))
        omega = np.empty((n, 3))
        yaw = np.empty(n)
        orient = self.kind == "soft" and p.orient_to_terrain
        normal = belief.normal
        # (a copy: a decoded terrain's array is read-only, and a read-only argument would
        # compile a second kernel signature at the first tick that passes one)
        ground = np.array(belief.ground, dtype=float)
        kernels.fill_base(
            ts, stepping, s, u, w2, fp, float(t), float(inp.t_end), float(self._yaw_cmd),
            float(inp.yaw_rate), ground, float(belief.h_com),
            normal if orient else self._z_axis, not orient, bp, bv, ba, quat, omega, yaw,
        )  # fmt: skip
        if orient:
            for k, yk in enumerate(yaw):
                quat[k] = quaternion_from_matrix(base_rotation(yk, normal))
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

    def _sample_feet(
        self, inp: SampleInputs, ts: np.ndarray, j: np.ndarray, contact: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Foot positions, velocities, accelerations at the samples [n, n_feet, 3]. A foot
        swinging now stands on its foothold in later footsteps; the next swing of a foot
        lifts off at the start of the first later footstep it swings in."""
        p, nf, footholds = self.p, self.n_feet, inp.footholds
        n = ts.size
        later = j != 0
        stance_later = self._stance_later
        swinging = self._swing
        for f in range(nf):
            stance_later[f] = footholds[f] if f in swinging else self._stance_latch[f]
        if later.any():
            swing_later = later[:, None] & ~contact
            for f in range(nf):
                ks = np.flatnonzero(swing_later[:, f])
                if ks.size:
                    t_lift = inp.t0 + int(j[ks[0]]) * p.swing_duration
                    self._make_swing(
                        t_lift, t_lift, stance_later[f], np.zeros(3), footholds[f],
                        inp.terrain.centres, inp.terrain.h_step, self._next_table[f],
                    )  # fmt: skip
        fp = np.empty((n, nf, 3))
        fv = np.empty((n, nf, 3))
        fa = np.empty((n, nf, 3))
        kernels.sample_feet(
            ts, later, contact, self._stance_latch, stance_later, self._swing_table,
            self._next_table, fp, fv, fa,
        )  # fmt: skip
        return fp, fv, fa

    def _pendulum_states(
        self, inp: SampleInputs, ts: np.ndarray, j: np.ndarray, stepping: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CoM states [m, 2 axes, (position, velocity)], ZMPs [m, 2] and pendulum rates
        omega^2 [m] of the m stepping samples, by stacked numpy (BLAS products as in the
        per-sample code; the closed-form flows by the compiled kernel)."""
        p, t, zmp, current, future = self.p, inp.t, inp.zmp, inp.current, inp.future
        st = np.flatnonzero(stepping)
        m = st.size
        if not m:
            return self._no_states, self._no_zmp, self._no_rates
        s_now = np.array([[inp.base_pos[0], inp.base_vel[0]], [inp.base_pos[1], inp.base_vel[1]]])
        jj = np.minimum(j[st], p.horizon)
        jj_list = jj.tolist()
        # CoM state at the end of the current footstep and after each later one (as far as
        # the samples reach).
        ends: list[np.ndarray] = []
        if jj_list[-1] > 0:
            a0, b0 = current.matrices()
            ends.append(s_now @ a0.T + np.outer(zmp[0], b0))
            af, bf = future.matrices()
            for jx in range(1, jj_list[-1]):
                ends.append(ends[jx - 1] @ af.T + np.outer(zmp[jx], bf))
        tk = ts[st]
        # The samples in the current footstep come first (jj is non-decreasing).
        n_cur = jj_list.count(0)
        flows = np.empty((m, 2, 2))
        b = np.empty((m, 2))
        w2 = np.empty(m)
        for model, lo, hi, taus in (
            (current, 0, n_cur, tk[:n_cur] - t),
            (future, n_cur, m, tk[n_cur:] - (inp.t0 + jj[n_cur:] * p.swing_duration)),
        ):
            if hi == lo:
                continue
            if model.constant:  # closed form, compiled (StepModel.flows' arithmetic)
                w = math.sqrt(max(model.omega2[0], 0.0))
                kernels.pendulum_flows(taus, w, model.duration, flows[lo:hi], b[lo:hi])
                w2[lo:hi] = float(model.omega2[0])
            else:
                f, w2_f = model.flows(taus.tolist())
                flows[lo:hi] = f
                w2[lo:hi] = w2_f
                b[lo:hi, 0] = 1.0 - f[:, 0, 0]
                b[lo:hi, 1] = -f[:, 1, 0]
        s_start = np.array([s_now if jx == 0 else ends[jx - 1] for jx in jj_list])
        u = zmp[jj]
        s = np.matmul(s_start, flows.transpose(0, 2, 1)) + u[:, :, None] * b[:, None, :]
        return s, u, w2


def _plane_normal(plane: np.ndarray) -> np.ndarray:
    """``sbip.model.plane.plane_normal`` without ``np.linalg.norm``'s checks (the same dot and
    square root, so the same value)."""
    n = np.array([-plane[0], -plane[1], 1.0])
    return n / math.sqrt(n.dot(n))


def _mean_rows(rows: np.ndarray) -> np.ndarray:
    """``rows.mean(axis=0)`` without its Python wrapper: the same sum, divided by the count."""
    return np.add.reduce(rows, axis=0) / rows.shape[0]
