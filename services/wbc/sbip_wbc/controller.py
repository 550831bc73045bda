"""Whole-body controller, paper Section V-C/D: eqs. (37)-(59), priorities of Table II.

Pure core: arrays in, arrays out; no I/O. One call of :meth:`WholeBodyController.step` is
one control tick: Pinocchio terms, the five priority levels, the hierarchical QP
(:mod:`sbip_wbc.hqp`) and the torques (39).

Optimisation vector (40): ``x = [v_dot (nv), f_c (3 nc), delta_d (nc)]``, with f_c the
contact forces of the stance feet in the world frame (Jacobians LOCAL_WORLD_ALIGNED at
the foot frames) and delta_d their desired penetrations; the rigid baseline (RC) has no
delta_d.

Levels (Table II):

1. physical consistency (41): ``M_u v_dot - J_cu' f = -h_u``;
2. torque limits (43), friction pyramid (45)-(49), force modulation (50);
3. soft contact (55) with the desired-penetration history (56)-(57) (RC: rigid contact (3));
4. base linear (51), base angular (52) and swing-foot (53) tracking;
5. energy (58) and contact-force (59) minimisation.

Frames: v is Pinocchio's free-flyer velocity (base linear and angular velocity in the BASE
frame). The base tasks are written on the world-frame quantities: with R the base
rotation, ``p_dot = R v_B`` so ``p_ddot = R v_dot_B + R (w_B x v_B)``, and ``w = R w_B`` so
``w_dot = R w_dot_B``; i.e. J_b,lin = [R 0 0], J_b,ang = [0 R 0] (the root joint's
LOCAL_WORLD_ALIGNED Jacobian) with the bias terms above.

Two deliberate readings of the paper's printed equations (both say what (51)-(53) say
for the other tasks):

- (51) and (53) print the feed-forward term as a velocity; it is the desired acceleration.
- (52) prints ``K_d w_des + K_p (q_des - q)``; we use the PD law of (51) and (53):
  ``w_dot_des + K_d (w_des - w) + K_p log(R_des R')`` (world frame).

Sign of (55): the text says ``delta_d <= 0`` but C_4 = [0 0 -I], d_4 = 0 means
``delta_d >= 0`` (compression only), which is what we impose.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from sbip.model.robot_model import RobotModel, build_robot_model
from sbip_wbc import hqp_kernel as _k
from sbip_wbc import tick_kernel as _tk
from sbip_wbc.hqp import HierarchicalQP, LevelSolution, PackedLevels

LEVEL_NAMES = ("consistency", "limits", "contact", "tracking", "minimisation")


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


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~10 us on 3-vectors; this is ~1 us.
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


@dataclass
class Reference:
    """Desired motion at this tick, world frame.

    Attributes:
        base_position: [3] m.
        base_velocity: [3] m/s.
        base_acceleration: [3] m/s^2.
        base_orientation: [4] quaternion x y z w.
        base_angular_velocity: [3] rad/s (world).
        base_angular_acceleration: [3] rad/s^2 (world).
        foot_positions: [4, 3] m, foot frames in the config's foot order (only swing feet
            are tracked).
        foot_velocities: [4, 3] m/s.
        foot_accelerations: [4, 3] m/s^2.
    """

    base_position: np.ndarray
    base_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    base_acceleration: np.ndarray = field(default_factory=lambda: np.zeros(3))
    base_orientation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 0, 1]))
    base_angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    base_angular_acceleration: np.ndarray = field(default_factory=lambda: np.zeros(3))
    foot_positions: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    foot_velocities: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))
    foot_accelerations: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))


@dataclass
class WbcOutput:
    """Result of one tick.

    Attributes:
        tau: [12] joint torques (39) [N m], Pinocchio joint order; on failure the last
            safe torques (never NaN).
        v_dot: [nv] generalised accelerations (zeros on failure).
        f_c: [4, 3] contact forces in the world frame [N] (zero rows for swing feet).
        delta_d: [4] desired penetrations [m] (zeros for swing feet and for RC).
        found: the hierarchical QP solved every level.
        level_residuals: [5, 2] per level [||A x - b||, ||inequality violation||].
        levels: the HQP's per-level diagnostics.
        solve_time: HQP wall time [s].
        torque_saturated: tau had to be clipped to the limits (only if level 2 was
            infeasible).
    """

    tau: np.ndarray
    v_dot: np.ndarray
    f_c: np.ndarray
    delta_d: np.ndarray
    found: bool
    level_residuals: np.ndarray
    levels: list[LevelSolution]
    solve_time: float
    torque_saturated: bool = False


class _Workspace:
    """Preallocated level matrices for one number of stance feet nc.

    The block layout depends on nc only (the k-th stance foot owns columns nv + 3k ... of
    f_c and row block k of every contact task), so the zero blocks are written once and
    each tick only overwrites the non-zero blocks.
    """

    def __init__(self, nv: int, nj: int, nc: int, sides: int, soft: bool) -> None:
        self.nc = nc
        nd = nc if soft else 0
        n = nv + 3 * nc + nd
        self.n = n
        self.f0 = nv  # first force column
        self.d0 = nv + 3 * nc  # first delta column
        nsw = 4 - nc
        m2 = nj + sides * nc + nc  # 2: torque limits (43), friction (45), modulation (50)
        m3 = 4 * nc if soft else 3 * nc  # 3: soft contact (55) or rigid contact (3)
        m4 = 6 + 3 * nsw  # 4: base linear (51), base angular (52), swing feet (53)
        m5 = nj + 3 * nc  # 5: energy (58), contact forces (59)
        # The level matrices are views into one packed copy (the compiled HQP's input).
        self.packed = PackedLevels(n, (6, 0, m3, m4, m5), (0, m2, nd, 0, 0), LEVEL_NAMES)
        self.levels = self.packed.levels
        L1, L2, L3, L4, L5 = self.levels
        self.A1, self.b1 = L1.A, L1.b
        self.C2, self.lo2, self.hi2 = L2.C, L2.lower, L2.upper
        self.hi2[:] = 0.0  # friction rows: -inf <= . <= 0 (the others are set each tick)
        self.A3, self.b3 = L3.A, L3.b
        self.C3, self.lo3, self.hi3 = L3.C, L3.lower, L3.upper
        self.lo3[:] = 0.0
        if soft:
            self.C3[:, self.d0 :] = np.eye(nd)  # delta_d >= 0
        self.A4, self.b4 = L4.A, L4.b
        self.A5, self.b5 = L5.A, L5.b
        self.force_weight = None  # weight written into A5's force block
        self.Jc = np.zeros((3 * nc, nv))  # stacked stance-foot Jacobians
        self.Jcdv = np.zeros(3 * nc)  # stacked J_c_dot v
        # Index patterns of the per-foot blocks, for one fancy-indexed write per block.
        k = np.arange(nc)
        c3 = np.arange(3)
        self.force_cols = (self.f0 + 3 * k[:, None] + c3).ravel()  # (3 nc,) foot k, axis c
        # friction rows (45): row nj + sides k + j, column f0 + 3 k + c
        j = np.arange(sides)
        self.fr_rows = np.broadcast_to(
            (nj + sides * k[:, None] + j)[:, :, None], (nc, sides, 3)
        ).ravel()
        self.fr_cols = np.broadcast_to(
            (self.f0 + 3 * k[:, None] + c3)[:, None, :], (nc, sides, 3)
        ).ravel()
        # force modulation rows (50): row nj + sides nc + k, columns of foot k
        self.fm_rows = np.repeat(nj + sides * nc + k, 3)
        # soft contact (55): force rows k, kinematic rows nc + k, delta columns d0 + k
        self.row_k = np.repeat(k, 3)
        self.delta_cols = self.d0 + k


class WholeBodyController:
    """The hierarchical whole-body controller (SC soft or RC rigid).

    Args:
        cfg: the resolved configuration (sections ``robot`` and ``wbc`` are used).
        kind: "soft" (SC, soft contact (55)) or "rigid" (RC, rigid contact (3)); default
            ``cfg["wbc"]["kind"]``.
        robot: a prebuilt RobotModel (default: built from ``cfg["robot"]``).
    """

    def __init__(
        self, cfg: dict[str, Any], kind: str | None = None, robot: RobotModel | None = None
    ) -> None:
        wcfg = cfg["wbc"]
        kind = kind or wcfg["kind"]
        if kind not in ("soft", "rigid"):
            raise ValueError(f"kind must be 'soft' or 'rigid', got {kind!r}")
        self.kind = kind
        self.soft = kind == "soft"
        self.robot = robot or build_robot_model(cfg["robot"])
        self.model = self.robot.model
        self.data = self.model.createData()
        self.nv = self.model.nv
        self.nj = self.nv - 6
        self.foot_ids = self.robot.foot_frame_ids
        self.n_feet = len(self.foot_ids)
        if self.n_feet != 4:
            raise ValueError(f"the WBC expects four feet, got {self.n_feet}")

        limit = np.asarray(cfg["robot"]["torque_limit"], dtype=float)
        self.tau_max = np.broadcast_to(limit, (self.nj,)).copy()  # [N m]
        self.kp_lin = np.broadcast_to(np.asarray(wcfg["base_linear_kp"], float), (3,)).copy()
        self.kd_lin = np.broadcast_to(np.asarray(wcfg["base_linear_kd"], float), (3,)).copy()
        self.kp_ang = np.broadcast_to(np.asarray(wcfg["base_angular_kp"], float), (3,)).copy()
        self.kd_ang = np.broadcast_to(np.asarray(wcfg["base_angular_kd"], float), (3,)).copy()
        self.kp_sw = np.broadcast_to(np.asarray(wcfg["swing_kp"], float), (3,)).copy()
        self.kd_sw = np.broadcast_to(np.asarray(wcfg["swing_kd"], float), (3,)).copy()
        self.mu = float(wcfg["mu"])
        self.sides = int(wcfg["friction_sides"])
        if self.sides < 3:
            raise ValueError(f"wbc.friction_sides must be >= 3, got {self.sides}")
        self.f_min = float(wcfg["normal_force_min"])  # [N]
        self.f_max = float(wcfg["normal_force_max"])  # [N]
        if not 0.0 <= self.f_min <= self.f_max:
            raise ValueError("need 0 <= wbc.normal_force_min <= wbc.normal_force_max")
        self.fade_max = bool(wcfg["force_fade_max"])
        self.w_energy = float(wcfg["energy_weight"])
        self.w_force = float(wcfg["force_weight"])
        theta = 2.0 * np.pi * np.arange(self.sides) / self.sides
        self._cos, self._sin = np.cos(theta), np.sin(theta)
        self.hqp = HierarchicalQP(
            sigma=float(wcfg["sigma"]),
            max_iter=int(wcfg["qp_max_iter"]),
            regularization=str(wcfg["regularization"]),
            backend=str(wcfg["qp_backend"]),
            active_set_max_iter=int(wcfg["active_set_max_iter"]),
        )

        self._ws: dict[int, _Workspace] = {}
        # Desired-penetration history (56)-(57): delta_{d,k-1}, delta_{d,k-2} per foot.
        self.delta_prev1 = np.zeros(4)
        self.delta_prev2 = np.zeros(4)
        self._prev_contact = np.zeros(4, dtype=bool)
        self.last_tau = np.zeros(self.nj)
        self._J = np.zeros((4, 3, self.nv))
        self._Jdv = np.zeros((4, 3))
        self._p = np.zeros((4, 3))
        self._N = np.zeros((4, 3))  # terrain normal, heading, lateral at each foot
        self._H = np.zeros((4, 3))
        self._L = np.zeros((4, 3))
        # lean-step constants and buffers
        self._patterns: dict[int, tuple] = {}
        self._neg_tau_max = -self.tau_max
        self._tau_max_tol = self.tau_max + 1e-6  # saturation test (as controller_reference's)
        self._cos3 = self._cos[:, None].copy()
        self._sin3 = self._sin[:, None].copy()
        self._T2 = np.zeros((2, 3))  # heading and lateral rows of one terrain plane
        self._compiled = self.hqp.backend == "compiled"  # compiled levels and HQP
        self._ones4 = np.ones(4)
        # compiled step's buffers
        self._kp4, self._kd4 = np.zeros(4), np.zeros(4)
        self._normals = np.zeros((4, 3))
        self._E = np.zeros((3, 3))

    def reset(self) -> None:
        """Forget the penetration history and the last torques."""
        self.delta_prev1[:] = 0.0
        self.delta_prev2[:] = 0.0
        self._prev_contact[:] = False
        self.last_tau[:] = 0.0

    def warm_up(self) -> float:
        """Compile (or load from numba's cache) the compiled kernels with the types of a
        control tick: one standing and one trotting step at the standing pose, then
        :meth:`reset` (the controller's state is as before). Returns the time taken [s]."""
        t0 = time.perf_counter()
        if self._compiled:
            q = self.robot.q_standing.copy()
            v = np.zeros(self.nv)
            ref = self.standing_reference(q)
            for contact in ([True] * 4, [True, False, False, True]):
                self.step(q, v, ref, np.array(contact), np.array([0.0, 0.0, 1.0]), 1e4, 1e2, 0.005)
            self.reset()
            self.hqp.fallbacks = 0
        return time.perf_counter() - t0

    def workspace(self, nc: int) -> _Workspace:
        ws = self._ws.get(nc)
        if ws is None:
            ws = self._ws[nc] = _Workspace(self.nv, self.nj, nc, self.sides, self.soft)
        return ws

    def standing_reference(self, q: np.ndarray) -> Reference:
        """Hold the base pose of ``q`` and the feet where they are (start-up)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        feet = np.array([self.data.oMf[f].translation for f in self.foot_ids])
        return Reference(
            base_position=np.array(q[:3], dtype=float),
            base_orientation=np.array(q[3:7], dtype=float),
            foot_positions=feet,
        )

    def foot_positions(self, q: np.ndarray) -> np.ndarray:
        """World positions of the foot frames [4, 3] at ``q``."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return np.array([self.data.oMf[f].translation for f in self.foot_ids])

    # ---------------------------------------------------------------------------------

    def model_terms(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Pinocchio terms of the next :meth:`step` at (q, v): M, h, the foot Jacobians,
        J_dot v and positions (one computeAllTerms). Returns the foot positions [4, 3]
        (world; a view, valid until the next call), which the ticker's early-touchdown
        test reads instead of a second forward kinematics. Call :meth:`step` with
        ``terms_ready=True`` and the same q, v afterwards."""
        model, data = self.model, self.data
        pin.computeAllTerms(model, data, q, v)
        J, Jdv, p = self._J, self._Jdv, self._p
        LWA = pin.LOCAL_WORLD_ALIGNED
        for i, fid in enumerate(self.foot_ids):
            J[i] = pin.getFrameJacobian(model, data, fid, LWA)[:3]
            # computeAllTerms leaves the zero-acceleration (bias) accelerations in data.a,
            # so the classical acceleration of the frame is J_dot v (checked in the tests).
            Jdv[i] = pin.getFrameClassicalAcceleration(model, data, fid, LWA).linear
            p[i] = data.oMf[fid].translation
        return p

    def _pattern(self, contact: np.ndarray) -> tuple:
        """Index arrays of one contact pattern (16 at most), built once."""
        key = int(contact[0]) | int(contact[1]) << 1 | int(contact[2]) << 2 | int(contact[3]) << 3
        pat = self._patterns.get(key)
        if pat is None:
            stance = np.flatnonzero(contact)
            swing = np.flatnonzero(~contact)
            pat = (stance, swing, stance.size, self.workspace(stance.size), np.arange(stance.size))
            self._patterns[key] = pat
        return pat

    def step(
        self,
        q: np.ndarray,
        v: np.ndarray,
        reference: Reference,
        contact: np.ndarray,
        terrain_normal: np.ndarray,
        kp: float | np.ndarray,
        kd: float | np.ndarray,
        dt: float,
        normal_force_scale: np.ndarray | None = None,
        terms_ready: bool = False,
    ) -> WbcOutput:
        """One control tick.

        With ``wbc.qp_backend = "piqp"``: the arithmetic of
        :func:`sbip_wbc.controller_reference.step_reference` (its
        oracle, equal bit for bit) with less per-tick overhead (index patterns per
        contact set, fewer temporaries, the lean HQP solve). With "compiled" (default):
        :meth:`_step_compiled`, the same controller in four compiled calls (rounding
        level and the QPs' tolerance apart).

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
            terms_ready: :meth:`model_terms` was called with this q, v (skip it here).

        Returns:
            WbcOutput (never NaN; ``found`` False means: keep the last safe command).
        """
        if self._compiled:
            return self._step_compiled(
                q, v, reference, contact, terrain_normal, kp, kd, dt, normal_force_scale,
                terms_ready,
            )  # fmt: skip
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

        # Touchdown resets the history (paper: the penetration starts from zero).
        reset = ~contact | (contact & ~self._prev_contact)
        self.delta_prev1[reset] = 0.0
        self.delta_prev2[reset] = 0.0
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
        self, ws: _Workspace, M: np.ndarray, h: np.ndarray, mJcT: np.ndarray
    ) -> None:
        """Level 1, physical consistency (41): ``M_u v_dot - J_cu' f = -h_u``."""
        ws.A1[:, : self.nv] = M[:6]
        ws.A1[:, ws.f0 : ws.d0] = mJcT[:6]
        np.negative(h[:6], out=ws.b1)

    def _limits_level(
        self,
        ws: _Workspace,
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
        ws: _Workspace,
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
        ws: _Workspace,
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
            - R @ _cross(wB, vB)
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
        self, ws: _Workspace, M: np.ndarray, h: np.ndarray, mJcT: np.ndarray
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
        self, ws: _Workspace, M: np.ndarray, h: np.ndarray, stance: np.ndarray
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
        """:meth:`step` with the compiled backend: the inputs' check, history reset and
        terrain frames (``tick_kernel.prepare``), the level assembly
        (``hqp_kernel.assemble_levels``), the HQP and the torques (``tick_kernel.finish``)
        in four compiled calls (rounding-level differences to the numpy path)."""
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
        N, Hd, Ld, E = self._N, self._H, self._L, self._E
        if not _tk.prepare(
            q, v, self._kp4, self._kd4, self._normals, contact, self._prev_contact,
            self.delta_prev1, self.delta_prev2, R, _c64(ref.base_orientation), N, Hd, Ld, E,
        ):  # fmt: skip
            return self._failure(nc)
        if scale is None:
            sc = self._ones4[:nc]
        else:
            sc = np.minimum(np.maximum(np.asarray(scale, dtype=float)[stance], 0.0), 1.0)
        _k.assemble_levels(
            M, h, self._J, self._Jdv, self._p, v, q[:3], R, stance, swing,
            N, Hd, Ld, single, self.tau_max, self.mu, self._cos, self._sin, self.f_min,
            self.f_max, self.fade_max, sc, self.soft, self.delta_prev1[stance],
            self.delta_prev2[stance], self._kp4[stance], self._kd4[stance], float(dt),
            _c64(ref.base_acceleration), _c64(ref.base_velocity), _c64(ref.base_position),
            _c64(ref.base_angular_acceleration), _c64(ref.base_angular_velocity),
            pin.log3(E), _c64(ref.foot_accelerations), _c64(ref.foot_velocities),
            _c64(ref.foot_positions), self.kp_lin, self.kd_lin, self.kp_ang, self.kd_ang,
            self.kp_sw, self.kd_sw, self.w_energy,
            ws.A1, ws.b1, ws.C2, ws.lo2, ws.hi2, ws.A3, ws.b3, ws.A4, ws.b4, ws.A5, ws.b5,
            ws.Jc,
        )  # fmt: skip
        if nc and ws.force_weight != self.w_force:
            ws.A5[self.nj :, ws.f0 : ws.d0] = self.w_force * np.eye(3 * nc)
            ws.force_weight = self.w_force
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
        tau, v_dot, f_c, delta = np.empty(self.nj), np.empty(self.nv), np.empty((4, 3)), np.empty(4)
        saturated = _tk.finish(
            M, h, ws.Jc, x, stance, self.soft and nc > 0, self.tau_max, self._tau_max_tol,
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

    def _failure(self, nc: int) -> WbcOutput:
        return WbcOutput(
            tau=self.last_tau.copy(),
            v_dot=np.zeros(self.nv),
            f_c=np.zeros((4, 3)),
            delta_d=np.zeros(4),
            found=False,
            level_residuals=np.full((len(LEVEL_NAMES), 2), -1.0),  # no solution
            levels=[],
            solve_time=0.0,
        )
