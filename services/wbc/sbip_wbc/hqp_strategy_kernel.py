"""One level of the compiled HQP (numba): the level reduced to the free space of the
levels above it, and the strategies that solve it, exact shortcuts first.

1. :func:`reduce_level`: the level's equalities, own rows and carried rows in the free
   space, and the unconstrained minimiser ``z_unc`` (normal equations when they are well
   conditioned, else a pivoted QR, or the filtered SVD with full regularisation); if
   ``z_unc`` satisfies every row it is the level's optimum;
2. :func:`hard_qp_level`: keep ``z_unc`` and move only in the null space of the level's
   equalities, ``min ||w||^2`` subject to the rows (no slacks);
3. :func:`slack_qp_level`: the slack QP (31)-(35) over ``[z, s]``, or the plain QP
   against the carried rows when the level has no rows of its own.

:func:`constrained_level` tries 2 then 3. Each strategy returns the level's solution as
``(status, z, iterations)`` (status of :mod:`sbip_wbc.active_set_kernel`), with the mode
code ``M_*`` that names it in ``hqp.LevelSolution.mode``.

numba's disk cache sees changes to the file of the function it compiles only; the
package drops every cached kernel when any kernel module changed (``sbip_wbc/__init__``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from sbip_wbc.active_set_kernel import QP_INFEASIBLE, QP_SOLVED, dual_active_set
from sbip_wbc.dense_kernel import (
    chol_solve,
    cholesky,
    gram,
    inlined,
    matmul,
    matvec,
    min_norm_ls,
    norm,
    qr_pivot,
    qr_rank,
    tmatvec,
)

# level modes (their names: hqp._MODE_NAMES)
M_NONE, M_UNC, M_HARD, M_SLACK, M_QP, M_NOFREE, M_DEFER, M_FAILED = range(8)


class Equalities(NamedTuple):
    """A level's equalities in the free space, ``AB z ~ res``, and their minimiser."""

    AB: np.ndarray  # (me, r)
    res: np.ndarray  # b - A x
    z_unc: np.ndarray  # the unconstrained minimiser
    rank: int  # rank of AB
    have_hessian: bool  # H holds the level's (regularised) Hessian
    H: np.ndarray
    Qn: np.ndarray  # orthonormal null-space basis of AB (columns), when have_null
    have_null: bool


class Rows(NamedTuple):
    """Inequalities ``lo <= G z <= hi`` in the free space, relative to the current x."""

    G: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


class ReducedLevel(NamedTuple):
    """A level seen from the free space of the levels above (``x + B z``)."""

    eqs: Equalities
    own: Rows  # the level's inequalities
    cx: np.ndarray  # C x
    car: Rows  # the higher levels' rows carried down
    feasible: bool  # z_unc satisfies the own and the carried rows


@inlined
def reduce_level(A, b, C, lo, hi, x, B, r, Cc_car, lo_car, hi_car, sigma, full_reg, rank_tol):
    """The level (``A x ~ b``, ``lo <= C x <= hi``) in the free space ``x + B z`` (B n x r),
    with the carried rows ``lo_car <= Cc_car (x' - x) <= hi_car``."""
    eqs = unconstrained_minimiser(A, b, x, B, r, sigma, full_reg, rank_tol)
    mi = C.shape[0]
    CcB = matmul(Cc_car, B)
    feasible = True
    CB = np.zeros((0, r))
    cx = np.zeros(0)
    own_lo = np.zeros(0)
    own_hi = np.zeros(0)
    if mi:
        CB = matmul(C, B)
        cx = matvec(C, x)
        own_lo = lo - cx
        own_hi = hi - cx
        feasible = _holds(CB, own_lo, own_hi, eqs.z_unc)
    if feasible and Cc_car.shape[0]:
        feasible = _holds(CcB, lo_car, hi_car, eqs.z_unc)
    return ReducedLevel(eqs, Rows(CB, own_lo, own_hi), cx, Rows(CcB, lo_car, hi_car), feasible)


@inlined
def _holds(G, lo, hi, z):
    g = matvec(G, z)
    for j in range(G.shape[0]):
        if g[j] > hi[j] or g[j] < lo[j]:
            return False
    return True


