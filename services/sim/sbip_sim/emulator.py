"""The hardware emulator core: MuJoCo plant, our terrain, joint drives. No I/O.

``Emulator.step_control`` plays one control period: physics_hz / control_hz physics steps
with the command held (zero-order hold). The drives add the joint PD of the command at
the physics rate (tau + kp (q_des - q) + kd (v_des - v)) and clamp to
``robot.torque_limit``. Without a valid command the drives go to safe mode: pure joint
damping ``-sim.damping_gain * v``.

``state()`` is what the hardware gives (encoders, IMU, motion capture), in Pinocchio
conventions; ``truth()`` is the ground truth for KPIs (never read by controllers).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import mujoco
import numpy as np

from sbip_sim import kernels
from sbip_sim.contact import TerrainContact
from sbip_sim.model import SimModel, build_sim_model, incline_quat_wxyz
from sbip_sim.terrain import Terrain, TerrainParams

JOINT_FIELDS = ("q_des", "v_des", "kp", "kd")
KERNELS = ("compiled", "reference")

log = logging.getLogger("sbip")


class SimulationDivergedError(RuntimeError):
    """The physics produced a non-finite state (or one beyond ``kernels.MAX_STATE``)."""


def validate_command(command: Any, n_joints: int) -> str | None:
    """Return why ``command`` cannot be applied, or None if it can.

    A command needs a finite ``tau`` of ``n_joints`` values; the optional PD fields
    (q_des, v_des, kp, kd) must have the same shape and be finite, and gains >= 0.
    """
    if command is None:
        return "no command"
    if not isinstance(command, dict) or "tau" not in command:
        return "command has no tau"
    if _valid_float_arrays(command, n_joints):
        return None
    # The reference checks, which also word the reason.
    for key in ("tau", *JOINT_FIELDS):
        value = command.get(key)
        if value is None:
            continue
        array = np.asarray(value, dtype=float)
        if array.shape != (n_joints,):
            return f"command {key} has shape {array.shape}, expected ({n_joints},)"
        if not np.all(np.isfinite(array)):
            return f"command {key} is not finite"
        if key in ("kp", "kd") and np.any(array < 0.0):
            return f"command {key} has negative gains"
    return None


_ABSENT: dict[int, np.ndarray] = {}


def _valid_float_arrays(command: dict[str, Any], n_joints: int) -> bool:
    """True if every field is a float64 array of n_joints finite values (gains >= 0): one
    compiled check. False also for anything else (lists, other dtypes), which
    the reference checks then accept or reject."""
    if kernels.load_error() is not None:
        return False
    # One buffer, one compiled signature (decoded arrays are read-only views).
    buffer = _ABSENT.get(n_joints)
    if buffer is None:
        buffer = _ABSENT[n_joints] = np.zeros((5, n_joints))
    for row, key in enumerate(("tau", *JOINT_FIELDS)):
        value = command.get(key)
        if value is None:
            buffer[row] = 0.0
        elif type(value) is np.ndarray and value.dtype == np.float64 and value.ndim == 1:
            if value.shape[0] != n_joints:
                return False
            buffer[row] = value
        else:
            return False
    return bool(kernels.command_finite(buffer))


class Emulator:
    """MuJoCo emulator of one robot on the configured terrain.

    Args:
        cfg: resolved configuration (``sbip.config.layers.resolve``).
        sim_model: a prebuilt plant (for tests that reuse one).
    """

    def __init__(self, cfg: dict[str, Any], sim_model: SimModel | None = None) -> None:
        self.cfg = cfg
        self.sim_model = sim_model if sim_model is not None else build_sim_model(cfg)
        sm = self.sim_model
        self.model = sm.mj_model
        self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        self.data = mujoco.MjData(self.model)
        sim = cfg["sim"]
        self.physics_hz = float(cfg["rates"]["physics_hz"])
        self.dt = 1.0 / self.physics_hz
        self.dt_ns = round(1e9 / self.physics_hz)
        if abs(self.dt_ns - 1e9 / self.physics_hz) > 1e-6:
            raise ValueError(f"rates.physics_hz = {self.physics_hz} is not a whole number of ns")
        self.control_hz = float(cfg["rates"]["control_hz"])
        self.n_joints = len(sm.joint_names)
        self.torque_limit = float(cfg["robot"]["torque_limit"])
        self.max_speed = float(cfg["robot"]["drive_max_speed"])
        self.damping_gain = float(sim["damping_gain"])
        self.params = TerrainParams.from_config(cfg)
        self.terrain = Terrain(self.params, len(sm.foot_sites), sm.foot_radius)
        self.contact = TerrainContact(self.model, sm.foot_sites, self.terrain)
        self.normal = self.terrain.normal
        self.gravity = np.array(self.model.opt.gravity, dtype=float)
        self._noise = bool(sim["noise"])
        self._base_measured = bool(cfg["backend"]["base_measured"])
        self._noise_std = {
            key: float(sim[key])
            for key in (
                "joint_position_noise",
                "joint_velocity_noise",
                "base_position_noise",
                "base_velocity_noise",
                "base_orientation_noise",
                "imu_angular_velocity_noise",
                "imu_linear_acceleration_noise",
            )
        }
        self.rng = np.random.default_rng(int(sim["seed"]))
        self._collision_points()
        # Per-step workspaces.
        self._qfrc = np.zeros(self.model.nv)
        self._tau = np.zeros(self.n_joints)
        self._tau_ff = np.zeros(self.n_joints)
        self._kp = np.zeros(self.n_joints)
        self._kd = np.zeros(self.n_joints)
        self._q_des = np.zeros(self.n_joints)
        self._v_des = np.zeros(self.n_joints)
        self.tau_applied = np.zeros(self.n_joints)
        self._rotation = np.zeros(9)
        self._setup_kernel(str(sim["physics_kernel"]))
        self.reset()

    def _setup_kernel(self, kernel: str) -> None:
        """Bind the compiled physics step (or keep the numpy reference, see ``kernels``).

        The compiled step shares the drive arrays and the terrain and contact state, so
        both paths step the same emulator; it is loaded (or compiled) here, never in a
        control tick.
        """
        if kernel not in KERNELS:
            raise ValueError(f"sim.physics_kernel must be one of {KERNELS}, got {kernel!r}")
        self.kernel = "reference"
        self.kernel_note = ""
        self.kernel_load_s = 0.0
        self._fast = None
        if kernel == "reference":
            return
        reason = kernels.load_error()
        if reason is not None:
            self.kernel_note = f"compiled physics step unavailable ({reason}): numpy reference"
            log.warning("sim: %s", self.kernel_note)
            return
        from sbip_sim.fastpath import FastContact

        sm = self.sim_model
        t0 = time.perf_counter()
        fast = FastContact(
            self.model,
            self.data,
            self.contact,
            sm.qpos_index,
            sm.dof_index,
            self.torque_limit,
            self.max_speed,
        )
        drive = fast.drive
        self._q_des, self._v_des, self._kp, self._kd = drive.q_des, drive.v_des, drive.kp, drive.kd
        self._tau_ff, self.tau_applied = drive.tau_ff, drive.tau_applied
        fast.steps(0)  # load the cached machine code (or compile it) now
        fast.kinematics()
        self._fast = fast
        self._body_contacts()
        validate_command(self.hold_command(), self.n_joints)
        self.kernel_load_s = time.perf_counter() - t0
        self.kernel = "compiled"

    # ------------------------------------------------------------------ setup

    def _collision_points(self) -> None:
        """Local points (and radii) whose distance to the plane detects base/leg contact."""
        m, sm = self.model, self.sim_model
        half = m.geom_size[sm.base_geom]
        corners = np.array(
            [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float
        )
        geoms, points, radii = [], [], []
        for corner in corners:
            geoms.append(sm.base_geom)
            points.append(corner * half)
            radii.append(0.0)
        for g in sm.leg_geoms:
            radius, half_length = m.geom_size[g][0], m.geom_size[g][1]
            for sign in (-1.0, 1.0):
                geoms.append(g)
                points.append([0.0, 0.0, sign * half_length])
                radii.append(radius)
        self._coll_geoms = np.array(geoms, dtype=int)
        self._coll_points = np.array(points, dtype=float)
        self._coll_radii = np.array(radii, dtype=float)
        self._coll_is_base = self._coll_geoms == sm.base_geom
        self._coll_points_flat = self._coll_points.reshape(-1)
        self._coll_world = np.zeros(3 * len(geoms))
        self._coll_dist = np.zeros(len(geoms))

    def standing_state(self) -> tuple[np.ndarray, np.ndarray]:
        """SRDF standing pose aligned with the terrain, feet just touching it (q, v)."""
        sm = self.sim_model
        q = np.array(sm.robot.q_standing, dtype=float)
        std = float(self.cfg["sim"]["initial_joint_std"])
        if std > 0.0:
            # Runs of one configuration differ by their seed through the initial joint
            # angles (a different start each time, like a robot put down by hand).
            rng = np.random.default_rng(int(self.cfg["sim"]["seed"]) + 1_000_003)
            q[7:] += rng.normal(0.0, std, self.n_joints)
        quat = incline_quat_wxyz(self.params.incline_deg)
        q[0:3] = 0.0
        q[3:7] = [quat[1], quat[2], quat[3], quat[0]]
        v = np.zeros(6 + self.n_joints)
        qpos, _ = sm.pin_to_mj(q, v)
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        lowest = np.min(self.terrain.signed_distance(self.data.site_xpos[sm.foot_sites]))
        q[0:3] = -lowest * self.normal
        return q, v

    def reset(self, q: np.ndarray | None = None, v: np.ndarray | None = None) -> None:
        """Start a run: the standing pose with the feet just touching, at rest.

        With ``sim.settle_time > 0`` the robot is then held for that long by a joint PD
        to the standing pose (``sim.hold_kp``, ``sim.hold_kd``) and the clock restarts
        at 0 from the settled state.

        Args:
            q: initial Pinocchio configuration instead of the standing pose.
            v: initial Pinocchio velocity (default zero).
        """
        mujoco.mj_resetData(self.model, self.data)
        q0, v0 = self.standing_state()
        q = q0 if q is None else np.asarray(q, dtype=float)
        v = v0 if v is None else np.asarray(v, dtype=float)
        qpos, qvel = self.sim_model.pin_to_mj(q, v)
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        self.data.qfrc_applied[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.terrain.reset()
        self.step_count = 0
        self.tau_applied[:] = 0.0
        self.tau_clamped = False
        self.base_contact = False
        self.leg_contact = False
        self.safe_mode = False
        self.safe_reason: str | None = None
        settle = float(self.cfg["sim"]["settle_time"])
        if settle > 0.0 and q is q0:
            hold = self.hold_command()
            for _ in range(round(settle * self.control_hz)):
                self.step_control(hold)
            self.step_count = 0
            self.base_contact = self.leg_contact = self.tau_clamped = False

    def hold_command(self, q_des: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """A joint PD command holding ``q_des`` (default: standing) with the hold gains."""
        sim = self.cfg["sim"]
        n = self.n_joints
        target = self.sim_model.robot.q_standing[7:] if q_des is None else q_des
        return {
            "tau": np.zeros(n),
            "q_des": np.array(target, dtype=float),
            "v_des": np.zeros(n),
            "kp": np.full(n, float(sim["hold_kp"])),
            "kd": np.full(n, float(sim["hold_kd"])),
        }

    # ------------------------------------------------------------------ stepping

    @property
    def time_ns(self) -> int:
        """Sim time [ns] (integer: step count times the physics step)."""
        return self.step_count * self.dt_ns

    @property
    def time(self) -> float:
        """Sim time [s]."""
        return self.time_ns * 1e-9

    def _load_command(self, command: dict[str, Any] | None) -> str | None:
        reason = validate_command(command, self.n_joints)
        if reason is not None:
            self._tau_ff[:] = 0.0
            self._kp[:] = 0.0
            self._q_des[:] = 0.0
            self._v_des[:] = 0.0
            self._kd[:] = self.damping_gain
            return reason
        self._tau_ff[:] = command["tau"]
        has_position = command.get("kp") is not None and command.get("q_des") is not None
        self._kp[:] = command["kp"] if has_position else 0.0
        self._q_des[:] = command["q_des"] if has_position else 0.0
        self._kd[:] = command["kd"] if command.get("kd") is not None else 0.0
        self._v_des[:] = command["v_des"] if command.get("v_des") is not None else 0.0
        return None

    def step_control(
        self,
        command: dict[str, Any] | None,
        dt_control: float | None = None,
        clear_flags: bool = True,
    ) -> dict[str, Any]:
        """Run one control period with ``command`` held; safe mode if it is not valid.

        Args:
            command: dict with tau [12] and optional q_des, v_des, kp, kd [12]
                (Pinocchio joint order), or None (no valid command: safe mode).
            dt_control: control period [s]; default 1 / rates.control_hz. Must be a
                whole number of physics steps.
            clear_flags: start a new period for the latched flags (tau_clamped,
                base_contact, leg_contact); False accumulates them over several calls.

        Returns:
            ``{"safe_mode": bool, "reason": str | None, "steps": int}``.
        """
        dt_control = 1.0 / self.control_hz if dt_control is None else dt_control
        steps = round(dt_control * self.physics_hz)
        if steps < 1 or abs(steps - dt_control * self.physics_hz) > 1e-6:
            raise ValueError(
                f"control period {dt_control} s is not a whole number of physics steps "
                f"of {self.dt} s"
            )
        reason = self._load_command(command)
        self.safe_mode = reason is not None
        self.safe_reason = reason
        if clear_flags:
            self.tau_clamped = False
            self.base_contact = False
            self.leg_contact = False
        self.physics_steps(steps)
        base, leg = self._body_contacts()
        self.base_contact |= base
        self.leg_contact |= leg
        return {"safe_mode": self.safe_mode, "reason": reason, "steps": steps}

    def physics_steps(self, count: int) -> None:
        """``count`` physics steps with the loaded drive command (compiled or reference)."""
        fast = self._fast
        if fast is None:
            for _ in range(count):
                self.physics_step()
            return
        flags = fast.steps(count)
        self.step_count += int(flags[kernels.F_STEPS])
        if flags[kernels.F_CLAMPED]:
            self.tau_clamped = True
        if flags[kernels.F_NCON]:
            self.base_contact = True
        status = flags[kernels.F_STATUS]
        if status == kernels.STATUS_DIVERGED:
            raise self._diverged()
        if status == kernels.STATUS_SINGULAR:
            raise np.linalg.LinAlgError("Singular matrix")

    def _diverged(self) -> SimulationDivergedError:
        return SimulationDivergedError(
            f"state diverged (non-finite or >= {kernels.MAX_STATE:.0e}) at t = {self.time:.4f} s"
        )

    def physics_step(self) -> None:
        """One physics step with the loaded drive command: the numpy reference."""
        m, d, sm = self.model, self.data, self.sim_model
        q = d.qpos[sm.qpos_index]
        v = d.qvel[sm.dof_index]
        tau = self._tau
        np.subtract(self._q_des, q, out=tau)
        tau *= self._kp
        tau += self._kd * (self._v_des - v)
        tau += self._tau_ff
        limit = self.torque_limit
        if np.any(np.abs(tau) > limit):
            np.clip(tau, -limit, limit, out=tau)
            self.tau_clamped = True
        # Above max_speed no torque in the direction of motion (braking is kept).
        runaway = (np.abs(v) > self.max_speed) & (tau * v > 0.0)
        if runaway.any():
            tau[runaway] = 0.0
            self.tau_clamped = True
        self.tau_applied[:] = tau
        self._qfrc[:] = 0.0
        self._qfrc[sm.dof_index] = tau
        self.contact.apply(d, self._qfrc)
        mujoco.mj_step2(m, d)
        mujoco.mj_step1(m, d)
        self.step_count += 1
        if (
            not (np.abs(d.qpos) < kernels.MAX_STATE).all()
            or not (np.abs(d.qvel) < kernels.MAX_STATE).all()
        ):
            raise self._diverged()
        # The only MuJoCo contacts are base box / floor (feet and legs do not collide);
        # leg contact is checked geometrically once per control period.
        if d.ncon:
            self.base_contact = True

    def _body_contacts(self) -> tuple[bool, bool]:
        """Whether the base box or a leg capsule touches the undeformed terrain plane."""
        d = self.data
        if self._fast is not None:
            base, leg = kernels.body_contacts(
                d.geom_xpos, d.geom_xmat, self._coll_geoms, self._coll_points_flat,
                self._coll_radii, self._coll_is_base, self.normal, self._coll_world,
                self._coll_dist,
            )  # fmt: skip
            return bool(base), bool(leg)
        rotation = d.geom_xmat[self._coll_geoms].reshape(-1, 3, 3)
        world = d.geom_xpos[self._coll_geoms] + np.einsum("kij,kj->ki", rotation, self._coll_points)
        touching = world @ self.normal - self._coll_radii <= 0.0
        return bool(touching[self._coll_is_base].any()), bool(touching[~self._coll_is_base].any())

    # ------------------------------------------------------------------ outputs

    def _base_rotation(self) -> np.ndarray:
        mujoco.mju_quat2Mat(self._rotation, self.data.qpos[3:7])
        return self._rotation.reshape(3, 3).copy()

    def state(self) -> dict[str, Any]:
        """The robot_state fields (encoders, IMU, motion capture), Pinocchio conventions.

        Returns:
            dict with q [19], v [18], imu_angular_velocity [3] (base),
            imu_linear_acceleration [3] (base, specific force incl. gravity),
            imu_orientation [4] (x y z w), tau_measured [12], robot (str).
        """
        d, sm = self.data, self.sim_model
        q, v = sm.mj_to_pin(d.qpos, d.qvel)
        rotation = self._base_rotation()
        # Free-joint qacc[0:3] is the world acceleration of the base origin (the IMU).
        specific_force = rotation.T @ (d.qacc[0:3] - self.gravity)
        gyro = d.qvel[3:6].copy()
        if self._noise:
            std, rng = self._noise_std, self.rng
            q[7:] += rng.normal(0.0, std["joint_position_noise"], self.n_joints)
            v[6:] += rng.normal(0.0, std["joint_velocity_noise"], self.n_joints)
            q[0:3] += rng.normal(0.0, std["base_position_noise"], 3)
            v[0:3] += rng.normal(0.0, std["base_velocity_noise"], 3)
            q[3:7] = _perturb_quat_xyzw(q[3:7], rng.normal(0.0, std["base_orientation_noise"], 3))
            gyro += rng.normal(0.0, std["imu_angular_velocity_noise"], 3)
            specific_force += rng.normal(0.0, std["imu_linear_acceleration_noise"], 3)
            v[3:6] = gyro
        imu_orientation = q[3:7].copy()
        if not self._base_measured:  # a robot without motion capture (docs/hardware.md)
            q[0:3] = 0.0
            q[3:7] = imu_orientation
            v[0:6] = 0.0
        return {
            "q": q,
            "v": v,
            "imu_angular_velocity": gyro,
            "imu_linear_acceleration": specific_force,
            "imu_orientation": imu_orientation,
            "tau_measured": self.tau_applied.copy(),
            "robot": str(self.cfg["robot"]["name"]),
        }

    def truth(self) -> dict[str, Any]:
        """The sim_truth fields (ground truth for KPIs; world frame unless stated).

        Foot positions, velocities and penetrations are those of the current state;
        contact forces (and the contact flags, f_n > 0) are those applied during the
        last physics step; base/leg contact and tau_clamped cover the last control
        period.
        """
        d = self.data
        rotation = self._base_rotation()
        if self._fast is not None:
            self._fast.kinematics()
        else:
            self.contact.update_kinematics(d)
        positions = self.contact.positions.copy()
        forces = self.terrain.forces.copy()
        # Never publish NaN forces (the node's trusted encode does not re-check them):
        # once seen in a loaded realtime run with a finite state; origin unknown.
        if not np.isfinite(forces).all():
            raise SimulationDivergedError(f"non-finite terrain forces at t = {self.time:.4f} s")
        return {
            "base_position": d.qpos[0:3].copy(),
            "base_quaternion": np.array([d.qpos[4], d.qpos[5], d.qpos[6], d.qpos[3]]),
            "base_velocity": d.qvel[0:3].copy(),
            "base_angular_velocity": rotation @ d.qvel[3:6],
            "foot_positions": positions,
            "foot_velocities": self.contact.velocities.copy(),
            "contact": forces @ self.normal > 0.0,
            "penetration": self.terrain.penetration(positions),
            "contact_forces": forces,
            "base_contact": bool(self.base_contact),
            "leg_contact": bool(self.leg_contact),
            "tau_applied": self.tau_applied.copy(),
            "tau_clamped": bool(self.tau_clamped),
            "safe_mode": bool(self.safe_mode),
            "terrain_kp": self.params.kp,
            "terrain_kd": self.params.kd,
            "terrain_mu": self.params.mu,
            "terrain_incline_deg": self.params.incline_deg,
        }


def _perturb_quat_xyzw(quat: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Rotate the quaternion (x y z w) by the small rotation vector ``rotvec`` (body)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-15:
        return quat
    axis = rotvec / angle
    s = math.sin(0.5 * angle)
    dq = np.array([axis[0] * s, axis[1] * s, axis[2] * s, math.cos(0.5 * angle)])
    x1, y1, z1, w1 = quat
    x2, y2, z2, w2 = dq
    out = np.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )
    return out / np.linalg.norm(out)
