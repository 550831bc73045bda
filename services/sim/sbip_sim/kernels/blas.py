"""numpy's matmul dispatch and ``linalg.solve``, reproduced call for call.

Every small matrix product of the kernels goes through ``mm``, which calls the BLAS
routine, with the arguments, that numpy's ``matmul`` dispatches to for those shapes and
strides; ``solve`` calls the LAPACK ``dgesv`` that ``numpy.linalg.solve`` calls, on the
same column-major copy. The same routines give the same rounding, which a plain loop
does not (OpenBLAS's FMA and summation order).
"""

from __future__ import annotations

import numpy as np

from sbip_sim.kernels.native import ddot, dgemm, dgemv, dgesv, njit

# CBLAS enums (C int)
ROW_MAJOR, COL_MAJOR = np.int32(101), np.int32(102)
NO_TRANS, TRANS = np.int32(111), np.int32(112)


@njit(cache=True, inline="always")
def _blasable(stride1: int, stride2: int, d2: int) -> bool:
    """numpy's is_blasable2d with element strides (unit inner stride, outer >= d2)."""
    return stride2 == 1 and stride1 >= d2


@njit(cache=True)
def mm(a, a0, ars, acs, b, b0, brs, bcs, out, o0, m, n, p):  # noqa: PLR0913
    """out[o0:o0+m*p] (C order, m x p) = A (m x n) @ B (n x p) exactly as numpy's matmul.

    A is at element offset a0 of the flat array a with row stride ars and column stride
    acs (elements); likewise B. numpy picks dot / gemv / gemm / its own loop by shape and
    strides; the same choice gives the same rounding.
    """
    ap = a.ctypes.data + 8 * a0
    bp = b.ctypes.data + 8 * b0
    op = out.ctypes.data + 8 * o0
    if m == 1 or n == 1 or p == 1:
        if m == 1 and p == 1:  # DOUBLE_dot: 0. + cblas_ddot
            s = 0.0
            s += ddot(n, ap, acs, bp, brs)
            out[o0] = s
        elif n == 1 and (p == 1 or m == 1):
            _noblas(a, a0, ars, acs, b, b0, brs, bcs, out, o0, m, n, p)
        elif m == 1 and (_blasable(brs, bcs, p) or _blasable(bcs, brs, n)):
            # vector @ matrix: gemv(ip2, is2_p, is2_n, ip1, ...), m <-> p swapped
            if _blasable(bcs, brs, n):
                dgemv(COL_MAJOR, TRANS, n, p, 1.0, bp, bcs, ap, acs, 0.0, op, 1)
            else:
                dgemv(ROW_MAJOR, TRANS, n, p, 1.0, bp, brs, ap, acs, 0.0, op, 1)
        elif p == 1 and (_blasable(ars, acs, n) or _blasable(acs, ars, m)):
            if _blasable(ars, acs, n):
                dgemv(COL_MAJOR, TRANS, n, m, 1.0, ap, ars, bp, brs, 0.0, op, 1)
            else:
                dgemv(ROW_MAJOR, TRANS, n, m, 1.0, ap, acs, bp, brs, 0.0, op, 1)
        else:
            _noblas(a, a0, ars, acs, b, b0, brs, bcs, out, o0, m, n, p)
        return
    a_ok = _blasable(ars, acs, n) or _blasable(acs, ars, m)
    b_ok = _blasable(brs, bcs, p) or _blasable(bcs, brs, n)
    if not (a_ok and b_ok):
        _noblas(a, a0, ars, acs, b, b0, brs, bcs, out, o0, m, n, p)
        return
    if _blasable(ars, acs, n):
        ta, lda = NO_TRANS, ars
    else:
        ta, lda = TRANS, acs
    if _blasable(brs, bcs, p):
        tb, ldb = NO_TRANS, brs
    else:
        tb, ldb = TRANS, bcs
    dgemm(ROW_MAJOR, ta, tb, m, p, n, 1.0, ap, lda, bp, ldb, 0.0, op, p)


@njit(cache=True)
def _noblas(a, a0, ars, acs, b, b0, brs, bcs, out, o0, m, n, p):  # noqa: PLR0913
    """numpy's matmul_inner_noblas: out = 0, then += a * b in order."""
    for i in range(m):
        for j in range(p):
            s = 0.0
            for k in range(n):
                s += a[a0 + i * ars + k * acs] * b[b0 + k * brs + j * bcs]
            out[o0 + i * p + j] = s


@njit(cache=True)
def solve(mat, vec, k, colmajor, ipiv, ints):
    """x = numpy.linalg.solve(mat[:k, :k], vec[:k]) into vec; False if singular.

    ``mat`` is C-ordered k x k (flat, leading dimension k); numpy copies it to column
    major and calls dgesv with one right-hand side.
    """
    for j in range(k):
        for i in range(k):
            colmajor[j * k + i] = mat[i * k + j]
    ints[0] = k
    ints[1] = 1
    ints[2] = 0
    ip = ints.ctypes.data
    dgesv(ip, ip + 8, colmajor.ctypes.data, ip, ipiv.ctypes.data, vec.ctypes.data, ip, ip + 16)
    return ints[2] == 0