@inlined
def unconstrained_minimiser(A, b, x, B, r, sigma, full_reg, rank_tol):
    """min ||AB z - res||^2 + sigma ||z||^2 (full) or + sigma ||z_null||^2 (null): the
    normal equations when AB is tall and well conditioned, else the minimum-norm
    least-squares solution (pivoted QR; the filtered SVD with full regularisation)."""
    me = A.shape[0]
    if me == 0:
        return Equalities(
            np.zeros((0, r)), np.zeros(0), np.zeros(r), 0, False, np.zeros((0, 0)),
            np.zeros((r, 0)), False,
        )  # fmt: skip
    AB = matmul(A, B)
    res = b - matvec(A, x)
    if me >= r:
        Hn = gram(AB)
        L = cholesky(Hn)
        if L.shape[0] == r and _well_conditioned(L):
            if full_reg:  # (32) as printed: sigma on the whole Hessian
                H = Hn.copy()
                for j in range(r):
                    H[j, j] += sigma
                z_unc = chol_solve(cholesky(H), tmatvec(AB, res))
            else:
                H = Hn
                z_unc = chol_solve(L, tmatvec(AB, res))
            return Equalities(AB, res, z_unc, r, True, H, np.zeros((r, 0)), False)
    if full_reg:
        z_unc, rank, Qn = _filtered_svd(AB, res, sigma, rank_tol)
    else:
        Q, R, perm = qr_pivot(AB.T.copy())
        rank = qr_rank(R, rank_tol)
        z_unc = min_norm_ls(Q, R, perm, rank, res)
        Qn = Q[:, rank:].copy()
    return Equalities(AB, res, z_unc, rank, False, np.zeros((0, 0)), Qn, True)


@inlined
def _well_conditioned(L):
    """The Cholesky pivots span less than 1e3 (the normal equations square the condition
    number: the solve stays accurate to ~1e-10)."""
    dmin, dmax = np.inf, 0.0
    for j in range(L.shape[0]):
        dmin = min(dmin, L[j, j])
        dmax = max(dmax, L[j, j])
    return dmin > 1e-3 * dmax


@inlined
def _filtered_svd(AB, res, sigma, rank_tol):
    """The reference's filtered SVD: z = V s / (s^2 + sigma) U' res, so a direction the
    task barely sees (s^2 << sigma) is not moved along. Returns (z, rank, null basis)."""
    U, sv, Vt = np.linalg.svd(AB)
    k = sv.size
    smax = sv[0] if k else 0.0
    floor = rank_tol * max(smax, 1e-300)
    rank = 0
    for j in range(k):
        if sv[j] > floor:
            rank += 1
    w = tmatvec(U[:, :k].copy(), res)
    for j in range(k):
        w[j] *= sv[j] / (sv[j] * sv[j] + sigma)
    z_unc = tmatvec(Vt[:k].copy(), w)
    return z_unc, rank, Vt[rank:].T.copy()


@inlined
def constrained_level(red, car_norm, r, hard_first, sigma, full_reg, tol, max_iter):
    """A level whose unconstrained minimiser breaks a row: the hard QP if it is feasible,
    else the slack QP. Returns (status, z, mode, iterations); status QP_UNFINISHED asks
    for the piqp fallback, QP_INFEASIBLE is a level neither solves."""
    eqs, own, car = red.eqs, red.own, red.car
    mi = own.G.shape[0]
    Gc, lo_c, hi_c, ok_c = condition_rows(car.G, car.lo, car.hi, car_norm, True, 0.0)
    ok_o = True
    Go = np.zeros((0, r))
    lo_o = np.zeros(0)
    hi_o = np.zeros(0)
    if mi:
        Go, lo_o, hi_o, ok_o = condition_rows(own.G, own.lo, own.hi, car_norm, False, tol)
    it = 0
    if eqs.rank < r and hard_first and ok_o and ok_c:
        st, z, it = hard_qp_level(eqs, Go, lo_o, hi_o, Gc, lo_c, hi_c, max_iter)
        if st != QP_INFEASIBLE:
            return st, z, M_HARD, it
    if not ok_c:
        return QP_INFEASIBLE, eqs.z_unc, M_UNC, it
    st, z, mode, it2 = slack_qp_level(eqs, own, Gc, lo_c, hi_c, r, sigma, full_reg, max_iter)
    return st, z, mode, it + it2


@inlined
def hard_qp_level(eqs, Go, lo_o, hi_o, Gc, lo_c, hi_c, max_iter):
    """Keep the level's unconstrained optimum and move only along the null space of its
    equalities: min ||w||^2 s.t. the (conditioned) own and carried rows at z_unc + N w. If
    feasible, this is the optimum (zero slack, sigma as tie-breaker)."""
    me = eqs.AB.shape[0]
    no, nc_ = Go.shape[0], Gc.shape[0]
    Gz = np.empty((no + nc_, Gc.shape[1]))
    Gz[:no] = Go
    Gz[no:] = Gc
    lo_z = np.concatenate((lo_o, lo_c))
    hi_z = np.concatenate((hi_o, hi_c))
    shift = matvec(Gz, eqs.z_unc)
    Gw = matmul(Gz, eqs.Qn) if me else Gz
    k = Gw.shape[1]
    st, w, it = dual_active_set(
        np.eye(k), np.zeros(k), Gw, lo_z - shift, hi_z - shift, True, max_iter
    )
    if st != QP_SOLVED:
        return st, eqs.z_unc, it
    return st, eqs.z_unc + (matvec(eqs.Qn, w) if me else w), it


