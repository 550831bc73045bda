"""Contact-aided invariant EKF of the base state, with a soft-contact foot model.

Pure core: arrays in, arrays out, no I/O (the node feeds it; the kinematics that turn
encoders and torques into foot positions, velocities and forces are in
``sbip_state.kinematics``). The filter is the right-invariant EKF of Hartley et al.
(IJRR 2020, "Contact-aided invariant extended Kalman filtering for robot state
estimation") on the group SE_{2+n}(3) of X = (R, v, p, d_1..d_n): base orientation (base
to world), base velocity and position in the world, and one contact point per foot (the
foot sphere centre) in the world. The error is the left perturbation X = exp(xi) X_hat,
xi = (theta, xi_v, xi_p, xi_d1..xi_dn), 3 + 3 + 3 + 3 n numbers.

Soft contact (the point of this filter): a stance foot is not still, it sinks along the
terrain normal n with the penetration rate of the terrain's spring-damper (paper eq. (5)),
d_dot = -n delta_dot, delta_dot = (f_n - kp delta) / kd, with f_n the foot's normal force
estimated from the measured torques. The penetration delta follows that first-order ODE
from 0 at touchdown (exact exponential discretisation, so the rigid preset, kd/kp = 1e-4 s,
is as well-posed as the soft one). ``contact_model = "rigid"`` takes d_dot = 0, the
standard assumption of leg odometry. A known world-frame input on d keeps the dynamics
group-affine: it adds the block u_i x to the theta column of the error dynamics, as
gravity does for v.

Measurements per tick: leg kinematics (position of each stance foot in the base frame,
Hartley's invariant observation), the stance foot's velocity in the base frame (equal to
R^T (u_i - v)), the IMU's orientation (tilt tight, yaw loose: its yaw may drift), and the
height of each stance foot below the ground plane found under the feet at start (= delta).

Sign conventions are checked against finite differences in ``tests/test_core.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sbip_state.kernels import N_PARAMS, ekf_step, world_covariance
from sbip_state.kernels import matrix_to_quat as kernel_matrix_to_quat
from sbip_state.lie import cross, skew, so3_exp, so3_left_jacobian, so3_log

GRAVITY = 9.81  # [m/s^2]
CONTACT_MODELS = ("soft", "rigid")
TERRAIN_SOURCES = ("config", "estimate")


@dataclass(frozen=True)
class StateParams:
    """Filter parameters (config section ``[state]``: the values and their meaning are in
    config/stack.toml).

    Standard deviations are per control tick for sensors (as the emulator's noise is
    given) and per second for random walks.
    """

    contact_model: str
    gyro_std: float  # [rad/s] per sample
    accel_std: float  # [m/s^2] per sample (sensor noise and vibration)
    contact_walk_std: float  # [m/s] random walk of a stance foot
    sink_velocity_std_ratio: float  # std of the predicted sink velocity / its size
    encoder_std: float  # [rad]
    encoder_velocity_std: float  # [rad/s]
    kinematics_std: float  # [m] foot position model error
    foot_velocity_std: float  # [m/s] stance foot velocity model error
    imu_tilt_std: float  # [rad] roll, pitch of the IMU orientation
    imu_yaw_std: float  # [rad] its yaw (may drift)
    ground_update: bool
    ground_std: float  # [m] stance foot height below the start plane
    swing_position_std: float  # [m] a foot's contact point while in swing
    contact_force_min: float  # [N] normal force that confirms a scheduled stance
    initial_velocity_std: float  # [m/s]
    initial_position_std: float  # [m]
    initial_orientation_std: float  # [rad]

    @classmethod
    def from_config(cls, cfg: dict[str, Any], mass: float) -> StateParams:
        """The ``[state]`` section, with the force threshold from ``contact_force_ratio``
        x the robot's weight."""
        s = cfg["state"]
        if s["contact_model"] not in CONTACT_MODELS:
            raise ValueError(
                f"state.contact_model must be one of {CONTACT_MODELS}, got {s['contact_model']!r}"
            )
        names = {f for f in cls.__dataclass_fields__} - {"contact_force_min", "contact_model"}
        values = {k: float(s[k]) for k in names if k != "ground_update"}
        return cls(
            contact_model=str(s["contact_model"]),
            ground_update=bool(s["ground_update"]),
            contact_force_min=float(s["contact_force_ratio"]) * mass * GRAVITY,
            **values,
        )

    def kernel_vector(self) -> np.ndarray:
        """The float parameters in the order of ``sbip_state.kernels`` (P_* indices)."""
        v = np.array(
            [
                self.gyro_std, self.accel_std, self.contact_walk_std,
                self.sink_velocity_std_ratio, self.kinematics_std, self.foot_velocity_std,
                self.imu_tilt_std, self.imu_yaw_std, self.ground_std, self.swing_position_std,
                self.contact_force_min,
            ]
        )  # fmt: skip
        assert len(v) == N_PARAMS
        return v


