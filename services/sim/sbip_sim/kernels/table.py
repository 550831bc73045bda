"""The step table: ``physics_steps`` on arrays given by address, one argument per call.

Unboxing the workspaces' ~70 arrays at every call costs ~30 us; their addresses in one
int64 array cost one argument. ``fastpath.FastContact`` writes the table: a head of
sizes and the model and data addresses, then the addresses of the bundles' arrays in
field order (the offsets below), then ``scalars`` holds the terrain's floats.
"""

from __future__ import annotations

import numpy as np

from sbip_sim.kernels.bundles import (
    ContactArrays,
    Drive,
    Indices,
    MjArrays,
    TerrainConst,
    TerrainState,
    Work,
)
from sbip_sim.kernels.native import carray, njit, voidptr
from sbip_sim.kernels.step import physics_steps

# head: n feet, nv, nq, joints, sites, model address, data address
HEAD = 7
MJD = HEAD  # MjArrays
NCON = MJD + len(MjArrays._fields)  # mjData.ncon (int32)
IDX = NCON + 1  # Indices
DRIVE = IDX + len(Indices._fields)  # Drive
TP = DRIVE + len(Drive._fields)  # TerrainConst's arrays: normal, origin, then 4 matrices
ST = TP + 6  # TerrainState
CT = ST + len(TerrainState._fields)  # ContactArrays
WS = CT + len(ContactArrays._fields)  # Work
TABLE_SIZE = WS + len(Work._fields)


@njit(cache=True, inline="always")
def _f64(table, i, size):
    return carray(voidptr(table[i]), size, np.float64)


@njit(cache=True, inline="always")
def _i64(table, i, size):
    return carray(voidptr(table[i]), size, np.int64)


@njit(cache=True, inline="always")
def _bool(table, i, size):
    return carray(voidptr(table[i]), size, np.bool_)


@njit(cache=True, inline="always")
def _mj_arrays(table, nq, nv, nsite):
    return MjArrays(
        _f64(table, MJD, nq),
        _f64(table, MJD + 1, nv),
        _f64(table, MJD + 2, nv),
        _f64(table, MJD + 3, nv),
        _f64(table, MJD + 4, nv),
        carray(voidptr(table[MJD + 5]), (nsite, 3), np.float64),
    )


@njit(cache=True, inline="always")
def _drive(table, nj, nv):
    t = DRIVE
    return Drive(
        _f64(table, t, nj),
        _f64(table, t + 1, nj),
        _f64(table, t + 2, nj),
        _f64(table, t + 3, nj),
        _f64(table, t + 4, nj),
        _f64(table, t + 5, nj),
        _f64(table, t + 6, nv),
        _f64(table, t + 7, nj),
        _f64(table, t + 8, 2),
    )


@njit(cache=True, inline="always")
def _terrain_const(table, scalars):
    return TerrainConst(
        _f64(table, TP, 3),
        _f64(table, TP + 1, 3),
        scalars[0],
        scalars[1],
        scalars[2],
        scalars[3] != 0.0,
        _f64(table, TP + 2, 9),
        _f64(table, TP + 3, 9),
        _f64(table, TP + 4, 9),
        _f64(table, TP + 5, 9),
        scalars[4],
    )


@njit(cache=True, inline="always")
def _work(table, n, nv):
    """Work's arrays (sizes as ``fastpath._work`` allocates them)."""
    m3, t = 3 * n, WS
    q = m3 * m3
    return Work(
        _f64(table, t, m3),
        _f64(table, t + 1, m3),
        _f64(table, t + 2, m3),
        _f64(table, t + 3, m3),
        _f64(table, t + 4, m3),
        _f64(table, t + 5, m3),
        _f64(table, t + 6, n),
        _f64(table, t + 7, n),
        _bool(table, t + 8, n),
        _bool(table, t + 9, n),
        _bool(table, t + 10, n),
        _bool(table, t + 11, n),
        _f64(table, t + 12, m3),
        _i64(table, t + 13, m3),
        _f64(table, t + 14, q),
        _f64(table, t + 15, m3),
        _f64(table, t + 16, q),
        _f64(table, t + 17, q),
        _i64(table, t + 18, m3),
        _i64(table, t + 19, 4),
        _f64(table, t + 20, q),
        _f64(table, t + 21, q),
        _f64(table, t + 22, q),
        _f64(table, t + 23, nv),
        _f64(table, t + 24, nv),
        _f64(table, t + 25, m3),
        _f64(table, t + 26, m3 * nv),
        _f64(table, t + 27, q),
    )


@njit(cache=True)
def run_table(table, scalars, steps, flags):
    """``physics_steps`` on the arrays of ``table`` (see the module docstring)."""
    n, nv, nq, nj, nsite = table[0], table[1], table[2], table[3], table[4]
    mp, dp = np.uint64(table[5]), np.uint64(table[6])
    m3 = 3 * n
    mjd = _mj_arrays(table, nq, nv, nsite)
    ncon = carray(voidptr(table[NCON]), 1, np.int32)
    idx = Indices(_i64(table, IDX, nj), _i64(table, IDX + 1, nj), _i64(table, IDX + 2, n))
    drive = _drive(table, nj, nv)
    tp = _terrain_const(table, scalars)
    st = TerrainState(
        _f64(table, ST, m3),
        _bool(table, ST + 1, n),
        _f64(table, ST + 2, m3),
        _bool(table, ST + 3, n),
    )
    ct = ContactArrays(
        _f64(table, CT, m3 * nv),
        _f64(table, CT + 1, m3),
        _f64(table, CT + 2, m3),
        _f64(table, CT + 3, nv),
    )
    ws = _work(table, n, nv)
    physics_steps(mp, dp, steps, mjd, ncon, idx, drive, tp, st, ct, ws, flags)
