"""The friction cone: feet the terrain would pull get no force, the rest at most mu f_n.

Shared by the explicit force law (``terrain_force``) and the implicit solve's fallback
(``implicit_solve``). ``maximum`` and ``minimum`` are numpy's element-wise rules for two
floats (ties and NaN included), so the compiled code picks what numpy picks.
"""

from __future__ import annotations

import numpy as np

from sbip_sim.kernels.blas import mm
from sbip_sim.kernels.native import njit


@njit(cache=True, inline="always")
def maximum(a, b):
    """np.maximum of two floats (the first on ties, NaN propagates)."""
    return a if (a >= b or np.isnan(a)) else b


@njit(cache=True, inline="always")
def minimum(a, b):
    """np.minimum of two floats (the first on ties, NaN propagates)."""
    return a if (a <= b or np.isnan(a)) else b


@njit(cache=True)
def project(forces, active, slipping, n_feet, normal, tangent, mu, ws):
    """Terrain._project: f_n >= 0, |f_t| <= mu f_n; feet at the cap slip."""
    fn, tang = ws.fn, ws.tang
    mm(forces, 0, 3, 1, normal, 0, 1, 1, fn, 0, n_feet, 3, 1)
    for i in range(n_feet):
        fn[i] = maximum(fn[i], 0.0)
    mm(forces, 0, 3, 1, tangent, 0, 3, 1, tang, 0, n_feet, 3, 3)
    for i in range(n_feet):
        # np.linalg.norm(axis=1): sqrt of the row sum of squares, summed in order
        t0, t1, t2 = tang[3 * i], tang[3 * i + 1], tang[3 * i + 2]
        tnorm = np.sqrt((t0 * t0 + t1 * t1) + t2 * t2)
        cap = mu * fn[i]
        over = tnorm > cap * (1.0 + 1e-9)
        scale = cap / maximum(tnorm, 1e-300) if over else 1.0
        for k in range(3):
            forces[3 * i + k] = fn[i] * normal[k] + tang[3 * i + k] * scale
        if not active[i]:
            for k in range(3):
                forces[3 * i + k] = 0.0
        if over and active[i]:
            slipping[i] = True
