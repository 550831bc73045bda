"""The piqp path of the hierarchical solve (``HierarchicalQP(backend="piqp")``, and the
compiled backend's fallback): the arithmetic of
:func:`sbip_wbc.hqp_reference.solve_reference`, bit for bit, without its per-tick overhead.

Each level is reduced to the free space of the levels above (:meth:`PiqpPath._reduce`),
then solved by the first strategy that solves it: its unconstrained minimiser, the hard
QP (:meth:`PiqpPath._hard_qp_level`) or the slack QP (:meth:`PiqpPath._slack_qp_level`);
each strategy returns the level's step (:class:`_Step`). Then its rows are carried down
and the free space shrinks (:meth:`PiqpPath._accept`).

Savings over the reference (same bits): the first level's identity basis and zero start
are not multiplied out, the carried-row buffers are reused across solves, and the LAPACK
kernels are called without numpy's per-call wrappers.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.linalg import _umath_linalg

from sbip_wbc.hqp_types import Level, LevelSolution, Solution, level_residuals
from sbip_wbc.piqp_qp import PiqpQPs

# numpy's LAPACK gufuncs, called without the Python wrappers of np.linalg (the same C
# kernels, so the same bits; failures come back as NaN and are checked by the caller).
_svd_full = _umath_linalg.svd_f
_cholesky = _umath_linalg.cholesky_lo
_solve1 = _umath_linalg.solve1
_now = time.perf_counter


class PiqpPath(PiqpQPs):
    """The piqp-path solve of :class:`sbip_wbc.hqp.HierarchicalQP` (a base class: it reads
    the solver's settings and keeps its carried-row buffers in ``_bufs``)."""

    sigma: float
    rank_tol: float
    feas_tol: float
    active_tol: float
    hard_first: bool
    defer: bool
    _bufs: dict[tuple[int, int], tuple[np.ndarray, ...]]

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
            condition_rows(task.CcB, task.rel_lo, task.rel_hi, sw.norm[: sw.ncar])
            if sw.ncar
            else (np.zeros((0, sw.r)), np.zeros(0), np.zeros(0), True)
        )
        own = (
            condition_rows(task.CB, task.own_lo, task.own_hi, None, self.feas_tol)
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
        at the optimum are returned to be fixed instead (``HierarchicalQP._carry_rule``). Returns the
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
        and of its violated rows (their value is fixed, ``HierarchicalQP._carry_rule``)."""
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


def condition_rows(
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
