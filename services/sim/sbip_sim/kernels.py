"""Compiled physics step: drives, foot kinematics, the terrain solve and MuJoCo, in one call.

The reference is the numpy code (``Emulator.physics_step`` -> ``TerrainContact.apply`` ->
``Terrain.step``); this module runs the same arithmetic without the interpreter in
between. It must give the reference's results bit for bit (lockstep runs are
byte-identical), so it does not re-derive anything: every small matrix product calls the
BLAS routine, with the arguments, that numpy's ``matmul`` dispatches to for those shapes
and strides (``_mm``), the linear solves call the LAPACK ``dgesv`` that
``numpy.linalg.solve`` calls, on the same column-major copy, and MuJoCo's ``mj_step1``,
``mj_step2``, ``mj_jacSite`` and ``mj_solveM`` are called directly from the library the
Python bindings wrap. Element-wise arithmetic keeps numpy's operation order (numba does
not contract to FMA without ``fastmath``). ``tests/test_kernels.py`` checks equality.

Libraries are bound by symbol name (``llvmlite.load_library_permanently``), so the
functions are cached on disk (``cache=True``). ``load_error()`` says why the compiled
path is unavailable (another BLAS under numpy, a MuJoCo without the symbols); the
emulator then falls back to the reference.
"""

from __future__ import annotations

import ctypes
import glob
import os
import time
from typing import NamedTuple

import mujoco
import numpy as np

_LOAD_ERROR: str | None = None
_BLAS_PREFIX, _BLAS_SUFFIX = "scipy_", "64_"


def _find_libraries() -> tuple[str, str]:
    """Paths of numpy's OpenBLAS (ILP64, scipy-openblas build) and of libmujoco."""
    libs = os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs")
    blas = sorted(glob.glob(os.path.join(libs, "libscipy_openblas64_*.so")))
    mj = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*")))
    if not blas:
        raise OSError("numpy is not linked to the scipy-openblas64 build")
    if not mj:
        raise OSError("libmujoco not found next to the mujoco package")
    cfg = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
    if cfg.get("name") != "scipy-openblas":
        raise OSError(f"numpy's BLAS is {cfg.get('name')}, not scipy-openblas")
    return blas[0], mj[0]


try:
    import llvmlite.binding as _llvm
    from numba import carray, njit, types
    from numba.core import cgutils
    from numba.extending import intrinsic

    _BLAS_PATH, _MJ_PATH = _find_libraries()
    for _path, _names in (
        (
            _BLAS_PATH,
            [
                f"{_BLAS_PREFIX}{n}{_BLAS_SUFFIX}"
                for n in ("cblas_dgemv", "cblas_dgemm", "cblas_ddot", "dgesv_")
            ],
        ),
        (_MJ_PATH, ["mj_step1", "mj_step2", "mj_jacSite", "mj_solveM"]),
    ):
        _lib = ctypes.CDLL(_path)
        for _name in _names:
            getattr(_lib, _name)  # AttributeError if absent
        _llvm.load_library_permanently(_path)
except Exception as exc:  # any reason: the reference path runs instead
    _LOAD_ERROR = f"{type(exc).__name__}: {exc}"


def load_error() -> str | None:
    """Why the compiled path cannot run here (None: it can)."""
    return _LOAD_ERROR


if _LOAD_ERROR is None:
    _P = types.uintp  # pointers are passed as integers (same registers in the C ABI)
    _I = types.int64
    _I32 = types.int32
    _D = types.float64
    _dgemv = types.ExternalFunction(
        f"{_BLAS_PREFIX}cblas_dgemv{_BLAS_SUFFIX}",
        types.void(_I32, _I32, _I, _I, _D, _P, _I, _P, _I, _D, _P, _I),
    )
    _dgemm = types.ExternalFunction(
        f"{_BLAS_PREFIX}cblas_dgemm{_BLAS_SUFFIX}",
        types.void(_I32, _I32, _I32, _I, _I, _I, _D, _P, _I, _P, _I, _D, _P, _I),
    )
    _ddot = types.ExternalFunction(
        f"{_BLAS_PREFIX}cblas_ddot{_BLAS_SUFFIX}", _D(_I, _P, _I, _P, _I)
    )
    _dgesv = types.ExternalFunction(
        f"{_BLAS_PREFIX}dgesv_{_BLAS_SUFFIX}", types.void(_P, _P, _P, _P, _P, _P, _P, _P)
    )
    _mj_step1 = types.ExternalFunction("mj_step1", types.void(_P, _P))
    _mj_step2 = types.ExternalFunction("mj_step2", types.void(_P, _P))
    _mj_jac_site = types.ExternalFunction("mj_jacSite", types.void(_P, _P, _P, _P, _I32))
    _mj_solve_m = types.ExternalFunction("mj_solveM", types.void(_P, _P, _P, _P, _I32))

    @intrinsic
    def _voidptr(typingctx, addr):
        """The integer ``addr`` as a void pointer (for ``carray``)."""
        if not isinstance(addr, types.Integer):
            return None

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], cgutils.voidptr_t)

        return types.voidptr(addr), codegen
