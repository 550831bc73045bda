"""Compiled physics step: drives, foot kinematics, the terrain solve and MuJoCo, in one call.

The reference is the numpy code (``Emulator.physics_step`` -> ``TerrainContact.apply`` ->
``Terrain.step``); this package runs the same arithmetic without the interpreter in
between. It must give the reference's results bit for bit (lockstep runs are
byte-identical), so it does not re-derive anything: every small matrix product calls the
BLAS routine, with the arguments, that numpy's ``matmul`` dispatches to for those shapes
and strides (``blas.mm``), the linear solves call the LAPACK ``dgesv`` that
``numpy.linalg.solve`` calls, on the same column-major copy, and MuJoCo's ``mj_step1``,
``mj_step2``, ``mj_jacSite`` and ``mj_solveM`` are called directly from the library the
Python bindings wrap (``native``). Element-wise arithmetic keeps numpy's operation order
(numba does not contract to FMA without ``fastmath``). ``tests/test_kernels.py`` checks
equality.

Modules, callee first: ``native`` (the libraries, ``load_error``), ``bundles`` (the
array bundles), ``blas``, ``friction_cone``, ``implicit_solve``, ``terrain_force``
(``Terrain.step``), ``contact`` (``TerrainContact.apply``), ``drive``, ``step``
(``physics_steps``), ``table`` (``run_table``, the one call per batch of steps) and
``period_checks`` (once per control period).

The functions are cached on disk (``cache=True``). numba checks a cached function
against a hash of its own file only, not of the files its callees live in (machine code
of a caller holds its callees'); so importing the package drops the package's cached
kernels whenever any of its modules changed since they were cached
(``drop_stale_cache``), and an edit of any module recompiles them all.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

STAMP_NAME = "sbip_sim_kernels.sources"  # in the cache directory: the sources' digest


def sources_digest(folder: Path) -> str:
    """SHA-256 over the names and contents of the modules in ``folder``."""
    digest = hashlib.sha256()
    for path in sorted(folder.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def drop_stale_cache(folder: Path, cache_dir: Path) -> bool:
    """Delete numba's cache files in ``cache_dir`` unless they were made from the
    modules of ``folder`` as they are now; True if the cache was stale.

    The digest of the sources is kept in ``cache_dir``; a cache that cannot be written
    (a read-only install, never edited) is left as it is.
    """
    digest = sources_digest(folder)
    stamp = cache_dir / STAMP_NAME
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    try:
        for path in [*cache_dir.glob("*.nbi"), *cache_dir.glob("*.nbc")]:
            path.unlink()
        stamp.write_text(digest)
    except OSError:
        pass
    return True


def _numba_cache_dir() -> Path | None:
    """Where numba caches this package's functions (numba's own choice), or None."""
    try:
        from numba.core.caching import FunctionCache

        return Path(FunctionCache(sources_digest).cache_path)
    except Exception:  # no numba (the reference runs) or another caching layout
        return None


_CACHE_DIR = _numba_cache_dir()
if _CACHE_DIR is not None:
    drop_stale_cache(Path(__file__).parent, _CACHE_DIR)


def warm_up() -> float:
    """Load (or compile) every kernel on a one-foot block; return the time taken [s].

    Called by ``sbip warmup`` after installing, so the first compile never lands in a
    service's start-up (``Emulator()`` then loads the cached machine code).
    """
    from sbip_sim.kernels.native import load_error

    if load_error() is not None:
        return 0.0
    t0 = time.perf_counter()
    from sbip_sim.fastpath import warm_up_block

    warm_up_block()
    return time.perf_counter() - t0
