"""Compiled assembly of the WBC's five priority levels (numba, compiled backend only).

:func:`assemble_levels` writes the levels of ``WholeBodyController.step`` (the numpy
assembly of :mod:`sbip_wbc.controller`'s piqp path, as loops: sums in another order, so
rounding-level differences) into the workspace's packed arrays, one function per level
of Table II:

1. :func:`consistency_level`: physical consistency (41);
2. :func:`limits_level`: torque limits (43), friction pyramid (45), force modulation (50);
3. :func:`soft_contact_level` (55) or :func:`rigid_contact_level` (3);
4. :func:`tracking_level`: base linear (51), base angular (52), swing feet (53);
5. :func:`minimisation_level`: energy (58); the force block (59) is constant.

Every entry a level does not write keeps its allocation value (the workspace's constant
blocks). Columns: ``x = [v_dot (nv), f_c (3 nc), delta_d (nc)]``. The level functions are
compiled into :func:`assemble_levels` (``dense_kernel.inlined``: no calls per tick).
"""

from __future__ import annotations

from numba import njit

from sbip_wbc.dense_kernel import inlined


@njit(cache=True)
def assemble_levels(
    M, h, J, Jdv, p, v, q3, R, stance, swing, N, Hd, Ld, single, tau_max, mu, cos_t, sin_t,
    f_min, f_max, fade_max, scale, soft, d1, d2, kp_s, kd_s, dt, base_acc, base_vel,
    base_pos, ang_acc, ang_vel, log_err, foot_acc, foot_vel, foot_pos, kp_lin, kd_lin,
    kp_ang, kd_ang, kp_sw, kd_sw, we,
    A1, b1, C2, lo2, hi2, A3, b3, A4, b4, A5, b5, Jc,
):  # fmt: skip
    """The five levels of ``WholeBodyController.step`` into the workspace's packed arrays
    (the module doc). ``scale``: the stance feet's force scales (already in [0, 1]);
    ``kp_s``, ``kd_s``, ``d1``, ``d2``: per stance foot; ``Jc``: the stacked stance-foot
    Jacobians, written here."""
    nv = M.shape[0]
    nc = stance.size
    for k in range(nc):
        for c in range(3):
            for j in range(nv):
                Jc[3 * k + c, j] = J[stance[k], c, j]
    consistency_level(M, h, Jc, A1, b1)
    limits_level(
        M, h, Jc, stance, N, Hd, Ld, single, tau_max, mu, cos_t, sin_t, f_min, f_max,
        fade_max, scale, C2, lo2, hi2,
    )  # fmt: skip
    if soft and nc:
        soft_contact_level(J, Jdv, stance, N, Hd, Ld, d1, d2, kp_s, kd_s, dt, A3, b3)
    elif nc:
        rigid_contact_level(Jdv, stance, Jc, A3, b3)
    tracking_level(
        J, Jdv, p, v, q3, R, swing, base_acc, base_vel, base_pos, ang_acc, ang_vel, log_err,
        foot_acc, foot_vel, foot_pos, kp_lin, kd_lin, kp_ang, kd_ang, kp_sw, kd_sw, A4, b4,
    )  # fmt: skip
    minimisation_level(M, h, Jc, we, A5, b5)


@inlined
def consistency_level(M, h, Jc, A1, b1):
    """Level 1 (41): ``M_u v_dot - J_cu' f = -h_u``."""
    nv = M.shape[0]
    f0 = nv
    for i in range(6):
        for j in range(nv):
            A1[i, j] = M[i, j]
        for r in range(Jc.shape[0]):
            A1[i, f0 + r] = -Jc[r, i]
        b1[i] = -h[i]


@inlined
def limits_level(
    M, h, Jc, stance, N, Hd, Ld, single, tau_max, mu, cos_t, sin_t, f_min, f_max, fade_max,
    scale, C2, lo2, hi2,
):  # fmt: skip
    """Level 2: torque limits (43), friction pyramid (45) (side s of foot k: ``(cos t_s h
    + sin t_s l - mu n)' f_k <= 0``, its bounds from the allocation), force modulation
    (50)."""
    nv = M.shape[0]
    nj = nv - 6
    nc = stance.size
    f0 = nv
    sides = cos_t.size
    for i in range(nj):
        for j in range(nv):
            C2[i, j] = M[6 + i, j]
        for r in range(3 * nc):
            C2[i, f0 + r] = -Jc[r, 6 + i]
        lo2[i] = -tau_max[i] - h[6 + i]
        hi2[i] = tau_max[i] - h[6 + i]
    for k in range(nc):
        ft = stance[k]
        fl = 0 if single else ft
        for s in range(sides):
            row = nj + sides * k + s
            for c in range(3):
                C2[row, f0 + 3 * k + c] = (
                    cos_t[s] * Hd[fl, c] + sin_t[s] * Ld[fl, c] - mu * N[fl, c]
                )
        row = nj + sides * nc + k
        for c in range(3):
            C2[row, f0 + 3 * k + c] = N[ft, c]
        lo2[row] = scale[k] * f_min
        hi2[row] = max(scale[k] * f_max, scale[k] * f_min) if fade_max else f_max