else:  # pragma: no cover - only without the libraries

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        return lambda f: f


# ---------------------------------------------------------------- array bundles


class TerrainConst(NamedTuple):
    """Terrain constants (kernels read them by name)."""

    normal: np.ndarray
    origin: np.ndarray
    radius: float
    mu: float
    dt: float
    implicit: bool
    tangent: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    bmat: np.ndarray
    friction_stiffness: float


class TerrainState(NamedTuple):
    """Views of ``Terrain``'s state arrays (flat)."""

    anchor: np.ndarray
    anchored: np.ndarray
    forces: np.ndarray
    slipping: np.ndarray


class ContactArrays(NamedTuple):
    """Views of ``TerrainContact``'s kinematics and output arrays (flat)."""

    jacobian: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    qfrc_terrain: np.ndarray


class MjArrays(NamedTuple):
    """Views of the mjData arrays the kernels read or write."""

    qpos: np.ndarray
    qvel: np.ndarray
    qfrc_applied: np.ndarray
    qfrc_passive: np.ndarray
    qfrc_bias: np.ndarray
    site_xpos: np.ndarray


class Indices(NamedTuple):
    """Joint and foot indices of the plant."""

    qpos_index: np.ndarray
    dof_index: np.ndarray
    sites: np.ndarray


class Drive(NamedTuple):
    """The loaded drive command and the drive workspaces."""

    q_des: np.ndarray
    v_des: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray
    tau: np.ndarray
    qfrc: np.ndarray
    tau_applied: np.ndarray
    limit: np.ndarray  # [torque limit, max speed]


class Work(NamedTuple):
    """Scratch arrays of the terrain solve (sizes for n feet, nv dofs)."""

    t1: np.ndarray
    t2: np.ndarray
    neg: np.ndarray
    tang: np.ndarray
    e: np.ndarray
    x: np.ndarray
    fn: np.ndarray
    dist: np.ndarray
    active: np.ndarray
    stick: np.ndarray
    slip: np.ndarray
    either: np.ndarray
    slip_dir: np.ndarray
    rows: np.ndarray
    S: np.ndarray
    rhs: np.ndarray
    sub: np.ndarray
    colmajor: np.ndarray
    ipiv: np.ndarray
    ints: np.ndarray
    cols: np.ndarray
    tests: np.ndarray
    wts: np.ndarray
    qsmooth: np.ndarray
    acc: np.ndarray
    free: np.ndarray
    minv_jt: np.ndarray
    delassus: np.ndarray


# CBLAS enums (C int)
ROW_MAJOR, COL_MAJOR = np.int32(101), np.int32(102)
NO_TRANS, TRANS = np.int32(111), np.int32(112)
STATUS_OK, STATUS_DIVERGED, STATUS_SINGULAR = 0, 1, 2
# A state coordinate this large has diverged: MuJoCo's mjMAXVAL, past which it warns
# "Nan, Inf or huge value" and (autoreset off) goes on integrating garbage.
MAX_STATE = 1e10
# flags[] written by physics_steps
F_STEPS, F_STATUS, F_CLAMPED, F_NCON = 0, 1, 2, 3


# ---------------------------------------------------------------- numpy's matmul dispatch


@njit(cache=True, inline="always")
def _blasable(stride1: int, stride2: int, d2: int) -> bool:
    """numpy's is_blasable2d with element strides (unit inner stride, outer >= d2)."""
    return stride2 == 1 and stride1 >= d2


