"""The compiled HQP's QP solver (numba): a dual active-set method (Goldfarb-Idnani).

``min 1/2 x'Px + c'x  s.t.  lo <= G x <= hi`` with P positive definite, worked on
``y = L'x`` (P = L L'), where the objective is ``1/2 ||y + L^-1 c||^2``: start at the
unconstrained minimum, add the most violated side, step in the primal (along the
projection of its normal on the active normals' null space) and the dual, dropping an
active side whose multiplier reaches zero. The active normals' QR is extended by
Gram-Schmidt when a side is added and recomputed when one is dropped.

Every QP of a level is strictly convex (identity, ``AB'AB + sigma Vn Vn'`` or its slack
extension), so its solution is unique and this method finds it to rounding.

The work arrays are allocated in :func:`dual_active_set` itself and the steps of its
inner loop are compiled into it (``dense_kernel.inlined``): with the arrays coming in as
arguments or from another function, LLVM cannot tell them apart and the loop ran 4-10 %
slower (measured).

numba's disk cache sees changes to the file of the function it compiles only; the
package drops every cached kernel when any kernel module changed (``sbip_wbc/__init__``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sbip_wbc.dense_kernel import cholesky, inlined, norm, orthonormalise

# dual active-set QP status
QP_SOLVED, QP_INFEASIBLE, QP_UNFINISHED = 0, 1, 2


@njit(cache=True)
def dual_active_set(P, c, G, lo, hi, identity, max_iter):
    """min 1/2 x'Px + c'x s.t. lo <= G x <= hi (P positive definite), Goldfarb-Idnani
    (the module doc); ``identity``: P is the identity (no factorisation).

    Returns (status, x, iterations); status QP_SOLVED, QP_INFEASIBLE (a violated side that
    no step can satisfy) or QP_UNFINISHED (iteration cap, or P not positive definite)."""
    n = P.shape[0]
    m = G.shape[0]
    if identity:
        L = np.zeros((0, 0))
        Gh = G.copy()
        y = -c
    else:
        L = cholesky(P)
        if L.shape[0] != n:
            return QP_UNFINISHED, np.zeros(n), 0
        Gh = np.empty((m, n))
        y = np.empty(n)
        _whiten(L, G, c, Gh, y)
    gy = np.empty(m)
    act = np.empty(n + 1, np.int64)  # active sides: row r lower -> r, upper -> m + r
    u = np.zeros(n + 1)  # their multipliers
    Nrm = np.empty((n, n + 1))  # active normals (columns)
    Qa = np.zeros((n, n + 1))  # their QR
    Ra = np.zeros((n + 1, n + 1))
    is_act = np.zeros(2 * m, np.bool_)
    npv = np.empty(n)  # normal of the side being added
    z = np.empty(n)  # primal direction
    d = np.empty(n + 1)
    rr = np.empty(n + 1)  # dual direction
    q = 0
    it = 0
    while True:
        p = _most_violated(Gh, y, lo, hi, is_act, gy)
        if p < 0:
            break
        row = p if p < m else p - m
        sign = 1.0 if p < m else -1.0
        rhs = lo[row] if p < m else -hi[row]
        for i in range(n):
            npv[i] = sign * Gh[row, i]
        up = 0.0
        while True:  # step towards side p until it holds
            it += 1
            if it > max_iter:
                return QP_UNFINISHED, np.zeros(n), it
            _directions(npv, Qa, Ra, q, z, d, rr)
            t1, kdrop = _dual_step_limit(u, rr, q)
            zn = norm(z)
            t2 = _primal_step_length(npv, z, zn, y, rhs)
            t = min(t1, t2)
            if t == np.inf:
                return QP_INFEASIBLE, np.zeros(n), it
            if t2 < np.inf:
                for i in range(n):
                    y[i] += t * z[i]
            for j in range(q):
                u[j] -= t * rr[j]
            up += t
            if t2 <= t1:  # full step: p joins the active set
                _append_side(p, up, zn, npv, z, d, act, u, Nrm, Qa, Ra, is_act, q)
                q += 1
                break
            # partial step: drop the side whose multiplier reached zero, then retry p
            q = _drop_side(kdrop, act, u, Nrm, Qa, Ra, is_act, q)
    return QP_SOLVED, _unwhitened(L, y, identity), it


@njit(cache=True)
def _whiten(L, G, c, Gh, y):
    """The problem in y = L'x: rows Gh = (L^-1 G')', start y = -L^-1 c."""
    m, n = Gh.shape
    for r in range(m):
        for i in range(n):
            s = G[r, i]
            for k in range(i):
                s -= L[i, k] * Gh[r, k]
            Gh[r, i] = s / L[i, i]
    for i in range(n):
        s = -c[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]