@inlined
def soft_contact_level(J, Jdv, stance, N, Hd, Ld, d1, d2, kp_s, kd_s, dt, A3, b3):
    """Level 3, soft contact (55) with the penetration history (56)-(57): per stance foot
    k a force row ``n'f - (kp + kd/dt) delta = -kd/dt delta_{k-1}``, a normal kinematic row
    ``n'J v_dot + delta/dt^2 = -n'J_dot v + (2 d1 - d2)/dt^2`` and two tangential ones,
    ``[h; l]' (J v_dot + J_dot v) = 0``."""
    nv = J.shape[2]
    nc = stance.size
    f0 = nv
    d0 = nv + 3 * nc
    inv_dt = 1.0 / dt
    inv_dt2 = 1.0 / (dt * dt)
    for k in range(nc):
        ft = stance[k]
        kds = kd_s[k] * inv_dt
        for c in range(3):
            A3[k, f0 + 3 * k + c] = N[ft, c]
        A3[k, d0 + k] = -(kp_s[k] + kds)
        b3[k] = -kds * d1[k]
        nJdv, hJdv, lJdv = 0.0, 0.0, 0.0
        for c in range(3):
            nJdv += N[ft, c] * Jdv[ft, c]
            hJdv += Hd[ft, c] * Jdv[ft, c]
            lJdv += Ld[ft, c] * Jdv[ft, c]
        for j in range(nv):
            sn, sh, sl = 0.0, 0.0, 0.0
            for c in range(3):
                sn += N[ft, c] * J[ft, c, j]
                sh += Hd[ft, c] * J[ft, c, j]
                sl += Ld[ft, c] * J[ft, c, j]
            A3[nc + k, j] = sn
            A3[2 * nc + 2 * k, j] = sh
            A3[2 * nc + 2 * k + 1, j] = sl
        A3[nc + k, d0 + k] = inv_dt2
        b3[nc + k] = (2.0 * d1[k] - d2[k]) * inv_dt2 - nJdv
        b3[2 * nc + 2 * k] = -hJdv
        b3[2 * nc + 2 * k + 1] = -lJdv


@inlined
def rigid_contact_level(Jdv, stance, Jc, A3, b3):
    """Level 3, rigid contact (3): ``J_c v_dot + J_c_dot v = 0``."""
    nv = Jc.shape[1]
    for r in range(Jc.shape[0]):
        for j in range(nv):
            A3[r, j] = Jc[r, j]
        b3[r] = -Jdv[stance[r // 3], r % 3]


@inlined
def tracking_level(
    J, Jdv, p, v, q3, R, swing, base_acc, base_vel, base_pos, ang_acc, ang_vel, log_err,
    foot_acc, foot_vel, foot_pos, kp_lin, kd_lin, kp_ang, kd_ang, kp_sw, kd_sw, A4, b4,
):  # fmt: skip
    """Level 4: base linear (51) and angular (52) tracking on the world-frame quantities
    (``p_ddot = R v_dot_B + R (w_B x v_B)``, ``w_dot = R w_dot_B``), then the swing feet
    (53), each a PD with the reference's acceleration as feed-forward."""
    nv = v.size
    vB0, vB1, vB2 = v[0], v[1], v[2]
    w0, w1, w2 = v[3], v[4], v[5]
    cr = (w1 * vB2 - w2 * vB1, w2 * vB0 - w0 * vB2, w0 * vB1 - w1 * vB0)
    for i in range(3):
        Rv, Rw, Rc = 0.0, 0.0, 0.0
        for c in range(3):
            A4[i, c] = R[i, c]
            A4[3 + i, 3 + c] = R[i, c]
            Rv += R[i, c] * v[c]
            Rw += R[i, c] * v[3 + c]
        Rc = R[i, 0] * cr[0] + R[i, 1] * cr[1] + R[i, 2] * cr[2]
        b4[i] = (
            base_acc[i] + kd_lin[i] * (base_vel[i] - Rv) + kp_lin[i] * (base_pos[i] - q3[i]) - Rc
        )
        b4[3 + i] = ang_acc[i] + kd_ang[i] * (ang_vel[i] - Rw) + kp_ang[i] * log_err[i]
    for s in range(swing.size):
        ft = swing[s]
        for c in range(3):
            row = 6 + 3 * s + c
            Jv = 0.0
            for j in range(nv):
                A4[row, j] = J[ft, c, j]
                Jv += J[ft, c, j] * v[j]
            b4[row] = (
                foot_acc[ft, c]
                + kd_sw[c] * (foot_vel[ft, c] - Jv)
                + kp_sw[c] * (foot_pos[ft, c] - p[ft, c])
                - Jdv[ft, c]
            )


@inlined
def minimisation_level(M, h, Jc, we, A5, b5):
    """Level 5: energy (58), ``we (M_j v_dot + h_j - J_cj' f)``; the force block (59) is
    constant (written by the caller)."""
    nv = M.shape[0]
    nj = nv - 6
    f0 = nv
    for i in range(nj):
        for j in range(nv):
            A5[i, j] = we * M[6 + i, j]
        for r in range(Jc.shape[0]):
            A5[i, f0 + r] = -we * Jc[r, 6 + i]
        b5[i] = -we * h[6 + i]