@njit(cache=True)
def _mm(a, a0, ars, acs, b, b0, brs, bcs, out, o0, m, n, p):  # noqa: PLR0913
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
            s += _ddot(n, ap, acs, bp, brs)
            out[o0] = s
        elif n == 1 and (p == 1 or m == 1):
            _noblas(a, a0, ars, acs, b, b0, brs, bcs, out, o0, m, n, p)
        elif m == 1 and (_blasable(brs, bcs, p) or _blasable(bcs, brs, n)):
            # vector @ matrix: gemv(ip2, is2_p, is2_n, ip1, ...), m <-> p swapped
            if _blasable(bcs, brs, n):
                _dgemv(COL_MAJOR, TRANS, n, p, 1.0, bp, bcs, ap, acs, 0.0, op, 1)
            else:
                _dgemv(ROW_MAJOR, TRANS, n, p, 1.0, bp, brs, ap, acs, 0.0, op, 1)
        elif p == 1 and (_blasable(ars, acs, n) or _blasable(acs, ars, m)):
            if _blasable(ars, acs, n):
                _dgemv(COL_MAJOR, TRANS, n, m, 1.0, ap, ars, bp, brs, 0.0, op, 1)
            else:
                _dgemv(ROW_MAJOR, TRANS, n, m, 1.0, ap, acs, bp, brs, 0.0, op, 1)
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
    _dgemm(ROW_MAJOR, ta, tb, m, p, n, 1.0, ap, lda, bp, ldb, 0.0, op, p)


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
def _solve(mat, vec, k, colmajor, ipiv, ints):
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
    _dgesv(ip, ip + 8, colmajor.ctypes.data, ip, ipiv.ctypes.data, vec.ctypes.data, ip, ip + 16)
    return ints[2] == 0


# ---------------------------------------------------------------- the terrain (terrain.py)


@njit(cache=True, inline="always")
def _maximum(a, b):
    """np.maximum of two floats (the first on ties, NaN propagates)."""
    return a if (a >= b or np.isnan(a)) else b


@njit(cache=True, inline="always")
def _minimum(a, b):
    """np.minimum of two floats (the first on ties, NaN propagates)."""
    return a if (a <= b or np.isnan(a)) else b


@njit(cache=True)
def _signed_distance(centers, n_feet, normal, origin, radius, tmp, out):
    """(centers - origin) @ normal - radius."""
    for i in range(n_feet):
        for k in range(3):
            tmp[3 * i + k] = centers[3 * i + k] - origin[k]
    _mm(tmp, 0, 3, 1, normal, 0, 1, 1, out, 0, n_feet, 3, 1)
    for i in range(n_feet):
        out[i] = out[i] - radius


@njit(cache=True)
def _project(forces, active, slipping, n_feet, normal, tangent, mu, ws):
    """Terrain._project: f_n >= 0, |f_t| <= mu f_n; feet at the cap slip."""
    fn, tang = ws.fn, ws.tang
    _mm(forces, 0, 3, 1, normal, 0, 1, 1, fn, 0, n_feet, 3, 1)
    for i in range(n_feet):
        fn[i] = _maximum(fn[i], 0.0)
    _mm(forces, 0, 3, 1, tangent, 0, 3, 1, tang, 0, n_feet, 3, 3)
    for i in range(n_feet):
        # np.linalg.norm(axis=1): sqrt of the row sum of squares, summed in order
        t0, t1, t2 = tang[3 * i], tang[3 * i + 1], tang[3 * i + 2]
        tnorm = np.sqrt((t0 * t0 + t1 * t1) + t2 * t2)
        cap = mu * fn[i]
        over = tnorm > cap * (1.0 + 1e-9)
        scale = cap / _maximum(tnorm, 1e-300) if over else 1.0
        for k in range(3):
            forces[3 * i + k] = fn[i] * normal[k] + tang[3 * i + k] * scale
        if not active[i]:
            for k in range(3):
                forces[3 * i + k] = 0.0
        if over and active[i]:
            slipping[i] = True