# ---- the group and its error coordinates ---------------------------------------------


@dataclass
class GroupState:
    """X = (R, v, p, d): base orientation, velocity [m/s] and position [m] in the world,
    contact points d [n, 3] in the world."""

    rotation: np.ndarray
    velocity: np.ndarray
    position: np.ndarray
    contacts: np.ndarray

    def copy(self) -> GroupState:
        return GroupState(
            self.rotation.copy(), self.velocity.copy(), self.position.copy(), self.contacts.copy()
        )


def dim(n_feet: int) -> int:
    """Size of the error state."""
    return 9 + 3 * n_feet


def retract(x: GroupState, xi: np.ndarray) -> GroupState:
    """exp(xi) X: the left perturbation of X by the error xi."""
    theta = xi[0:3]
    r = so3_exp(theta)
    jl = so3_left_jacobian(theta)
    n = x.contacts.shape[0]
    return GroupState(
        r @ x.rotation,
        r @ x.velocity + jl @ xi[3:6],
        r @ x.position + jl @ xi[6:9],
        x.contacts @ r.T + (xi[9 : 9 + 3 * n].reshape(n, 3) @ jl.T),
    )


def local(x: GroupState, x_ref: GroupState) -> np.ndarray:
    """log(X X_ref^-1): the error xi with X = exp(xi) X_ref (inverse of ``retract``)."""
    dr = x.rotation @ x_ref.rotation.T
    theta = so3_log(dr)
    jl_inv = np.linalg.inv(so3_left_jacobian(theta))
    parts = [
        theta,
        jl_inv @ (x.velocity - dr @ x_ref.velocity),
        jl_inv @ (x.position - dr @ x_ref.position),
        ((x.contacts - x_ref.contacts @ dr.T) @ jl_inv.T).ravel(),
    ]
    return np.concatenate(parts)


def adjoint(x: GroupState) -> np.ndarray:
    """Ad_X of SE_{2+n}(3): maps a body-frame noise (gyro, accel, p, d_i) to the error."""
    n = x.contacts.shape[0]
    r = x.rotation
    ad = np.zeros((dim(n), dim(n)))
    ad[0:3, 0:3] = r
    ad[3:6, 0:3] = skew(x.velocity) @ r
    ad[3:6, 3:6] = r
    ad[6:9, 0:3] = skew(x.position) @ r
    ad[6:9, 6:9] = r
    for i in range(n):
        j = 9 + 3 * i
        ad[j : j + 3, 0:3] = skew(x.contacts[i]) @ r
        ad[j : j + 3, j : j + 3] = r
    return ad


# ---- process model --------------------------------------------------------------------


def propagate_mean(
    x: GroupState,
    gyro: np.ndarray,
    accel_world: np.ndarray,
    sink_velocity: np.ndarray,
    dt: float,
) -> GroupState:
    """Mean propagation over ``dt`` [s]: gyro [rad/s] (base), accel_world = R a (world
    specific force, gravity not included) [m/s^2], contact point velocities [n, 3]."""
    g = np.array([0.0, 0.0, -GRAVITY])
    acc = accel_world + g
    return GroupState(
        x.rotation @ so3_exp(gyro * dt),
        x.velocity + acc * dt,
        x.position + x.velocity * dt + 0.5 * acc * dt * dt,
        x.contacts + sink_velocity * dt,
    )


