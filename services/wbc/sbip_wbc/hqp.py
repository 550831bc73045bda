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

Modules: this one holds the solver (:class:`HierarchicalQP`: settings, the backends'
dispatch, the compiled call); the data types are in :mod:`sbip_wbc.hqp_types`, the piqp
path in :mod:`sbip_wbc.hqp_piqp` (its QPs in :mod:`sbip_wbc.piqp_qp`), the compiled solve
in :mod:`sbip_wbc.hqp_kernel` and the original implementation, the tests' oracle, in
:mod:`sbip_wbc.hqp_reference`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import piqp

from sbip_wbc import hqp_kernel as _k
from sbip_wbc.hqp_piqp import PiqpPath
from sbip_wbc.hqp_types import Level, LevelSolution, PackedLevels, Solution, finite_level

_now = time.perf_counter

# level modes of the compiled solve (hqp_strategy_kernel.M_*)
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


class HierarchicalQP(PiqpPath):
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
                if not finite_level(lv, n):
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
        packed = self._packed(levels, n, packed)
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
        out = _level_solutions(modes, eqs, viols, ndims, iters)
        return Solution(x.copy(), status == _k.OK, out, _now() - t_start)

    def _packed(self, levels: Sequence[Level], n: int, packed: PackedLevels | None) -> PackedLevels:
        """``packed`` if it holds ``levels``, else this shape's cached pack with a copy of
        them."""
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
        return packed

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


def _level_solutions(
    modes: np.ndarray, eqs: np.ndarray, viols: np.ndarray, ndims: np.ndarray, iters: np.ndarray
) -> list[LevelSolution]:
    """The compiled solve's per-level arrays as LevelSolutions (the levels it reached)."""
    return [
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