@njit(cache=True)
def _solve_implicit(e, free, delassus, active, forces, slipping, n_feet, tp, ws):  # noqa: PLR0912, PLR0915
    """Terrain._solve_implicit: the implicit-Euler contact forces with the active set."""
    normal, mu = tp.normal, tp.mu
    stiffness, bmat = tp.stiffness, tp.bmat
    m3 = 3 * n_feet
    S, rhs = ws.S, ws.rhs
    # S = I + dt B A (B block-diagonal): numpy's stacked B @ A.reshape(n, 3, 3n)
    for i in range(n_feet):
        _mm(bmat, 0, 3, 1, delassus, 3 * i * m3, m3, 1, S, 3 * i * m3, 3, 3, m3)
    for i in range(m3 * m3):
        S[i] = S[i] * tp.dt
    for i in range(m3):
        S[i * m3 + i] = S[i * m3 + i] + 1.0
    # rhs = -e @ K - free @ B
    neg, t1, t2 = ws.neg, ws.t1, ws.t2
    for i in range(m3):
        neg[i] = -e[i]
    _mm(neg, 0, 3, 1, stiffness, 0, 3, 1, t1, 0, n_feet, 3, 3)
    _mm(free, 0, 3, 1, bmat, 0, 3, 1, t2, 0, n_feet, 3, 3)
    for i in range(m3):
        rhs[i] = t1[i] - t2[i]
    stick, slip, slip_dir = ws.stick, ws.slip, ws.slip_dir
    for i in range(n_feet):
        stick[i] = active[i]
        slip[i] = False
        for k in range(3):
            slip_dir[3 * i + k] = 0.0
    fn, tang, rows = ws.fn, ws.tang, ws.rows
    sub, x = ws.sub, ws.x
    consistent = False
    for _ in range(2 * n_feet + 1):
        for i in range(m3):
            forces[i] = 0.0
        any_stick = False
        any_slip = False
        for i in range(n_feet):
            any_stick |= stick[i]
            any_slip |= slip[i]
        if not (any_stick or any_slip):
            consistent = True
            break
        if not any_slip:
            k = 0
            for i in range(n_feet):
                if stick[i]:
                    for c in range(3):
                        rows[k] = 3 * i + c
                        k += 1
            for r in range(k):
                for c in range(k):
                    sub[r * k + c] = S[rows[r] * m3 + rows[c]]
                x[r] = rhs[rows[r]]
            if not _solve(sub, x, k, ws.colmajor, ws.ipiv, ws.ints):
                return False
            for r in range(k):
                forces[rows[r]] = x[r]
        else:
            # Sticking feet: 3 unit columns; slipping feet: f = lam (n + mu d), tested
            # with the normal only. cols, tests are the rows of numpy's P.T, W.T.
            cols, tests = ws.cols, ws.tests
            k = 0
            for i in range(n_feet):
                if stick[i]:
                    for c in range(3):
                        for r in range(m3):
                            cols[k * m3 + r] = 0.0
                            tests[k * m3 + r] = 0.0
                        cols[k * m3 + 3 * i + c] = 1.0
                        tests[k * m3 + 3 * i + c] = 1.0
                        k += 1
                elif slip[i]:
                    for r in range(m3):
                        cols[k * m3 + r] = 0.0
                        tests[k * m3 + r] = 0.0
                    for c in range(3):
                        cols[k * m3 + 3 * i + c] = normal[c] + mu * slip_dir[3 * i + c]
                        tests[k * m3 + 3 * i + c] = normal[c]
                    k += 1
            # W.T @ S (W.T C-ordered k x 3n), then @ P (P = cols.T: F-ordered 3n x k)
            wts = ws.wts
            _mm(tests, 0, m3, 1, S, 0, m3, 1, wts, 0, k, m3, m3)
            _mm(wts, 0, m3, 1, cols, 0, 1, m3, sub, 0, k, m3, k)
            _mm(tests, 0, m3, 1, rhs, 0, 1, 1, x, 0, k, m3, 1)
            if not _solve(sub, x, k, ws.colmajor, ws.ipiv, ws.ints):
                return False
            _mm(cols, 0, 1, m3, x, 0, 1, 1, forces, 0, m3, k, 1)
        _mm(forces, 0, 3, 1, normal, 0, 1, 1, fn, 0, n_feet, 3, 1)
        # Feet the terrain would pull are released.
        pulling = False
        for i in range(n_feet):
            if (stick[i] or slip[i]) and fn[i] < 0.0:
                pulling = True
                stick[i] = False
                slip[i] = False
        if pulling:
            continue
        # Sticking feet outside the friction cone slip along their tangential force.
        over_any = False
        for i in range(n_feet):
            for c in range(3):
                tang[3 * i + c] = forces[3 * i + c] - fn[i] * normal[c]
            t0, t1_, t2_ = tang[3 * i], tang[3 * i + 1], tang[3 * i + 2]
            # np.einsum("ij,ij->i"): numpy's SIMD sum of three products, (0 + 2) + 1
            tnorm = np.sqrt((t0 * t0 + t2_ * t2_) + t1_ * t1_)
            if stick[i] and tnorm > mu * fn[i] * (1.0 + 1e-9):
                over_any = True
                for c in range(3):
                    slip_dir[3 * i + c] = tang[3 * i + c] / tnorm
                stick[i] = False
                slip[i] = True
        if not over_any:
            consistent = True
            break
    if not consistent:  # no consistent active set: project on the cone
        for i in range(n_feet):
            ws.either[i] = stick[i] or slip[i]
        _project(forces, ws.either, slipping, n_feet, normal, tp.tangent, mu, ws)
    for i in range(n_feet):
        slipping[i] |= slip[i]
    return True


