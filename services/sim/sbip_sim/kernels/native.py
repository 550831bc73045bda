"""The native routines the kernels call: numpy's OpenBLAS/LAPACK and libmujoco, by symbol.

The compiled functions call these routines by symbol name, so they hold no addresses and
can be cached on disk (``cache=True``); each name is registered with LLVM at import
(``llvmlite.binding.add_symbol``). Only those names: loading the whole library for LLVM
(``load_library_permanently``) makes every symbol of numpy's OpenBLAS global, and scipy's
own OpenBLAS (the LAPACK of numba's ``np.linalg``, the WBC's SVDs) then bound LAPACK's
helpers of the other integer width: its workspace queries returned garbage and the WBC
aborted ("Insufficient memory for buffer allocation required by LAPACK") in any process
that had imported the emulator's kernels first, a service forked from ``sbip up``'s
preloaded server among them.
``load_error()`` says why the compiled path is unavailable (another BLAS under numpy, a
MuJoCo without the symbols, no numba); the emulator then falls back to the reference.
Without the libraries the names below are placeholders and ``njit`` leaves functions
as plain Python (they are never called then).
"""

from __future__ import annotations

import ctypes
import glob
import os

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
        _lib = ctypes.CDLL(_path)  # RTLD_LOCAL: the library's other symbols stay private
        for _name in _names:  # AttributeError if absent
            _llvm.add_symbol(_name, ctypes.cast(getattr(_lib, _name), ctypes.c_void_p).value)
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
    dgemv = types.ExternalFunction(
        f"{_BLAS_PREFIX}cblas_dgemv{_BLAS_SUFFIX}",
        types.void(_I32, _I32, _I, _I, _D, _P, _I, _P, _I, _D, _P, _I),
    )
    dgemm = types.ExternalFunction(
        f"{_BLAS_PREFIX}cblas_dgemm{_BLAS_SUFFIX}",
        types.void(_I32, _I32, _I32, _I, _I, _I, _D, _P, _I, _P, _I, _D, _P, _I),
    )
    ddot = types.ExternalFunction(f"{_BLAS_PREFIX}cblas_ddot{_BLAS_SUFFIX}", _D(_I, _P, _I, _P, _I))
    dgesv = types.ExternalFunction(
        f"{_BLAS_PREFIX}dgesv_{_BLAS_SUFFIX}", types.void(_P, _P, _P, _P, _P, _P, _P, _P)
    )
    mj_step1 = types.ExternalFunction("mj_step1", types.void(_P, _P))
    mj_step2 = types.ExternalFunction("mj_step2", types.void(_P, _P))
    mj_jac_site = types.ExternalFunction("mj_jacSite", types.void(_P, _P, _P, _P, _I32))
    mj_solve_m = types.ExternalFunction("mj_solveM", types.void(_P, _P, _P, _P, _I32))

    @intrinsic
    def voidptr(typingctx, addr):
        """The integer ``addr`` as a void pointer (for ``carray``)."""
        if not isinstance(addr, types.Integer):
            return None

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], cgutils.voidptr_t)

        return types.voidptr(addr), codegen
else:  # pragma: no cover - only without the libraries

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        return lambda f: f

    carray = voidptr = None  # type: ignore[assignment]
    dgemv = dgemm = ddot = dgesv = None  # type: ignore[assignment]
    mj_step1 = mj_step2 = mj_jac_site = mj_solve_m = None  # type: ignore[assignment]