def transition_matrix(n_feet: int, sink_velocity: np.ndarray, dt: float) -> np.ndarray:
    """Phi = exp(A dt) of the error dynamics (A is nilpotent: the series stops at A^2).

    A[v, theta] = g x, A[p, v] = I, A[d_i, theta] = u_i x: independent of the state, the
    invariant EKF's property (only the known inputs g and u enter).
    """
    g = np.array([0.0, 0.0, -GRAVITY])
    phi = np.eye(dim(n_feet))
    phi[3:6, 0:3] = skew(g) * dt
    phi[6:9, 3:6] = np.eye(3) * dt
    phi[6:9, 0:3] = 0.5 * skew(g) * dt * dt
    for i in range(n_feet):
        j = 9 + 3 * i
        phi[j : j + 3, 0:3] = skew(sink_velocity[i]) * dt
    return phi


# ---- measurements ---------------------------------------------------------------------
# Each residual is zero at the truth; with X = exp(xi) X_hat it is H xi to first order.


def kinematic_residual(x: GroupState, i: int, foot_in_base: np.ndarray) -> np.ndarray:
    """R y - (d_i - p), y the foot position in the base frame from the encoders."""
    return x.rotation @ foot_in_base - (x.contacts[i] - x.position)


def kinematic_jacobian(n_feet: int, i: int) -> np.ndarray:
    """H of :func:`kinematic_residual`: [0, 0, -I, .., I (d_i), ..] (state-independent)."""
    h = np.zeros((3, dim(n_feet)))
    h[:, 6:9] = -np.eye(3)
    h[:, 9 + 3 * i : 12 + 3 * i] = np.eye(3)
    return h


def velocity_residual(
    x: GroupState, foot_velocity_in_base: np.ndarray, sink_velocity: np.ndarray
) -> np.ndarray:
    """(u_i - v) - R y_v, y_v the stance foot's velocity relative to the base, in the base
    frame (omega x r + J q_dot), u_i its world velocity (sinking)."""
    return (sink_velocity - x.velocity) - x.rotation @ foot_velocity_in_base


def velocity_jacobian(n_feet: int, sink_velocity: np.ndarray) -> np.ndarray:
    """H of :func:`velocity_residual`: theta: -u x, v: I (rigid contact: invariant)."""
    h = np.zeros((3, dim(n_feet)))
    h[:, 0:3] = -skew(sink_velocity)
    h[:, 3:6] = np.eye(3)
    return h


def orientation_residual(x: GroupState, measured_rotation: np.ndarray) -> np.ndarray:
    """log(R_imu R^T) [rad], world frame."""
    return so3_log(measured_rotation @ x.rotation.T)


def orientation_jacobian(n_feet: int) -> np.ndarray:
    h = np.zeros((3, dim(n_feet)))
    h[:, 0:3] = np.eye(3)
    return h


def ground_residual(
    x: GroupState, i: int, normal: np.ndarray, offset: float, depth: float
) -> float:
    """-depth - (n . d_i - offset): a stance foot is ``depth`` below the start plane
    n . x = offset (its sphere centre's plane)."""
    return -depth - (float(normal @ x.contacts[i]) - offset)


def ground_jacobian(x: GroupState, i: int, normal: np.ndarray) -> np.ndarray:
    """H of :func:`ground_residual`: theta: (d_i x n)^T, d_i: n^T."""
    h = np.zeros((1, dim(x.contacts.shape[0])))
    h[0, 0:3] = cross(x.contacts[i], normal)
    h[0, 9 + 3 * i : 12 + 3 * i] = normal
    return h


def sink_step(delta: float, force: float, kp: float, kd: float, dt: float) -> tuple[float, float]:
    """Penetration after ``dt`` of f = kp delta + kd delta_dot under a constant normal
    force (exact), and the mean penetration rate over the step: (delta', rate)."""
    force = max(force, 0.0)
    target = force / kp
    decay = math.exp(-dt * kp / kd) if kd > 0.0 else 0.0
    new = target + (delta - target) * decay
    return new, (new - delta) / dt