@njit(cache=True)
def _update_anchors(centers, active, forces, slipping, anchor, anchored, n_feet, tp, ws):
    """Terrain._update_anchors: drag slipping anchors so the spring gives the cap."""
    fn = ws.fn
    _mm(forces, 0, 3, 1, tp.normal, 0, 1, 1, fn, 0, n_feet, 3, 1)
    sel = ws.rows
    k = 0
    for i in range(n_feet):
        loaded = active[i] and fn[i] > 0.0
        if slipping[i] and loaded:
            sel[k] = i
            k += 1
        ws.either[i] = loaded
    if k > 0:
        gathered, along, tang = ws.t1, ws.t2, ws.tang
        for r in range(k):
            for c in range(3):
                gathered[3 * r + c] = forces[3 * sel[r] + c]
        _mm(gathered, 0, 3, 1, tp.tangent, 0, 3, 1, tang, 0, k, 3, 3)
        for r in range(k):
            for c in range(3):
                gathered[3 * r + c] = centers[3 * sel[r] + c] - anchor[3 * sel[r] + c]
        _mm(gathered, 0, 3, 1, tp.tangent, 0, 3, 1, along, 0, k, 3, 3)
        for r in range(k):
            for c in range(3):
                offset = tang[3 * r + c] / tp.friction_stiffness
                anchor[3 * sel[r] + c] += along[3 * r + c] + offset
    for i in range(n_feet):
        anchored[i] = ws.either[i]


@njit(cache=True)
def terrain_step(centers, velocities, free, delassus, implicit, tp, st, ws):
    """Terrain.step on flat arrays (centers, velocities, free: 3n; delassus: 9n^2).

    ``implicit`` False (or the explicit scheme): the explicit spring-damper. Updates the
    state ``st`` (anchor, anchored, forces, slipping) in place; False if singular.
    """
    n_feet = st.anchored.shape[0]
    forces, slipping, active = st.forces, st.slipping, ws.active
    dist = ws.dist
    _signed_distance(centers, n_feet, tp.normal, tp.origin, tp.radius, ws.t1, dist)
    any_active = False
    for i in range(n_feet):
        active[i] = dist[i] < 0.0
        any_active |= active[i]
        slipping[i] = False
        for k in range(3):
            forces[3 * i + k] = 0.0
    if not any_active:
        for i in range(n_feet):
            st.anchored[i] = False
        return True
    # Terrain._elongation
    anchor, e = st.anchor, ws.e
    for i in range(n_feet):
        if active[i] and not st.anchored[i]:
            for k in range(3):
                anchor[3 * i + k] = centers[3 * i + k]
    diff = ws.t1
    for i in range(3 * n_feet):
        diff[i] = centers[i] - anchor[i]
    _mm(diff, 0, 3, 1, tp.tangent, 0, 3, 1, e, 0, n_feet, 3, 3)
    for i in range(n_feet):
        depth = _minimum(dist[i], 0.0)
        for k in range(3):
            e[3 * i + k] += depth * tp.normal[k]
    if implicit:
        if not _solve_implicit(e, free, delassus, active, forces, slipping, n_feet, tp, ws):
            return False
    else:
        # forces[active] = -e[active] @ K - velocities[active] @ D
        sel, ne, gv, t1 = ws.rows, ws.neg, ws.t2, ws.tang
        k = 0
        for i in range(n_feet):
            if active[i]:
                sel[k] = i
                k += 1
        for r in range(k):
            for c in range(3):
                ne[3 * r + c] = -e[3 * sel[r] + c]
                gv[3 * r + c] = velocities[3 * sel[r] + c]
        _mm(ne, 0, 3, 1, tp.stiffness, 0, 3, 1, t1, 0, k, 3, 3)
        _mm(gv, 0, 3, 1, tp.damping, 0, 3, 1, ws.x, 0, k, 3, 3)
        for r in range(k):
            for c in range(3):
                forces[3 * sel[r] + c] = t1[3 * r + c] - ws.x[3 * r + c]
        _project(forces, active, slipping, n_feet, tp.normal, tp.tangent, tp.mu, ws)
    _update_anchors(centers, active, forces, slipping, st.anchor, st.anchored, n_feet, tp, ws)
    return True


