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
            bit the arithmetic of :meth:`solve_reference`.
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
        With the piqp backend, the same arithmetic as :meth:`solve_reference` (bit for bit), without its per-tick
        overhead: the first level's identity basis and zero start are not multiplied out,
        the carried-row buffers are reused across solves, and the LAPACK kernels are called
        without numpy's per-call wrappers. The projector method and full regularisation
        (tests only) run the reference.

        Args:
            levels: the priority levels; all share the variable dimension n.
            n: number of variables (default: from the first level).
            check: validate shapes and finiteness of every level first (a caller that
                builds the levels from checked inputs may skip it; a non-finite result is
                still reported as a failure).

        Returns:
            A Solution; never raises on infeasibility or solver failure.
        """
        if self.method == "projector" or self.regularization == "full":
            return self.solve_reference(levels, n, check)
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
        sigma = self.sigma
        tol = self.feas_tol
        rank_tol = self.rank_tol
        active_tol = self.active_tol
        # The basis starts as the identity and x at zero: `eye` and `x is None` skip the
        # products with them (exact: A I = A, b - A 0 = b, 0 + y = y).
        x = None if n else np.zeros(0)
        B = None
        r = n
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
        Cc_buf, norm_buf, lo_buf, hi_buf = bufs
        ncar = 0
        deferred = -1
        no_defer: set[int] = set()
        nlev = len(levels)
        out: list[LevelSolution | None] = [None] * nlev
        state = None

        i = 0
        while i < nlev:
            lv = levels[i]
            t0 = _now()
            A, C = lv.A, lv.C
            me, mi = A.shape[0], C.shape[0]
            if r == 0:
                eq, viol = level_residuals(lv, x)
                out[i] = LevelSolution(True, "no_freedom", eq, viol, 0, _now() - t0)
                i += 1
                continue
            rel_lo, rel_hi = lo_buf[:ncar], hi_buf[:ncar]
            CcB = (Cc_buf[:ncar] + 0.0 if B is None else Cc_buf[:ncar] @ B) if ncar else None

            rank = 0
            H = None
            Vt = None
            if me:
                AB = A + 0.0 if B is None else A @ B
                res = lv.b if x is None else lv.b - A @ x
                if me >= r:
                    H = _normal_matrix_fast(AB)
                if H is not None:
                    rank = r
                    z_unc = _solve1(H, AB.T @ res, signature="dd->d")
                    if z_unc.size and not np.isfinite(z_unc).all():
                        raise np.linalg.LinAlgError("Singular matrix")
                else:
                    U, sv, Vt = _svd_full(AB, signature="d->ddd")
                    if sv.size and not np.isfinite(sv[0]):
                        raise np.linalg.LinAlgError("SVD did not converge")
                    smax = sv[0] if sv.size else 0.0
                    rank = int(np.count_nonzero(sv > rank_tol * max(smax, 1e-300)))
                    z_unc = Vt[:rank].T @ ((U[:, :rank].T @ res) / sv[:rank])
            else:
                z_unc = np.zeros(r)

            if mi:
                CB = C + 0.0 if B is None else C @ B
                cx = np.zeros(mi) if x is None else C @ x
                own_lo, own_hi = lv.lower - cx, lv.upper - cx
                g_own = CB @ z_unc
                feasible = not ((g_own > own_hi).any() or (g_own < own_lo).any())
            else:
                feasible = True
            if feasible and ncar:
                g_car = CcB @ z_unc
                feasible = not ((g_car > rel_hi).any() or (g_car < rel_lo).any())

            if (
                not feasible
                and me == 0
                and self.defer
                and i not in no_defer
                and deferred < 0
                and i + 1 < nlev
                and levels[i + 1].A.shape[0]
            ):
                state = (x, B, r, ncar, rel_lo.copy(), rel_hi.copy())
                Cc_buf[ncar : ncar + mi] = C
                norm_buf[ncar : ncar + mi] = np.sqrt(np.einsum("ij,ij->i", C, C))
                lo_buf[ncar : ncar + mi] = own_lo - tol
                hi_buf[ncar : ncar + mi] = own_hi + tol
                ncar += mi
                deferred = i
                out[i] = LevelSolution(True, "deferred", null_dim=r)
                i += 1
                continue

            mode = "unconstrained"
            iters = 0
            z = z_unc
            if not feasible:
                z = None
                car = (
                    _condition_rows(CcB, rel_lo, rel_hi, norm_buf[:ncar])
                    if ncar
                    else (np.zeros((0, r)), np.zeros(0), np.zeros(0), True)
                )
                own = _condition_rows(CB, own_lo, own_hi, None, tol) if mi else None
                if rank < r and self.hard_first and (own is None or own[3]) and car[3]:
                    N = Vt[rank:].T if me else None
                    rows = [car[0]] if own is None else [own[0], car[0]]
                    Gz = np.vstack(rows) if len(rows) > 1 else rows[0]
                    lo_z = car[1] if own is None else np.concatenate([own[1], car[1]])
                    hi_z = car[2] if own is None else np.concatenate([own[2], car[2]])
                    shift = Gz @ z_unc
                    Gw = Gz @ N if N is not None else Gz
                    k = Gw.shape[1]
                    sol, exact, iters = self._qp(
                        self._identity(k), np.zeros(k), Gw, lo_z - shift, hi_z - shift
                    )
                    if sol is not None:
                        z = z_unc + (N @ sol if N is not None else sol)
                        mode = "hard_qp" if exact else "hard_qp_inexact"
                if z is None and car[3] and H is None:
                    H = AB.T @ AB if me else np.zeros((r, r))
                    if not me:
                        H[np.diag_indices(r)] += sigma
                    else:
                        Vn = Vt[rank:].T
                        H += sigma * (Vn @ Vn.T)
                if z is None and car[3]:
                    cz = -(AB.T @ res) if me else np.zeros(r)
                    if mi:
                        sol, exact, it2 = self._slack_qp(H, cz, CB, own_lo, own_hi, *car[:3])
                        label = "slack_qp"
                    else:
                        sol, exact, it2 = self._qp(H, cz, *car[:3])
                        label = "qp"
                    iters += it2
                    if sol is not None:
                        z = sol[:r]
                        mode = label if exact else label + "_inexact"
                if z is None and deferred >= 0:
                    x, B, r, ncar, lo_saved, hi_saved = state
                    lo_buf[:ncar], hi_buf[:ncar] = lo_saved, hi_saved
                    no_defer.add(deferred)
                    i, deferred = deferred, -1
                    continue
                if z is None or not np.isfinite(z).all():
                    out[i] = LevelSolution(
                        False,
                        "failed",
                        null_dim=r,
                        solve_time=_now() - t0,
                        iterations=iters,
                    )
                    done = [lvs for lvs in out if lvs is not None]
                    x_out = np.zeros(n) if x is None else x
                    return Solution(x_out, False, done, _now() - t_start)

            if B is None:  # x = 0 + I z
                x = z + 0.0 if x is None else x + z
            else:
                x = x + B @ z
            if me:
                e = res - AB @ z
                eq = math.sqrt(e.dot(e))
            else:
                eq = 0.0
            viol = 0.0
            fixed = None
            if ncar:
                g_car = CcB @ z
                np.subtract(rel_lo, g_car, out=rel_lo)
                np.subtract(rel_hi, g_car, out=rel_hi)
                np.minimum(rel_lo, -tol, out=rel_lo)
                np.maximum(rel_hi, tol, out=rel_hi)
            if deferred >= 0:
                d_eq, d_viol = level_residuals(levels[deferred], x)
                out[deferred] = LevelSolution(True, "deferred", d_eq, d_viol, r, 0.0, 0)
                deferred = -1
            if mi:
                cx = cx + CB @ z
                s_up = np.maximum(cx - lv.upper, 0.0)
                s_dn = np.maximum(lv.lower - cx, 0.0)
                s = s_up + s_dn
                viol = math.sqrt(s.dot(s))
                violated = (s_up > active_tol) | (s_dn > active_tol)
                lo_rows = lv.lower - s_dn - cx - tol
                hi_rows = lv.upper + s_up - cx + tol
                Ck = C
                if violated.any():
                    fixed = C[violated]
                    keep = ~violated
                    Ck, lo_rows, hi_rows = C[keep], lo_rows[keep], hi_rows[keep]
                mk = Ck.shape[0]
                Cc_buf[ncar : ncar + mk] = Ck
                norm_buf[ncar : ncar + mk] = np.sqrt(np.einsum("ij,ij->i", Ck, Ck))
                lo_buf[ncar : ncar + mk] = lo_rows
                hi_buf[ncar : ncar + mk] = hi_rows
                ncar += mk
            out[i] = LevelSolution(True, mode, eq, viol, r, _now() - t0, iters)

            if fixed is not None:
                E = np.vstack([A, fixed])
                if B is not None:
                    E = E @ B
                _, sv, Vt = _svd_full(E, signature="d->ddd")
                if sv.size and not np.isfinite(sv[0]):
                    raise np.linalg.LinAlgError("SVD did not converge")
                smax = sv[0] if sv.size else 0.0
                rank = int(np.count_nonzero(sv > rank_tol * max(smax, 1e-300)))
            if rank:
                if Vt is None:  # full column rank: nothing left
                    B = np.zeros((n, 0))
                    r = 0
                elif B is None:  # I V, as the C-ordered array the product would be
                    B = np.ascontiguousarray(Vt[rank:].T)
                    B += 0.0
                    r = B.shape[1]
                else:
                    B = B @ Vt[rank:].T
                    r = B.shape[1]
            i += 1

        if x is None:
            x = np.zeros(n)
        if deferred >= 0:
            d_eq, d_viol = level_residuals(levels[deferred], x)
            out[deferred] = LevelSolution(True, "deferred", d_eq, d_viol, 0, 0.0, 0)
        return Solution(x, True, [lvs for lvs in out if lvs is not None], _now() - t_start)

    def solve_reference(
        self, levels: Sequence[Level], n: int | None = None, check: bool = True
    ) -> Solution:
        """The original implementation of :meth:`solve`, kept as its test oracle (and
        ``sbip bench wbc --reference``); same arguments and results, bit for bit.

        Args:
            levels: the priority levels; all share the variable dimension n.
            n: number of variables (default: from the first level).
            check: validate shapes and finiteness of every level first (a caller that
                builds the levels from checked inputs may skip it; a non-finite result is
                still reported as a failure).

        Returns:
            A Solution; never raises on infeasibility or solver failure.
        """
        t_start = time.perf_counter()
        if n is None:
            n = levels[0].A.shape[1] if levels else 0
        x = np.zeros(n)
        if check:
            for lv in levels:
                if not _finite_level(lv, n):
                    bad = LevelSolution(found=False, mode="invalid")
                    return Solution(x, False, [bad], time.perf_counter() - t_start)

        projector = self.method == "projector"
        full_reg = self.regularization == "full"
        sigma = self.sigma
        tol = self.feas_tol
        B = self._identity(n).copy()  # Z (n x r) or N (n x n)
        r = n
        # Higher-level inequalities with their optimal slacks (35), as bounds relative to
        # the current x: rel_lo <= Cc (x' - x) <= rel_hi, in preallocated buffers.
        m_all = sum(lv.C.shape[0] for lv in levels)
        Cc_buf = np.empty((m_all, n))
        norm_buf = np.empty(m_all)  # row norms of Cc (in x)
        lo_buf = np.empty(m_all)
        hi_buf = np.empty(m_all)
        ncar = 0
        # A deferred level (see _defer_rule): its index, its rows carried hard.
        deferred = -1
        no_defer: set[int] = set()
        out: list[LevelSolution | None] = [None] * len(levels)
        state = None  # saved (x, ncar, bounds) to redo a deferred level

        i = 0
        while i < len(levels):
            lv = levels[i]
            t0 = time.perf_counter()
            A, C = lv.A, lv.C
            me, mi = A.shape[0], C.shape[0]
            if r == 0:
                # No freedom left: the level is evaluated, not solved.
                eq, viol = level_residuals(lv, x)
                out[i] = LevelSolution(True, "no_freedom", eq, viol, 0, time.perf_counter() - t0)
                i += 1
                continue
            Cc = Cc_buf[:ncar]
            rel_lo, rel_hi = lo_buf[:ncar], hi_buf[:ncar]
            CcB = Cc @ B if ncar else None

            # Reduced equality task: min ||AB z - res||^2 + sigma ||z||^2 (full) or
            # + sigma ||z_null||^2 (null: only where the task leaves z undetermined).
            rank = 0
            H = None
            if me:
                AB = A @ B
                res = lv.b - A @ x
                if me >= r and not projector:
                    # Square or tall and well conditioned: no null space left, and the
                    # normal equations (a Cholesky) are cheaper than an SVD.
                    H = _well_conditioned_normal_matrix(AB)
                if H is not None:
                    rank, Vt = r, None
                    if full_reg:
                        H[np.diag_indices(r)] += sigma
                    z_unc = np.linalg.solve(H, AB.T @ res)
                else:
                    U, sv, Vt = np.linalg.svd(AB, full_matrices=True)
                    smax = sv[0] if sv.size else 0.0
                    rank = int(np.count_nonzero(sv > self.rank_tol * max(smax, 1e-300)))
                    if full_reg:
                        k = sv.size
                        z_unc = Vt[:k].T @ ((sv / (sv * sv + sigma)) * (U[:, :k].T @ res))
                    else:
                        z_unc = Vt[:rank].T @ ((U[:, :rank].T @ res) / sv[:rank])
            else:
                z_unc = np.zeros(r)

            if mi:
                CB = C @ B
                cx = C @ x
                own_lo, own_hi = lv.lower - cx, lv.upper - cx
                g_own = CB @ z_unc
                feasible = not ((g_own > own_hi).any() or (g_own < own_lo).any())
            else:
                feasible = True
            if feasible and ncar:
                g_car = CcB @ z_unc
                feasible = not ((g_car > rel_hi).any() or (g_car < rel_lo).any())

            if (
                not feasible
                and me == 0
                and self.defer
                and i not in no_defer
                and deferred < 0
                and i + 1 < len(levels)
                and levels[i + 1].A.shape[0]
            ):
                # Defer this inequality-only level: carry its rows hard to the next level.
                state = (x, ncar, rel_lo.copy(), rel_hi.copy())
                Cc_buf[ncar : ncar + mi] = C
                norm_buf[ncar : ncar + mi] = np.sqrt(np.einsum("ij,ij->i", C, C))
                lo_buf[ncar : ncar + mi] = own_lo - tol
                hi_buf[ncar : ncar + mi] = own_hi + tol
                ncar += mi
                deferred = i
                out[i] = LevelSolution(True, "deferred", null_dim=r)
                i += 1
                continue

            mode = "unconstrained"
            iters = 0
            z = z_unc
            if not feasible:
                z = None
                car = (
                    _condition_rows(CcB, rel_lo, rel_hi, norm_buf[:ncar])
                    if ncar
                    else (np.zeros((0, r)), np.zeros(0), np.zeros(0), True)
                )
                own = _condition_rows(CB, own_lo, own_hi, None, tol) if mi else None
                # 1) Keep the level's unconstrained optimum and move only along the null
                #    space of its equalities: min ||w||^2 s.t. the rows at z_unc + N w. If
                #    feasible, this is the optimum (zero slack, sigma as tie-breaker).
                if rank < r and self.hard_first and (own is None or own[3]) and car[3]:
                    N = Vt[rank:].T if me else None
                    rows = [car[0]] if own is None else [own[0], car[0]]
                    Gz = np.vstack(rows) if len(rows) > 1 else rows[0]
                    lo_z = car[1] if own is None else np.concatenate([own[1], car[1]])
                    hi_z = car[2] if own is None else np.concatenate([own[2], car[2]])
                    shift = Gz @ z_unc
                    Gw = Gz @ N if N is not None else Gz
                    k = Gw.shape[1]
                    sol, exact, iters = self._qp(
                        self._identity(k), np.zeros(k), Gw, lo_z - shift, hi_z - shift
                    )
                    if sol is not None:
                        z = z_unc + (N @ sol if N is not None else sol)
                        mode = "hard_qp" if exact else "hard_qp_inexact"
                # 2) Otherwise the level trades its equalities against the rows: the
                #    slack QP (31)-(35), or a plain QP when only carried rows bind.
                if z is None and car[3] and H is None:
                    H = AB.T @ AB if me else np.zeros((r, r))
                    if full_reg or not me:
                        H[np.diag_indices(r)] += sigma
                    else:
                        Vn = Vt[rank:].T
                        H += sigma * (Vn @ Vn.T)
                if z is None and car[3]:
                    cz = -(AB.T @ res) if me else np.zeros(r)
                    if mi:
                        sol, exact, it2 = self._slack_qp(H, cz, CB, own_lo, own_hi, *car[:3])
                        label = "slack_qp"
                    else:
                        # z = 0 is feasible by construction (unless a deferred level's
                        # rows are carried): never infeasible.
                        sol, exact, it2 = self._qp(H, cz, *car[:3])
                        label = "qp"
                    iters += it2
                    if sol is not None:
                        z = sol[:r]
                        mode = label if exact else label + "_inexact"
                if z is None and deferred >= 0:
                    # The deferred level's rows cannot hold here: it may be infeasible
                    # itself. Solve it properly (with its slacks) and redo this level.
                    x, ncar, lo_saved, hi_saved = state
                    lo_buf[:ncar], hi_buf[:ncar] = lo_saved, hi_saved
                    no_defer.add(deferred)
                    i, deferred = deferred, -1
                    continue
                if z is None or not np.isfinite(z).all():
                    out[i] = LevelSolution(
                        False,
                        "failed",
                        null_dim=r,
                        solve_time=time.perf_counter() - t0,
                        iterations=iters,
                    )
                    done = [lvs for lvs in out if lvs is not None]
                    return Solution(x, False, done, time.perf_counter() - t_start)

            x = x + B @ z
            eq = float(np.linalg.norm(res - AB @ z)) if me else 0.0
            viol = 0.0
            fixed = None
            if ncar:
                # Carried bounds relative to the new x, widened so z = 0 stays feasible
                # (a deferred level's rows hold now: they join the others).
                g_car = CcB @ z
                np.subtract(rel_lo, g_car, out=rel_lo)
                np.subtract(rel_hi, g_car, out=rel_hi)
                np.minimum(rel_lo, -tol, out=rel_lo)
                np.maximum(rel_hi, tol, out=rel_hi)
            if deferred >= 0:
                dlv = levels[deferred]
                d_eq, d_viol = level_residuals(dlv, x)
                out[deferred] = LevelSolution(True, "deferred", d_eq, d_viol, r, 0.0, 0)
                deferred = -1
            if mi:
                cx = cx + CB @ z
                s_up = np.maximum(cx - lv.upper, 0.0)
                s_dn = np.maximum(lv.lower - cx, 0.0)
                viol = float(np.linalg.norm(s_up + s_dn))
                # Carry the rows down (35); rows violated at the optimum are fixed
                # instead (see _carry_rule).
                violated = (s_up > self.active_tol) | (s_dn > self.active_tol)
                lo_rows = lv.lower - s_dn - cx - tol
                hi_rows = lv.upper + s_up - cx + tol
                Ck = C
                if violated.any():
                    fixed = C[violated]
                    keep = ~violated
                    Ck, lo_rows, hi_rows = C[keep], lo_rows[keep], hi_rows[keep]
                mk = Ck.shape[0]
                Cc_buf[ncar : ncar + mk] = Ck
                norm_buf[ncar : ncar + mk] = np.sqrt(np.einsum("ij,ij->i", Ck, Ck))
                lo_buf[ncar : ncar + mk] = lo_rows
                hi_buf[ncar : ncar + mk] = hi_rows
                ncar += mk
            out[i] = LevelSolution(True, mode, eq, viol, r, time.perf_counter() - t0, iters)

            # Shrink the free space by the null space of this level's equalities (29)-(30),
            # and of its violated inequality rows (their value is fixed, see _carry_rule).
            if fixed is not None:
                E = np.vstack([A, fixed]) @ B
                _, sv, Vt = np.linalg.svd(E, full_matrices=True)
                smax = sv[0] if sv.size else 0.0
                rank = int(np.count_nonzero(sv > self.rank_tol * max(smax, 1e-300)))
            if rank:
                if projector:
                    # Null(E N) = I - (E N)^+ (E N), from the SVD.
                    Vr = Vt[:rank].T
                    B = B @ (self._identity(n) - Vr @ Vr.T)
                    if _projector_rank(B) == 0:
                        r = 0
                elif Vt is None:  # full column rank: nothing left
                    B = B[:, :0]
                    r = 0
                else:
                    B = B @ Vt[rank:].T
                    r = B.shape[1]
            i += 1

        if deferred >= 0:  # the last levels had no freedom: evaluate the deferred one
            d_eq, d_viol = level_residuals(levels[deferred], x)
            out[deferred] = LevelSolution(True, "deferred", d_eq, d_viol, 0, 0.0, 0)
        return Solution(
            x, True, [lvs for lvs in out if lvs is not None], time.perf_counter() - t_start
        )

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


def _well_conditioned_normal_matrix(AB: np.ndarray) -> np.ndarray | None:
    """``AB' AB`` if AB has full column rank and a condition number below about 1e3
    (from the Cholesky pivots), else None (the caller then takes the SVD). The normal
    equations square the condition number: 1e3 keeps the solve accurate to ~1e-10."""
    H = AB.T @ AB
    try:
        d = np.diagonal(np.linalg.cholesky(H))
    except np.linalg.LinAlgError:
        return None
    return H if d.min() > 1e-3 * d.max() else None


def _normal_matrix_fast(AB: np.ndarray) -> np.ndarray | None:
    """:func:`_well_conditioned_normal_matrix` with numpy's Cholesky kernel called directly
    (a failed factorisation is NaN: the comparison below is then False, as the
    reference's LinAlgError)."""
    H = AB.T @ AB
    d = np.diagonal(_cholesky(H, signature="d->d"))
    return H if d.min() > 1e-3 * d.max() else None


def _projector_rank(N: np.ndarray) -> int:
    return int(np.linalg.matrix_rank(N, tol=1e-8))
