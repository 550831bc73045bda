"""Compiled kernels of the plan sampling (numba, cached on disk).

Only element-wise float arithmetic in the same order as the Python reference
(:func:`sbip_planner.trajectory.evaluate_swing`); numba compiles without fast-math, so
LLVM neither fuses multiply-adds nor reorders, and the values are bit-identical (tested).
Matrix products stay in numpy, whose BLAS kernels round differently from plain loops.

:func:`warm_up` compiles or loads the kernels; the planner calls it at construction so
that the first control tick does not pay it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sbip_planner.trajectory import (
    SWING_FX,
    SWING_FY,
    SWING_HX,
    SWING_HY,
    SWING_SIZE,
    SWING_T_END,
    SWING_T_H_END,
    SWING_T_NOW,
    SWING_T_V1,
    SWING_V0,
    SWING_V1,
)


@njit(cache=True)
def _evaluate(r, t, pos, vel, acc):  # pragma: no cover - compiled
    t_now = r[SWING_T_NOW]
    t = min(max(t, t_now), r[SWING_T_END])
    if t >= r[SWING_T_H_END]:
        pos[0] = r[SWING_FX]
        pos[1] = r[SWING_FY]
        vel[0] = 0.0
        vel[1] = 0.0
        acc[0] = 0.0
        acc[1] = 0.0
    else:
        s = t - t_now
        for i in range(2):
            o = SWING_HX if i == 0 else SWING_HY
            c0, c1, c2, c3 = r[o], r[o + 1], r[o + 2], r[o + 3]
            pos[i] = c0 + s * (c1 + s * (c2 + s * c3))
            vel[i] = c1 + s * (2.0 * c2 + 3.0 * s * c3)
            acc[i] = 2.0 * c2 + 6.0 * s * c3
    if t >= r[SWING_T_V1]:
        o = SWING_V1
        s = t - r[SWING_T_V1]
    else:
        o = SWING_V0
        s = t - t_now
    c0, c1, c2, c3 = r[o], r[o + 1], r[o + 2], r[o + 3]
    pos[2] = c0 + s * (c1 + s * (c2 + s * c3))
    vel[2] = c1 + s * (2.0 * c2 + 3.0 * s * c3)
    acc[2] = 2.0 * c2 + 6.0 * s * c3


@njit(cache=True)
def sample_feet(
    ts, later, contact, stance_now, stance_later, swing_now, swing_later, fp, fv, fa
):  # pragma: no cover - compiled
    """Feet of every plan sample.

    Sample ``k`` lies in the current footstep (``later[k]`` false) or a later one. A foot
    in contact stands on ``stance_now[f]`` / ``stance_later[f]`` at rest; a swinging foot
    follows the packed swing ``swing_now[f]`` / ``swing_later[f]`` (``SWING_*`` layout).
    """
    n, nf = contact.shape
    for k in range(n):
        for f in range(nf):
            if contact[k, f]:
                src = stance_later if later[k] else stance_now
                for i in range(3):
                    fp[k, f, i] = src[f, i]
                    fv[k, f, i] = 0.0
                    fa[k, f, i] = 0.0
            else:
                r = swing_later[f] if later[k] else swing_now[f]
                _evaluate(r, ts[k], fp[k, f], fv[k, f], fa[k, f])


@njit(cache=True)
def evaluate_swing_compiled(r, t, pos, vel, acc):  # pragma: no cover - compiled
    """:func:`sbip_planner.trajectory.evaluate_swing`, compiled."""
    _evaluate(r, t, pos, vel, acc)


def warm_up(n_samples: int = 2, n_feet: int = 4) -> None:
    """Compile (first run) or load (cached) the kernels with the planner's argument types."""
    ts = np.zeros(n_samples)
    later = np.zeros(n_samples, dtype=np.bool_)
    contact = np.zeros((n_samples, n_feet), dtype=np.bool_)
    stance = np.zeros((n_feet, 3))
    swing = np.zeros((n_feet, SWING_SIZE))
    swing[:, SWING_T_V1] = np.inf
    out = np.zeros((n_samples, n_feet, 3))
    sample_feet(ts, later, contact, stance, stance, swing, swing, out, out.copy(), out.copy())
    v = np.zeros(3)
    evaluate_swing_compiled(swing[0], 0.0, v, v.copy(), v.copy())
