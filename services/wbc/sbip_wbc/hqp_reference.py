"""The original hierarchical solve, kept as the test oracle of :mod:`sbip_wbc.hqp`.

:func:`solve_reference` is the first implementation of ``HierarchicalQP.solve`` (the
paper's algorithm written plainly: numpy's checked linear algebra, a fresh identity basis
and buffers per solve). The piqp backend of the production solve must reproduce it bit for
bit (``tests/test_hqp.py``); the compiled backend agrees to the QPs' tolerance. It is also
the only implementation of the projector method (29)-(30) and of the full regularisation of
(32), which tests and ``sbip bench wbc --reference`` use; production never calls it.
Frozen: change it only with the production code, never to make a test pass.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from sbip_wbc.hqp import (
    HierarchicalQP,
    Level,
    LevelSolution,
    Solution,
    _condition_rows,
    _finite_level,
    level_residuals,
)


def solve_reference(
    hqp: HierarchicalQP, levels: Sequence[Level], n: int | None = None, check: bool = True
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

    projector = hqp.method == "projector"
    full_reg = hqp.regularization == "full"
    sigma = hqp.sigma
    tol = hqp.feas_tol
    B = hqp._identity(n).copy()  # Z (n x r) or N (n x n)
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
                rank = int(np.count_nonzero(sv > hqp.rank_tol * max(smax, 1e-300)))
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
            and hqp.defer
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
            if rank < r and hqp.hard_first and (own is None or own[3]) and car[3]:
                N = Vt[rank:].T if me else None
                rows = [car[0]] if own is None else [own[0], car[0]]
                Gz = np.vstack(rows) if len(rows) > 1 else rows[0]
                lo_z = car[1] if own is None else np.concatenate([own[1], car[1]])
                hi_z = car[2] if own is None else np.concatenate([own[2], car[2]])
                shift = Gz @ z_unc
                Gw = Gz @ N if N is not None else Gz
                k = Gw.shape[1]
                sol, exact, iters = hqp._qp(
                    hqp._identity(k), np.zeros(k), Gw, lo_z - shift, hi_z - shift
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
                    sol, exact, it2 = hqp._slack_qp(H, cz, CB, own_lo, own_hi, *car[:3])
                    label = "slack_qp"
                else:
                    # z = 0 is feasible by construction (unless a deferred level's
                    # rows are carried): never infeasible.
                    sol, exact, it2 = hqp._qp(H, cz, *car[:3])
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
            violated = (s_up > hqp.active_tol) | (s_dn > hqp.active_tol)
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
            rank = int(np.count_nonzero(sv > hqp.rank_tol * max(smax, 1e-300)))
        if rank:
            if projector:
                # Null(E N) = I - (E N)^+ (E N), from the SVD.
                Vr = Vt[:rank].T
                B = B @ (hqp._identity(n) - Vr @ Vr.T)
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
    return Solution(x, True, [lvs for lvs in out if lvs is not None], time.perf_counter() - t_start)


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