# ---- the filter -----------------------------------------------------------------------


@dataclass(slots=True)
class FootMeasurements:
    """What the kinematics give for one tick (base frame, from encoders and torques).

    Attributes:
        position: foot sphere centres in the base frame [n, 3] [m].
        position_cov: their covariance from the encoder noise [n, 3, 3].
        velocity: foot velocities relative to the base, base frame [n, 3] [m/s].
        velocity_cov: their covariance from joint-velocity and gyro noise [n, 3, 3].
        force: contact force on each foot, world frame [n, 3] [N] (from J^T f = h - tau).
    """

    position: np.ndarray
    position_cov: np.ndarray
    velocity: np.ndarray
    velocity_cov: np.ndarray
    force: np.ndarray


@dataclass(slots=True)
class Estimate:
    """One tick's output (world frame, as ``sim/truth``)."""

    position: np.ndarray
    quaternion: np.ndarray
    rotation: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    covariance: np.ndarray  # [9, 9]: position, orientation (world rotation vector), velocity
    contact: np.ndarray  # bool [n]: the stance set used
    normal_force: np.ndarray  # [n] [N]
    penetration: np.ndarray  # [n] [m] the filter's own delta
    sink_velocity: np.ndarray  # [n, 3] [m/s] u_i used


class ContactEKF:
    """The invariant EKF with soft (or rigid) stance feet.

    The arithmetic of a step is the functions above (the specification), compiled as one
    kernel (``sbip_state.kernels.ekf_step``) on state arrays this object owns: ``x`` holds
    views of them, updated in place.

    Args:
        params: filter parameters.
        n_feet: number of feet.
    """

    def __init__(self, params: StateParams, n_feet: int) -> None:
        self.params = params
        self.n = n_feet
        self.x: GroupState | None = None
        self.cov = np.zeros((dim(n_feet), dim(n_feet)))
        self.delta = np.zeros(n_feet)
        self.stance = np.zeros(n_feet, dtype=bool)
        self.plane_normal = np.array([0.0, 0.0, 1.0])
        self.plane_offset = 0.0
        self._prm = params.kernel_vector()
        self._soft = params.contact_model == "soft"
        self._last_accel = np.zeros(4)  # world specific force of the last tick, set flag
        self._normal_force = np.zeros(n_feet)
        self._u = np.zeros((n_feet, 3))

    @property
    def initialised(self) -> bool:
        return self.x is not None

    def initialise(
        self,
        rotation: np.ndarray,
        feet: FootMeasurements,
        base_xy: np.ndarray,
        foot_height: float,
    ) -> None:
        """Start standing: orientation from the IMU, base xy given, feet centres at
        ``foot_height`` above the world's z = 0; the start plane is fitted through them."""
        p = self.params
        feet_world = feet.position @ rotation.T
        position = np.array([base_xy[0], base_xy[1], foot_height - feet_world[:, 2].mean()])
        contacts = np.ascontiguousarray(feet_world + position)
        self.x = GroupState(np.array(rotation, dtype=float), np.zeros(3), position, contacts)
        self.plane_normal, self.plane_offset = fit_plane(contacts)
        sig = np.concatenate(
            [
                np.full(3, p.initial_orientation_std),
                np.full(3, p.initial_velocity_std),
                np.full(3, p.initial_position_std),
                np.full(3 * self.n, p.initial_position_std),
            ]
        )
        self.cov = np.diag(sig**2)
        self.stance[:] = True
        self._last_accel[:] = 0.0

    def step(
        self,
        dt: float,
        gyro: np.ndarray,
        accel: np.ndarray,
        imu_rotation: np.ndarray,
        feet: FootMeasurements,
        scheduled: np.ndarray,
        normal: np.ndarray,
        kp: float,
        kd: float,
    ) -> Estimate:
        """One tick: predict with the IMU, then update with the stance feet and the IMU
        orientation. ``scheduled`` is the plan's contact set, confirmed here by the
        estimated normal force (> ``contact_force_min``); ``normal`` the terrain normal
        (world); kp, kd the terrain.

        Penetration: every foot's delta follows its estimated normal force
        (:func:`sink_step`, zero sink velocity for the rigid model), not the schedule: a
        foot the plan has lifted may still be in the ground (late lift-off). The world
        specific force is the trapezoid of this tick's and the last one's. A swing foot's
        contact point is forgotten (its covariance reset to ``swing_position_std``) and
        follows the foot, so that a touchdown starts where the kinematics put it. Array
        arguments are float64 (bool for ``scheduled``), C-contiguous and writable.
        """
        if self.x is None:
            raise RuntimeError("ContactEKF.step before initialise")
        if not dt > 0.0:  # the sink rate divides by dt (0 made every state NaN for good)
            raise ValueError(f"step of {dt} s: states must have increasing stamps")
        x = self.x
        u = np.empty((self.n, 3))
        normal_force = np.empty(self.n)
        stance = np.empty(self.n, dtype=bool)
        ekf_step(
            x.rotation, x.velocity, x.position, x.contacts, self.cov, self.delta,
            self._last_accel, float(dt), gyro, accel, imu_rotation, feet.position,
            feet.position_cov, feet.velocity, feet.velocity_cov, feet.force, scheduled,
            normal, float(kp), float(kd), self._soft, self.plane_normal, self.plane_offset,
            self.params.ground_update, self._prm, stance, normal_force, u,
        )  # fmt: skip
        self.stance = stance
        return self._estimate(gyro, stance, normal_force, u)

    def sink_covariance(self, u: np.ndarray) -> np.ndarray:
        """World covariance [m^2/s^2] of a predicted sink velocity ``u``: a standard
        deviation of ``sink_velocity_std_ratio`` x |u| along u (force and kp, kd errors)."""
        speed_sq = float(u @ u)
        if speed_sq == 0.0:
            return np.zeros((3, 3))
        return self.params.sink_velocity_std_ratio**2 * np.outer(u, u)

    def current(self, gyro: np.ndarray, normal_force: np.ndarray) -> Estimate:
        """The estimate as it stands (after ``initialise``, before the first step)."""
        return self._estimate(gyro, self.stance, normal_force, np.zeros((self.n, 3)))

    def world_covariance(self) -> np.ndarray:
        """Covariance [9, 9] of (position, orientation, velocity) errors in the world:
        p - p_hat = -p_hat x theta + xi_p, v - v_hat = -v_hat x theta + xi_v."""
        out = np.empty((9, 9))
        world_covariance(self.x.position, self.x.velocity, self.cov, out)
        return out

    def _estimate(
        self, gyro: np.ndarray, stance: np.ndarray, normal_force: np.ndarray, u: np.ndarray
    ) -> Estimate:
        x = self.x
        return Estimate(
            position=x.position.copy(),
            quaternion=kernel_matrix_to_quat(x.rotation),
            rotation=x.rotation.copy(),
            velocity=x.velocity.copy(),
            angular_velocity=x.rotation @ gyro,
            covariance=self.world_covariance(),
            contact=stance.copy(),
            normal_force=normal_force,
            penetration=self.delta.copy(),
            sink_velocity=u,
        )


def block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    """Block-diagonal matrix of square blocks."""
    size = sum(b.shape[0] for b in blocks)
    out = np.zeros((size, size))
    k = 0
    for b in blocks:
        m = b.shape[0]
        out[k : k + m, k : k + m] = b
        k += m
    return out


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane z = a x + b y + c through ``points`` [n, 3]: unit normal
    (z up) and offset o with n . x = o on the plane."""
    a = np.column_stack([points[:, 0], points[:, 1], np.ones(len(points))])
    coef, *_ = np.linalg.lstsq(a, points[:, 2], rcond=None)
    normal = np.array([-coef[0], -coef[1], 1.0])
    norm = float(np.linalg.norm(normal))
    return normal / norm, float(coef[2]) / norm