@inlined
def slack_qp_level(eqs, own, Gc, lo_c, hi_c, r, sigma, full_reg, max_iter):
    """The level trades its equalities against the rows: the slack QP (31)-(35), or a
    plain QP when only carried rows bind (z = 0 is then feasible by construction, unless
    a deferred level's rows are carried). Returns (status, z, mode, iterations)."""
    me = eqs.AB.shape[0]
    H = eqs.H if eqs.have_hessian else slack_hessian(eqs, r, sigma, full_reg)
    cz = -tmatvec(eqs.AB, eqs.res) if me else np.zeros(r)
    if own.G.shape[0]:
        st, sol, it = slack_qp(H, cz, own.G, own.lo, own.hi, Gc, lo_c, hi_c, max_iter)
        mode = M_SLACK
    else:
        st, sol, it = dual_active_set(H, cz, Gc, lo_c, hi_c, False, max_iter)
        mode = M_QP
    if st != QP_SOLVED:
        return st, eqs.z_unc, mode, it
    return st, sol[:r].copy(), mode, it


@inlined
def slack_hessian(eqs, r, sigma, full_reg):
    """The level's Hessian in z: ``AB'AB`` plus sigma on the whole space (full) or on the
    null space of AB (null); sigma I without equalities."""
    if eqs.AB.shape[0] and full_reg:
        H = gram(eqs.AB)
        for a in range(r):
            H[a, a] += sigma
    elif eqs.AB.shape[0]:
        H = gram(eqs.AB)
        Qn = eqs.Qn
        kn = Qn.shape[1]
        for a in range(r):
            for c in range(r):
                s = 0.0
                for j in range(kn):
                    s += Qn[a, j] * Qn[c, j]
                H[a, c] += sigma * s
    else:
        H = np.zeros((r, r))
        for a in range(r):
            H[a, a] += sigma
    return H


@njit(cache=True)
def slack_qp(H, cz, CB, own_lo, own_hi, Gc, lo_c, hi_c, max_iter):
    """piqp_qp.PiqpQPs._slack_qp: variables [z, s], one slack per own row (scaled to unit norm in z),
    and the carried rows on z."""
    r = H.shape[0]
    mi = CB.shape[0]
    nv = r + mi
    P = np.zeros((nv, nv))
    P[:r, :r] = H
    for i in range(mi):
        P[r + i, r + i] = 1.0
    c = np.zeros(nv)
    c[:r] = cz
    scale = np.empty(mi)
    nup, ndn = 0, 0
    for i in range(mi):
        nrm = norm(CB[i])
        scale[i] = 1.0 / (nrm if nrm > 1e-12 else 1.0)
        if np.isfinite(own_hi[i]):
            nup += 1
        if np.isfinite(own_lo[i]):
            ndn += 1
    ncar = Gc.shape[0]
    mg = nup + ndn + ncar
    G = np.zeros((mg, nv))
    lo = np.empty(mg)
    hi = np.empty(mg)
    j = 0
    for i in range(mi):  # C z - s <= u
        if np.isfinite(own_hi[i]):
            for k in range(r):
                G[j, k] = CB[i, k] * scale[i]
            G[j, r + i] = -scale[i]
            lo[j] = -np.inf
            hi[j] = own_hi[i] * scale[i]
            j += 1
    for i in range(mi):  # C z + s >= l
        if np.isfinite(own_lo[i]):
            for k in range(r):
                G[j, k] = CB[i, k] * scale[i]
            G[j, r + i] = scale[i]
            lo[j] = own_lo[i] * scale[i]
            hi[j] = np.inf
            j += 1
    for i in range(ncar):
        for k in range(r):
            G[j, k] = Gc[i, k]
        lo[j] = lo_c[i]
        hi[j] = hi_c[i]
        j += 1
    return dual_active_set(P, c, G, lo, hi, False, max_iter)


@njit(cache=True)
def condition_rows(GB, lo, hi, g_norm, use_norm, tol):
    """hqp_piqp.condition_rows: the reduced rows scaled to unit norm, rows z cannot move
    dropped (``use_norm``: below 1e-9 of their norm in x, ``g_norm``; else exactly zero).
    Returns (rows, lo, hi, ok); ok False when a dropped row is violated at z = 0 by more
    than ``tol``."""
    m, r = GB.shape
    nrm = np.empty(m)
    nkeep = 0
    ok = True
    keep = np.zeros(m, np.bool_)
    for i in range(m):
        s = 0.0
        for j in range(r):
            s += GB[i, j] * GB[i, j]
        nrm[i] = np.sqrt(s)
        floor = max(1e-9 * g_norm[i], 1e-300) if use_norm else 1e-300
        if nrm[i] > floor:
            keep[i] = True
            nkeep += 1
        elif not (lo[i] <= tol and hi[i] >= -tol):
            ok = False
    G = np.empty((nkeep, r))
    lo_o = np.empty(nkeep)
    hi_o = np.empty(nkeep)
    k = 0
    for i in range(m):
        if keep[i]:
            inv = 1.0 / nrm[i]
            for j in range(r):
                G[k, j] = GB[i, j] * inv
            lo_o[k] = lo[i] * inv
            hi_o[k] = hi[i] * inv
            k += 1
    return G, lo_o, hi_o, ok
