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

Modules: this one holds the controller (configuration, state, model terms, the backends'
dispatch); the tick itself is in :mod:`sbip_wbc.step_numpy` (piqp backend: one method per
level) and :mod:`sbip_wbc.step_compiled` (compiled backend), the level matrices in
:mod:`sbip_wbc.workspace`, the tick's input and output in :mod:`sbip_wbc.controller_types`.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pinocchio as pin

from sbip.model.robot_model import RobotModel, build_robot_model
from sbip_wbc.controller_types import Reference, WbcOutput
from sbip_wbc.hqp import HierarchicalQP
from sbip_wbc.step_compiled import CompiledStep
from sbip_wbc.step_numpy import NumpyStep
from sbip_wbc.workspace import LEVEL_NAMES, Workspace


class WholeBodyController(NumpyStep, CompiledStep):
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
        self._read_tasks(cfg["robot"], wcfg)
        self.hqp = HierarchicalQP(
            sigma=float(wcfg["sigma"]),
            max_iter=int(wcfg["qp_max_iter"]),
            regularization=str(wcfg["regularization"]),
            backend=str(wcfg["qp_backend"]),
            active_set_max_iter=int(wcfg["active_set_max_iter"]),
        )
        self._ws: dict[int, Workspace] = {}
        # Desired-penetration history (56)-(57): delta_{d,k-1}, delta_{d,k-2} per foot.
        self.delta_prev1 = np.zeros(4)
        self.delta_prev2 = np.zeros(4)
        # What a reset foot's history becomes (wbc.history_init: zero, or the node writes
        # the measured depth and its rate before each step).
        self.history_seed1 = np.zeros(4)
        self.history_seed2 = np.zeros(4)
        self._prev_contact = np.zeros(4, dtype=bool)
        self.last_tau = np.zeros(self.nj)
        self._allocate_buffers()

    def _read_tasks(self, rcfg: dict[str, Any], wcfg: dict[str, Any]) -> None:
        """Torque limits, task gains, friction pyramid, force bounds and weights."""
        limit = np.asarray(rcfg["torque_limit"], dtype=float)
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

    def _allocate_buffers(self) -> None:
        """The model terms' buffers and the per-tick constants of both backends."""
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

    def workspace(self, nc: int) -> Workspace:
        ws = self._ws.get(nc)
        if ws is None:
            ws = self._ws[nc] = Workspace(self.nv, self.nj, nc, self.sides, self.soft)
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
        the same controller in four compiled calls (rounding level and the QPs'
        tolerance apart, :mod:`sbip_wbc.step_compiled`).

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
        return self._step_numpy(
            q, v, reference, contact, terrain_normal, kp, kd, dt, normal_force_scale,
            terms_ready,
        )  # fmt: skip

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
