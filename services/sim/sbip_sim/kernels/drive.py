"""The joint drive model (``Emulator.physics_step``'s drives) at the physics rate.

Each physics step applies ``tau_ff + kp (q_des - q) + kd (v_des - v)`` with the loaded
command held, clamped to the torque limit; above the drive's maximum speed a joint gets
no torque in its direction of motion (braking is kept).
"""

from __future__ import annotations

from sbip_sim.kernels.native import njit


@njit(cache=True, inline="always")
def drive_torques(qpos, qvel, idx, drive):
    """drive.tau, drive.tau_applied and drive.qfrc (tau at the driven dofs, 0 elsewhere).

    True if a torque was clamped (torque limit or drive speed).
    """
    qi, di = idx.qpos_index, idx.dof_index
    nj = qi.shape[0]
    tau, qfrc = drive.tau, drive.qfrc
    limit, max_speed = drive.limit[0], drive.limit[1]
    clamp = False
    for j in range(nj):
        # ((q_des - q) kp + kd (v_des - v)) + tau_ff, numpy's order
        t = (drive.q_des[j] - qpos[qi[j]]) * drive.kp[j]
        t = t + drive.kd[j] * (drive.v_des[j] - qvel[di[j]])
        t = t + drive.tau_ff[j]
        tau[j] = t
        clamp |= abs(t) > limit
    clamped = clamp
    if clamp:
        for j in range(nj):
            t = tau[j] if tau[j] > -limit else -limit  # np.clip: min(max(x, lo), hi)
            tau[j] = t if t < limit else limit
    for j in range(nj):
        vj = qvel[di[j]]
        if (vj > max_speed and tau[j] > 0.0) or (vj < -max_speed and tau[j] < 0.0):
            tau[j] = 0.0
            clamped = True
    for j in range(nj):
        drive.tau_applied[j] = tau[j]
    for j in range(qfrc.shape[0]):
        qfrc[j] = 0.0
    for j in range(nj):
        qfrc[di[j]] = tau[j]
    return clamped
