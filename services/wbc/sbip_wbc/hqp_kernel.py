"""Compiled hierarchical-QP solve (numba): the arithmetic of ``HierarchicalQP._solve_piqp``
with other factorisations, in one call per tick.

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
"""

from __future__ import annotations

import numpy as np
from numba import njit

# status of hqp_solve
OK = 0
FAILED = 1  # a level could not be solved (Solution.found False)
FALLBACK = 2  # a QP did not finish here: solve with piqp instead
INVALID = 3  # non-finite input

# level modes (hqp.MODE_NAMES)
M_NONE, M_UNC, M_HARD, M_SLACK, M_QP, M_NOFREE, M_DEFER, M_FAILED = range(8)

# dual active-set QP status
QP_SOLVED, QP_INFEASIBLE, QP_UNFINISHED = 0, 1, 2


@njit(cache=True)
def _matmul(A, B):
    m, k = A.shape
    n = B.shape[1]
    out = np.zeros((m, n))
    for i in range(m):
        for p in range(k):
            a = A[i, p]
            if a != 0.0:
                for j in range(n):
                    out[i, j] += a * B[p, j]
    return out


@njit(cache=True)
def _matvec(A, x):
    m, k = A.shape
    out = np.zeros(m)
    for i in range(m):
        s = 0.0
        for p in range(k):
            s += A[i, p] * x[p]
        out[i] = s
    return out


@njit(cache=True)
def _tmatvec(A, x):
    """A' x."""
    m, k = A.shape
    out = np.zeros(k)
    for i in range(m):
        xi = x[i]
        if xi != 0.0:
            for p in range(k):
                out[p] += A[i, p] * xi
    return out


@njit(cache=True)
def _gram(A):
    """A' A."""
    m, k = A.shape
    out = np.zeros((k, k))
    for i in range(m):
        for p in range(k):
            a = A[i, p]
            if a != 0.0:
                for q in range(p, k):
                    out[p, q] += a * A[i, q]
    for p in range(k):
        for q in range(p):
            out[p, q] = out[q, p]
    return out


@njit(cache=True)
def _norm(x):
    s = 0.0
    for v in x:
        s += v * v
    return np.sqrt(s)