# ---------------------------------------------------------------- MuJoCo glue (contact.py)


@njit(cache=True)
def kinematics(mp, dp, sites, qvel, site_xpos, ct):
    """TerrainContact.update_kinematics: J (3n x nv), positions, velocities = J qvel."""
    n_feet = sites.shape[0]
    nv = qvel.shape[0]
    jac, jp = ct.jacobian, ct.jacobian.ctypes.data
    for i in range(n_feet):
        _mj_jac_site(mp, dp, jp + 8 * 3 * i * nv, 0, np.int32(sites[i]))  # no jacr
        for k in range(3):
            ct.positions[3 * i + k] = site_xpos[sites[i], k]
    _mm(jac, 0, nv, 1, qvel, 0, 1, 1, ct.velocities, 0, 3 * n_feet, nv, 1)


@njit(cache=True)
def contact_apply(mp, dp, mjd, sites, qfrc_other, tp, st, ct, ws):
    """TerrainContact.apply after mj_step1: terrain forces into ``qfrc_applied``."""
    qvel, qfrc_applied = mjd.qvel, mjd.qfrc_applied
    n_feet = sites.shape[0]
    nv = qvel.shape[0]
    m3 = 3 * n_feet
    kinematics(mp, dp, sites, qvel, mjd.site_xpos, ct)
    jac = ct.jacobian
    _signed_distance(ct.positions, n_feet, tp.normal, tp.origin, tp.radius, ws.t1, ws.dist)
    touching = False
    for i in range(n_feet):
        touching |= ws.dist[i] < 0.0
    implicit = touching and tp.implicit
    if implicit:
        qs, acc = ws.qsmooth, ws.acc
        for j in range(nv):
            qs[j] = (qfrc_other[j] + mjd.qfrc_passive[j]) - mjd.qfrc_bias[j]
        _mj_solve_m(mp, dp, acc.ctypes.data, qs.ctypes.data, np.int32(1))
        for j in range(nv):
            qs[j] = qvel[j] + tp.dt * acc[j]  # qvel + dt * acc_free
        _mm(jac, 0, nv, 1, qs, 0, 1, 1, ws.free, 0, m3, nv, 1)
        minv = ws.minv_jt
        _mj_solve_m(mp, dp, minv.ctypes.data, jac.ctypes.data, np.int32(m3))
        # J @ minv_jt.T (the second operand F-ordered)
        _mm(jac, 0, nv, 1, minv, 0, 1, nv, ws.delassus, 0, m3, nv, m3)
    ok = terrain_step(ct.positions, ct.velocities, ws.free, ws.delassus, implicit, tp, st, ws)
    _mm(st.forces, 0, 1, 1, jac, 0, nv, 1, ct.qfrc_terrain, 0, 1, m3, nv)
    for j in range(nv):
        qfrc_applied[j] = qfrc_other[j] + ct.qfrc_terrain[j]
    return ok


# ---------------------------------------------------------------- the emulator (emulator.py)


