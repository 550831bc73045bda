"""Compiled hierarchical-QP solve (numba): the arithmetic of the piqp path
(:mod:`sbip_wbc.hqp_piqp`) with other factorisations, in one call per tick.

The same algorithm as the module doc of :mod:`sbip_wbc.hqp` (null-space method, "null"
regularisation, hard QP first, deferral, carry rule), with three substitutions that change
the results at rounding level only:

- null-space bases and minimum-norm least-squares solutions from a Householder QR with
  column pivoting of ``(A_p Z)'`` instead of a full SVD. The null space of ``A_p Z`` is the
  orthogonal complement of its row space, spanned by the trailing columns of the QR's Q;
  any orthonormal basis of it gives the same hierarchy (every objective is a norm of
  ``B z`` = norm of z);
- the QPs of a level (all strictly convex: identity, ``AB'AB + sigma Vn Vn'`` or its
  slack extension) solved by a dual active-set method (Goldfarb-Idnani) instead of
  piqp's interior point: their solutions are unique, and the active-set method finds them
  to rounding (piqp to its 1e-8 tolerances);
- small dense products as plain loops (deterministic, no BLAS threads, no call overhead).

The kernel reports a QP it cannot finish (iteration cap, a numerically indefinite
Hessian) as ``FALLBACK``; the caller then solves the tick with piqp.

This module is the sweep over the levels (:func:`hqp_solve`): deferral, the rows carried
down (35) and the shrinking free space (29)-(30). One level's reduction and strategies are
in :mod:`sbip_wbc.hqp_strategy_kernel`, the QP solver in :mod:`sbip_wbc.active_set_kernel`,
the loops of linear algebra in :mod:`sbip_wbc.dense_kernel`. numba's disk cache sees
changes to this file only, so the package drops every cached kernel when any kernel
module changed (``sbip_wbc/__init__``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from sbip_wbc.active_set_kernel import QP_SOLVED, QP_UNFINISHED
from sbip_wbc.dense_kernel import inlined, matmul, matvec, norm, qr_pivot, qr_rank
from sbip_wbc.hqp_strategy_kernel import (  # noqa: F401 (M_*: the modes' one source)
    M_DEFER,
    M_FAILED,
    M_HARD,
    M_NOFREE,
    M_NONE,
    M_QP,
    M_SLACK,
    M_UNC,
    constrained_level,
    reduce_level,
)

# status of hqp_solve
OK = 0
FAILED = 1  # a level could not be solved (Solution.found False)
FALLBACK = 2  # a QP did not finish here: solve with piqp instead
INVALID = 3  # non-finite input


class _Packed(NamedTuple):
    """The levels packed in stacked arrays: level i owns rows ea[i]:ea[i + 1] of A, b and
    ca[i]:ca[i + 1] of C, lo, hi."""

    A: np.ndarray
    b: np.ndarray
    ea: np.ndarray
    C: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    ca: np.ndarray


class _Carried(NamedTuple):
    """The higher levels' inequalities carried down with their optimal slacks (35), as
    bounds relative to the current x, ``lo <= C (x' - x) <= hi``, in the first ``ncar``
    rows; ``norm``: the rows' norms in x."""

    C: np.ndarray
    norm: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


class _Outputs(NamedTuple):
    """Per level: mode M_*, equality residual, violation, null dimension, QP iterations."""

    modes: np.ndarray
    eqres: np.ndarray
    viols: np.ndarray
    ndims: np.ndarray
    iters: np.ndarray


@njit(cache=True)
def hqp_solve(
    n, A_all, b_all, ea, C_all, lo_all, hi_all, ca, sigma, full_reg, tol, rank_tol,
    active_tol, hard_first, defer, max_iter, x_out, modes, eqres, viols, ndims, iters,
):  # fmt: skip
    """Solve the packed levels (level i: rows ea[i]:ea[i+1] of A_all, b_all and
    ca[i]:ca[i+1] of C_all, lo_all, hi_all). Fills x_out and the per-level arrays
    (modes M_*, equality residual, violation, null dimension, QP iterations); returns
    OK, FAILED, FALLBACK or INVALID."""
    pk = _Packed(A_all, b_all, ea, C_all, lo_all, hi_all, ca)
    if not _valid(pk):
        return INVALID
    nlev = ea.size - 1
    out = _Outputs(modes, eqres, viols, ndims, iters)
    _clear(out, nlev)
    x = np.zeros(n)
    B = np.eye(n)  # basis of the free space (n x r)
    r = n
    m_all = C_all.shape[0]
    car = _Carried(np.empty((m_all, n)), np.empty(m_all), np.empty(m_all), np.empty(m_all))
    ncar = 0
    deferred = -1  # the deferred level (hqp._defer_rule), its rows carried hard
    no_defer = np.zeros(nlev, np.bool_)
    # the state before the deferred level, to redo it from
    sx, sB, sr, sncar = np.zeros(n), B, 0, 0
    slo = np.empty(m_all)
    shi = np.empty(m_all)

    i = 0
    while i < nlev:
        A, b, C, lo, hi = _level(pk, i)
        if r == 0:  # no freedom left: the level is evaluated, not solved
            eq, viol = _residuals(A, b, C, lo, hi, x)
            _record(out, i, M_NOFREE, eq, viol, 0, 0)
            i += 1
            continue
        red = reduce_level(
            A, b, C, lo, hi, x, B, r, car.C[:ncar], car.lo[:ncar], car.hi[:ncar], sigma,
            full_reg, rank_tol,
        )  # fmt: skip
        if not red.feasible and _may_defer(pk, i, defer, no_defer, deferred):
            sx, sB, sr, sncar = x.copy(), B, r, ncar
            slo[:ncar] = red.car.lo
            shi[:ncar] = red.car.hi
            ncar = _carry_hard(C, red.own.lo, red.own.hi, car, ncar, tol)
            deferred = i
            out.modes[i], out.ndims[i] = M_DEFER, r
            i += 1
            continue
        mode, it, z = M_UNC, 0, red.eqs.z_unc
        if not red.feasible:
            st, z, mode, it = constrained_level(
                red, car.norm[:ncar], r, hard_first, sigma, full_reg, tol, max_iter
            )
            if st == QP_UNFINISHED:
                return FALLBACK
            if st != QP_SOLVED and deferred >= 0:
                # The deferred level's rows cannot hold here: solve it properly (with its
                # slacks) and redo this level.
                x, B, r, ncar = sx.copy(), sB, sr, sncar
                car.lo[:ncar] = slo[:ncar]
                car.hi[:ncar] = shi[:ncar]
                no_defer[deferred] = True
                i, deferred = deferred, -1
                continue
            if st != QP_SOLVED or not _finite(z):
                out.modes[i], out.ndims[i], out.iters[i] = M_FAILED, r, it
                x_out[:] = x
                return FAILED
        x, B, r, ncar = _accept(
            pk, i, red, z, mode, it, x, B, r, car, ncar, deferred, out, tol, active_tol, rank_tol
        )
        deferred = -1  # (if one was) its rows hold now: they joined the others
        i += 1

    if deferred >= 0:  # the last levels had no freedom: evaluate the deferred one
        _record_deferred(pk, deferred, x, out, 0)
    x_out[:] = x
    return OK


@inlined
def _accept(pk, i, red, z, mode, it, x, B, r, car, ncar, deferred, out, tol, active_tol, rank_tol):
    """Level i's step z accepted: move x, carry its rows down (35), record it (and the
    deferred level, whose rows hold now), shrink the free space (29)-(30). Returns (x, B,
    r, ncar)."""
    A, b, C, lo, hi = _level(pk, i)
    x = x + matvec(B, z)
    eq = 0.0
    if A.shape[0]:
        eq = norm(red.eqs.res - matvec(red.eqs.AB, z))
    if ncar:
        _follow_carried(red.car.G, z, car, ncar, tol)
    if deferred >= 0:
        _record_deferred(pk, deferred, x, out, r)
    viol, ncar, fixed, nfix = _carry_rows(
        C, lo, hi, red.cx, red.own.G, z, car, ncar, tol, active_tol
    )
    _record(out, i, mode, eq, viol, r, it)
    eqs = red.eqs
    B, r = _shrink(A, fixed, nfix, B, r, eqs.rank, eqs.Qn, eqs.have_null, rank_tol)
    return x, B, r, ncar


@inlined
def _valid(pk):
    """Everything finite but the bounds, which may be infinite (not NaN)."""
    for v in pk.A.ravel():
        if not np.isfinite(v):
            return False
    for v in pk.C.ravel():
        if not np.isfinite(v):
            return False
    for v in pk.b:
        if not np.isfinite(v):
            return False
    for i in range(pk.lo.size):
        if np.isnan(pk.lo[i]) or np.isnan(pk.hi[i]):
            return False
    return True


@inlined
def _clear(out, nlev):
    for i in range(nlev):
        _record(out, i, M_NONE, 0.0, 0.0, 0, 0)


@inlined
def _record(out, i, mode, eq, viol, ndim, it):
    out.modes[i] = mode
    out.eqres[i] = eq
    out.viols[i] = viol
    out.ndims[i] = ndim
    out.iters[i] = it


@inlined
def _level(pk, i):
    """Level i's rows: (A, b, C, lo, hi)."""
    e0, e1, c0, c1 = pk.ea[i], pk.ea[i + 1], pk.ca[i], pk.ca[i + 1]
    return pk.A[e0:e1], pk.b[e0:e1], pk.C[c0:c1], pk.lo[c0:c1], pk.hi[c0:c1]


@inlined
def _finite(z):
    for v in z:
        if not np.isfinite(v):
            return False
    return True


@inlined
def _may_defer(pk, i, defer, no_defer, deferred):
    """Inequality-only level i may be deferred: allowed, not redone, no other deferred and
    a next level with equalities to solve subject to its rows (hqp._defer_rule)."""
    nlev = pk.ea.size - 1
    return (
        pk.ea[i + 1] == pk.ea[i]
        and defer
        and not no_defer[i]
        and deferred < 0
        and i + 1 < nlev
        and pk.ea[i + 2] > pk.ea[i + 1]
    )


@inlined
def _carry_hard(C, own_lo, own_hi, car, ncar, tol):
    """A deferred level's rows carried hard (zero slack, widened by tol); returns ncar."""
    for j in range(C.shape[0]):
        car.C[ncar + j] = C[j]
        car.norm[ncar + j] = norm(C[j])
        car.lo[ncar + j] = own_lo[j] - tol
        car.hi[ncar + j] = own_hi[j] + tol
    return ncar + C.shape[0]


@inlined
def _follow_carried(CcB, z, car, ncar, tol):
    """Carried bounds relative to the new x, widened so z = 0 stays feasible."""
    g = matvec(CcB, z)
    for j in range(ncar):
        car.lo[j] = min(car.lo[j] - g[j], -tol)
        car.hi[j] = max(car.hi[j] - g[j], tol)


@inlined
def _carry_rows(C, lo, hi, cx, CB, z, car, ncar, tol, active_tol):
    """Carry the level's rows down with their optimal slacks (35); rows violated at the
    optimum are returned to be fixed instead (hqp._carry_rule). Returns (violation norm,
    ncar, fixed rows, their count)."""
    mi = C.shape[0]
    nfix = 0
    fixed = np.empty((mi, C.shape[1]))
    if not mi:
        return 0.0, ncar, fixed, nfix
    cx = cx + matvec(CB, z)
    s2 = 0.0
    for j in range(mi):
        s_up = max(cx[j] - hi[j], 0.0)
        s_dn = max(lo[j] - cx[j], 0.0)
        s = s_up + s_dn
        s2 += s * s
        if s_up > active_tol or s_dn > active_tol:
            fixed[nfix] = C[j]
            nfix += 1
        else:
            car.C[ncar] = C[j]
            car.norm[ncar] = norm(C[j])
            car.lo[ncar] = lo[j] - s_dn - cx[j] - tol
            car.hi[ncar] = hi[j] + s_up - cx[j] + tol
            ncar += 1
    return np.sqrt(s2), ncar, fixed, nfix


@inlined
def _shrink(A, fixed, nfix, B, r, rank, Qn, have_null, rank_tol):
    """The free space restricted to the null space of the level's equalities (29)-(30)
    and of its fixed rows. Returns (B, r)."""
    n = B.shape[0]
    if nfix:
        me = A.shape[0]
        E = np.empty((me + nfix, n))
        E[:me] = A
        E[me:] = fixed[:nfix]
        EB = matmul(E, B)
        Q, R, perm = qr_pivot(EB.T.copy())
        rank = qr_rank(R, rank_tol)
        Qn = Q[:, rank:].copy()
        have_null = True
    if not rank:
        return B, r
    if not have_null:  # full column rank: nothing left
        return np.zeros((n, 0)), 0
    B = matmul(B, Qn)
    return B, B.shape[1]


@inlined
def _record_deferred(pk, d, x, out, ndim):
    """The deferred level d, solved by the levels below: its residuals at x."""
    A, b, C, lo, hi = _level(pk, d)
    eq, viol = _residuals(A, b, C, lo, hi, x)
    _record(out, d, M_DEFER, eq, viol, ndim, 0)


@njit(cache=True)
def _residuals(A, b, C, lo, hi, x):
    """(||A x - b||, ||inequality violation||)."""
    eq = 0.0
    if A.shape[0]:
        e = matvec(A, x) - b
        eq = norm(e)
    viol = 0.0
    if C.shape[0]:
        cx = matvec(C, x)
        s = 0.0
        for i in range(cx.size):
            v = max(cx[i] - hi[i], 0.0) + max(lo[i] - cx[i], 0.0)
            s += v * v
        viol = np.sqrt(s)
    return eq, viol
