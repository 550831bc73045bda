"""The original hierarchical solve, kept as the test oracle of :mod:`sbip_wbc.hqp`.

:func:`solve_reference` is the first implementation of ``HierarchicalQP.solve`` (the
paper's algorithm written plainly: numpy's checked linear algebra, a fresh identity basis
and buffers per solve). The piqp backend of the production solve must reproduce it bit for
bit (``tests/test_hqp.py``); the compiled backend agrees to the QPs' tolerance. It is also
the only implementation of the projector method (29)-(30) and of the full regularisation of
(32), which tests and ``sbip bench wbc --reference`` use; production never calls it.
Frozen: change it only with the production code, never to make a test pass.

It shares only the piqp QPs (``HierarchicalQP._qp``, ``_slack_qp``: :mod:`sbip_wbc.piqp_qp`)
and the row conditioning with the production piqp path; every step of the sweep is its own
(:class:`_ReferenceSweep`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from sbip_wbc.hqp import HierarchicalQP
from sbip_wbc.hqp_piqp import condition_rows
from sbip_wbc.hqp_types import Level, LevelSolution, Solution, finite_level, level_residuals


def solve_reference(
    hqp: HierarchicalQP, levels: Sequence[Level], n: int | None = None, check: bool = True
) -> Solution:
    """The original implementation of ``HierarchicalQP.solve``, kept as its test oracle (and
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
            if not finite_level(lv, n):
                bad = LevelSolution(found=False, mode="invalid")
                return Solution(x, False, [bad], time.perf_counter() - t_start)
    sw = _ReferenceSweep(hqp, levels, n, x)
    i = 0
    while i < len(levels):
        i = sw.level(i)
        if sw.failed:
            done = [lvs for lvs in sw.out if lvs is not None]
            return Solution(sw.x, False, done, time.perf_counter() - t_start)
    if sw.deferred >= 0:  # the last levels had no freedom: evaluate the deferred one
        d_eq, d_viol = level_residuals(levels[sw.deferred], sw.x)
        sw.out[sw.deferred] = LevelSolution(True, "deferred", d_eq, d_viol, 0, 0.0, 0)
    done = [lvs for lvs in sw.out if lvs is not None]
    return Solution(sw.x, True, done, time.perf_counter() - t_start)


class _Task:
    """One level in the free space: ``AB z ~ res``, own rows ``own_lo <= CB z <= own_hi``
    (``cx = C x``), carried rows ``CcB`` (None: none), the unconstrained minimiser
    ``z_unc`` with the rank of AB and the SVD's Vt or the normal matrix H."""

    __slots__ = (
        "lv", "me", "mi", "CcB", "AB", "res", "H", "Vt", "rank", "z_unc", "CB", "cx", "own_lo",
        "own_hi", "feasible",
    )  # fmt: skip

    def __init__(self, lv: Level) -> None:
        self.lv = lv
        self.me, self.mi = lv.A.shape[0], lv.C.shape[0]
        self.CcB = self.AB = self.res = self.H = self.Vt = None
        self.rank = 0
        self.z_unc = self.CB = self.cx = self.own_lo = self.own_hi = None
        self.feasible = True


class _ReferenceSweep:
    """The state of one reference solve between levels: x, the basis B of the free
    space (Z, n x r; the projector N, n x n, with the projector method) and the higher
    levels' inequalities carried down with their optimal slacks (35), as bounds relative
    to the current x, ``rel_lo <= Cc (x' - x) <= rel_hi``, in preallocated buffers."""

    __slots__ = (
        "hqp", "levels", "n", "x", "projector", "full_reg", "B", "r", "Cc_buf", "norm_buf",
        "lo_buf", "hi_buf", "ncar", "deferred", "no_defer", "out", "state", "failed",
    )  # fmt: skip

    def __init__(self, hqp: HierarchicalQP, levels: Sequence[Level], n: int, x: np.ndarray):
        self.hqp, self.levels, self.n, self.x = hqp, levels, n, x
        self.projector = hqp.method == "projector"
        self.full_reg = hqp.regularization == "full"
        self.B = hqp._identity(n).copy()
        self.r = n
        m_all = sum(lv.C.shape[0] for lv in levels)
        self.Cc_buf = np.empty((m_all, n))
        self.norm_buf = np.empty(m_all)  # row norms of Cc (in x)
        self.lo_buf = np.empty(m_all)
        self.hi_buf = np.empty(m_all)
        self.ncar = 0
        # A deferred level (see _defer_rule): its index, its rows carried hard.
        self.deferred = -1
        self.no_defer: set[int] = set()
        self.out: list[LevelSolution | None] = [None] * len(levels)
        self.state = None  # saved (x, ncar, bounds) to redo a deferred level
        self.failed = False

    def level(self, i: int) -> int:
        """Solve level i (or defer it, or redo the deferred one); returns the next level's
        index. Sets ``failed`` when the level has no solution."""
        lv = self.levels[i]
        t0 = time.perf_counter()
        if self.r == 0:
            # No freedom left: the level is evaluated, not solved.
            eq, viol = level_residuals(lv, self.x)
            self.out[i] = LevelSolution(True, "no_freedom", eq, viol, 0, time.perf_counter() - t0)
            return i + 1
        task = self._reduce(lv)
        if self._may_defer(task, i):
            self._defer(task, i)
            return i + 1
        mode = "unconstrained"
        iters = 0
        z = task.z_unc
        if not task.feasible:
            z, mode, iters = self._constrained(task)
            if z is None and self.deferred >= 0:
                # The deferred level's rows cannot hold here: it may be infeasible
                # itself. Solve it properly (with its slacks) and redo this level.
                return self._undo_deferral()
            if z is None or not np.isfinite(z).all():
                self.out[i] = LevelSolution(
                    False,
                    "failed",
                    null_dim=self.r,
                    solve_time=time.perf_counter() - t0,
                    iterations=iters,
                )
                self.failed = True
                return i
        self._accept(task, z, mode, iters, i, t0)
        return i + 1

    def _reduce(self, lv: Level) -> _Task:
        """The level in the free space, its unconstrained minimiser and whether that
        satisfies its own and the carried rows."""
        task = _Task(lv)
        ncar, B, x = self.ncar, self.B, self.x
        Cc = self.Cc_buf[:ncar]
        task.CcB = Cc @ B if ncar else None
        self._unconstrained(task)
        if task.mi:
            task.CB = lv.C @ B
            task.cx = cx = lv.C @ x
            task.own_lo, task.own_hi = lv.lower - cx, lv.upper - cx
            g_own = task.CB @ task.z_unc
            task.feasible = not ((g_own > task.own_hi).any() or (g_own < task.own_lo).any())
        if task.feasible and ncar:
            rel_lo, rel_hi = self.lo_buf[:ncar], self.hi_buf[:ncar]
            g_car = task.CcB @ task.z_unc
            task.feasible = not ((g_car > rel_hi).any() or (g_car < rel_lo).any())
        return task

    def _unconstrained(self, task: _Task) -> None:
        """Reduced equality task: min ||AB z - res||^2 + sigma ||z||^2 (full) or + sigma
        ||z_null||^2 (null: only where the task leaves z undetermined)."""
        hqp, sigma, r = self.hqp, self.hqp.sigma, self.r
        A = task.lv.A
        if not task.me:
            task.z_unc = np.zeros(r)
            return
        task.AB = AB = A @ self.B
        task.res = res = task.lv.b - A @ self.x
        if task.me >= r and not self.projector:
            # Square or tall and well conditioned: no null space left, and the normal
            # equations (a Cholesky) are cheaper than an SVD.
            task.H = _well_conditioned_normal_matrix(AB)
        if task.H is not None:
            task.rank, task.Vt = r, None
            if self.full_reg:
                task.H[np.diag_indices(r)] += sigma
            task.z_unc = np.linalg.solve(task.H, AB.T @ res)
            return
        U, sv, Vt = np.linalg.svd(AB, full_matrices=True)
        task.Vt = Vt
        smax = sv[0] if sv.size else 0.0
        rank = task.rank = int(np.count_nonzero(sv > hqp.rank_tol * max(smax, 1e-300)))
        if self.full_reg:
            k = sv.size
            task.z_unc = Vt[:k].T @ ((sv / (sv * sv + sigma)) * (U[:, :k].T @ res))
        else:
            task.z_unc = Vt[:rank].T @ ((U[:, :rank].T @ res) / sv[:rank])

    def _may_defer(self, task: _Task, i: int) -> bool:
        levels = self.levels
        return (
            not task.feasible
            and task.me == 0
            and self.hqp.defer
            and i not in self.no_defer
            and self.deferred < 0
            and i + 1 < len(levels)
            and bool(levels[i + 1].A.shape[0])
        )

    def _defer(self, task: _Task, i: int) -> None:
        """Defer this inequality-only level: carry its rows hard to the next level."""
        ncar, mi, C, tol = self.ncar, task.mi, task.lv.C, self.hqp.feas_tol
        self.state = (self.x, ncar, self.lo_buf[:ncar].copy(), self.hi_buf[:ncar].copy())
        self.Cc_buf[ncar : ncar + mi] = C
        self.norm_buf[ncar : ncar + mi] = np.sqrt(np.einsum("ij,ij->i", C, C))
        self.lo_buf[ncar : ncar + mi] = task.own_lo - tol
        self.hi_buf[ncar : ncar + mi] = task.own_hi + tol
        self.ncar += mi
        self.deferred = i
        self.out[i] = LevelSolution(True, "deferred", null_dim=self.r)

    def _undo_deferral(self) -> int:
        """Back to the state before the deferred level, not to defer it again; returns its
        index."""
        self.x, ncar, lo_saved, hi_saved = self.state
        self.ncar = ncar
        self.lo_buf[:ncar], self.hi_buf[:ncar] = lo_saved, hi_saved
        self.no_defer.add(self.deferred)
        i, self.deferred = self.deferred, -1
        return i

    def _constrained(self, task: _Task) -> tuple[np.ndarray | None, str, int]:
        """The unconstrained minimiser breaks a row: the hard QP, then the slack QP.
        Returns (z or None, mode, iterations)."""
        ncar, r, tol = self.ncar, self.r, self.hqp.feas_tol
        rel_lo, rel_hi = self.lo_buf[:ncar], self.hi_buf[:ncar]
        car = (
            condition_rows(task.CcB, rel_lo, rel_hi, self.norm_buf[:ncar])
            if ncar
            else (np.zeros((0, r)), np.zeros(0), np.zeros(0), True)
        )
        own = condition_rows(task.CB, task.own_lo, task.own_hi, None, tol) if task.mi else None
        z, mode, iters = None, "unconstrained", 0
        if task.rank < r and self.hqp.hard_first and (own is None or own[3]) and car[3]:
            z, mode, iters = self._hard_qp(task, own, car)
        if z is None and car[3]:
            z, mode, iters = self._slack_qp(task, car, mode, iters)
        return z, mode, iters

    def _hard_qp(self, task: _Task, own: tuple | None, car: tuple):
        """Keep the level's unconstrained optimum and move only along the null space of
        its equalities: min ||w||^2 s.t. the rows at z_unc + N w. If feasible, this is
        the optimum (zero slack, sigma as tie-breaker)."""
        hqp, z_unc = self.hqp, task.z_unc
        N = task.Vt[task.rank :].T if task.me else None
        rows = [car[0]] if own is None else [own[0], car[0]]
        Gz = np.vstack(rows) if len(rows) > 1 else rows[0]
        lo_z = car[1] if own is None else np.concatenate([own[1], car[1]])
        hi_z = car[2] if own is None else np.concatenate([own[2], car[2]])
        shift = Gz @ z_unc
        Gw = Gz @ N if N is not None else Gz
        k = Gw.shape[1]
        sol, exact, iters = hqp._qp(hqp._identity(k), np.zeros(k), Gw, lo_z - shift, hi_z - shift)
        if sol is None:
            return None, "unconstrained", iters
        z = z_unc + (N @ sol if N is not None else sol)
        return z, "hard_qp" if exact else "hard_qp_inexact", iters

    def _slack_qp(self, task: _Task, car: tuple, mode: str, iters: int):
        """The level trades its equalities against the rows: the slack QP (31)-(35), or
        a plain QP when only carried rows bind."""
        hqp, sigma, r = self.hqp, self.hqp.sigma, self.r
        if task.H is None:
            H = task.AB.T @ task.AB if task.me else np.zeros((r, r))
            if self.full_reg or not task.me:
                H[np.diag_indices(r)] += sigma
            else:
                Vn = task.Vt[task.rank :].T
                H += sigma * (Vn @ Vn.T)
            task.H = H
        cz = -(task.AB.T @ task.res) if task.me else np.zeros(r)
        if task.mi:
            sol, exact, it2 = hqp._slack_qp(task.H, cz, task.CB, task.own_lo, task.own_hi, *car[:3])
            label = "slack_qp"
        else:
            # z = 0 is feasible by construction (unless a deferred level's rows are
            # carried): never infeasible.
            sol, exact, it2 = hqp._qp(task.H, cz, *car[:3])
            label = "qp"
        iters += it2
        if sol is None:
            return None, mode, iters
        return sol[:r], label if exact else label + "_inexact", iters

    def _accept(self, task: _Task, z: np.ndarray, mode: str, iters: int, i: int, t0: float):
        """Move x by the level's step, carry its rows down (35), shrink the free space
        (29)-(30)."""
        self.x = x = self.x + self.B @ z
        eq = float(np.linalg.norm(task.res - task.AB @ z)) if task.me else 0.0
        viol = 0.0
        fixed = None
        ncar, tol = self.ncar, self.hqp.feas_tol
        if ncar:
            # Carried bounds relative to the new x, widened so z = 0 stays feasible
            # (a deferred level's rows hold now: they join the others).
            rel_lo, rel_hi = self.lo_buf[:ncar], self.hi_buf[:ncar]
            g_car = task.CcB @ z
            np.subtract(rel_lo, g_car, out=rel_lo)
            np.subtract(rel_hi, g_car, out=rel_hi)
            np.minimum(rel_lo, -tol, out=rel_lo)
            np.maximum(rel_hi, tol, out=rel_hi)
        if self.deferred >= 0:
            dlv = self.levels[self.deferred]
            d_eq, d_viol = level_residuals(dlv, x)
            self.out[self.deferred] = LevelSolution(True, "deferred", d_eq, d_viol, self.r, 0.0, 0)
            self.deferred = -1
        if task.mi:
            viol, fixed = self._carry(task, z)
        self.out[i] = LevelSolution(True, mode, eq, viol, self.r, time.perf_counter() - t0, iters)
        self._shrink(task, fixed)

    def _carry(self, task: _Task, z: np.ndarray) -> tuple[float, np.ndarray | None]:
        """Carry the rows down (35); rows violated at the optimum are fixed instead (see
        _carry_rule). Returns the violation norm and the fixed rows (None: none)."""
        lv, C, tol, ncar = task.lv, task.lv.C, self.hqp.feas_tol, self.ncar
        cx = task.cx + task.CB @ z
        s_up = np.maximum(cx - lv.upper, 0.0)
        s_dn = np.maximum(lv.lower - cx, 0.0)
        viol = float(np.linalg.norm(s_up + s_dn))
        violated = (s_up > self.hqp.active_tol) | (s_dn > self.hqp.active_tol)
        lo_rows = lv.lower - s_dn - cx - tol
        hi_rows = lv.upper + s_up - cx + tol
        Ck = C
        fixed = None
        if violated.any():
            fixed = C[violated]
            keep = ~violated
            Ck, lo_rows, hi_rows = C[keep], lo_rows[keep], hi_rows[keep]
        mk = Ck.shape[0]
        self.Cc_buf[ncar : ncar + mk] = Ck
        self.norm_buf[ncar : ncar + mk] = np.sqrt(np.einsum("ij,ij->i", Ck, Ck))
        self.lo_buf[ncar : ncar + mk] = lo_rows
        self.hi_buf[ncar : ncar + mk] = hi_rows
        self.ncar += mk
        return viol, fixed

    def _shrink(self, task: _Task, fixed: np.ndarray | None) -> None:
        """Shrink the free space by the null space of this level's equalities (29)-(30),
        and of its violated inequality rows (their value is fixed, see _carry_rule)."""
        rank, Vt, B = task.rank, task.Vt, self.B
        if fixed is not None:
            E = np.vstack([task.lv.A, fixed]) @ B
            _, sv, Vt = np.linalg.svd(E, full_matrices=True)
            smax = sv[0] if sv.size else 0.0
            rank = int(np.count_nonzero(sv > self.hqp.rank_tol * max(smax, 1e-300)))
        if not rank:
            return
        if self.projector:
            # Null(E N) = I - (E N)^+ (E N), from the SVD.
            Vr = Vt[:rank].T
            self.B = B @ (self.hqp._identity(self.n) - Vr @ Vr.T)
            if _projector_rank(self.B) == 0:
                self.r = 0
        elif Vt is None:  # full column rank: nothing left
            self.B = B[:, :0]
            self.r = 0
        else:
            self.B = B @ Vt[rank:].T
            self.r = self.B.shape[1]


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


def _projector_rank(N: np.ndarray) -> int:
    return int(np.linalg.matrix_rank(N, tol=1e-8))