@njit(cache=True)
def physics_steps(mp, dp, steps, mjd, ncon, em, drive, tp, st, ct, ws, flags):  # noqa: PLR0913
    """``steps`` of Emulator.physics_step with the loaded drive command.

    flags: [steps done, status, tau clamped (torque limit or drive speed), base contact
    (ncon > 0 after a step)]. Stops early on a state that is non-finite or beyond
    MAX_STATE (status STATUS_DIVERGED) or a singular contact
    system (STATUS_SINGULAR).
    """
    qpos, qvel = mjd.qpos, mjd.qvel
    qi, di = em.qpos_index, em.dof_index
    nj = qi.shape[0]
    tau, qfrc = drive.tau, drive.qfrc
    limit, max_speed = drive.limit[0], drive.limit[1]
    flags[F_STATUS] = STATUS_OK
    for s in range(steps):
        clamp = False
        for j in range(nj):
            # ((q_des - q) kp + kd (v_des - v)) + tau_ff, numpy's order
            t = (drive.q_des[j] - qpos[qi[j]]) * drive.kp[j]
            t = t + drive.kd[j] * (drive.v_des[j] - qvel[di[j]])
            t = t + drive.tau_ff[j]
            tau[j] = t
            clamp |= abs(t) > limit
        if clamp:
            for j in range(nj):
                t = tau[j] if tau[j] > -limit else -limit  # np.clip: min(max(x, lo), hi)
                tau[j] = t if t < limit else limit
            flags[F_CLAMPED] = 1
        for j in range(nj):
            # Above max_speed no torque in the direction of motion (braking is kept).
            vj = qvel[di[j]]
            if (vj > max_speed and tau[j] > 0.0) or (vj < -max_speed and tau[j] < 0.0):
                tau[j] = 0.0
                flags[F_CLAMPED] = 1
        for j in range(nj):
            drive.tau_applied[j] = tau[j]
        for j in range(qfrc.shape[0]):
            qfrc[j] = 0.0
        for j in range(nj):
            qfrc[di[j]] = tau[j]
        if not contact_apply(mp, dp, mjd, em.sites, qfrc, tp, st, ct, ws):
            flags[F_STEPS] += s
            flags[F_STATUS] = STATUS_SINGULAR
            return
        _mj_step2(mp, dp)
        _mj_step1(mp, dp)
        finite = True  # (NaN fails the comparison)
        for j in range(qpos.shape[0]):
            finite &= abs(qpos[j]) < MAX_STATE
        for j in range(qvel.shape[0]):
            finite &= abs(qvel[j]) < MAX_STATE
        if not finite:
            flags[F_STEPS] += s + 1
            flags[F_STATUS] = STATUS_DIVERGED
            return
        if ncon[0]:
            flags[F_NCON] = 1
    flags[F_STEPS] += steps


# ---------------------------------------------------------------- once per control period


@njit(cache=True)
def body_contacts(geom_xpos, geom_xmat, geoms, points, radii, is_base, normal, world, dist):
    """Emulator._body_contacts: (base touches, a leg touches) the undeformed plane.

    world = geom_xpos + einsum("kij,kj->ki", R, p): numpy's SIMD einsum sums the three
    products as (0 + 2) + 1; then world @ normal through numpy's gemv.
    """
    count = geoms.shape[0]
    for k in range(count):
        g = geoms[k]
        for i in range(3):
            r0 = geom_xmat[g, 3 * i] * points[3 * k]
            r1 = geom_xmat[g, 3 * i + 1] * points[3 * k + 1]
            r2 = geom_xmat[g, 3 * i + 2] * points[3 * k + 2]
            world[3 * k + i] = geom_xpos[g, i] + ((r0 + r2) + r1)
    _mm(world, 0, 3, 1, normal, 0, 1, 1, dist, 0, count, 3, 1)
    base = False
    leg = False
    for k in range(count):
        if dist[k] - radii[k] <= 0.0:
            if is_base[k]:
                base = True
            else:
                leg = True
    return base, leg


@njit(cache=True)
def command_finite(fields):
    """validate_command's numeric checks on the rows tau, q_des, v_des, kp, kd (5 x nj):
    all finite, gains (rows 3, 4) >= 0."""
    for r in range(fields.shape[0]):
        for j in range(fields.shape[1]):
            x = fields[r, j]
            if not np.isfinite(x) or (r >= 3 and x < 0.0):
                return False
    return True


# ---------------------------------------------------------------- one call per batch of steps


@njit(cache=True, inline="always")
def _f64(table, i, size):
    return carray(_voidptr(table[i]), size, np.float64)


@njit(cache=True, inline="always")
def _i64(table, i, size):
    return carray(_voidptr(table[i]), size, np.int64)


@njit(cache=True, inline="always")
def _bool(table, i, size):
    return carray(_voidptr(table[i]), size, np.bool_)


