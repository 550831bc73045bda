"""The footstep MPC of Section IV-B: one QP per horizontal axis, solved with piqp (dense).

Decision vector (11) per axis: ``z = [u_1, x_1, xd_1, ..., u_N, x_N, xd_N]`` with ``u_i``
the ZMP of footstep ``i`` and ``s_i = [x_i, xd_i]`` the CoM state at the end of footstep
``i``. The state at the end of the current footstep, ``s_0 = A(t_rem) s(0) + B(t_rem) u_0``
(12), is known from the measurement, as is the current ZMP ``u_0``.

Tasks (16), as weighted least squares ``1/2 sum w (r . z - b)^2``:

- dynamics (12): ``s_i = A_i s_{i-1} + B_i u_i`` (footstep ``i`` is walked on ZMP ``u_i``;
  the paper's (12) writes ``u_{i-1}``, its cost (16) ``u_i``: the latter is the one
  consistent with ``s_0`` using ``u_0``), weight ``q_dyn`` or a hard equality;
- velocity tracking (14): ``xd_i = v_des,i`` (``end_of_step``, the paper), weight
  ``q_des``. On a pendulum the velocity at the footstep ends is the largest of the step, so
  the mean speed of the periodic gait is below ``v_des`` (by 6 % for ANYmal C, 13 % for
  SOLO12 at T_s = 0.2 s). ``orbit_mean`` tracks instead the end-of-step velocity of the
  periodic orbit whose mean velocity is ``v_des``: ``kappa v_des`` with ``kappa`` from
  the step's flow (:func:`orbit_velocity_ratio`; for the LIP
  ``kappa = (w T / 2) / tanh(w T / 2)``). (Tracking the mean velocity directly leaves an
  undamped alternating mode in the ZMP sequence, so it is not offered.)
- step-length minimisation (15): ``u_i - u_{i-1} = 0``, weight ``q_min``;
- kinematic limit (13): ``|u_i - u_{i-1}| <= d`` (two-sided so that backward and lateral
  commands are limited too).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import piqp

from sbip_planner.lip import StepModel

DYNAMICS_MODES = ("hard", "soft")
_SOLVED = int(piqp.PIQP_SOLVED)
_STATUS_NAMES: dict[int, str] = {}
VELOCITY_MODES = ("end_of_step", "orbit_mean")


def orbit_velocity_ratio(step: StepModel) -> float:
    """End-of-step over mean velocity of the periodic gait on ``step`` (kappa >= 1).

    In coordinates relative to the footstep's ZMP, a periodic gait of step length ``l``
    starts every footstep in the same state ``e0``: ``Phi e0 = e0 + [l, 0]``, so
    ``e0 = (Phi - I)^-1 [l, 0]``; its end-of-step velocity is ``e0[1]`` and its mean
    velocity ``l / T``. For the LIP this is ``(w T / 2) / tanh(w T / 2)``.
    """
    phi = step.flow(step.duration)
    m = phi - np.eye(2)
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    return step.duration * (-m[1, 0] / det)


@dataclass
class AxisSolution:
    """Result of one axis QP.

    Attributes:
        found: the solver reported PIQP_SOLVED.
        zmp: ZMPs ``[u_0, u_1, ..., u_N]`` [m].
        states: CoM states ``[s_0, s_1, ..., s_N]`` (N+1, 2) at the footstep ends.
        iterations: interior-point iterations.
        solve_time: wall time of ``solve()`` [s].
        status: solver status name.
    """

    found: bool
    zmp: np.ndarray
    states: np.ndarray
    iterations: int = 0
    solve_time: float = 0.0
    status: str = ""


@dataclass
class MpcSettings:
    """Weights and options of the footstep MPC (the ``[planner]`` and ``[gait]`` keys)."""

    horizon: int
    step_duration: float
    q_dyn: float
    q_des: float
    q_min: float
    max_step_length: float
    dynamics: str = "hard"
    velocity_tracking: str = "end_of_step"
    eps_abs: float = 1e-9
    eps_rel: float = 1e-10
    max_iter: int = 100

    def __post_init__(self) -> None:
        if self.dynamics not in DYNAMICS_MODES:
            raise ValueError(
                f"planner.mpc_dynamics must be one of {DYNAMICS_MODES}, got {self.dynamics!r}"
            )
        if self.velocity_tracking not in VELOCITY_MODES:
            raise ValueError(
                f"planner.velocity_tracking must be one of {VELOCITY_MODES}, "
                f"got {self.velocity_tracking!r}"
            )
        if self.horizon < 1:
            raise ValueError(f"gait.horizon_steps must be >= 1, got {self.horizon}")
        if not self.q_dyn > self.q_des > self.q_min > 0:
            raise ValueError(
                "weights must be ordered q_dyn > q_des > q_min > 0 (16), got "
                f"{self.q_dyn}, {self.q_des}, {self.q_min}"
            )

    @classmethod
    def from_config(cls, cfg: dict) -> MpcSettings:
        """Build from the resolved config (sections ``gait`` and ``planner``)."""
        p = cfg["planner"]
        return cls(
            horizon=int(cfg["gait"]["horizon_steps"]),
            step_duration=float(cfg["gait"]["swing_duration"]),
            q_dyn=float(p["q_dyn"]),
            q_des=float(p["q_des"]),
            q_min=float(p["q_min"]),
            max_step_length=float(p["max_step_length"]),
            dynamics=p["mpc_dynamics"],
            velocity_tracking=p["velocity_tracking"],
        )


class AxisMpc:
    """One axis of the footstep MPC. Matrices are preallocated; piqp is set up on the first
    solve and updated afterwards."""

    def __init__(self, settings: MpcSettings) -> None:
        self.s = settings
        n = settings.horizon
        self.n = n
        self.nz = 3 * n
        self._solver = piqp.DenseSolver()
        st = self._solver.settings
        st.verbose = False
        st.compute_timings = False
        st.eps_abs = settings.eps_abs
        st.eps_rel = settings.eps_rel
        st.max_iter = settings.max_iter
        self._is_setup = False
        # Least-squares rows: N step-min + N velocity (+ 2N soft dynamics).
        n_dyn_rows = 2 * n
        n_rows = 2 * n + (n_dyn_rows if settings.dynamics == "soft" else 0)
        self._r = np.zeros((n_rows, self.nz))
        self._b = np.zeros(n_rows)
        self._w = np.zeros(n_rows)
        self._aeq = np.zeros((n_dyn_rows, self.nz))
        self._beq = np.zeros(n_dyn_rows)
        g = np.zeros((n, self.nz))
        for i in range(n):
            g[i, 3 * i] = 1.0
            if i > 0:
                g[i, 3 * (i - 1)] = -1.0
        self._g = np.asfortranarray(g)
        self._hl = np.full(n, -settings.max_step_length)
        self._hu = np.full(n, settings.max_step_length)
        self._p = np.zeros((self.nz, self.nz), order="F")
        self._c = np.zeros(self.nz)
        self._last_key: np.ndarray | None = None
        self._neg_rw_t: np.ndarray | None = None
        self._fill_constant_rows()

    # Index helpers into z.
    @staticmethod
    def _u(i: int) -> int:
        return 3 * (i - 1)

    @staticmethod
    def _x(i: int) -> int:
        return 3 * (i - 1) + 1

    @staticmethod
    def _v(i: int) -> int:
        return 3 * (i - 1) + 2

    def _fill_constant_rows(self) -> None:
        n, s = self.n, self.s
        r, w = self._r, self._w
        for i in range(1, n + 1):
            row = i - 1  # step-length minimisation (15)
            r[row, self._u(i)] = 1.0
            if i > 1:
                r[row, self._u(i - 1)] = -1.0
            w[row] = s.q_min
            row = n + i - 1  # velocity tracking (14)
            r[row, self._v(i)] = 1.0
            w[row] = s.q_des
        if s.dynamics == "soft":
            w[2 * n :] = s.q_dyn

    def _dynamics_rows(self, mats: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """Rows of ``s_i - A_i s_{i-1} - B_i u_i`` (2N, nz), without the known s_0 part."""
        rows = np.zeros((2 * self.n, self.nz))
        for i in range(1, self.n + 1):
            a, b = mats[i - 1]
            k = 2 * (i - 1)
            rows[k, self._x(i)] = 1.0
            rows[k + 1, self._v(i)] = 1.0
            rows[k : k + 2, self._u(i)] = -b
            if i > 1:
                rows[k : k + 2, self._x(i - 1)] = -a[:, 0]
                rows[k : k + 2, self._v(i - 1)] = -a[:, 1]
        return rows

    def solve(
        self,
        state_now: np.ndarray,
        zmp_now: float,
        current_step: StepModel,
        future_steps: list[StepModel],
        v_des: np.ndarray,
        zmp1_fixed: float | None = None,
    ) -> AxisSolution:
        """Solve the QP for one axis.

        Args:
            state_now: measured ``[x, xdot]`` of the CoM now.
            zmp_now: current ZMP ``u_0`` [m], held for the rest of the current step.
            current_step: model of the rest of the current step (duration t_rem).
            future_steps: models of footsteps 1..N.
            v_des: desired velocity [m/s] per footstep (N,).
            zmp1_fixed: if given, ``u_1`` is pinned to it (the first footstep from standing
                is walked on feet that are already down), within the step limit.

        Returns:
            The solution (ZMPs and states including the known ``u_0``, ``s_0``).
        """
        return self.solve_prepared(
            state_now, zmp_now, StepBatch(current_step, future_steps, self.s), v_des, zmp1_fixed
        )

    def solve_prepared(
        self,
        state_now: np.ndarray,
        zmp_now: float,
        steps: StepBatch,
        v_des: np.ndarray,
        zmp1_fixed: float | None = None,
    ) -> AxisSolution:
        """:meth:`solve` with the step matrices already gathered (shared by both axes).

        The common tick updates the vectors in place and solves; the matrices are rebuilt
        and loaded (:meth:`_rebuild_matrices`, :meth:`_load_matrices`) only when the
        future steps' A, B change.
        """
        n, s = self.n, self.s
        if len(steps.mats) != n:
            raise ValueError(f"expected {n} future step models, got {len(steps.mats)}")
        a0, b0 = steps.current
        s0 = a0 @ np.asarray(state_now, dtype=float) + b0 * zmp_now
        # (The keys always have the same shape: array_equal's element test, NaN unequal.)
        matrices_changed = self._last_key is None or not (steps.key == self._last_key).all()
        if matrices_changed or self._neg_rw_t is None:
            self._rebuild_matrices(steps.mats)
        # Known right-hand sides.
        # Only these entries change: b[1:n] (step-length targets) and the dynamics
        # right-hand side past its first state stay zero from construction.
        self._b[0] = zmp_now
        self._b[n : 2 * n] = v_des
        if s.velocity_tracking == "orbit_mean":
            self._b[n : 2 * n] *= steps.ratios
        a1 = steps.mats[0][0]
        if s.dynamics == "soft":
            self._b[2 * n : 2 * n + 2] = a1 @ s0
        else:
            self._beq[0:2] = a1 @ s0
        np.matmul(self._neg_rw_t, self._b, out=self._c)
        # The step limits around u_0 (the others were set at construction).
        d = s.max_step_length
        self._hl[0] = -d + zmp_now
        self._hu[0] = d + zmp_now
        if zmp1_fixed is not None:
            pinned = min(max(zmp1_fixed, self._hl[0]), self._hu[0])
            self._hl[0] = self._hu[0] = pinned
        hard = s.dynamics == "hard"
        if not self._is_setup or matrices_changed:
            self._load_matrices(hard)
        else:
            self._solver.update(
                c=self._c, b=self._beq if hard else None, h_l=self._hl, h_u=self._hu
            )
        self._last_key = steps.key
        t0 = time.perf_counter()
        status = self._solver.solve()
        elapsed = time.perf_counter() - t0
        result = self._solver.result
        z = np.array(result.x)
        zmp = np.empty(n + 1)
        zmp[0] = zmp_now
        zmp[1:] = z[0::3]
        states = np.empty((n + 1, 2))
        states[0] = s0
        states[1:, 0] = z[1::3]
        states[1:, 1] = z[2::3]
        code = int(status)
        found = code == _SOLVED and bool(np.isfinite(z).all())
        name = _STATUS_NAMES.get(code)
        if name is None:  # the pybind11 enum's str() is slow: once per status
            name = _STATUS_NAMES[code] = str(status)
        return AxisSolution(
            found=found,
            zmp=zmp,
            states=states,
            iterations=result.info.iter,
            solve_time=elapsed,
            status=name,
        )

    def _rebuild_matrices(self, mats: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """The QP's matrices depend only on the future steps' A, B (``mats``): their
        dynamics rows, then P and the factor of the linear cost."""
        dyn = self._dynamics_rows(mats)
        if self.s.dynamics == "soft":
            self._r[2 * self.n :] = dyn
        else:
            self._aeq[:] = dyn
        rw = self._r * self._w[:, None]
        self._p[:] = self._r.T @ rw
        self._neg_rw_t = -rw.T

    def _load_matrices(self, hard: bool) -> None:
        """Give piqp the matrices and vectors: set it up on the first solve, else update
        them all."""
        if not self._is_setup:
            self._solver.setup(
                self._p,
                self._c,
                np.asfortranarray(self._aeq) if hard else None,
                self._beq if hard else None,
                self._g,
                self._hl,
                self._hu,
            )
            self._is_setup = True
        else:
            self._solver.update(
                P=self._p,
                c=self._c,
                A=np.asfortranarray(self._aeq) if hard else None,
                b=self._beq if hard else None,
                h_l=self._hl,
                h_u=self._hu,
            )


class StepBatch:
    """The step matrices one MPC tick needs, gathered once for both axes.

    ``current`` is ``(A, B)`` of the rest of the current step, ``mats`` those of the N
    future steps, ``key`` their values in one array (to detect a change), ``ratios`` the
    orbit velocity ratios (``orbit_mean`` only), ``models`` the model objects.
    """

    __slots__ = ("current", "key", "mats", "models", "ratios")

    def __init__(
        self,
        current_step: StepModel,
        future_steps: list[StepModel],
        settings: MpcSettings,
        previous: StepBatch | None = None,
    ) -> None:
        self.current = current_step.matrices()
        self.models = tuple(future_steps)
        if (
            previous is not None
            and len(previous.models) == len(self.models)
            and all(a is b for a, b in zip(previous.models, self.models, strict=True))
        ):  # the same (immutable) model objects: the same values
            self.mats, self.key, self.ratios = previous.mats, previous.key, previous.ratios
            return
        self.mats = [m.matrices() for m in self.models]
        self.key = np.concatenate([np.concatenate((a.ravel(), b)) for a, b in self.mats])
        self.ratios = None
        if settings.velocity_tracking == "orbit_mean":
            self.ratios = np.array([_orbit_ratio_cached(m) for m in self.models])


def _orbit_ratio_cached(step: StepModel) -> float:
    """:func:`orbit_velocity_ratio` once per model object."""
    ratio = getattr(step, "_orbit_ratio", None)
    if ratio is None:
        ratio = orbit_velocity_ratio(step)
        step._orbit_ratio = ratio
    return ratio


@dataclass
class MpcSolution:
    """Both axes of one MPC solve."""

    x: AxisSolution
    y: AxisSolution
    solve_time: float = 0.0
    found: bool = field(init=False)

    def __post_init__(self) -> None:
        self.found = self.x.found and self.y.found

    @property
    def zmp(self) -> np.ndarray:
        """Planned ZMPs (N+1, 2): current, then N footsteps."""
        out = np.empty((self.x.zmp.shape[0], 2))
        out[:, 0] = self.x.zmp
        out[:, 1] = self.y.zmp
        return out


class FootstepMpc:
    """The x and y QPs of the footstep MPC (two separate solvers, same models)."""

    def __init__(self, settings: MpcSettings) -> None:
        self.settings = settings
        self.x = AxisMpc(settings)
        self.y = AxisMpc(settings)
        self._last_batch: StepBatch | None = None

    def solve(
        self,
        state_now_xy: np.ndarray,
        zmp_now_xy: np.ndarray,
        current_step: StepModel,
        future_steps: list[StepModel],
        v_des_xy: np.ndarray,
        zmp1_fixed_xy: np.ndarray | None = None,
    ) -> MpcSolution:
        """Solve both axes.

        Args:
            state_now_xy: (2, 2) rows ``[x, xdot]`` and ``[y, ydot]``.
            zmp_now_xy: current ZMP (2,).
            current_step, future_steps: step models (shared by both axes).
            v_des_xy: (N, 2) desired world velocity per footstep.
            zmp1_fixed_xy: optional pinned ``u_1`` (2,).
        """
        t0 = time.perf_counter()
        fx = None if zmp1_fixed_xy is None else float(zmp1_fixed_xy[0])
        fy = None if zmp1_fixed_xy is None else float(zmp1_fixed_xy[1])
        steps = StepBatch(current_step, future_steps, self.settings, self._last_batch)
        self._last_batch = steps
        sx = self.x.solve_prepared(state_now_xy[0], float(zmp_now_xy[0]), steps, v_des_xy[:, 0], fx)
        sy = self.y.solve_prepared(state_now_xy[1], float(zmp_now_xy[1]), steps, v_des_xy[:, 1], fy)
        return MpcSolution(sx, sy, time.perf_counter() - t0)
