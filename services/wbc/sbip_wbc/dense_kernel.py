"""Small dense linear algebra as plain loops, for the compiled HQP (numba).

Products, Gram matrices, Cholesky factor and solve, Householder QR with column pivoting,
the minimum-norm least-squares solution from that QR, and a Gram-Schmidt QR of a few
columns. The sizes are small (tens of rows and columns): loops are deterministic (no BLAS
threads, one summation order) and cost no call overhead.

numba's disk cache sees changes to the file of the function it compiles only, and the
kernels that call these (``active_set_kernel``, ``hqp_strategy_kernel``, ``hqp_kernel``)
hold them: the package drops every cached kernel when any kernel module changed
(``sbip_wbc/__init__``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# The decorator of the compiled HQP's small steps: compiled into their caller by numba
# (``inline="always"``). A numba call passes every array with its reference count, and
# LLVM cannot tell apart arrays that come in as arguments: as calls, the steps made the
# solve 4-10 % slower than the one function they were cut from (measured).
inlined = njit(cache=True, inline="always")


@njit(cache=True)
def matmul(A, B):
    """A B."""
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
def matvec(A, x):
    """A x."""
    m, k = A.shape
    out = np.zeros(m)
    for i in range(m):
        s = 0.0
        for p in range(k):
            s += A[i, p] * x[p]
        out[i] = s
    return out


@njit(cache=True)
def tmatvec(A, x):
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
def gram(A):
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
def norm(x):
    """Euclidean norm."""
    s = 0.0
    for v in x:
        s += v * v
    return np.sqrt(s)


@njit(cache=True)
def cholesky(H):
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
def chol_solve(L, b):
    """x with L L' x = b (L lower triangular)."""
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
def qr_pivot(M):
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
def qr_rank(R, rank_tol):
    """Numerical rank from the pivoted QR's diagonal: the leading |R[j, j]| above
    ``rank_tol`` times the first."""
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
def min_norm_ls(Q, R, perm, rank, res):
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
        Qt, Rt, pt = qr_pivot(T)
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
def orthonormalise(Nrm, q, Qa, Ra):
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
        nv = norm(v)
        Ra[j, j] = nv
        for i in range(n):
            Qa[i, j] = v[i] / nv if nv > 0.0 else 0.0
