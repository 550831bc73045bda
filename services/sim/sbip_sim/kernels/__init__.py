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
(``sbip.runtime.numba_cache``), and an edit of any module recompiles them all.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from sbip.runtime.numba_cache import guard_kernel_cache

STAMP_NAME = "sbip_sim_kernels.sources"  # in the cache directory: the sources' digest


def kernel_sources() -> list[Path]:
    """The package's modules: every one holds kernels or what they call."""
    return sorted(Path(__file__).parent.glob("*.py"))


_CACHE_DIR = guard_kernel_cache(kernel_sources, kernel_sources(), STAMP_NAME)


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
    from sbip_sim.kernels.period_checks import command_finite

    warm_up_block()
    # The command check's one signature (a C-ordered 5 x nj float64 buffer): otherwise its
    # machine code is loaded at the run's first command, inside a control period.
    command_finite(np.zeros((5, 12)))
    return time.perf_counter() - t0
