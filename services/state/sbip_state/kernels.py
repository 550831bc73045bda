"""Compiled (numba) kernels of the state estimator's tick: the per-foot kinematics after
Pinocchio, and the whole EKF step (propagate, swing reset, stacked update, outputs).

Each kernel is the arithmetic of the readable functions in ``sbip_state.core`` and
``sbip_state.lie`` (which stay the specification and are checked against finite
differences in ``tests/test_core.py``), in the same order of operations, so the compiled
tick agrees with the pure-numpy one to round-off (``tests/test_fast_path.py`` compares
them tick by tick to 1e-12 on the golden recording). What they save is Python: the
numpy tick made ~250 small-array calls of ~5 us each on this host; one kernel call is a
few microseconds.

The filter state is held in arrays the node owns and the kernels update in place:
rotation [3, 3], velocity [3], position [3], contacts [n, 3], cov [9 + 3 n]^2, delta [n].
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

GRAVITY = 9.81  # [m/s^2] (the same constant as sbip_state.core.GRAVITY)
_SMALL = 1e-9  # [rad] as sbip_state.lie._SMALL
_LSTSQ_RCOND = 3 * np.finfo(np.float64).eps  # numpy's rcond=None for a 3 x 3 matrix

# Indices of the float parameter vector ``prm`` (StateParams in this order, see
# ``sbip_state.core.StateParams.kernel_vector``).
P_GYRO, P_ACCEL, P_WALK, P_SINK_RATIO, P_KIN, P_FOOT_VEL = 0, 1, 2, 3, 4, 5
P_TILT, P_YAW, P_GROUND, P_SWING, P_FORCE_MIN = 6, 7, 8, 9, 10
N_PARAMS = 11


@njit(cache=True)
def skew(w):
    out = np.zeros((3, 3))
    out[0, 1] = -w[2]
    out[0, 2] = w[1]
    out[1, 0] = w[2]
    out[1, 2] = -w[0]
    out[2, 0] = -w[1]
    out[2, 1] = w[0]
    return out


@njit(cache=True)
def cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def so3_exp(theta):
    angle = math.sqrt(theta @ theta)
    k = skew(theta)
    if angle < _SMALL:
        return np.eye(3) + k + 0.5 * k @ k
    return np.eye(3) + (math.sin(angle) / angle) * k + ((1.0 - math.cos(angle)) / angle**2) * k @ k


@njit(cache=True)
def so3_left_jacobian(theta):
    angle = math.sqrt(theta @ theta)
    k = skew(theta)
    if angle < _SMALL:
        return np.eye(3) + 0.5 * k
    return (
        np.eye(3)
        + ((1.0 - math.cos(angle)) / angle**2) * k
        + ((angle - math.sin(angle)) / angle**3) * k @ k
    )


@njit(cache=True)
def so3_log(rotation):
    cos_angle = min(1.0, max(-1.0, 0.5 * (np.trace(rotation) - 1.0)))
    angle = math.acos(cos_angle)
    w = np.empty(3)
    w[0] = rotation[2, 1] - rotation[1, 2]
    w[1] = rotation[0, 2] - rotation[2, 0]
    w[2] = rotation[1, 0] - rotation[0, 1]
    if angle < 1e-6:
        return 0.5 * w
    if angle > np.pi - 1e-6:
        b = 0.5 * (rotation + np.eye(3))
        k = int(np.argmax(np.diag(b)))
        axis = b[k].copy()
        axis = axis / np.linalg.norm(axis)
        return angle * axis
    return angle / (2.0 * math.sin(angle)) * w


@njit(cache=True)
def matrix_to_quat(m):
    """Quaternion x y z w (w >= 0), as sbip_state.lie.matrix_to_quat."""
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    q = np.empty(4)
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q[0] = (m[2, 1] - m[1, 2]) / s
        q[1] = (m[0, 2] - m[2, 0]) / s
        q[2] = (m[1, 0] - m[0, 1]) / s
        q[3] = 0.25 * s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q[0] = 0.25 * s
        q[1] = (m[0, 1] + m[1, 0]) / s
        q[2] = (m[0, 2] + m[2, 0]) / s
        q[3] = (m[2, 1] - m[1, 2]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q[0] = (m[0, 1] + m[1, 0]) / s
        q[1] = 0.25 * s
        q[2] = (m[1, 2] + m[2, 1]) / s
        q[3] = (m[0, 2] - m[2, 0]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q[0] = (m[0, 2] + m[2, 0]) / s
        q[1] = (m[1, 2] + m[2, 1]) / s
        q[2] = 0.25 * s
        q[3] = (m[1, 0] - m[0, 1]) / s
    q /= np.linalg.norm(q)
    if q[3] < 0.0:
        return -q
    return q


@njit(cache=True)
def quat_to_matrix(q_xyzw):
    """Rotation matrix of a quaternion x y z w (normalised here)."""
    qn = q_xyzw / np.linalg.norm(q_xyzw)
    x, y, z, w = qn[0], qn[1], qn[2], qn[3]
    out = np.empty((3, 3))
    out[0, 0] = 1 - 2 * (y * y + z * z)
    out[0, 1] = 2 * (x * y - z * w)
    out[0, 2] = 2 * (x * z + y * w)
    out[1, 0] = 2 * (x * y + z * w)
    out[1, 1] = 1 - 2 * (x * x + z * z)
    out[1, 2] = 2 * (y * z - x * w)
    out[2, 0] = 2 * (x * z - y * w)
    out[2, 1] = 2 * (y * z + x * w)
    out[2, 2] = 1 - 2 * (x * x + y * y)
    return out


# ---- leg kinematics after Pinocchio ------------------------------------------------------


@njit(cache=True)
def foot_measurements(
    rotation, jacobians, translations, columns, gyro, joint_v, h, tau, var_q, var_dq,
    var_gyro, positions, position_cov, velocities, velocity_cov, forces,
):  # fmt: skip
    """Fill the foot measurements (``sbip_state.kinematics.LegKinematics.measure``) from
    the feet's world-aligned linear Jacobians [n, 3, nv], frame translations [n, 3] and
    the joint rows of the inverse dynamics ``h`` [nj]. A foot whose 3 x 3 leg Jacobian is
    singular (a stretched leg) gets its force by least squares."""
    rt = rotation.T.copy()
    for i in range(jacobians.shape[0]):
        cols = columns[i]
        j_leg_world = np.empty((3, 3))
        for c in range(3):
            j_leg_world[:, c] = jacobians[i, :, 6 + cols[c]]
        j_leg = rt @ j_leg_world
        r_base = rt @ translations[i]
        positions[i] = r_base
        jj = j_leg @ j_leg.T
        position_cov[i] = var_q * jj
        jv = np.empty(3)
        rhs = np.empty(3)
        for c in range(3):
            jv[c] = joint_v[cols[c]]
            rhs[c] = h[cols[c]] - tau[cols[c]]
        velocities[i] = cross(gyro, r_base) + j_leg @ jv
        r_skew = skew(r_base)
        velocity_cov[i] = var_dq * jj + var_gyro * (r_skew @ r_skew.T)
        a = j_leg_world.T.copy()
        try:
            forces[i] = np.linalg.solve(a, rhs)
        except Exception:  # singular (LAPACK's test, as numpy's): least squares
            forces[i] = np.linalg.lstsq(a, rhs, _LSTSQ_RCOND)[0]


# ---- the EKF step --------------------------------------------------------------------------


@njit(cache=True)
def _sink_covariance(u, ratio):
    speed_sq = u @ u
    if speed_sq == 0.0:
        return np.zeros((3, 3))
    return ratio**2 * np.outer(u, u)


@njit(cache=True)
def _predict(rotation, velocity, position, contacts, cov, gyro, accel_world, u, stance, dt, prm):
    n = contacts.shape[0]
    dim = 9 + 3 * n
    g = np.array([0.0, 0.0, -GRAVITY])
    # Phi = exp(A dt) (core.transition_matrix)
    phi = np.eye(dim)
    sg = skew(g)
    phi[3:6, 0:3] = sg * dt
    phi[6:9, 3:6] = np.eye(3) * dt
    phi[6:9, 0:3] = 0.5 * sg * dt * dt
    for i in range(n):
        j = 9 + 3 * i
        phi[j : j + 3, 0:3] = skew(u[i]) * dt
    # the mean (core.propagate_mean), on the old v for p
    acc = accel_world + g
    rotation[:, :] = rotation @ so3_exp(gyro * dt)
    new_v = velocity + acc * dt
    position[:] = position + velocity * dt + 0.5 * acc * dt * dt
    velocity[:] = new_v
    contacts[:, :] = contacts + u * dt
    # Ad_X at the propagated state (core.adjoint)
    ad = np.zeros((dim, dim))
    r = rotation
    ad[0:3, 0:3] = r
    ad[3:6, 0:3] = skew(velocity) @ r
    ad[3:6, 3:6] = r
    ad[6:9, 0:3] = skew(position) @ r
    ad[6:9, 6:9] = r
    for i in range(n):
        j = 9 + 3 * i
        ad[j : j + 3, 0:3] = skew(contacts[i]) @ r
        ad[j : j + 3, j : j + 3] = r
    q_body = np.zeros(dim)
    q_body[0:3] = (prm[P_GYRO] * dt) ** 2
    q_body[3:6] = (prm[P_ACCEL] * dt) ** 2
    q_body[6:9] = (0.5 * prm[P_ACCEL] * dt * dt) ** 2
    noise = (ad * q_body) @ ad.T.copy()
    for i in range(n):
        j = 9 + 3 * i
        noise[j : j + 3, j : j + 3] += (prm[P_WALK] ** 2 * dt) * np.eye(3)
        noise[j : j + 3, j : j + 3] += _sink_covariance(u[i], prm[P_SINK_RATIO]) * dt * dt
    cov[:, :] = phi @ cov @ phi.T.copy() + noise
    for i in range(n):
        if stance[i]:
            continue
        j = 9 + 3 * i
        cov[j : j + 3, :] = 0.0
        cov[:, j : j + 3] = 0.0
        cov[j : j + 3, j : j + 3] = np.eye(3) * prm[P_SWING] ** 2


@njit(cache=True)
def _update(
    rotation, velocity, position, contacts, cov, delta, feet_pos, feet_pos_cov, feet_vel,
    feet_vel_cov, stance, u, imu_rotation, plane_normal, plane_offset, ground_update, prm,
):  # fmt: skip
    n = contacts.shape[0]
    dim = 9 + 3 * n
    per_foot = 7 if ground_update else 6
    m = 3
    for i in range(n):
        if stance[i]:
            m += per_foot
    r = np.zeros(m)
    h = np.zeros((m, dim))
    noise = np.zeros((m, m))
    rm = rotation
    eye3 = np.eye(3)
    k = 0
    for i in range(n):
        if not stance[i]:
            continue
        j = 9 + 3 * i
        # kinematics: R y - (d_i - p), H = [0, 0, -I, .., I, ..]
        r[k : k + 3] = rm @ feet_pos[i] - (contacts[i] - position)
        h[k : k + 3, 6:9] = -eye3
        h[k : k + 3, j : j + 3] = eye3
        cov_b = feet_pos_cov[i] + eye3 * prm[P_KIN] ** 2
        noise[k : k + 3, k : k + 3] = rm @ cov_b @ rm.T.copy()
        k += 3
        # foot velocity: (u_i - v) - R y_v, H: theta -u x, v I
        r[k : k + 3] = (u[i] - velocity) - rm @ feet_vel[i]
        h[k : k + 3, 0:3] = -skew(u[i])
        h[k : k + 3, 3:6] = eye3
        cov_v = feet_vel_cov[i] + eye3 * prm[P_FOOT_VEL] ** 2
        noise[k : k + 3, k : k + 3] = rm @ cov_v @ rm.T.copy() + _sink_covariance(
            u[i], prm[P_SINK_RATIO]
        )
        k += 3
        if ground_update:
            r[k] = -delta[i] - (plane_normal @ contacts[i] - plane_offset)
            h[k, 0:3] = cross(contacts[i], plane_normal)
            h[k, j : j + 3] = plane_normal
            noise[k, k] = prm[P_GROUND] ** 2
            k += 1
    r[k : k + 3] = so3_log(imu_rotation @ rm.T.copy())
    h[k : k + 3, 0:3] = eye3
    noise[k, k] = prm[P_TILT] ** 2
    noise[k + 1, k + 1] = prm[P_TILT] ** 2
    noise[k + 2, k + 2] = prm[P_YAW] ** 2
    ht = h.T.copy()
    ph = cov @ ht
    s = h @ ph + noise
    gain = np.linalg.solve(s, ph.T.copy()).T.copy()
    xi = gain @ r
    # retract (core.retract): X <- exp(xi) X
    theta = xi[0:3].copy()
    rr = so3_exp(theta)
    jl = so3_left_jacobian(theta)
    rotation[:, :] = rr @ rotation
    velocity[:] = rr @ velocity + jl @ xi[3:6].copy()
    position[:] = rr @ position + jl @ xi[6:9].copy()
    contacts[:, :] = contacts @ rr.T.copy() + (xi[9 : 9 + 3 * n].copy().reshape(n, 3) @ jl.T.copy())
    ikh = np.eye(dim) - gain @ h
    new = ikh @ cov @ ikh.T.copy() + gain @ noise @ gain.T.copy()
    cov[:, :] = 0.5 * (new + new.T)


@njit(cache=True)
def ekf_step(
    rotation, velocity, position, contacts, cov, delta, last_accel, dt, gyro, accel,
    imu_rotation, feet_pos, feet_pos_cov, feet_vel, feet_vel_cov, feet_force, scheduled,
    normal, kp, kd, soft, plane_normal, plane_offset, ground_update, prm, stance,
    normal_force, u,
):  # fmt: skip
    """One tick of ``sbip_state.core.ContactEKF.step`` on the state arrays (in place).

    ``last_accel`` [4]: the previous world specific force (0:3) and a flag (3) that it is
    set. Outputs ``stance`` [n] (bool), ``normal_force`` [n], ``u`` [n, 3] (sink
    velocities) are written in place."""
    n = contacts.shape[0]
    for i in range(n):
        normal_force[i] = feet_force[i] @ normal
        stance[i] = scheduled[i] and normal_force[i] > prm[P_FORCE_MIN]
    u[:, :] = 0.0
    if soft:
        for i in range(n):
            force = max(normal_force[i], 0.0)
            target = force / kp
            decay = math.exp(-dt * kp / kd) if kd > 0.0 else 0.0
            new = target + (delta[i] - target) * decay
            rate = (new - delta[i]) / dt
            delta[i] = new
            u[i] = -normal * rate
    accel_world = rotation @ accel
    prev = accel_world if last_accel[3] == 0.0 else last_accel[0:3].copy()
    last_accel[0:3] = accel_world
    last_accel[3] = 1.0
    _predict(
        rotation, velocity, position, contacts, cov, gyro, 0.5 * (prev + accel_world), u,
        stance, dt, prm,
    )  # fmt: skip
    rt = rotation.T.copy()
    for i in range(n):
        if not stance[i]:
            contacts[i] = position + feet_pos[i] @ rt
    _update(
        rotation, velocity, position, contacts, cov, delta, feet_pos, feet_pos_cov, feet_vel,
        feet_vel_cov, stance, u, imu_rotation, plane_normal, plane_offset, ground_update, prm,
    )  # fmt: skip


@njit(cache=True)
def world_covariance(position, velocity, cov, out):
    """Covariance [9, 9] of (position, orientation, velocity) errors in the world
    (``sbip_state.core.ContactEKF.world_covariance``), into ``out``."""
    g = np.zeros((9, cov.shape[0]))
    g[0:3, 0:3] = -skew(position)
    g[0:3, 6:9] = np.eye(3)
    g[3:6, 0:3] = np.eye(3)
    g[6:9, 0:3] = -skew(velocity)
    g[6:9, 3:6] = np.eye(3)
    out[:, :] = g @ cov @ g.T.copy()


def warm_up(n_feet: int = 4, nv: int = 18) -> None:
    """Compile (first run) or load (cached) the kernels with the node's argument types."""
    nj = nv - 6
    rot = np.eye(3)
    z3 = np.zeros(3)
    pos = np.zeros((n_feet, 3))
    pos[:, 2] = -0.5
    jac = np.zeros((n_feet, 3, nv))
    for i in range(n_feet):
        jac[i, :, 6 + 3 * i : 9 + 3 * i] = np.eye(3)
    cols = np.arange(nj, dtype=np.int64).reshape(n_feet, 3)
    out = [np.zeros((n_feet, 3)), np.zeros((n_feet, 3, 3)), np.zeros((n_feet, 3)),
           np.zeros((n_feet, 3, 3)), np.zeros((n_feet, 3))]  # fmt: skip
    foot_measurements(rot, jac, pos, cols, z3, np.zeros(nj), np.zeros(nj), np.zeros(nj),
                      1.0, 1.0, 1.0, *out)  # fmt: skip
    dim = 9 + 3 * n_feet
    prm = np.ones(N_PARAMS)
    ekf_step(
        np.eye(3), np.zeros(3), np.zeros(3), pos.copy(), np.eye(dim), np.zeros(n_feet),
        np.zeros(4), 0.005, z3, np.array([0.0, 0.0, GRAVITY]), np.eye(3), pos, out[1], out[2],
        out[3], out[4], np.ones(n_feet, dtype=np.bool_), np.array([0.0, 0.0, 1.0]), 1e3, 1e2,
        True, np.array([0.0, 0.0, 1.0]), 0.0, True, prm, np.zeros(n_feet, dtype=np.bool_),
        np.zeros(n_feet), np.zeros((n_feet, 3)),
    )  # fmt: skip
    world_covariance(z3, z3, np.eye(dim), np.zeros((9, 9)))
    matrix_to_quat(rot)
    quat_to_matrix(np.array([0.0, 0.0, 0.0, 1.0]))
