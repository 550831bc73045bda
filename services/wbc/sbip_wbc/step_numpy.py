"""The whole-body controller's tick with the piqp backend (``wbc.qp_backend = "piqp"``):
the five levels of Table II assembled in numpy, one method per level, the hierarchical
solve and the torques (39).

The arithmetic of :func:`sbip_wbc.controller_reference.step_reference` (its oracle, equal
bit for bit) with less per-tick overhead: index patterns per contact set, fewer
temporaries, the lean HQP solve.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin

from sbip_wbc.controller_types import Reference, WbcOutput
from sbip_wbc.workspace import Workspace


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of 3-vectors (np.cross costs ~10 us on 3-vectors; this is ~1 us)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


class NumpyStep:
    """The piqp-backend tick of :class:`sbip_wbc.controller.WholeBodyController` (a base
    class: it reads the controller's model terms, gains, limits and buffers)."""

    nv: int
    nj: int
    soft: bool
    data: Any
    delta_prev1: np.ndarray
    delta_prev2: np.ndarray
    history_seed1: np.ndarray
    history_seed2: np.ndarray
    last_tau: np.ndarray

    def _step_numpy(
        self,
        q: np.ndarray,
        v: np.ndarray,
        reference: Reference,
        contact: np.ndarray,
        terrain_normal: np.ndarray,
        kp: float | np.ndarray,
        kd: float | np.ndarray,
        dt: float,
        normal_force_scale: np.ndarray | None,
        terms_ready: bool,
    ) -> WbcOutput:
        """:meth:`WholeBodyController.step` with the piqp backend: the numpy levels, one
        method each, then the hierarchical solve and the torques."""
        nv = self.nv
        contact = np.asarray(contact, dtype=bool)
        stance, swing, nc, ws, k = self._pattern(contact)
        single = np.ndim(terrain_normal) == 1
        if not (
            np.isfinite(q).all()
            and np.isfinite(v).all()
            and np.isfinite(kp).all()
            and np.isfinite(kd).all()
            and np.isfinite(terrain_normal).all()
        ):
            return self._failure(nc)

        # Touchdown resets the history (paper: the penetration starts from zero; the
        # seeds are zero unless wbc.history_init is not "zero").
        reset = ~contact | (contact & ~self._prev_contact)
        self.delta_prev1[reset] = self.history_seed1[reset]
        self.delta_prev2[reset] = self.history_seed2[reset]
        self._prev_contact[:] = contact

        if not terms_ready:
            self.model_terms(q, v)
        M, h = self.data.M, self.data.nle
        R = self.data.oMi[1].rotation
        N, Hd, Ld = self._terrain_frames(terrain_normal, R[:, 0], single)
        Ns = N[stance]
        if nc:
            ws.Jc[:] = self._J[stance].reshape(3 * nc, nv)
            ws.Jcdv[:] = self._Jdv[stance].reshape(3 * nc)
        mJcT = -ws.Jc.T

        self._consistency_level(ws, M, h, mJcT)
        self._limits_level(ws, M, h, mJcT, stance, N, Ns, Hd, Ld, single, normal_force_scale)
        self._contact_level(ws, stance, k, N, Ns, Hd, Ld, single, kp, kd, dt)
        self._tracking_level(ws, q, v, R, reference, swing)
        self._minimisation_level(ws, M, h, mJcT)
        return self._solve_levels(ws, M, h, stance)

    def _consistency_level(
        self, ws: Workspace, M: np.ndarray, h: np.ndarray, mJcT: np.ndarray
    ) -> None:
        """Level 1, physical consistency (41): ``M_u v_dot - J_cu' f = -h_u``."""
        ws.A1[:, : self.nv] = M[:6]
        ws.A1[:, ws.f0 : ws.d0] = mJcT[:6]
        np.negative(h[:6], out=ws.b1)

    def _limits_level(
        self,
        ws: Workspace,
        M: np.ndarray,
        h: np.ndarray,
        mJcT: np.ndarray,
        stance: np.ndarray,
        N: np.ndarray,
        Ns: np.ndarray,
        Hd: np.ndarray,
        Ld: np.ndarray,
        single: bool,
        normal_force_scale: np.ndarray | None,
    ) -> None:
        """Level 2: torque limits (43), friction pyramid (45), force modulation (50). The
        friction rows keep lo = -inf, hi = 0 from the allocation."""
        nj, nc, f0, d0 = self.nj, stance.size, ws.f0, ws.d0
        C2, lo2, hi2 = ws.C2, ws.lo2, ws.hi2
        h6 = h[6:]
        C2[:nj, : self.nv] = M[6:]
        C2[:nj, f0:d0] = mJcT[6:]
        np.subtract(self._neg_tau_max, h6, out=lo2[:nj])
        np.subtract(self.tau_max, h6, out=hi2[:nj])
        if not nc:
            return
        # side j of foot k: (cos t_j h_k + sin t_j l_k - mu n_k)' f_k <= 0
        if single:  # the same sides at every foot
            D = self._cos3 * Hd[0] + self._sin3 * Ld[0] - self.mu * N[0]
            C2[ws.fr_rows, ws.fr_cols] = np.tile(D.ravel(), nc)
        else:
            D = (
                self._cos[None, :, None] * Hd[stance, None, :]
                + self._sin[None, :, None] * Ld[stance, None, :]
                - self.mu * Ns[:, None, :]
            )
            C2[ws.fr_rows, ws.fr_cols] = D.ravel()
        C2[ws.fm_rows, ws.force_cols] = Ns.ravel()
        r_fm = nj + self.sides * nc
        if normal_force_scale is None:
            lo2[r_fm:] = self.f_min  # scale 1
            hi2[r_fm:] = np.maximum(self.f_max, self.f_min) if self.fade_max else self.f_max
        else:
            scale = np.asarray(normal_force_scale, dtype=float)[stance]
            scale = np.minimum(np.maximum(scale, 0.0), 1.0)
            lo2[r_fm:] = scale * self.f_min
            hi2[r_fm:] = (
                np.maximum(scale * self.f_max, scale * self.f_min) if self.fade_max else self.f_max
            )

    def _contact_level(
        self,
        ws: Workspace,
        stance: np.ndarray,
        k: np.ndarray,
        N: np.ndarray,
        Ns: np.ndarray,
        Hd: np.ndarray,
        Ld: np.ndarray,
        single: bool,
        kp: float | np.ndarray,
        kd: float | np.ndarray,
        dt: float,
    ) -> None:
        """Level 3: soft contact (55) with the penetration history (56)-(57), or rigid
        contact (3): the stance feet do not accelerate."""
        nv, nc = self.nv, stance.size
        A3, b3 = ws.A3, ws.b3
        if not nc:
            return
        if not self.soft:
            A3[:, :nv] = ws.Jc
            np.negative(ws.Jcdv, out=b3)
            return
        d1, d2 = self.delta_prev1[stance], self.delta_prev2[stance]
        inv_dt, inv_dt2 = 1.0 / dt, 1.0 / (dt * dt)
        kp_s = kp if np.ndim(kp) == 0 else np.asarray(kp, dtype=float)[stance]
        kd_s = kd if np.ndim(kd) == 0 else np.asarray(kd, dtype=float)[stance]
        kds = kd_s * inv_dt
        # force rows: n'f - (kp + kd/dt) delta = -kd/dt delta_{k-1}
        A3[ws.row_k, ws.force_cols] = Ns.ravel()
        A3[k, ws.delta_cols] = -(kp_s + kds)
        b3[:nc] = -kds * d1
        # normal kinematics: n'J v_dot + delta/dt^2 = -n'J_dot v + (2 d1 - d2)/dt^2
        # tangential: [h; l]' (J v_dot + J_dot v) = 0
        Js = self._J[stance]
        Jdvs = self._Jdv[stance]
        if single:
            T2 = self._T2
            T2[0] = Hd[0]
            T2[1] = Ld[0]
            nJ = N[0] @ Js  # (nc, nv)
            tJ = T2 @ Js  # (nc, 2, nv)
            nJdv = Jdvs @ N[0]
            tJdv = Jdvs @ T2.T  # (nc, 2)
        else:
            T = np.stack([Hd[stance], Ld[stance]], axis=1)  # (nc, 2, 3)
            nJ = np.einsum("kc,kcn->kn", Ns, Js)
            tJ = T @ Js
            nJdv = np.einsum("kc,kc->k", Ns, Jdvs)
            tJdv = np.einsum("kjc,kc->kj", T, Jdvs)
        A3[nc : 2 * nc, :nv] = nJ
        A3[nc + k, ws.delta_cols] = inv_dt2
        b3[nc : 2 * nc] = (2.0 * d1 - d2) * inv_dt2 - nJdv
        A3[2 * nc :, :nv] = tJ.reshape(2 * nc, nv)
        np.negative(tJdv.ravel(), out=b3[2 * nc :])

    def _tracking_level(
        self,
        ws: Workspace,
        q: np.ndarray,
        v: np.ndarray,
        R: np.ndarray,
        ref: Reference,
        swing: np.ndarray,
    ) -> None:
        """Level 4: base linear (51), base angular (52) and swing-foot (53) tracking."""
        nv = self.nv
        A4, b4 = ws.A4, ws.b4
        vB, wB = v[:3], v[3:6]
        A4[0:3, 0:3] = R
        b4[0:3] = (
            ref.base_acceleration
            + self.kd_lin * (ref.base_velocity - R @ vB)
            + self.kp_lin * (ref.base_position - q[:3])
            - R @ cross3(wB, vB)
        )
        A4[3:6, 3:6] = R
        R_des = pin.Quaternion(np.asarray(ref.base_orientation, dtype=float)).toRotationMatrix()
        b4[3:6] = (
            ref.base_angular_acceleration
            + self.kd_ang * (ref.base_angular_velocity - R @ wB)
            + self.kp_ang * pin.log3(R_des @ R.T)
        )
        if swing.size:
            J, Jdv, p = self._J, self._Jdv, self._p
            Jv = (J.reshape(12, nv) @ v).reshape(4, 3)  # foot velocities (world)
            A4[6:, :nv] = J[swing].reshape(3 * swing.size, nv)
            b4[6:] = (
                ref.foot_accelerations[swing]
                + self.kd_sw * (ref.foot_velocities[swing] - Jv[swing])
                + self.kp_sw * (ref.foot_positions[swing] - p[swing])
                - Jdv[swing]
            ).ravel()

    def _minimisation_level(
        self, ws: Workspace, M: np.ndarray, h: np.ndarray, mJcT: np.ndarray
    ) -> None:
        """Level 5: energy (58) and contact-force (59) minimisation."""
        nj, nc, f0, d0 = self.nj, ws.nc, ws.f0, ws.d0
        A5, b5 = ws.A5, ws.b5
        we, wf = self.w_energy, self.w_force
        M6, h6 = M[6:], h[6:]
        if we == 1.0:  # 1 x = x, -1 x = -x
            A5[:nj, : self.nv] = M6
            A5[:nj, f0:d0] = mJcT[6:]
            np.negative(h6, out=b5[:nj])
        else:
            A5[:nj, : self.nv] = we * M6
            A5[:nj, f0:d0] = -we * ws.Jc.T[6:]
            b5[:nj] = -we * h6
        if nc and ws.force_weight != wf:
            A5[nj:, f0:d0] = wf * np.eye(3 * nc)
            ws.force_weight = wf

    def _solve_levels(
        self, ws: Workspace, M: np.ndarray, h: np.ndarray, stance: np.ndarray
    ) -> WbcOutput:
        """The hierarchical solve of the five levels, then the torques (39) and the
        penetration history (56)-(57); the last safe torques when a level fails."""
        nv, nc, f0, d0 = self.nv, stance.size, ws.f0, ws.d0
        try:
            # Inputs were checked by step; a non-finite reference or terrain value still
            # fails the solve (or its result), never the control loop.
            sol = self.hqp.solve(ws.levels, ws.n, check=False, packed=ws.packed)
        except np.linalg.LinAlgError:
            return self._failure(nc)
        x = sol.x
        if sol.found and not np.isfinite(x).all():
            sol.found = False
        if not sol.found:
            out = self._failure(nc)
            out.levels = sol.levels
            out.solve_time = sol.solve_time
            return out
        v_dot = x[:nv]
        f_stance = x[f0:d0]
        tau = M[6:] @ v_dot + h[6:] - ws.Jc[:, 6:].T @ f_stance  # (39)
        saturated = bool((np.abs(tau) > self._tau_max_tol).any())
        tau = np.minimum(np.maximum(tau, self._neg_tau_max), self.tau_max)
        f_c = np.zeros((4, 3))
        f_c[stance] = f_stance.reshape(nc, 3)
        delta = np.zeros(4)
        if self.soft and nc:
            delta[stance] = x[d0:]
            # Shift the history (56)-(57) with the optimised delta_d.
            self.delta_prev2[:] = self.delta_prev1
            self.delta_prev1[:] = delta
        self.last_tau[:] = tau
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

    def _terrain_frames(
        self, terrain_normal: np.ndarray, x_axis: np.ndarray, single: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-foot unit normal, heading and lateral directions, each [4, 3].

        The heading is the base x axis projected on the terrain plane (47)-(49); where the
        base x axis is along the normal any tangent is used.
        """
        N, Hd, Ld = self._N, self._H, self._L
        if single:
            # One plane for all feet (the estimator's): scalar arithmetic, then broadcast.
            nx, ny, nz = (float(c) for c in terrain_normal)
            inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
            nx, ny, nz = nx * inv, ny * inv, nz * inv
            ax, ay, az = (float(c) for c in x_axis)
            d = ax * nx + ay * ny + az * nz
            hx, hy, hz = ax - d * nx, ay - d * ny, az - d * nz
            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
            if hn < 1e-6:
                hx, hy, hz = 1.0 - nx * nx, -nx * ny, -nx * nz
                hn = math.sqrt(hx * hx + hy * hy + hz * hz)
            hx, hy, hz = hx / hn, hy / hn, hz / hn
            N[:] = (nx, ny, nz)
            Hd[:] = (hx, hy, hz)
            Ld[:] = (ny * hz - nz * hy, nz * hx - nx * hz, nx * hy - ny * hx)
            return N, Hd, Ld
        N[:] = terrain_normal
        N /= np.sqrt(np.einsum("ij,ij->i", N, N))[:, None]
        Hd[:] = x_axis - (N @ x_axis)[:, None] * N
        hn = np.sqrt(np.einsum("ij,ij->i", Hd, Hd))
        if (hn < 1e-6).any():
            alt = np.array([1.0, 0.0, 0.0]) - N[:, :1] * N
            Hd[:] = np.where((hn < 1e-6)[:, None], alt, Hd)
            hn = np.sqrt(np.einsum("ij,ij->i", Hd, Hd))
        Hd /= hn[:, None]
        Ld[:] = N[:, [1, 2, 0]] * Hd[:, [2, 0, 1]] - N[:, [2, 0, 1]] * Hd[:, [1, 2, 0]]
        return N, Hd, Ld
