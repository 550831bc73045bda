"""Hierarchical quadratic programming, paper Section V-A/B, eqs. (25)-(36).

A problem is a list of priority levels. Level p is the task pair (28)

    A_p x - b_p = s_e,p        (equalities, least squares)
    l_p <= C_p x <= u_p        (inequalities, violation absorbed by slacks s_i,p)

The paper writes one-sided rows ``C x - d <= s``; a double-sided row ``l <= C x <= u`` with
one slack is the same thing as the two rows ``[C; -C] x <= [u; -l]`` (at most one side can
be violated when l <= u, so the optimal slack is the same), with half the slack variables.

Levels are solved in order. Level p + 1 only moves x inside the null space of the stacked
equality matrices of levels 1..p (29)-(30), and keeps every higher inequality with its
optimal slack (35), so no lower level can degrade a higher one. sigma (32) regularises the
step.

Two equivalent parametrisations of the null space are implemented:

- ``method="nullspace"`` (default): an orthonormal basis Z of the null space from an SVD
  of ``A_p Z_{p-1}``; level p solves for z in R^r, r = dim null space, so the QPs shrink
  level by level;
- ``method="projector"``: the paper's recursive projector N_p = N_{p-1} Null(A_p N_{p-1})
  (30) with n variables at every level (kept as the reference for the test that both
  agree).

Per level (exact shortcuts first, piqp only when needed):

1. the unconstrained minimiser (closed form from the SVD); if it satisfies the level's
   own and the carried inequalities it is the optimum of the convex level problem;
2. otherwise keep the level's unconstrained optimum and move only in the null space of
   its equalities, min ||w||^2 subject to the rows at z_unc + N w (a hard QP, no slacks;
   for a level with inequalities only N = I). If feasible, its optimum has the smallest
   possible equality residual and zero slack: the sigma -> 0 limit of (31) (the slack
   formulation would trade an O(sigma) violation for a smaller sigma ||z||^2). If it is
   infeasible (or the equalities leave no null space), go to 3;
3. the slack QP (31)-(35) over [z, s] (or, when the level has no inequalities of its
   own, the plain QP with the carried rows).

A level with inequalities only that its z = 0 violates is deferred: its rows are carried
hard to the next level instead of solving a QP for a feasible point the levels below
would move anyway (``_defer_rule``; solved properly if the next level finds them
infeasible). Violated rows of a level are fixed as equalities below it (``_carry_rule``).

Failures are data: a level whose QP does not solve returns ``found=False``, the solve
stops and ``Solution.x`` holds the (finite) solution of the levels above it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import piqp
from numpy.linalg import _umath_linalg

from sbip_wbc import hqp_kernel as _k

# numpy's LAPACK gufuncs, called without the Python wrappers of np.linalg (the same C
# kernels, so the same bits; failures come back as NaN and are checked by the caller).
_svd_full = _umath_linalg.svd_f
_cholesky = _umath_linalg.cholesky_lo
_solve1 = _umath_linalg.solve1
_now = time.perf_counter

_SOLVED = piqp.PIQP_SOLVED
_INFEASIBLE = piqp.PIQP_PRIMAL_INFEASIBLE

# level modes of the compiled solve (hqp_kernel.M_*)
_MODE_NAMES = (
    "",
    "unconstrained",
    "hard_qp",
    "slack_qp",
    "qp",
    "no_freedom",
    "deferred",
    "failed",
)
BACKENDS = ("compiled", "piqp")


@dataclass
class Level:
    """One priority level (28): equalities ``A x = b`` and inequalities ``lower <= C x <=
    upper`` (``lower`` defaults to -inf, as in the paper's ``C x <= d``).

    Attributes:
        A: (me, n) equality matrix (me may be 0).
        b: (me,) equality target.
        C: (mi, n) inequality matrix (mi may be 0).
        upper: (mi,) upper bounds d (+inf for none).
        lower: (mi,) lower bounds (-inf for none).
        name: label for diagnostics.

    Every inequality row needs lower <= upper and at least one finite bound; a level that
    breaks this (or holds NaN) is reported as invalid, not solved.
    """

    A: np.ndarray
    b: np.ndarray
    C: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    name: str = ""

    @classmethod
    def make(
        cls,
        n: int,
        A: np.ndarray | None = None,
        b: np.ndarray | None = None,
        C: np.ndarray | None = None,
        d: np.ndarray | None = None,
        d_lower: np.ndarray | None = None,
        name: str = "",
    ) -> Level:
        """Build a level from the paper's form; missing parts become empty arrays.

        Args:
            n: number of variables.
            A, b: equality task (or None).
            C, d: inequality task ``C x <= d`` (or None).
            d_lower: optional lower bounds, making the rows ``d_lower <= C x <= d``.
            name: label.
        """
        if A is None:
            A, b = np.zeros((0, n)), np.zeros(0)
        if C is None:
            C, d = np.zeros((0, n)), np.zeros(0)
        if d is None:
            d = np.full(C.shape[0], np.inf)
        if d_lower is None:
            d_lower = np.full(C.shape[0], -np.inf)
        return cls(A=A, b=b, C=C, upper=d, lower=d_lower, name=name)


@dataclass
class LevelSolution:
    """Outcome of one level.

    Attributes:
        found: the level was solved (always True for closed-form solves).
        mode: "unconstrained", "hard_qp", "slack_qp" (suffix "_inexact": piqp's last
            iterate, verified feasible), "no_freedom", "failed" or "invalid".
        eq_residual: ||A x - b|| right after this level.
        ineq_violation: ||max(C x - u, 0) + max(l - C x, 0)|| right after this level
            (the optimal slack norm).
        null_dim: dimension of the free space this level solved in.
        solve_time: wall time of the level [s].
        iterations: piqp iterations (0 for closed-form solves).
    """

    found: bool
    mode: str
    eq_residual: float = 0.0
    ineq_violation: float = 0.0
    null_dim: int = 0
    solve_time: float = 0.0
    iterations: int = 0


@dataclass
class Solution:
    """Outcome of a hierarchical solve.

    Attributes:
        x: the solution (always finite; on failure, the solution of the levels above the
            failed one).
        found: every level was solved.
        levels: one LevelSolution per level solved or attempted.
        solve_time: total wall time [s].
    """

    x: np.ndarray
    found: bool
    levels: list[LevelSolution] = field(default_factory=list)
    solve_time: float = 0.0

    @property
    def residuals(self) -> np.ndarray:
        """(levels, 2) array of [eq_residual, ineq_violation] at each level's solve."""
        return np.array([[lv.eq_residual, lv.ineq_violation] for lv in self.levels])


def level_residuals(level: Level, x: np.ndarray) -> tuple[float, float]:
    """Return (||A x - b||, ||inequality violation||) of ``level`` at ``x``."""
    eq = float(np.linalg.norm(level.A @ x - level.b)) if level.A.shape[0] else 0.0
    if level.C.shape[0] == 0:
        return eq, 0.0
    cx = level.C @ x
    viol = np.maximum(cx - level.upper, 0.0) + np.maximum(level.lower - cx, 0.0)
    return eq, float(np.linalg.norm(viol))


class PackedLevels:
    """Levels stored in four stacked arrays, the input of the compiled solve.

    ``levels`` are views into the stacked arrays (row blocks), so a caller that writes
    its level matrices in place (the WBC's workspaces) fills the packed form at the same
    time. Build with :meth:`from_levels` (copies) or :meth:`allocate` (zeros).

    Attributes:
        A, b: stacked equalities; level i owns rows ea[i]:ea[i + 1].
        C, lower, upper: stacked inequalities; level i owns rows ca[i]:ca[i + 1].
        levels: the Level views.
    """

    def __init__(self, n: int, me: Sequence[int], mi: Sequence[int], names: Sequence[str]) -> None:
        self.n = int(n)
        self.ea = np.concatenate([[0], np.cumsum(me)]).astype(np.int64)
        self.ca = np.concatenate([[0], np.cumsum(mi)]).astype(np.int64)
        self.A = np.zeros((int(self.ea[-1]), self.n))
        self.b = np.zeros(int(self.ea[-1]))
        self.C = np.zeros((int(self.ca[-1]), self.n))
        self.lower = np.full(int(self.ca[-1]), -np.inf)
        self.upper = np.full(int(self.ca[-1]), np.inf)
        self.levels = []
        for i, name in enumerate(names):
            ea, eb, ca, cb = self.ea[i], self.ea[i + 1], self.ca[i], self.ca[i + 1]
            self.levels.append(
                Level(
                    self.A[ea:eb],
                    self.b[ea:eb],
                    self.C[ca:cb],
                    self.upper[ca:cb],
                    self.lower[ca:cb],
                    name,
                )
            )
        k = len(names)
        self.out = (np.zeros(self.n), np.zeros(k, np.int64), np.zeros(k), np.zeros(k))
        self.out_int = (np.zeros(k, np.int64), np.zeros(k, np.int64))

    @classmethod
    def from_levels(cls, levels: Sequence[Level], n: int) -> PackedLevels:
        """A packed copy of ``levels``."""
        pk = cls(
            n,
            [lv.A.shape[0] for lv in levels],
            [lv.C.shape[0] for lv in levels],
            [lv.name for lv in levels],
        )
        for dst, src in zip(pk.levels, levels, strict=True):
            dst.A[:] = src.A
            dst.b[:] = src.b
            dst.C[:] = src.C
            dst.lower[:] = src.lower
            dst.upper[:] = src.upper
        return pk

    def holds(self, levels: Sequence[Level]) -> bool:
        """``levels`` are this pack's own views."""
        return len(levels) == len(self.levels) and all(
            a is b for a, b in zip(levels, self.levels, strict=False)
        )


class HierarchicalQP:
    """Strict-priority solver of a list of Levels with piqp's dense interface.

    One ``piqp.DenseSolver`` is set up per QP shape (variables, rows) and then only updated,
    so the steady state of a controller whose contact set repeats allocates no solvers.

    Args:
        sigma: regularisation of (32).
        method: "nullspace" (reduced basis) or "projector" (paper's (29)-(30)).
        regularization: "full" adds sigma I to the whole reduced Hessian, as (32) is
            printed; this also biases the task directions by sigma / s^2 (s a singular
            value of A_p Z), 4e-4 relative on SOLO12's dynamics with sigma = 1e-6, so
            that the highest-priority equalities are not met exactly. "null" (default)
            adds sigma only on the null space of A_p Z, where (32) would be singular: Q
            is positive definite as (32) wants, the tasks are solved exactly (the
            sigma -> 0 limit), and the leftover freedom still gets the minimum norm.
            Both backends solve either rule.
        rank_tol: singular values below rank_tol * max singular value count as zero when
            computing null spaces.
        feas_tol: absolute tolerance added to carried inequality bounds (35) so that the
            higher levels' optimum stays strictly feasible for the QP solver.
        eps_abs, eps_rel, eps_gap_abs, eps_gap_rel, max_iter: piqp settings (primal/dual
            residual and duality-gap tolerances; piqp's defaults).
        hard_first: before the slack QP, try the hard QP in the null space of the level's
            equalities (step 2 of the module doc).
        active_tol: an inequality row violated by more than this at its level's optimum
            is fixed at its value for the lower levels (see ``_carry_rule``).
        defer: defer inequality-only levels to the next level (see ``_defer_rule``).
        accept_tol: largest row violation of an unconverged piqp iterate accepted as an
            inexact level solution (see ``_qp``).
        backend: "compiled" (default): the whole solve in one numba call
            (:mod:`sbip_wbc.hqp_kernel`: QR null spaces, dual active-set QPs; results equal
            the piqp path's to the QPs' tolerance, not bit for bit), falling back to the
            piqp path for a tick whose QP it cannot finish; "piqp": the piqp path, bit for
            bit the arithmetic of :func:`sbip_wbc.hqp_reference.solve_reference`.
        active_set_max_iter: iteration cap of one compiled QP (then the piqp fallback).
    """

    def __init__(
        self,
        sigma: float = 1e-6,
        method: str = "nullspace",
        regularization: str = "null",
        rank_tol: float = 1e-12,
        feas_tol: float = 1e-9,
        eps_abs: float = 1e-8,
        eps_rel: float = 1e-9,
        eps_gap_abs: float = 1e-8,
        eps_gap_rel: float = 1e-9,
        max_iter: int = 200,
        hard_first: bool = True,
        active_tol: float = 1e-6,
        accept_tol: float = 1e-7,
        defer: bool = True,
        backend: str = "compiled",
        active_set_max_iter: int = 500,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.backend = backend
        self.active_set_max_iter = int(active_set_max_iter)
        self.fallbacks = 0  # compiled solves redone with piqp
        if method not in ("nullspace", "projector"):
            raise ValueError(f"method must be 'nullspace' or 'projector', got {method!r}")
        if regularization not in ("null", "full"):
            raise ValueError(f"regularization must be 'null' or 'full', got {regularization!r}")
        self.regularization = regularization
        if sigma <= 0:
            raise ValueError(f"sigma must be > 0 (it makes (32) positive definite), got {sigma}")
        self.sigma = float(sigma)
        self.method = method
        self.rank_tol = float(rank_tol)
        self.feas_tol = float(feas_tol)
        self.eps_abs = float(eps_abs)
        self.eps_rel = float(eps_rel)
        self.eps_gap_abs = float(eps_gap_abs)
        self.eps_gap_rel = float(eps_gap_rel)
        self.max_iter = int(max_iter)
        self.hard_first = bool(hard_first)
        self.active_tol = float(active_tol)
        self.accept_tol = float(accept_tol)
        self.defer = bool(defer)
        self._solvers: dict[tuple[int, int], piqp.DenseSolver] = {}
        # carried-row buffers per (rows, variables), reused by solve
        self._bufs: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}
        self._eye: dict[int, np.ndarray] = {}
        self._packs: dict[tuple, PackedLevels] = {}

    def warm_up(self) -> float:
        """Compile (or load from numba's cache) the compiled solve with a small problem,
        so that the first control tick does not pay it. Returns the time taken [s]."""
        t0 = _now()
        if self.backend == "compiled":
            n = 3
            levels = [
                Level.make(n, A=np.eye(1, n), b=np.ones(1)),
                Level.make(n, C=np.eye(n), d=np.full(n, 0.5)),
                Level.make(n, A=np.ones((1, n)), b=np.full(1, 3.0)),
            ]
            self.solve(levels, n)
        return _now() - t0

    # -- helpers -------------------------------------------------------------------------

    def _identity(self, n: int) -> np.ndarray:
        eye = self._eye.get(n)
        if eye is None:
            eye = self._eye[n] = np.eye(n)
        return eye

    def _qp(
        self, P: np.ndarray, c: np.ndarray, G: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> tuple[np.ndarray | None, bool, int]:
        """Solve min 1/2 x'Px + c'x s.t. lo <= Gx <= hi.

        Returns:
            (x or None, exact, iterations). When piqp stops without converging (typically
            a free direction pinned by higher-level rows to an interval of width ~1e-9,
            where the interior point crawls), its last iterate is accepted as inexact if
            it is finite and satisfies every row within ``accept_tol``: it then keeps the
            higher levels intact, which is what the hierarchy needs.
        """
        key = (P.shape[0], G.shape[0])
        solver = self._solvers.get(key)
        P = np.asfortranarray(P)
        G = np.asfortranarray(G)
        if solver is None:
            solver = piqp.DenseSolver()
            s = solver.settings
            s.verbose = False
            s.compute_timings = False
            s.eps_abs = self.eps_abs
            s.eps_rel = self.eps_rel
            s.eps_duality_gap_abs = self.eps_gap_abs
            s.eps_duality_gap_rel = self.eps_gap_rel
            s.max_iter = self.max_iter
            solver.setup(P, c, None, None, G, lo, hi)
            self._solvers[key] = solver
        else:
            solver.update(P=P, c=c, G=G, h_l=lo, h_u=hi)
        status = solver.solve()
        res = solver.result
        iters = int(res.info.iter)
        if status == _INFEASIBLE:
            return None, False, iters
        x = np.array(res.x)
        if not np.all(np.isfinite(x)):
            return None, False, iters
        if status == _SOLVED:
            return x, True, iters
        g = G @ x
        tol = self.accept_tol
        if np.all(g <= hi + tol) and np.all(g >= lo - tol):
            return x, False, iters
        return None, False, iters

    # -- main ----------------------------------------------------------------------------

    def solve(
        self,
        levels: Sequence[Level],
        n: int | None = None,
        check: bool = True,
        packed: PackedLevels | None = None,
    ) -> Solution:
        """Solve ``levels`` (highest priority first).

        With the compiled backend, one numba call (see ``backend``); ``packed``: the
        levels are ``packed.levels`` (a caller that keeps a PackedLevels saves the copy).
        With the piqp backend, the same arithmetic as
        :func:`sbip_wbc.hqp_reference.solve_reference` (bit for bit), without its per-tick
        overhead: the first level's identity basis and zero start are not multiplied out,
        the carried-row buffers are reused across solves, and the LAPACK kernels are called
        without numpy's per-call wrappers. The projector method (tests only), and full
        regularisation with the piqp backend, run the reference.

        Args:
            levels: the priority levels; all share the variable dimension n.
            n: number of variables (default: from the first level).
            check: validate shapes and finiteness of every level first (a caller that
                builds the levels from checked inputs may skip it; a non-finite result is
                still reported as a failure).

        Returns:
            A Solution; never raises on infeasibility or solver failure.
        """
        if self.method == "projector" or (
            self.regularization == "full" and self.backend != "compiled"
        ):
            from sbip_wbc.hqp_reference import solve_reference  # tests only

            return solve_reference(self, levels, n, check)
        t_start = _now()
        if n is None:
            n = levels[0].A.shape[1] if levels else 0
        if check:
            for lv in levels:
                if not _finite_level(lv, n):
                    bad = LevelSolution(found=False, mode="invalid")
                    return Solution(np.zeros(n), False, [bad], _now() - t_start)
        if self.backend == "compiled" and levels:
            sol = self._solve_compiled(levels, n, packed, t_start)
            if sol is not None:
                return sol
            self.fallbacks += 1
        with np.errstate(all="ignore"):  # LAPACK failures are checked, as numpy would
            return self._solve(levels, n, t_start)

    def _solve_compiled(
        self, levels: Sequence[Level], n: int, packed: PackedLevels | None, t_start: float
    ) -> Solution | None:
        """The compiled solve; None when the kernel asks for the piqp fallback."""
        if packed is None or not packed.holds(levels):
            key = (n, *((lv.A.shape[0], lv.C.shape[0]) for lv in levels))
            packed = self._packs.get(key)
            if packed is None:
                packed = self._packs[key] = PackedLevels.from_levels(levels, n)
            else:
                for dst, src in zip(packed.levels, levels, strict=True):
                    dst.A[:] = src.A
                    dst.b[:] = src.b
                    dst.C[:] = src.C
                    dst.lower[:] = src.lower
                    dst.upper[:] = src.upper
        x, modes, eqs, viols = packed.out
        ndims, iters = packed.out_int
        status = _k.hqp_solve(
            n,
            packed.A,
            packed.b,
            packed.ea,
            packed.C,
            packed.lower,
            packed.upper,
            packed.ca,
            self.sigma,
            self.regularization == "full",
            self.feas_tol,
            self.rank_tol,
            self.active_tol,
            self.hard_first,
            self.defer,
            self.active_set_max_iter,
            x,
            modes,
            eqs,
            viols,
            ndims,
            iters,
        )
        if status == _k.FALLBACK:
            return None
        if status == _k.INVALID:
            bad = LevelSolution(found=False, mode="invalid")
            return Solution(np.zeros(n), False, [bad], _now() - t_start)
        out = [
            LevelSolution(
                m != _k.M_FAILED,
                _MODE_NAMES[m],
                float(e),
                float(v),
                int(d),
                0.0,
                int(it),
            )
            for m, e, v, d, it in zip(
                modes.tolist(),
                eqs.tolist(),
                viols.tolist(),
                ndims.tolist(),
                iters.tolist(),
                strict=True,
            )
            if m != _k.M_NONE
        ]
        return Solution(x.copy(), status == _k.OK, out, _now() - t_start)

    def _solve(self, levels: Sequence[Level], n: int, t_start: float) -> Solution:
        """The piqp path: each level reduced to the free space, then the first strategy
        that solves it (unconstrained, hard QP, slack QP), then its rows carried down."""
        sw = self._sweep(levels, n)
        nlev = len(levels)
        out: list[LevelSolution | None] = [None] * nlev
        no_defer: set[int] = set()
        i = 0
        while i < nlev:
            lv = levels[i]
            t0 = _now()
            if sw.r == 0:
                eq, viol = level_residuals(lv, sw.x)
                out[i] = LevelSolution(True, "no_freedom", eq, viol, 0, _now() - t0)
                i += 1
                continue
            task = self._reduce(lv, sw)
            feasible = task.holds(task.z_unc)
            if not feasible and task.me == 0 and self.defer and i not in no_defer:
                if sw.deferred < 0 and i + 1 < nlev and levels[i + 1].A.shape[0]:
                    self._defer_level(task, sw, i)
                    out[i] = LevelSolution(True, "deferred", null_dim=sw.r)
                    i += 1
                    continue
            if feasible:
                step = _Step(task.z_unc, "unconstrained", 0)
            else:
                step = self._constrained(task, sw)
                if step.z is None and sw.deferred >= 0:
                    # The deferred level's rows cannot hold here: solve it properly (with
                    # its slacks) and redo this level.
                    no_defer.add(sw.deferred)
                    i = sw.undo_deferral()
                    continue
                if step.z is None or not np.isfinite(step.z).all():
                    out[i] = LevelSolution(
                        False, "failed", null_dim=sw.r, solve_time=_now() - t0,
                        iterations=step.iters,
                    )  # fmt: skip
                    done = [lvs for lvs in out if lvs is not None]
                    x_out = np.zeros(n) if sw.x is None else sw.x
                    return Solution(x_out, False, done, _now() - t_start)
            out[i] = self._accept(task, step, sw, levels, out, t0)
            i += 1

        x = np.zeros(n) if sw.x is None else sw.x
        if sw.deferred >= 0:
            d_eq, d_viol = level_residuals(levels[sw.deferred], x)
            out[sw.deferred] = LevelSolution(True, "deferred", d_eq, d_viol, 0, 0.0, 0)
        return Solution(x, True, [lvs for lvs in out if lvs is not None], _now() - t_start)

    def _sweep(self, levels: Sequence[Level], n: int) -> _Sweep:
        """The state of a solve before its first level, with this shape's carried-row
        buffers (reused across solves)."""
        m_all = 0
        for lv in levels:
            m_all += lv.C.shape[0]
        bufs = self._bufs.get((m_all, n))
        if bufs is None:
            bufs = self._bufs[(m_all, n)] = (
                np.empty((m_all, n)),
                np.empty(m_all),
                np.empty(m_all),
                np.empty(m_all),
            )
        return _Sweep(n, *bufs)

    def _reduce(self, lv: Level, sw: _Sweep) -> _Task:
        """Level ``lv`` in the free space of the levels above: its rows times the basis,
        its residuals at the current x, and its unconstrained minimiser (closed form)."""
        task = _Task(lv, sw)
        x, B, r = sw.x, sw.B, sw.r
        if task.me:
            A = lv.A
            task.AB = AB = A + 0.0 if B is None else A @ B
            task.res = res = lv.b if x is None else lv.b - A @ x
            if task.me >= r:
                task.H = _normal_matrix_fast(AB)
            if task.H is not None:
                task.rank = r
                z_unc = _solve1(task.H, AB.T @ res, signature="dd->d")
                if z_unc.size and not np.isfinite(z_unc).all():
                    raise np.linalg.LinAlgError("Singular matrix")
            else:
                U, sv, task.Vt = _svd_full(AB, signature="d->ddd")
                if sv.size and not np.isfinite(sv[0]):
                    raise np.linalg.LinAlgError("SVD did not converge")
                smax = sv[0] if sv.size else 0.0
                rank = task.rank = int(np.count_nonzero(sv > self.rank_tol * max(smax, 1e-300)))
                z_unc = task.Vt[:rank].T @ ((U[:, :rank].T @ res) / sv[:rank])
            task.z_unc = z_unc
        else:
            task.z_unc = np.zeros(r)
        if task.mi:
            C = lv.C
            task.CB = C + 0.0 if B is None else C @ B
            task.cx = cx = np.zeros(task.mi) if x is None else C @ x
            task.own_lo, task.own_hi = lv.lower - cx, lv.upper - cx
        return task

    def _defer_level(self, task: _Task, sw: _Sweep, i: int) -> None:
        """Carry the rows of inequality-only level ``i`` hard to the next level (see
        ``_defer_rule``), remembering the state to redo it from."""
        tol, C, ncar, mi = self.feas_tol, task.level.C, sw.ncar, task.mi
        sw.saved = (sw.x, sw.B, sw.r, ncar, task.rel_lo.copy(), task.rel_hi.copy())
        sw.Cc[ncar : ncar + mi] = C
        sw.norm[ncar : ncar + mi] = np.sqrt(np.einsum("ij,ij->i", C, C))
        sw.lo[ncar : ncar + mi] = task.own_lo - tol
        sw.hi[ncar : ncar + mi] = task.own_hi + tol
        sw.ncar += mi
        sw.deferred = i

    def _constrained(self, task: _Task, sw: _Sweep) -> _Step:
        """A level whose unconstrained minimiser breaks a row: the hard QP if it is
        feasible, else the slack QP; ``z`` None when neither solves."""
        car = (
            _condition_rows(task.CcB, task.rel_lo, task.rel_hi, sw.norm[: sw.ncar])
            if sw.ncar
            else (np.zeros((0, sw.r)), np.zeros(0), np.zeros(0), True)
        )
        own = (
            _condition_rows(task.CB, task.own_lo, task.own_hi, None, self.feas_tol)
            if task.mi
            else None
        )
        step = _Step(None, "unconstrained", 0)
        if task.rank < sw.r and self.hard_first and (own is None or own[3]) and car[3]:
            step = self._hard_qp_level(task, own, car)
        if step.z is None and car[3]:
            step = self._slack_qp_level(task, car, step.iters)
        return step

    def _hard_qp_level(self, task: _Task, own: tuple | None, car: tuple) -> _Step:
        """Keep the level's unconstrained optimum and move only along the null space of its
        equalities: min ||w||^2 s.t. the rows at z_unc + N w. If feasible, this is the
        optimum (zero slack, sigma as tie-breaker)."""
        N = task.Vt[task.rank :].T if task.me else None
        rows = [car[0]] if own is None else [own[0], car[0]]
        Gz = np.vstack(rows) if len(rows) > 1 else rows[0]
        lo_z = car[1] if own is None else np.concatenate([own[1], car[1]])
        hi_z = car[2] if own is None else np.concatenate([own[2], car[2]])
        shift = Gz @ task.z_unc
        Gw = Gz @ N if N is not None else Gz
        k = Gw.shape[1]
        sol, exact, iters = self._qp(self._identity(k), np.zeros(k), Gw, lo_z - shift, hi_z - shift)
        if sol is None:
            return _Step(None, "unconstrained", iters)
        z = task.z_unc + (N @ sol if N is not None else sol)
        return _Step(z, "hard_qp" if exact else "hard_qp_inexact", iters)

    def _slack_qp_level(self, task: _Task, car: tuple, iters: int) -> _Step:
        """The level trades its equalities against the rows: the slack QP (31)-(35), or a
        plain QP when only carried rows bind (z = 0 is then feasible by construction,
        unless a deferred level's rows are carried)."""
        r, H = task.r, task.H
        if H is None:
            H = task.AB.T @ task.AB if task.me else np.zeros((r, r))
            if not task.me:
                H[np.diag_indices(r)] += self.sigma
            else:
                Vn = task.Vt[task.rank :].T
                H += self.sigma * (Vn @ Vn.T)
            task.H = H
        cz = -(task.AB.T @ task.res) if task.me else np.zeros(r)
        if task.mi:
            sol, exact, it2 = self._slack_qp(H, cz, task.CB, task.own_lo, task.own_hi, *car[:3])
            label = "slack_qp"
        else:
            sol, exact, it2 = self._qp(H, cz, *car[:3])
            label = "qp"
        iters += it2
        if sol is None:
            return _Step(None, "unconstrained", iters)
        return _Step(sol[:r], label if exact else label + "_inexact", iters)

    def _accept(
        self,
        task: _Task,
        step: _Step,
        sw: _Sweep,
        levels: Sequence[Level],
        out: list[LevelSolution | None],
        t0: float,
    ) -> LevelSolution:
        """Move x by the level's step, carry its rows down (35) and shrink the free space
        by its equalities and violated rows (29)-(30); returns the level's solution."""
        tol, z, me = self.feas_tol, step.z, task.me
        B, x = sw.B, sw.x
        if B is None:  # x = 0 + I z
            sw.x = x = z + 0.0 if x is None else x + z
        else:
            sw.x = x = x + B @ z
        if me:
            e = task.res - task.AB @ z
            eq = math.sqrt(e.dot(e))
        else:
            eq = 0.0
        if task.ncar:
            # Carried bounds relative to the new x, widened so z = 0 stays feasible.
            g_car = task.CcB @ z
            rel_lo, rel_hi = task.rel_lo, task.rel_hi
            np.subtract(rel_lo, g_car, out=rel_lo)
            np.subtract(rel_hi, g_car, out=rel_hi)
            np.minimum(rel_lo, -tol, out=rel_lo)
            np.maximum(rel_hi, tol, out=rel_hi)
        if sw.deferred >= 0:  # its rows hold now: they join the others
            d_eq, d_viol = level_residuals(levels[sw.deferred], x)
            out[sw.deferred] = LevelSolution(True, "deferred", d_eq, d_viol, sw.r, 0.0, 0)
            sw.deferred = -1
        viol, fixed = self._carry_rows(task, z, sw) if task.mi else (0.0, None)
        solved = LevelSolution(True, step.mode, eq, viol, sw.r, _now() - t0, step.iters)
        self._shrink(task, fixed, sw)
        return solved

    def _carry_rows(
        self, task: _Task, z: np.ndarray, sw: _Sweep
    ) -> tuple[float, np.ndarray | None]:
        """Carry the level's inequalities down with their optimal slacks (35); rows violated
        at the optimum are returned to be fixed instead (see ``_carry_rule``). Returns the
        level's violation norm and the fixed rows (None: none)."""
        tol, lv, C = self.feas_tol, task.level, task.level.C
        cx = task.cx + task.CB @ z
        s_up = np.maximum(cx - lv.upper, 0.0)
        s_dn = np.maximum(lv.lower - cx, 0.0)
        s = s_up + s_dn
        viol = math.sqrt(s.dot(s))
        violated = (s_up > self.active_tol) | (s_dn > self.active_tol)
        lo_rows = lv.lower - s_dn - cx - tol
        hi_rows = lv.upper + s_up - cx + tol
        Ck = C
        fixed = None
        if violated.any():
            fixed = C[violated]
            keep = ~violated
            Ck, lo_rows, hi_rows = C[keep], lo_rows[keep], hi_rows[keep]
        ncar, mk = sw.ncar, Ck.shape[0]
        sw.Cc[ncar : ncar + mk] = Ck
        sw.norm[ncar : ncar + mk] = np.sqrt(np.einsum("ij,ij->i", Ck, Ck))
        sw.lo[ncar : ncar + mk] = lo_rows
        sw.hi[ncar : ncar + mk] = hi_rows
        sw.ncar += mk
        return viol, fixed

    def _shrink(self, task: _Task, fixed: np.ndarray | None, sw: _Sweep) -> None:
        """Restrict the free space to the null space of the level's equalities (29)-(30)
        and of its violated rows (their value is fixed, see ``_carry_rule``)."""
        rank, Vt = task.rank, task.Vt
        if fixed is not None:
            E = np.vstack([task.level.A, fixed])
            if sw.B is not None:
                E = E @ sw.B
            _, sv, Vt = _svd_full(E, signature="d->ddd")
            if sv.size and not np.isfinite(sv[0]):
                raise np.linalg.LinAlgError("SVD did not converge")
            smax = sv[0] if sv.size else 0.0
            rank = int(np.count_nonzero(sv > self.rank_tol * max(smax, 1e-300)))
        if not rank:
            return
        if Vt is None:  # full column rank: nothing left
            sw.B = np.zeros((sw.n, 0))
            sw.r = 0
        elif sw.B is None:  # I V, as the C-ordered array the product would be
            B = np.ascontiguousarray(Vt[rank:].T)
            B += 0.0
            sw.B, sw.r = B, B.shape[1]
        else:
            B = sw.B @ Vt[rank:].T
            sw.B, sw.r = B, B.shape[1]

    @staticmethod
    def _defer_rule() -> None:
        """Deferred inequality-only levels (``defer=True``), implemented in ``solve``.

        A level with inequalities only and no equalities leaves the null space as it is;
        when its rows hold with zero slack its optimal set is simply their feasible set,
        and which feasible point it returns does not matter to the levels below (they
        optimise over the same affine space, subject to the same rows). So instead of
        solving it (a QP each tick for the WBC's force bounds), its rows are carried hard
        to the next level, which solves its own problem subject to them. If the next
        level cannot satisfy them (its QP is infeasible), the deferred level is solved
        properly, with its slacks, and the next level is redone: the result is the same
        lexicographic optimum either way.
        """

    def _slack_qp(
        self,
        H: np.ndarray,
        cz: np.ndarray,
        CB: np.ndarray,
        own_lo: np.ndarray,
        own_hi: np.ndarray,
        CcB: np.ndarray | None,
        car_lo: np.ndarray | None,
        car_hi: np.ndarray | None,
    ) -> tuple[np.ndarray | None, bool, int]:
        """The slack QP (31)-(35): variables [z, s], one slack per own inequality row."""
        r = H.shape[0]
        mi = CB.shape[0]
        nv = r + mi
        P = np.zeros((nv, nv))
        P[:r, :r] = H
        P[r:, r:] = self._identity(mi)
        c = np.zeros(nv)
        c[:r] = cz
        # Own rows scaled to unit norm in z (rows z cannot move keep scale 1: their slack
        # column keeps them well posed).
        nrm = np.linalg.norm(CB, axis=1)
        scale = 1.0 / np.where(nrm > 1e-12, nrm, 1.0)
        CBs, lo_s, hi_s = CB * scale[:, None], own_lo * scale, own_hi * scale
        up = np.flatnonzero(np.isfinite(own_hi))
        dn = np.flatnonzero(np.isfinite(own_lo))
        ncar = 0 if CcB is None else CcB.shape[0]
        G = np.zeros((up.size + dn.size + ncar, nv))
        lo = np.empty(G.shape[0])
        hi = np.empty(G.shape[0])
        # C z - s <= u  and  C z + s >= l
        G[: up.size, :r] = CBs[up]
        G[np.arange(up.size), r + up] = -scale[up]
        lo[: up.size] = -np.inf
        hi[: up.size] = hi_s[up]
        j = up.size
        G[j : j + dn.size, :r] = CBs[dn]
        G[j + np.arange(dn.size), r + dn] = scale[dn]
        lo[j : j + dn.size] = lo_s[dn]
        hi[j : j + dn.size] = np.inf
        j += dn.size
        if ncar:
            G[j:, :r] = CcB
            lo[j:] = car_lo
            hi[j:] = car_hi
        return self._qp(P, c, G, lo, hi)

    @staticmethod
    def _carry_rule() -> None:
        """How inequalities are carried down (35), implemented inline in ``solve``.

        A row violated at its level's optimum (slack > active_tol) has the same value
        c x = u + s* in every optimal solution of that level (were c x smaller, a smaller
        slack would be feasible, contradicting the uniqueness of the optimal slack), so
        the carried inequality of (35) is in fact an equality: it is added to the
        null-space basis instead of being carried. Same feasible set as (35), without
        the zero-width inequality pairs an interior-point solver stalls on.

        The other rows are carried with bounds widened by their slack and feas_tol; after
        each level the bounds are widened to contain the new x (by at most the QP
        solver's tolerance), so that z = 0 stays feasible for every lower level.
        """


class _Step(NamedTuple):
    """A strategy's answer for one level: the step z in the free space (None: not
    solved), the mode label and the QP iterations spent."""

    z: np.ndarray | None
    mode: str
    iters: int


class _Sweep:
    """The state of one piqp-path solve between levels: x, the free-space basis B
    (n x r), and the higher levels' inequalities carried down with their optimal slacks
    (35) as bounds relative to x, ``lo <= Cc (x' - x) <= hi``, in the first ``ncar``
    rows of reused buffers. ``x`` None is x = 0 and ``B`` None the identity (their
    products are skipped: exact, A I = A, b - A 0 = b, 0 + y = y)."""

    __slots__ = ("n", "x", "B", "r", "Cc", "norm", "lo", "hi", "ncar", "deferred", "saved")

    def __init__(
        self, n: int, Cc: np.ndarray, norm: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> None:
        self.n = n
        self.x: np.ndarray | None = None if n else np.zeros(0)
        self.B: np.ndarray | None = None
        self.r = n
        self.Cc, self.norm, self.lo, self.hi = Cc, norm, lo, hi  # norm: row norms of Cc in x
        self.ncar = 0
        self.deferred = -1  # the deferred level (see _defer_rule), its rows carried hard
        self.saved: tuple | None = None  # (x, B, r, ncar, lo, hi) to redo it from

    def undo_deferral(self) -> int:
        """Back to the state before the deferred level; returns its index."""
        x, B, r, ncar, lo_saved, hi_saved = self.saved
        self.x, self.B, self.r, self.ncar = x, B, r, ncar
        self.lo[:ncar], self.hi[:ncar] = lo_saved, hi_saved
        i, self.deferred = self.deferred, -1
        return i


class _Task:
    """One level reduced to the free space of the levels above it (see
    ``HierarchicalQP._reduce``): ``AB z ~ res`` (equalities), ``own_lo <= CB z <= own_hi``
    (its inequalities), ``rel_lo <= CcB z <= rel_hi`` (the carried rows, views of the
    sweep's buffers), the unconstrained minimiser ``z_unc`` with the rank of AB, and the
    SVD's Vt or the normal matrix H that gave it."""

    __slots__ = (
        "level", "me", "mi", "r", "ncar", "CcB", "rel_lo", "rel_hi", "AB", "res", "H", "Vt",
        "rank", "z_unc", "CB", "cx", "own_lo", "own_hi",
    )  # fmt: skip

    def __init__(self, lv: Level, sw: _Sweep) -> None:
        self.level = lv
        self.me, self.mi = lv.A.shape[0], lv.C.shape[0]
        self.r = sw.r
        ncar = self.ncar = sw.ncar
        self.rel_lo, self.rel_hi = sw.lo[:ncar], sw.hi[:ncar]
        Cc = sw.Cc[:ncar]
        self.CcB = (Cc + 0.0 if sw.B is None else Cc @ sw.B) if ncar else None
        self.AB = self.res = self.H = self.Vt = None
        self.rank = 0
        self.z_unc = None
        self.CB = self.cx = self.own_lo = self.own_hi = None

    def holds(self, z: np.ndarray) -> bool:
        """The level's own and the carried rows hold at ``z``."""
        if self.mi:
            g_own = self.CB @ z
            if (g_own > self.own_hi).any() or (g_own < self.own_lo).any():
                return False
        if self.ncar:
            g_car = self.CcB @ z
            return not ((g_car > self.rel_hi).any() or (g_car < self.rel_lo).any())
        return True


def _finite_level(lv: Level, n: int) -> bool:
    """Shapes agree and nothing is NaN (infinite bounds are allowed)."""
    if lv.A.ndim != 2 or lv.C.ndim != 2 or lv.A.shape[1] != n or lv.C.shape[1] != n:
        return False
    if lv.b.shape != (lv.A.shape[0],) or lv.upper.shape != (lv.C.shape[0],):
        return False
    if lv.lower.shape != (lv.C.shape[0],):
        return False
    if not (np.all(np.isfinite(lv.A)) and np.all(np.isfinite(lv.b)) and np.all(np.isfinite(lv.C))):
        return False
    if np.any(np.isnan(lv.upper)) or np.any(np.isnan(lv.lower)):
        return False
    if np.any(lv.lower > lv.upper):
        return False
    return not np.any(np.isinf(lv.lower) & np.isinf(lv.upper))


def _condition_rows(
    GB: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    g_norm: np.ndarray | None,
    tol: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Scale the reduced rows ``lo <= GB z <= hi`` to unit norm and drop the rows that z
    cannot move (reduced norm below 1e-9 of the row's norm in x, ``g_norm``; None: only
    rows of exactly zero reduced norm are dropped).

    A row of norm 1e-7 (a delta_d bound seen through the null-space basis) otherwise lets
    piqp certify a feasible problem as infeasible.

    Returns:
        (rows, lo, hi, dropped_ok): dropped_ok is False when a dropped row is violated at
        z = 0 by more than ``tol`` (the hard problem is then infeasible).
    """
    nrm = np.sqrt(np.einsum("ij,ij->i", GB, GB))
    floor = 1e-300 if g_norm is None else np.maximum(1e-9 * g_norm, 1e-300)
    keep = nrm > floor
    ok = True
    if not keep.all():
        gone = ~keep
        ok = bool((lo[gone] <= tol).all() and (hi[gone] >= -tol).all())
        GB, lo, hi, nrm = GB[keep], lo[keep], hi[keep], nrm[keep]
    inv = 1.0 / nrm
    return GB * inv[:, None], lo * inv, hi * inv, ok


def _normal_matrix_fast(AB: np.ndarray) -> np.ndarray | None:
    """``hqp_reference._well_conditioned_normal_matrix`` with numpy's Cholesky kernel called directly
    (a failed factorisation is NaN: the comparison below is then False, as the
    reference's LinAlgError)."""
    H = AB.T @ AB
    d = np.diagonal(_cholesky(H, signature="d->d"))
    return H if d.min() > 1e-3 * d.max() else None