@njit(cache=True)
def _unwhitened(L, y, identity):
    """x = L^-T y."""
    if identity:
        return y.copy()
    n = y.size
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@njit(cache=True)
def _most_violated(Gh, y, lo, hi, is_act, gy):
    """The inactive side violated most at y (row r's lower side r, its upper side m + r),
    or -1 when every side holds; ``gy``: Gh y, written here."""
    m, n = Gh.shape
    for r in range(m):
        s = 0.0
        for i in range(n):
            s += Gh[r, i] * y[i]
        gy[r] = s
    worst, p = 0.0, -1
    for r in range(m):
        if np.isfinite(lo[r]) and not is_act[r]:
            s = gy[r] - lo[r]
            if s < -1e-12 * (1.0 + abs(lo[r])) and s < worst:
                worst, p = s, r
        if np.isfinite(hi[r]) and not is_act[m + r]:
            s = hi[r] - gy[r]
            if s < -1e-12 * (1.0 + abs(hi[r])) and s < worst:
                worst, p = s, m + r
    return p


@inlined
def _directions(npv, Qa, Ra, q, z, d, rr):
    """Primal direction z = (I - Q Q') n_p and d = Q' n_p (twice, for orthogonality),
    and the dual direction rr = R^-1 d."""
    n = npv.size
    for i in range(n):
        z[i] = npv[i]
    for j in range(q):
        d[j] = 0.0
    for _ in range(2):
        for j in range(q):
            s = 0.0
            for i in range(n):
                s += Qa[i, j] * z[i]
            d[j] += s
            for i in range(n):
                z[i] -= s * Qa[i, j]
    for j in range(q - 1, -1, -1):
        s = d[j]
        for k in range(j + 1, q):
            s -= Ra[j, k] * rr[k]
        rr[j] = s / Ra[j, j]


@inlined
def _dual_step_limit(u, rr, q):
    """The longest step before an active multiplier reaches zero, and that side (inf, -1:
    none)."""
    t1, kdrop = np.inf, -1
    for j in range(q):
        if rr[j] > 0.0:
            t = u[j] / rr[j]
            if t < t1:
                t1, kdrop = t, j
    return t1, kdrop


@inlined
def _primal_step_length(npv, z, zn, y, rhs):
    """The step along z that makes the side hold with equality (inf: z is zero, the side's
    normal lies in the active normals' span)."""
    n = npv.size
    s_p = -rhs
    for i in range(n):
        s_p += npv[i] * y[i]
    t2 = np.inf
    zz = 0.0
    if zn > 1e-12 * norm(npv):
        for i in range(n):
            zz += z[i] * npv[i]
        t2 = -s_p / zz if s_p < 0.0 else 0.0
    return t2


@inlined
def _append_side(p, up, zn, npv, z, d, act, u, Nrm, Qa, Ra, is_act, q):
    """Side p becomes active number q, multiplier ``up``; its normal extends the QR."""
    n = npv.size
    act[q] = p
    u[q] = up
    is_act[p] = True
    for i in range(n):
        Nrm[i, q] = npv[i]
        Qa[i, q] = z[i] / zn
    for j in range(q):
        Ra[j, q] = d[j]
    Ra[q, q] = zn


@njit(cache=True)
def _drop_side(kdrop, act, u, Nrm, Qa, Ra, is_act, q):
    """Remove active side kdrop and recompute the QR of the others; returns their count."""
    n = Nrm.shape[0]
    is_act[act[kdrop]] = False
    for j in range(kdrop, q - 1):
        act[j] = act[j + 1]
        u[j] = u[j + 1]
        for i in range(n):
            Nrm[i, j] = Nrm[i, j + 1]
    q -= 1
    orthonormalise(Nrm, q, Qa, Ra)
    return q
