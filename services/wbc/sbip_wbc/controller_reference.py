"""The original whole-body controller tick, kept as the test oracle of :mod:`sbip_wbc.controller`.

:func:`step_reference` is the first implementation of ``WholeBodyController.step``: every
term recomputed each tick, fresh temporaries, and the original hierarchical solve
(:func:`sbip_wbc.hqp_reference.solve_reference`). ``WholeBodyController.step`` with the piqp
backend must reproduce it bit for bit (``tests/test_lean_path.py``); it is also the
"before" of ``sbip bench wbc --compare`` (``WbcTicker(reference=True)``). It reads the
controller's configuration and updates its penetration history and last torques, as a
tick does. Frozen: change it only with the production code, never to make a test pass.

Its steps are its own (one function per level); it shares with the production tick only
the controller's configuration, workspace, terrain frames and failure output.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from sbip_wbc.controller import WholeBodyController
from sbip_wbc.controller_types import Reference, WbcOutput
from sbip_wbc.hqp_reference import solve_reference
from sbip_wbc.step_numpy import cross3
from sbip_wbc.workspace import Workspace


def step_reference(
    wbc: WholeBodyController,
    q: np.ndarray,
    v: np.ndarray,
    reference: Reference,
    contact: np.ndarray,
    terrain_normal: np.ndarray,
    kp: float | np.ndarray,
    kd: float | np.ndarray,
    dt: float,
    normal_force_scale: np.ndarray | None = None,
) -> WbcOutput:
    """The original implementation of ``wbc.step`` (with the original HQP solve): the same
    results as its piqp backend, bit for bit.

    Args:
        q: [nq] configuration (Pinocchio order, quaternion x y z w).
        v: [nv] velocity (base linear/angular in the BASE frame).
        reference: desired motion (world frame).
        contact: [4] bool, planned stance feet.
        terrain_normal: [3] unit normal of the terrain plane, or [4, 3] per foot.
        kp: terrain stiffness [N/m], scalar or [4].
        kd: terrain damping [N s/m], scalar or [4].
        dt: control period [s] for the backward differences (56)-(57).
        normal_force_scale: optional [4] in [0, 1] fading the force-modulation bounds
            (50) at lift-off/touchdown: F_min = scale * normal_force_min (and F_max =
            max(scale * normal_force_max, F_min) when wbc.force_fade_max).

    Returns:
        WbcOutput (never NaN; ``found`` False means: keep the last safe command).
    """
    nv = wbc.nv
    contact = np.asarray(contact, dtype=bool)
    stance = np.flatnonzero(contact)
    swing = np.flatnonzero(~contact)
    nc = stance.size
    ws = wbc.workspace(nc)

    single = np.ndim(terrain_normal) == 1
    if not (
        np.isfinite(q).all()
        and np.isfinite(v).all()
        and np.isfinite(kp).all()
        and np.isfinite(kd).all()
        and np.isfinite(terrain_normal).all()
    ):
        return wbc._failure(nc)
    _reset_history(wbc, contact)
    M, h, R, Jv = _model_terms(wbc, q, v)

    # Terrain frames at every foot: normal n, heading h (base x projected on the
    # terrain plane) and lateral l = n x h, for (45)-(49) and (55).
    N, Hd, Ld = wbc._terrain_frames(terrain_normal, R[:, 0], single)
    kp_f = np.broadcast_to(np.asarray(kp, dtype=float), (4,)) if np.ndim(kp) else kp
    kd_f = np.broadcast_to(np.asarray(kd, dtype=float), (4,)) if np.ndim(kd) else kd

    Ns = N[stance]
    if nc:
        ws.Jc[:] = wbc._J[stance].reshape(3 * nc, nv)
        ws.Jcdv[:] = wbc._Jdv[stance].reshape(3 * nc)
    _consistency(wbc, ws, M, h)
    _limits(wbc, ws, M, h, stance, Hd, Ld, Ns, normal_force_scale)
    if wbc.soft and nc:
        _soft_contact(wbc, ws, stance, N, Hd, Ld, Ns, single, kp_f, kd_f, dt)
    elif nc:
        ws.A3[:, :nv] = ws.Jc
        ws.b3[:] = -ws.Jcdv
    _tracking(wbc, ws, q, v, R, Jv, reference, swing)
    _minimisation(wbc, ws, M, h)
    return _solve(wbc, ws, M, h, stance)


def _reset_history(wbc: WholeBodyController, contact: np.ndarray) -> None:
    """Touchdown resets the history (paper: the penetration starts from zero; to the
    seeds, which are zero unless ``wbc.history_init`` is not "zero")."""
    touchdown = contact & ~wbc._prev_contact
    reset = touchdown | ~contact
    wbc.delta_prev1[reset] = wbc.history_seed1[reset]
    wbc.delta_prev2[reset] = wbc.history_seed2[reset]
    wbc._prev_contact[:] = contact


def _model_terms(
    wbc: WholeBodyController, q: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """M, h, the foot Jacobians, J_dot v and positions (one computeAllTerms, into the
    controller's buffers); returns (M, h, the base rotation R, the feet's velocities)."""
    model, data = wbc.model, wbc.data
    pin.computeAllTerms(model, data, q, v)
    J, Jdv, p = wbc._J, wbc._Jdv, wbc._p
    LWA = pin.LOCAL_WORLD_ALIGNED
    for i, fid in enumerate(wbc.foot_ids):
        J[i] = pin.getFrameJacobian(model, data, fid, LWA)[:3]
        # computeAllTerms leaves the zero-acceleration (bias) accelerations in data.a,
        # so the classical acceleration of the frame is J_dot v (checked in the tests).
        Jdv[i] = pin.getFrameClassicalAcceleration(model, data, fid, LWA).linear
        p[i] = data.oMf[fid].translation
    R = data.oMi[1].rotation
    Jv = (J.reshape(12, wbc.nv) @ v).reshape(4, 3)  # foot velocities (world)
    return data.M, data.nle, R, Jv


def _consistency(wbc: WholeBodyController, ws: Workspace, M: np.ndarray, h: np.ndarray) -> None:
    """Level 1: physical consistency (41)."""
    ws.A1[:, : wbc.nv] = M[:6]
    ws.A1[:, ws.f0 : ws.d0] = -ws.Jc.T[:6]
    ws.b1[:] = -h[:6]


def _limits(
    wbc: WholeBodyController,
    ws: Workspace,
    M: np.ndarray,
    h: np.ndarray,
    stance: np.ndarray,
    Hd: np.ndarray,
    Ld: np.ndarray,
    Ns: np.ndarray,
    normal_force_scale: np.ndarray | None,
) -> None:
    """Level 2: torque limits (43), friction pyramid (45), force modulation (50)."""
    nv, nj, nc, f0, d0 = wbc.nv, wbc.nj, stance.size, ws.f0, ws.d0
    C2, lo2, hi2 = ws.C2, ws.lo2, ws.hi2
    JcT = ws.Jc.T
    C2[:nj, :nv] = M[6:]
    C2[:nj, f0:d0] = -JcT[6:]
    lo2[:nj] = -wbc.tau_max - h[6:]
    hi2[:nj] = wbc.tau_max - h[6:]
    if not nc:
        return
    # side j of foot k: (cos t_j h_k + sin t_j l_k - mu n_k)' f_k <= 0
    D = (
        wbc._cos[None, :, None] * Hd[stance, None, :]
        + wbc._sin[None, :, None] * Ld[stance, None, :]
        - wbc.mu * Ns[:, None, :]
    )
    C2[ws.fr_rows, ws.fr_cols] = D.ravel()
    C2[ws.fm_rows, ws.force_cols] = Ns.ravel()
    scale = (
        np.ones(nc)
        if normal_force_scale is None
        else np.clip(np.asarray(normal_force_scale, dtype=float)[stance], 0.0, 1.0)
    )
    r_fm = nj + wbc.sides * nc
    lo2[r_fm:] = scale * wbc.f_min
    hi2[r_fm:] = np.maximum(scale * wbc.f_max, scale * wbc.f_min) if wbc.fade_max else wbc.f_max
    # friction rows keep lo = -inf, hi = 0 from the allocation


def _soft_contact(
    wbc: WholeBodyController,
    ws: Workspace,
    stance: np.ndarray,
    N: np.ndarray,
    Hd: np.ndarray,
    Ld: np.ndarray,
    Ns: np.ndarray,
    single: bool,
    kp_f: float | np.ndarray,
    kd_f: float | np.ndarray,
    dt: float,
) -> None:
    """Level 3: soft contact (55) with the penetration history (56)-(57)."""
    nv, nc = wbc.nv, stance.size
    A3, b3 = ws.A3, ws.b3
    J, Jdv = wbc._J, wbc._Jdv
    d1, d2 = wbc.delta_prev1[stance], wbc.delta_prev2[stance]
    inv_dt, inv_dt2 = 1.0 / dt, 1.0 / (dt * dt)
    kp_s = kp_f if np.ndim(kp_f) == 0 else kp_f[stance]
    kds = (kd_f if np.ndim(kd_f) == 0 else kd_f[stance]) * inv_dt
    k = np.arange(nc)
    # force rows: n'f - (kp + kd/dt) delta = -kd/dt delta_{k-1}
    A3[ws.row_k, ws.force_cols] = Ns.ravel()
    A3[k, ws.delta_cols] = -(kp_s + kds)
    b3[:nc] = -kds * d1
    # normal kinematics: n'J v_dot + delta/dt^2 = -n'J_dot v + (2 d1 - d2)/dt^2
    # tangential: [h; l]' (J v_dot + J_dot v) = 0
    Js = J[stance]
    if single:
        nJ = N[0] @ Js  # (nc, nv)
        tJ = np.stack([Hd[0], Ld[0]]) @ Js  # (nc, 2, nv)
        nJdv = Jdv[stance] @ N[0]
        tJdv = Jdv[stance] @ np.stack([Hd[0], Ld[0]]).T  # (nc, 2)
    else:
        T = np.stack([Hd[stance], Ld[stance]], axis=1)  # (nc, 2, 3)
        nJ = np.einsum("kc,kcn->kn", Ns, Js)
        tJ = T @ Js
        nJdv = np.einsum("kc,kc->k", Ns, Jdv[stance])
        tJdv = np.einsum("kjc,kc->kj", T, Jdv[stance])
    A3[nc : 2 * nc, :nv] = nJ
    A3[nc + k, ws.delta_cols] = inv_dt2
    b3[nc : 2 * nc] = (2.0 * d1 - d2) * inv_dt2 - nJdv
    A3[2 * nc :, :nv] = tJ.reshape(2 * nc, nv)
    b3[2 * nc :] = -tJdv.ravel()


def _tracking(
    wbc: WholeBodyController,
    ws: Workspace,
    q: np.ndarray,
    v: np.ndarray,
    R: np.ndarray,
    Jv: np.ndarray,
    ref: Reference,
    swing: np.ndarray,
) -> None:
    """Level 4: base linear (51), base angular (52), swing feet (53)."""
    A4, b4 = ws.A4, ws.b4
    vB, wB = v[:3], v[3:6]
    A4[0:3, 0:3] = R
    b4[0:3] = (
        ref.base_acceleration
        + wbc.kd_lin * (ref.base_velocity - R @ vB)
        + wbc.kp_lin * (ref.base_position - q[:3])
        - R @ cross3(wB, vB)
    )
    A4[3:6, 3:6] = R
    R_des = pin.Quaternion(np.asarray(ref.base_orientation, dtype=float)).toRotationMatrix()
    b4[3:6] = (
        ref.base_angular_acceleration
        + wbc.kd_ang * (ref.base_angular_velocity - R @ wB)
        + wbc.kp_ang * pin.log3(R_des @ R.T)
    )
    if swing.size:
        J, Jdv, p = wbc._J, wbc._Jdv, wbc._p
        A4[6:, : wbc.nv] = J[swing].reshape(3 * swing.size, wbc.nv)
        b4[6:] = (
            ref.foot_accelerations[swing]
            + wbc.kd_sw * (ref.foot_velocities[swing] - Jv[swing])
            + wbc.kp_sw * (ref.foot_positions[swing] - p[swing])
            - Jdv[swing]
        ).ravel()


def _minimisation(wbc: WholeBodyController, ws: Workspace, M: np.ndarray, h: np.ndarray) -> None:
    """Level 5: energy (58) and contact forces (59)."""
    nv, nj, nc, f0, d0 = wbc.nv, wbc.nj, ws.nc, ws.f0, ws.d0
    A5, b5 = ws.A5, ws.b5
    we, wf = wbc.w_energy, wbc.w_force
    A5[:nj, :nv] = we * M[6:]
    A5[:nj, f0:d0] = -we * ws.Jc.T[6:]
    b5[:nj] = -we * h[6:]
    if nc and ws.force_weight != wf:
        A5[nj:, f0:d0] = wf * np.eye(3 * nc)
        ws.force_weight = wf


def _solve(
    wbc: WholeBodyController, ws: Workspace, M: np.ndarray, h: np.ndarray, stance: np.ndarray
) -> WbcOutput:
    """The original hierarchical solve, the torques (39) and the history shift."""
    nv, nc, f0, d0 = wbc.nv, stance.size, ws.f0, ws.d0
    try:
        # Inputs were checked above; a non-finite reference or terrain value still
        # fails the solve (or its result) below, never the control loop.
        sol = solve_reference(wbc.hqp, ws.levels, ws.n, check=False)
    except np.linalg.LinAlgError:
        return wbc._failure(nc)
    if sol.found and not np.isfinite(sol.x).all():
        sol.found = False
    if not sol.found:
        out = wbc._failure(nc)
        out.levels = sol.levels
        out.solve_time = sol.solve_time
        return out
    x = sol.x
    v_dot = x[:nv]
    f_stance = x[f0:d0]
    tau = M[6:] @ v_dot + h[6:] - ws.Jc[:, 6:].T @ f_stance  # (39)
    saturated = bool(np.any(np.abs(tau) > wbc.tau_max + 1e-6))
    tau = np.clip(tau, -wbc.tau_max, wbc.tau_max)
    f_c = np.zeros((4, 3))
    f_c[stance] = f_stance.reshape(nc, 3)
    delta = np.zeros(4)
    if wbc.soft and nc:
        delta[stance] = x[d0:]
        # Shift the history (56)-(57) with the optimised delta_d.
        wbc.delta_prev2[:] = wbc.delta_prev1
        wbc.delta_prev1[:] = delta
    wbc.last_tau[:] = tau
    return WbcOutput(
        tau=tau,
        v_dot=v_dot.copy(),
        f_c=f_c,
        delta_d=delta,
        found=True,
        level_residuals=sol.residuals,
        levels=sol.levels,
        solve_time=sol.solve_time,
        torque_saturated=saturated,
    )