@njit(cache=True)
def run_table(table, scalars, steps, flags):
    """``physics_steps`` on arrays given by address (``table``, see ``fastpath.table``).

    Unboxing the workspaces' ~70 arrays at every call costs ~30 us; their addresses in
    one int64 array cost one argument. ``fastpath.FastContact`` writes the table.
    """
    n, nv, nq, nj, nsite = table[0], table[1], table[2], table[3], table[4]
    mp, dp = np.uint64(table[5]), np.uint64(table[6])
    m3 = 3 * n
    mjd = MjArrays(
        _f64(table, 7, nq),
        _f64(table, 8, nv),
        _f64(table, 9, nv),
        _f64(table, 10, nv),
        _f64(table, 11, nv),
        carray(_voidptr(table[12]), (nsite, 3), np.float64),
    )
    ncon = carray(_voidptr(table[13]), 1, np.int32)
    idx = Indices(_i64(table, 14, nj), _i64(table, 15, nj), _i64(table, 16, n))
    drive = Drive(
        _f64(table, 17, nj),
        _f64(table, 18, nj),
        _f64(table, 19, nj),
        _f64(table, 20, nj),
        _f64(table, 21, nj),
        _f64(table, 22, nj),
        _f64(table, 23, nv),
        _f64(table, 24, nj),
        _f64(table, 25, 2),
    )
    tp = TerrainConst(
        _f64(table, 26, 3),
        _f64(table, 27, 3),
        scalars[0],
        scalars[1],
        scalars[2],
        scalars[3] != 0.0,
        _f64(table, 28, 9),
        _f64(table, 29, 9),
        _f64(table, 30, 9),
        _f64(table, 31, 9),
        scalars[4],
    )
    st = TerrainState(
        _f64(table, 32, m3), _bool(table, 33, n), _f64(table, 34, m3), _bool(table, 35, n)
    )
    ct = ContactArrays(
        _f64(table, 36, m3 * nv), _f64(table, 37, m3), _f64(table, 38, m3), _f64(table, 39, nv)
    )
    q = m3 * m3
    ws = Work(
        _f64(table, 40, m3),
        _f64(table, 41, m3),
        _f64(table, 42, m3),
        _f64(table, 43, m3),
        _f64(table, 44, m3),
        _f64(table, 45, m3),
        _f64(table, 46, n),
        _f64(table, 47, n),
        _bool(table, 48, n),
        _bool(table, 49, n),
        _bool(table, 50, n),
        _bool(table, 51, n),
        _f64(table, 52, m3),
        _i64(table, 53, m3),
        _f64(table, 54, q),
        _f64(table, 55, m3),
        _f64(table, 56, q),
        _f64(table, 57, q),
        _i64(table, 58, m3),
        _i64(table, 59, 4),
        _f64(table, 60, q),
        _f64(table, 61, q),
        _f64(table, 62, q),
        _f64(table, 63, nv),
        _f64(table, 64, nv),
        _f64(table, 65, m3),
        _f64(table, 66, m3 * nv),
        _f64(table, 67, q),
    )
    physics_steps(mp, dp, steps, mjd, ncon, idx, drive, tp, st, ct, ws, flags)


TABLE_SIZE = 68


# ---------------------------------------------------------------- Python side


def ncon_view(data: mujoco.MjData) -> np.ndarray:
    """A one-element int32 array aliasing ``data.ncon`` (the bindings expose no view).

    The field's offset in mjData is found by writing two sentinels through the bindings
    on a scratch copy of the struct layout and searching for them between ``solver_niter``
    and ``energy`` (ncon lies between the statistics arrays and the global properties).
    The search stays inside the struct: reading past it (a fixed 16 kB window before)
    could touch unmapped memory (a segfault in memcpy) or a freed scratch struct that
    still holds a sentinel (two hits: "cannot locate").
    """
    scratch = mujoco.MjData(data.model) if hasattr(data, "model") else None
    probe = scratch if scratch is not None else data
    start = probe.solver_niter.ctypes.data
    window = probe.energy.ctypes.data - start
    if not 0 < window <= 4096:
        raise RuntimeError("cannot locate mjData.ncon (unexpected mjData layout)")
    found = None
    for sentinel in (0x5B1D_0C0A, 0x1234_5678):
        saved = probe.ncon
        probe.ncon = sentinel
        raw = np.frombuffer(ctypes.string_at(start, window), dtype=np.int32)
        probe.ncon = saved
        hits = np.flatnonzero(raw == sentinel)
        if len(hits) != 1:
            raise RuntimeError("cannot locate mjData.ncon")
        offset = start - probe._address + 4 * int(hits[0])
        if found is not None and found != offset:
            raise RuntimeError("cannot locate mjData.ncon")
        found = offset
    view = np.ctypeslib.as_array((ctypes.c_int32 * 1).from_address(data._address + found))
    if int(view[0]) != data.ncon:
        raise RuntimeError("mjData.ncon view does not match")
    return view


def warm_up() -> float:
    """Load (or compile) every kernel on a one-foot block; return the time taken [s].

    Called at emulator construction, so the JIT or cache load never lands in a tick.
    """
    if _LOAD_ERROR is not None:
        return 0.0
    t0 = time.perf_counter()
    from sbip_sim.fastpath import warm_up_block

    warm_up_block()
    return time.perf_counter() - t0
