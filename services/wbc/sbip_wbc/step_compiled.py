"""The whole-body controller's tick with the compiled backend (``wbc.qp_backend =
"compiled"``, default): the same controller as :mod:`sbip_wbc.step_numpy` in four compiled
calls, rounding level and the QPs' tolerance apart.

1. ``tick_kernel.prepare``: the inputs' check, the penetration-history reset and the
   terrain frames;
2. ``levels_kernel.assemble_levels``: the five levels;
3. the HQP (``hqp_kernel.hqp_solve``, through :meth:`HierarchicalQP.solve`);
4. ``tick_kernel.finish``: the torques (39) and the history shift (56)-(57).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin

from sbip_wbc import levels_kernel as _lk
from sbip_wbc import tick_kernel as _tk
from sbip_wbc.controller_types import Reference, WbcOutput
from sbip_wbc.hqp import HierarchicalQP
from sbip_wbc.hqp_types import Solution
from sbip_wbc.workspace import Workspace


def _f64(a: Any) -> np.ndarray:
    """A writable C-ordered float64 copy (the array type the compiled kernels are compiled
    for: a read-only input, e.g. a decoded message, would compile another version)."""
    return np.array(a, dtype=np.float64, order="C")


def _c64(a: Any) -> np.ndarray:
    """``a`` itself if it already is what the kernels take (a writable C-ordered float64
    array, e.g. the plan cursor's), else :func:`_f64` of it."""
    if (
        type(a) is np.ndarray
        and a.dtype == np.float64
        and a.flags.c_contiguous
        and a.flags.writeable
    ):
        return a
    return _f64(a)


class CompiledStep:
    """The compiled-backend tick of :class:`sbip_wbc.controller.WholeBodyController` (a
    base class: it reads the controller's model terms, gains, limits and buffers)."""

    nv: int
    nj: int
    soft: bool
    data: Any
    hqp: HierarchicalQP
    delta_prev1: np.ndarray
    delta_prev2: np.ndarray
    history_seed1: np.ndarray
    history_seed2: np.ndarray
    last_tau: np.ndarray

    def _step_compiled(
        self,
        q: np.ndarray,
        v: np.ndarray,
        ref: Reference,
        contact: np.ndarray,
        terrain_normal: np.ndarray,
        kp: float | np.ndarray,
        kd: float | np.ndarray,
        dt: float,
        scale: np.ndarray | None,
        terms_ready: bool,
    ) -> WbcOutput:
        """:meth:`WholeBodyController.step` with the compiled backend (the module doc)."""
        contact = np.asarray(contact, dtype=bool)
        stance, swing, nc, ws, _ = self._pattern(contact)
        single = np.ndim(terrain_normal) == 1
        q, v = _c64(q), _c64(v)
        try:
            self._kp4[:] = kp
            self._kd4[:] = kd
            self._normals[:] = terrain_normal
        except ValueError:  # a shape that does not broadcast: not a valid input
            return self._failure(nc)
        if not terms_ready:
            self.model_terms(q, v)
        data = self.data
        M, h = data.M, data.nle
        R = data.oMi[1].rotation
        if not _tk.prepare(
            q, v, self._kp4, self._kd4, self._normals, contact, self._prev_contact,
            self.delta_prev1, self.delta_prev2, self.history_seed1, self.history_seed2, R,
            _c64(ref.base_orientation), self._N,
            self._H, self._L, self._E,
        ):  # fmt: skip
            return self._failure(nc)
        self._assemble_compiled(ws, M, h, q, v, R, ref, stance, swing, single, scale, dt)
        try:
            sol = self.hqp.solve(ws.levels, ws.n, check=False, packed=ws.packed)
        except np.linalg.LinAlgError:
            return self._failure(nc)
        x = sol.x
        if not (sol.found and np.isfinite(x).all()):
            out = self._failure(nc)
            out.levels = sol.levels
            out.solve_time = sol.solve_time
            return out
        return self._finish_compiled(ws, M, h, sol, stance, nc)

    def _assemble_compiled(
        self,
        ws: Workspace,
        M: np.ndarray,
        h: np.ndarray,
        q: np.ndarray,
        v: np.ndarray,
        R: np.ndarray,
        ref: Reference,
        stance: np.ndarray,
        swing: np.ndarray,
        single: bool,
        scale: np.ndarray | None,
        dt: float,
    ) -> None:
        """The five levels into the workspace (``levels_kernel.assemble_levels``), from the
        terrain frames and orientation error ``prepare`` wrote; the force block of level 5
        when its weight changed."""
        nc = stance.size
        if scale is None:
            sc = self._ones4[:nc]
        else:
            sc = np.minimum(np.maximum(np.asarray(scale, dtype=float)[stance], 0.0), 1.0)
        _lk.assemble_levels(
            M, h, self._J, self._Jdv, self._p, v, q[:3], R, stance, swing,
            self._N, self._H, self._L, single, self.tau_max, self.mu, self._cos, self._sin,
            self.f_min, self.f_max, self.fade_max, sc, self.soft, self.delta_prev1[stance],
            self.delta_prev2[stance], self._kp4[stance], self._kd4[stance], float(dt),
            _c64(ref.base_acceleration), _c64(ref.base_velocity), _c64(ref.base_position),
            _c64(ref.base_angular_acceleration), _c64(ref.base_angular_velocity),
            pin.log3(self._E), _c64(ref.foot_accelerations), _c64(ref.foot_velocities),
            _c64(ref.foot_positions), self.kp_lin, self.kd_lin, self.kp_ang, self.kd_ang,
            self.kp_sw, self.kd_sw, self.w_energy,
            ws.A1, ws.b1, ws.C2, ws.lo2, ws.hi2, ws.A3, ws.b3, ws.A4, ws.b4, ws.A5, ws.b5,
            ws.Jc,
        )  # fmt: skip
        if nc and ws.force_weight != self.w_force:
            ws.A5[self.nj :, ws.f0 : ws.d0] = self.w_force * np.eye(3 * nc)
            ws.force_weight = self.w_force

    def _finish_compiled(
        self,
        ws: Workspace,
        M: np.ndarray,
        h: np.ndarray,
        sol: Solution,
        stance: np.ndarray,
        nc: int,
    ) -> WbcOutput:
        """The torques (39), forces and penetrations of the solved tick
        (``tick_kernel.finish``, which also shifts the history (56)-(57))."""
        tau, v_dot, f_c, delta = np.empty(self.nj), np.empty(self.nv), np.empty((4, 3)), np.empty(4)
        saturated = _tk.finish(
            M, h, ws.Jc, sol.x, stance, self.soft and nc > 0, self.tau_max, self._tau_max_tol,
            self.delta_prev1, self.delta_prev2, tau, v_dot, f_c, delta,
        )  # fmt: skip
        self.last_tau[:] = tau
        return WbcOutput(
            tau=tau,
            v_dot=v_dot,
            f_c=f_c,
            delta_d=delta,
            found=True,
            level_residuals=sol.residuals,
            levels=sol.levels,
            solve_time=sol.solve_time,
            torque_saturated=saturated,
        )