@njit(cache=True)
def _cholesky(H):
    """Lower Cholesky factor, or an empty matrix when H is not numerically positive
    definite."""
    n = H.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return np.zeros((0, 0))
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = H[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    return L


@njit(cache=True)
def _chol_solve(L, b):
    n = L.shape[0]
    y = b.copy()
    for i in range(n):
        s = y[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * y[k]
        y[i] = s / L[i, i]
    return y


@njit(cache=True)
def _qr_pivot(M):
    """Householder QR with column pivoting, M[:, perm] = Q R.

    Returns (Q (p x p), R (p x q), perm (q)); |R[j, j]| is non-increasing."""
    p, q = M.shape
    R = M.copy()
    perm = np.arange(q)
    kmax = min(p, q)
    V = np.zeros((p, kmax))  # Householder vectors
    beta = np.zeros(kmax)
    for j in range(kmax):
        # pivot: the remaining column of largest norm (recomputed: the sizes are small)
        best, jb = -1.0, j
        for c in range(j, q):
            s = 0.0
            for i in range(j, p):
                s += R[i, c] * R[i, c]
            if s > best:
                best, jb = s, c
        if jb != j:
            for i in range(p):
                R[i, j], R[i, jb] = R[i, jb], R[i, j]
            perm[j], perm[jb] = perm[jb], perm[j]
        nrm = np.sqrt(best)
        if nrm == 0.0:
            continue
        a0 = R[j, j]
        alpha = -nrm if a0 >= 0.0 else nrm
        V[j, j] = a0 - alpha
        for i in range(j + 1, p):
            V[i, j] = R[i, j]
        vv = 0.0
        for i in range(j, p):
            vv += V[i, j] * V[i, j]
        if vv == 0.0:
            continue
        b = 2.0 / vv
        beta[j] = b
        for c in range(j, q):
            s = 0.0
            for i in range(j, p):
                s += V[i, j] * R[i, c]
            s *= b
            for i in range(j, p):
                R[i, c] -= s * V[i, j]
        R[j, j] = alpha
        for i in range(j + 1, p):
            R[i, j] = 0.0
    Q = np.eye(p)
    for j in range(kmax - 1, -1, -1):
        b = beta[j]
        if b == 0.0:
            continue
        for c in range(j, p):
            s = 0.0
            for i in range(j, p):
                s += V[i, j] * Q[i, c]
            s *= b
            for i in range(j, p):
                Q[i, c] -= s * V[i, j]
    return Q, R, perm


@njit(cache=True)
def _rank(R, rank_tol):
    k = min(R.shape[0], R.shape[1])
    if k == 0:
        return 0
    top = abs(R[0, 0])
    floor = rank_tol * max(top, 1e-300)
    rank = 0
    for j in range(k):
        if abs(R[j, j]) > floor:
            rank += 1
        else:
            break
    return rank


@njit(cache=True)
def _min_norm_ls(Q, R, perm, rank, res):
    """Minimum-norm least-squares solution of (AB) z = res from AB' [:, perm] = Q R."""
    me = R.shape[1]
    r = Q.shape[0]
    rp = np.empty(me)
    for j in range(me):
        rp[j] = res[perm[j]]
    w = np.zeros(rank)
    if rank == me:
        # AB[perm] = R1' Q1': R1' w = res[perm] (lower triangular)
        for i in range(rank):
            s = rp[i]
            for k in range(i):
                s -= R[k, i] * w[k]
            w[i] = s / R[i, i]
    elif rank > 0:
        # min ||T w - rp||, T = R[:rank, :]' (me x rank, full column rank), by its QR
        T = np.empty((me, rank))
        for i in range(me):
            for k in range(rank):
                T[i, k] = R[k, i]
        Qt, Rt, pt = _qr_pivot(T)
        qtr = np.zeros(rank)
        for k in range(rank):
            s = 0.0
            for i in range(me):
                s += Qt[i, k] * rp[i]
            qtr[k] = s
        wp = np.zeros(rank)
        for i in range(rank - 1, -1, -1):
            s = qtr[i]
            for k in range(i + 1, rank):
                s -= Rt[i, k] * wp[k]
            wp[i] = s / Rt[i, i]
        for k in range(rank):
            w[pt[k]] = wp[k]
    z = np.zeros(r)
    for i in range(r):
        s = 0.0
        for k in range(rank):
            s += Q[i, k] * w[k]
        z[i] = s
    return z


@njit(cache=True)
def _orthonormalise(Nrm, q, Qa, Ra):
    """Qa[:, :q], Ra[:q, :q]: QR of the columns Nrm[:, :q] (classical Gram-Schmidt,
    twice)."""
    n = Nrm.shape[0]
    for j in range(q):
        v = Nrm[:, j].copy()
        for c in range(q):
            Ra[c, j] = 0.0
        for _ in range(2):
            for c in range(j):
                s = 0.0
                for i in range(n):
                    s += Qa[i, c] * v[i]
                Ra[c, j] += s
                for i in range(n):
                    v[i] -= s * Qa[i, c]
        nv = _norm(v)
        Ra[j, j] = nv
        for i in range(n):
            Qa[i, j] = v[i] / nv if nv > 0.0 else 0.0


@njit(cache=True)
def dual_active_set(P, c, G, lo, hi, identity, max_iter):
    """min 1/2 x'Px + c'x s.t. lo <= G x <= hi (P positive definite), Goldfarb-Idnani.

    Works on y = L'x (P = L L'), where the objective is 1/2 ||y + L^-1 c||^2: start at the
    unconstrained minimum, add the most violated side, step in the primal (along the
    projection of its normal on the active normals' null space) and the dual, dropping an
    active side whose multiplier reaches zero. The active normals' QR is extended by
    Gram-Schmidt when a side is added and recomputed when one is dropped.

    Returns (status, x, iterations); status QP_SOLVED, QP_INFEASIBLE (a violated side that
    no step can satisfy) or QP_UNFINISHED (iteration cap, or P not positive definite)."""
    n = P.shape[0]
    m = G.shape[0]
    if identity:
        Gh = G.copy()
        y = -c
        L = np.zeros((0, 0))
    else:
        L = _cholesky(P)
        if L.shape[0] != n:
            return QP_UNFINISHED, np.zeros(n), 0
        # rows of Gh = (L^-1 G')', y0 = -L^-1 c
        Gh = np.empty((m, n))
        for r in range(m):
            for i in range(n):
                s = G[r, i]
                for k in range(i):
                    s -= L[i, k] * Gh[r, k]
                Gh[r, i] = s / L[i, i]
        y = np.empty(n)
        for i in range(n):
            s = -c[i]
            for k in range(i):
                s -= L[i, k] * y[k]
            y[i] = s / L[i, i]
    gy = np.empty(m)
    act = np.empty(n + 1, np.int64)  # active sides: row r lower -> r, upper -> m + r
    u = np.zeros(n + 1)
    Nrm = np.empty((n, n + 1))  # active normals (columns)
    Qa = np.zeros((n, n + 1))
    Ra = np.zeros((n + 1, n + 1))
    is_act = np.zeros(2 * m, np.bool_)
    q = 0
    it = 0
    npv = np.empty(n)
    z = np.empty(n)
    d = np.empty(n + 1)
    rr = np.empty(n + 1)
    while True:
        # the most violated inactive side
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
        if p < 0:
            break
        row = p if p < m else p - m
        sign = 1.0 if p < m else -1.0
        rhs = lo[row] if p < m else -hi[row]
        for i in range(n):
            npv[i] = sign * Gh[row, i]
        up = 0.0
        while True:
            it += 1
            if it > max_iter:
                return QP_UNFINISHED, np.zeros(n), it
            # z = (I - Q Q') n_p, d = Q' n_p (twice, for orthogonality)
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
            # dual direction rr = R^-1 d
            for j in range(q - 1, -1, -1):
                s = d[j]
                for k in range(j + 1, q):
                    s -= Ra[j, k] * rr[k]
                rr[j] = s / Ra[j, j]
            t1, kdrop = np.inf, -1
            for j in range(q):
                if rr[j] > 0.0:
                    t = u[j] / rr[j]
                    if t < t1:
                        t1, kdrop = t, j
            zn = _norm(z)
            s_p = -rhs
            for i in range(n):
                s_p += npv[i] * y[i]
            t2 = np.inf
            zz = 0.0
            if zn > 1e-12 * _norm(npv):
                for i in range(n):
                    zz += z[i] * npv[i]
                t2 = -s_p / zz if s_p < 0.0 else 0.0
            t = min(t1, t2)
            if t == np.inf:
                return QP_INFEASIBLE, np.zeros(n), it
            if t2 < np.inf:
                for i in range(n):
                    y[i] += t * z[i]
            for j in range(q):
                u[j] -= t * rr[j]
            up += t
            if t2 <= t1:
                # full step: p joins the active set
                act[q] = p
                u[q] = up
                is_act[p] = True
                for i in range(n):
                    Nrm[i, q] = npv[i]
                    Qa[i, q] = z[i] / zn
                for j in range(q):
                    Ra[j, q] = d[j]
                Ra[q, q] = zn
                q += 1
                break
            # partial step: drop the side whose multiplier reached zero, then retry p
            is_act[act[kdrop]] = False
            for j in range(kdrop, q - 1):
                act[j] = act[j + 1]
                u[j] = u[j + 1]
                for i in range(n):
                    Nrm[i, j] = Nrm[i, j + 1]
            q -= 1
            _orthonormalise(Nrm, q, Qa, Ra)
    # x = L^-T y
    if identity:
        return QP_SOLVED, y.copy(), it
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return QP_SOLVED, x, it


@njit(cache=True)
def _condition_rows(GB, lo, hi, g_norm, use_norm, tol):
    """hqp._condition_rows: unit-norm reduced rows, rows z cannot move dropped."""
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


@njit(cache=True)
def _residuals(A, b, C, lo, hi, x):
    eq = 0.0
    if A.shape[0]:
        e = _matvec(A, x) - b
        eq = _norm(e)
    viol = 0.0
    if C.shape[0]:
        cx = _matvec(C, x)
        s = 0.0
        for i in range(cx.size):
            v = max(cx[i] - hi[i], 0.0) + max(lo[i] - cx[i], 0.0)
            s += v * v
        viol = np.sqrt(s)
    return eq, viol


@njit(cache=True)
def _slack_qp(H, cz, CB, own_lo, own_hi, Gc, lo_c, hi_c, max_iter):
    """hqp._slack_qp: variables [z, s], one slack per own row."""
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
        nrm = _norm(CB[i])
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
def hqp_solve(
    n,
    A_all,
    b_all,
    ea,
    C_all,
    lo_all,
    hi_all,
    ca,
    sigma,
    full_reg,
    tol,
    rank_tol,
    active_tol,
    hard_first,
    defer,
    max_iter,
    x_out,
    modes,
    eqres,
    viols,
    ndims,
    iters,
):
    """Solve the packed levels (level i: rows ea[i]:ea[i+1] of A_all, b_all and
    ca[i]:ca[i+1] of C_all, lo_all, hi_all). Fills x_out and the per-level arrays
    (modes M_*, equality residual, violation, null dimension, QP iterations); returns
    OK, FAILED, FALLBACK or INVALID."""
    nlev = ea.size - 1
    for v in A_all.ravel():
        if not np.isfinite(v):
            return INVALID
    for v in C_all.ravel():
        if not np.isfinite(v):
            return INVALID
    for v in b_all:
        if not np.isfinite(v):
            return INVALID
    for i in range(lo_all.size):
        if np.isnan(lo_all[i]) or np.isnan(hi_all[i]):
            return INVALID
    for i in range(nlev):
        modes[i] = M_NONE
        eqres[i] = 0.0
        viols[i] = 0.0
        ndims[i] = 0
        iters[i] = 0
    x = np.zeros(n)
    B = np.eye(n)
    r = n
    m_all = C_all.shape[0]
    Cc = np.empty((m_all, n))
    cnorm = np.empty(m_all)
    clo = np.empty(m_all)
    chi = np.empty(m_all)
    ncar = 0
    deferred = -1
    no_defer = np.zeros(nlev, np.bool_)
    # saved state to redo a deferred level
    sx = np.zeros(n)
    sB = B
    sr, sncar = 0, 0
    slo = np.empty(m_all)
    shi = np.empty(m_all)

    i = 0
    while i < nlev:
        A = A_all[ea[i] : ea[i + 1]]
        b = b_all[ea[i] : ea[i + 1]]
        C = C_all[ca[i] : ca[i + 1]]
        lo = lo_all[ca[i] : ca[i + 1]]
        hi = hi_all[ca[i] : ca[i + 1]]
        me, mi = A.shape[0], C.shape[0]
        if r == 0:
            eq, viol = _residuals(A, b, C, lo, hi, x)
            modes[i], eqres[i], viols[i], ndims[i], iters[i] = M_NOFREE, eq, viol, 0, 0
            i += 1
            continue
        CcB = _matmul(Cc[:ncar], B)
        rel_lo = clo[:ncar]
        rel_hi = chi[:ncar]

        rank = 0
        have_H = False
        H = np.zeros((0, 0))
        Qn = np.zeros((r, 0))  # null-space basis of A B (columns), when computed
        have_null = False
        AB = np.zeros((0, r))
        res = np.zeros(0)
        z_unc = np.zeros(r)
        if me:
            AB = _matmul(A, B)
            res = b - _matvec(A, x)
            if me >= r:
                Hn = _gram(AB)
                L = _cholesky(Hn)
                if L.shape[0] == r:
                    dmin, dmax = np.inf, 0.0
                    for j in range(r):
                        dmin = min(dmin, L[j, j])
                        dmax = max(dmax, L[j, j])
                    if dmin > 1e-3 * dmax:
                        have_H = True
                        rank = r
                        if full_reg:  # (32) as printed: sigma on the whole Hessian
                            H = Hn.copy()
                            for j in range(r):
                                H[j, j] += sigma
                            z_unc = _chol_solve(_cholesky(H), _tmatvec(AB, res))
                        else:
                            H = Hn
                            z_unc = _chol_solve(L, _tmatvec(AB, res))
            if not have_H and full_reg:
                # The reference's filtered SVD: z = V s / (s^2 + sigma) U' res, so a
                # direction the task barely sees (s^2 << sigma) is not moved along.
                U, sv, Vt = np.linalg.svd(AB)
                k = sv.size
                smax = sv[0] if k else 0.0
                floor = rank_tol * max(smax, 1e-300)
                rank = 0
                for j in range(k):
                    if sv[j] > floor:
                        rank += 1
                w = _tmatvec(U[:, :k].copy(), res)
                for j in range(k):
                    w[j] *= sv[j] / (sv[j] * sv[j] + sigma)
                z_unc = _tmatvec(Vt[:k].copy(), w)
                Qn = Vt[rank:].T.copy()
                have_null = True
            elif not have_H:
                Q, R, perm = _qr_pivot(AB.T.copy())
                rank = _rank(R, rank_tol)
                z_unc = _min_norm_ls(Q, R, perm, rank, res)
                Qn = Q[:, rank:].copy()
                have_null = True

        feasible = True
        CB = np.zeros((0, r))
        cx = np.zeros(0)
        own_lo = np.zeros(0)
        own_hi = np.zeros(0)
        if mi:
            CB = _matmul(C, B)
            cx = _matvec(C, x)
            own_lo = lo - cx
            own_hi = hi - cx
            g = _matvec(CB, z_unc)
            for j in range(mi):
                if g[j] > own_hi[j] or g[j] < own_lo[j]:
                    feasible = False
                    break
        if feasible and ncar:
            g = _matvec(CcB, z_unc)
            for j in range(ncar):
                if g[j] > rel_hi[j] or g[j] < rel_lo[j]:
                    feasible = False
                    break

        if (
            not feasible
            and me == 0
            and defer
            and not no_defer[i]
            and deferred < 0
            and i + 1 < nlev
            and ea[i + 2] > ea[i + 1]
        ):
            sx = x.copy()
            sB = B
            sr, sncar = r, ncar
            slo[:ncar] = rel_lo
            shi[:ncar] = rel_hi
            for j in range(mi):
                Cc[ncar + j] = C[j]
                cnorm[ncar + j] = _norm(C[j])
                clo[ncar + j] = own_lo[j] - tol
                chi[ncar + j] = own_hi[j] + tol
            ncar += mi
            deferred = i
            modes[i], ndims[i] = M_DEFER, r
            i += 1
            continue

        mode = M_UNC
        it = 0
        z = z_unc
        if not feasible:
            found = False
            Gc, lo_c, hi_c, ok_c = _condition_rows(CcB, rel_lo, rel_hi, cnorm[:ncar], True, 0.0)
            ok_o = True
            Go = np.zeros((0, r))
            lo_o = np.zeros(0)
            hi_o = np.zeros(0)
            if mi:
                Go, lo_o, hi_o, ok_o = _condition_rows(CB, own_lo, own_hi, cnorm, False, tol)
            if rank < r and hard_first and ok_o and ok_c:
                no, nc_ = Go.shape[0], Gc.shape[0]
                Gz = np.empty((no + nc_, r))
                Gz[:no] = Go
                Gz[no:] = Gc
                lo_z = np.concatenate((lo_o, lo_c))
                hi_z = np.concatenate((hi_o, hi_c))
                shift = _matvec(Gz, z_unc)
                Gw = _matmul(Gz, Qn) if me else Gz
                k = Gw.shape[1]
                st, w, it = dual_active_set(
                    np.eye(k), np.zeros(k), Gw, lo_z - shift, hi_z - shift, True, max_iter
                )
                if st == QP_UNFINISHED:
                    return FALLBACK
                if st == QP_SOLVED:
                    z = z_unc + (_matvec(Qn, w) if me else w)
                    mode = M_HARD
                    found = True
            if not found and ok_c and not have_H:
                if me and full_reg:
                    H = _gram(AB)
                    for a in range(r):
                        H[a, a] += sigma
                elif me:
                    H = _gram(AB)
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
                have_H = True
            if not found and ok_c:
                cz = -_tmatvec(AB, res) if me else np.zeros(r)
                if mi:
                    st, sol, it2 = _slack_qp(H, cz, CB, own_lo, own_hi, Gc, lo_c, hi_c, max_iter)
                    label = M_SLACK
                else:
                    st, sol, it2 = dual_active_set(H, cz, Gc, lo_c, hi_c, False, max_iter)
                    label = M_QP
                it += it2
                if st == QP_UNFINISHED:
                    return FALLBACK
                if st == QP_SOLVED:
                    z = sol[:r].copy()
                    mode = label
                    found = True
            if not found and deferred >= 0:
                x = sx.copy()
                B = sB
                r, ncar = sr, sncar
                clo[:ncar] = slo[:ncar]
                chi[:ncar] = shi[:ncar]
                no_defer[deferred] = True
                i = deferred
                deferred = -1
                continue
            finite = found
            if found:
                for v in z:
                    if not np.isfinite(v):
                        finite = False
            if not finite:
                modes[i], ndims[i], iters[i] = M_FAILED, r, it
                x_out[:] = x
                return FAILED

        x = x + _matvec(B, z)
        eq = 0.0
        if me:
            eq = _norm(res - _matvec(AB, z))
        viol = 0.0
        if ncar:
            g = _matvec(CcB, z)
            for j in range(ncar):
                clo[j] = min(clo[j] - g[j], -tol)
                chi[j] = max(chi[j] - g[j], tol)
        if deferred >= 0:
            de, dv = _residuals(
                A_all[ea[deferred] : ea[deferred + 1]],
                b_all[ea[deferred] : ea[deferred + 1]],
                C_all[ca[deferred] : ca[deferred + 1]],
                lo_all[ca[deferred] : ca[deferred + 1]],
                hi_all[ca[deferred] : ca[deferred + 1]],
                x,
            )
            modes[deferred], eqres[deferred], viols[deferred] = M_DEFER, de, dv
            ndims[deferred], iters[deferred] = r, 0
            deferred = -1
        nfix = 0
        fixed = np.empty((mi, n))
        if mi:
            cx = cx + _matvec(CB, z)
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
                    Cc[ncar] = C[j]
                    cnorm[ncar] = _norm(C[j])
                    clo[ncar] = lo[j] - s_dn - cx[j] - tol
                    chi[ncar] = hi[j] + s_up - cx[j] + tol
                    ncar += 1
            viol = np.sqrt(s2)
        modes[i], eqres[i], viols[i], ndims[i], iters[i] = mode, eq, viol, r, it

        # shrink the free space by the null space of the equalities and fixed rows
        if nfix:
            E = np.empty((me + nfix, n))
            E[:me] = A
            E[me:] = fixed[:nfix]
            EB = _matmul(E, B)
            Q, R, perm = _qr_pivot(EB.T.copy())
            rank = _rank(R, rank_tol)
            Qn = Q[:, rank:].copy()
            have_null = True
        if rank:
            if not have_null:  # full column rank: nothing left
                B = np.zeros((n, 0))
                r = 0
            else:
                B = _matmul(B, Qn)
                r = B.shape[1]
        i += 1

    if deferred >= 0:
        de, dv = _residuals(
            A_all[ea[deferred] : ea[deferred + 1]],
            b_all[ea[deferred] : ea[deferred + 1]],
            C_all[ca[deferred] : ca[deferred + 1]],
            lo_all[ca[deferred] : ca[deferred + 1]],
            hi_all[ca[deferred] : ca[deferred + 1]],
            x,
        )
        modes[deferred], eqres[deferred], viols[deferred] = M_DEFER, de, dv
        ndims[deferred], iters[deferred] = 0, 0
    x_out[:] = x
    return OK


@njit(cache=True)
def assemble_levels(
    M, h, J, Jdv, p, v, q3, R, stance, swing, N, Hd, Ld, single, tau_max, mu, cos_t, sin_t,
    f_min, f_max, fade_max, scale, soft, d1, d2, kp_s, kd_s, dt, base_acc, base_vel,
    base_pos, ang_acc, ang_vel, log_err, foot_acc, foot_vel, foot_pos, kp_lin, kd_lin,
    kp_ang, kd_ang, kp_sw, kd_sw, we,
    A1, b1, C2, lo2, hi2, A3, b3, A4, b4, A5, b5, Jc,
):  # fmt: skip
    """The five levels of ``WholeBodyController.step`` (its numpy assembly, as loops) into
    the workspace's packed arrays; every entry it does not write keeps its allocation
    value (the workspace's constant blocks). ``scale``: the stance feet's force scales
    (already in [0, 1]); ``kp_s``, ``kd_s``: per stance foot."""
    nv = M.shape[0]
    nj = nv - 6
    nc = stance.size
    f0 = nv
    sides = cos_t.size
    for k in range(nc):
        for c in range(3):
            for j in range(nv):
                Jc[3 * k + c, j] = J[stance[k], c, j]
    # 1: M_u v_dot - J_cu' f = -h_u (41)
    for i in range(6):
        for j in range(nv):
            A1[i, j] = M[i, j]
        for r in range(3 * nc):
            A1[i, f0 + r] = -Jc[r, i]
        b1[i] = -h[i]
    # 2: torque limits (43), friction pyramid (45), force modulation (50)
    for i in range(nj):
        for j in range(nv):
            C2[i, j] = M[6 + i, j]
        for r in range(3 * nc):
            C2[i, f0 + r] = -Jc[r, 6 + i]
        lo2[i] = -tau_max[i] - h[6 + i]
        hi2[i] = tau_max[i] - h[6 + i]
    for k in range(nc):
        ft = stance[k]
        fl = 0 if single else ft
        for s in range(sides):
            row = nj + sides * k + s
            for c in range(3):
                C2[row, f0 + 3 * k + c] = (
                    cos_t[s] * Hd[fl, c] + sin_t[s] * Ld[fl, c] - mu * N[fl, c]
                )
        row = nj + sides * nc + k
        for c in range(3):
            C2[row, f0 + 3 * k + c] = N[ft, c]
        lo2[row] = scale[k] * f_min
        hi2[row] = max(scale[k] * f_max, scale[k] * f_min) if fade_max else f_max
    # 3: soft contact (55) / rigid contact (3)
    if soft and nc:
        d0 = nv + 3 * nc
        inv_dt = 1.0 / dt
        inv_dt2 = 1.0 / (dt * dt)
        for k in range(nc):
            ft = stance[k]
            kds = kd_s[k] * inv_dt
            for c in range(3):
                A3[k, f0 + 3 * k + c] = N[ft, c]
            A3[k, d0 + k] = -(kp_s[k] + kds)
            b3[k] = -kds * d1[k]
            # normal and tangential kinematics
            nJdv, hJdv, lJdv = 0.0, 0.0, 0.0
            for c in range(3):
                nJdv += N[ft, c] * Jdv[ft, c]
                hJdv += Hd[ft, c] * Jdv[ft, c]
                lJdv += Ld[ft, c] * Jdv[ft, c]
            for j in range(nv):
                sn, sh, sl = 0.0, 0.0, 0.0
                for c in range(3):
                    sn += N[ft, c] * J[ft, c, j]
                    sh += Hd[ft, c] * J[ft, c, j]
                    sl += Ld[ft, c] * J[ft, c, j]
                A3[nc + k, j] = sn
                A3[2 * nc + 2 * k, j] = sh
                A3[2 * nc + 2 * k + 1, j] = sl
            A3[nc + k, d0 + k] = inv_dt2
            b3[nc + k] = (2.0 * d1[k] - d2[k]) * inv_dt2 - nJdv
            b3[2 * nc + 2 * k] = -hJdv
            b3[2 * nc + 2 * k + 1] = -lJdv
    elif nc:
        for r in range(3 * nc):
            for j in range(nv):
                A3[r, j] = Jc[r, j]
            b3[r] = -Jdv[stance[r // 3], r % 3]
    # 4: base linear (51), base angular (52), swing feet (53)
    vB0, vB1, vB2 = v[0], v[1], v[2]
    w0, w1, w2 = v[3], v[4], v[5]
    cr = (w1 * vB2 - w2 * vB1, w2 * vB0 - w0 * vB2, w0 * vB1 - w1 * vB0)
    for i in range(3):
        Rv, Rw, Rc = 0.0, 0.0, 0.0
        for c in range(3):
            A4[i, c] = R[i, c]
            A4[3 + i, 3 + c] = R[i, c]
            Rv += R[i, c] * v[c]
            Rw += R[i, c] * v[3 + c]
        Rc = R[i, 0] * cr[0] + R[i, 1] * cr[1] + R[i, 2] * cr[2]
        b4[i] = (
            base_acc[i] + kd_lin[i] * (base_vel[i] - Rv) + kp_lin[i] * (base_pos[i] - q3[i]) - Rc
        )
        b4[3 + i] = ang_acc[i] + kd_ang[i] * (ang_vel[i] - Rw) + kp_ang[i] * log_err[i]
    for s in range(swing.size):
        ft = swing[s]
        for c in range(3):
            row = 6 + 3 * s + c
            Jv = 0.0
            for j in range(nv):
                A4[row, j] = J[ft, c, j]
                Jv += J[ft, c, j] * v[j]
            b4[row] = (
                foot_acc[ft, c]
                + kd_sw[c] * (foot_vel[ft, c] - Jv)
                + kp_sw[c] * (foot_pos[ft, c] - p[ft, c])
                - Jdv[ft, c]
            )
    # 5: energy (58); the force block (59) is constant (written by the caller)
    for i in range(nj):
        for j in range(nv):
            A5[i, j] = we * M[6 + i, j]
        for r in range(3 * nc):
            A5[i, f0 + r] = -we * Jc[r, 6 + i]
        b5[i] = -we * h[6 + i]
