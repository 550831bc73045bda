"""Compiled per-tick glue of ``WholeBodyController.step`` (numba, compiled backend only):
what comes before the level assembly and after the solve, in one call each instead of
about forty small numpy calls.

- :func:`prepare`: the finiteness check of the inputs, the desired-penetration history
  reset at touchdown and in swing, the terrain frames at every foot and the orientation
  error rotation ``R_des R'`` (whose log Pinocchio takes);
- :func:`finish`: the torques (39), their saturation test and clip, the contact forces
  and penetrations per foot, and the history shift (56)-(57).

Both are compiled by ``WholeBodyController.warm_up`` (a standing and a trotting step with
the real argument types: Pinocchio's matrices' memory layouts included).

The arithmetic is the numpy path's as loops (sums in another order, a division replaced
by a product with the inverse as in the single-plane terrain frames): rounding level.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _finite(a: np.ndarray) -> bool:
    for x in a.flat:
        if not math.isfinite(x):
            return False
    return True


@njit(cache=True)
def prepare(
    q: np.ndarray,
    v: np.ndarray,
    kp4: np.ndarray,
    kd4: np.ndarray,
    normals: np.ndarray,
    contact: np.ndarray,
    prev_contact: np.ndarray,
    d1: np.ndarray,
    d2: np.ndarray,
    s1: np.ndarray,
    s2: np.ndarray,
    R: np.ndarray,
    quat_des: np.ndarray,
    N: np.ndarray,
    Hd: np.ndarray,
    Ld: np.ndarray,
    E: np.ndarray,
) -> bool:
    """Check the inputs (False: a non-finite one, nothing else done); reset the history
    of the swing feet and of those touching down to the seeds ``s1``, ``s2``; write the unit normal ``N``, heading
    ``Hd`` (the base x axis projected on the plane; any tangent where it is along the
    normal) and lateral ``Ld = N x Hd`` of each foot's plane (``normals`` [4, 3]); write
    ``E = R_des R'`` with ``R_des`` the rotation of the quaternion ``quat_des`` (x y z w,
    normalised here)."""
    if not (_finite(q) and _finite(v) and _finite(kp4) and _finite(kd4) and _finite(normals)):
        return False
    for f in range(4):
        if (not contact[f]) or (not prev_contact[f]):
            d1[f] = s1[f]
            d2[f] = s2[f]
        prev_contact[f] = contact[f]
    ax, ay, az = R[0, 0], R[1, 0], R[2, 0]
    for f in range(4):
        nx, ny, nz = normals[f, 0], normals[f, 1], normals[f, 2]
        inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
        nx, ny, nz = nx * inv, ny * inv, nz * inv
        d = ax * nx + ay * ny + az * nz
        hx, hy, hz = ax - d * nx, ay - d * ny, az - d * nz
        hn = math.sqrt(hx * hx + hy * hy + hz * hz)
        if hn < 1e-6:
            hx, hy, hz = 1.0 - nx * nx, -nx * ny, -nx * nz
            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
        hx, hy, hz = hx / hn, hy / hn, hz / hn
        N[f, 0], N[f, 1], N[f, 2] = nx, ny, nz
        Hd[f, 0], Hd[f, 1], Hd[f, 2] = hx, hy, hz
        Ld[f, 0] = ny * hz - nz * hy
        Ld[f, 1] = nz * hx - nx * hz
        Ld[f, 2] = nx * hy - ny * hx
    x, y, z, w = quat_des[0], quat_des[1], quat_des[2], quat_des[3]
    s = 1.0 / math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x * s, y * s, z * s, w * s
    Rd = np.empty((3, 3))
    Rd[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    Rd[0, 1] = 2.0 * (x * y - z * w)
    Rd[0, 2] = 2.0 * (x * z + y * w)
    Rd[1, 0] = 2.0 * (x * y + z * w)
    Rd[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    Rd[1, 2] = 2.0 * (y * z - x * w)
    Rd[2, 0] = 2.0 * (x * z - y * w)
    Rd[2, 1] = 2.0 * (y * z + x * w)
    Rd[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    for i in range(3):
        for j in range(3):
            E[i, j] = Rd[i, 0] * R[j, 0] + Rd[i, 1] * R[j, 1] + Rd[i, 2] * R[j, 2]
    return True


@njit(cache=True)
def finish(
    M: np.ndarray,
    h: np.ndarray,
    Jc: np.ndarray,
    x: np.ndarray,
    stance: np.ndarray,
    soft: bool,
    tau_max: np.ndarray,
    sat_tol: np.ndarray,
    d1: np.ndarray,
    d2: np.ndarray,
    tau: np.ndarray,
    v_dot: np.ndarray,
    f_c: np.ndarray,
    delta: np.ndarray,
) -> bool:
    """From the solution ``x``: ``tau = M_j v_dot + h_j - J_cj' f`` (39) clipped to
    ``tau_max``, ``v_dot``, ``f_c`` [4, 3] and ``delta`` [4] (zero for swing feet); shift
    the history (soft contact). Returns whether tau was saturated (|tau| > sat_tol)."""
    nv = M.shape[0]
    nj = nv - 6
    nc = stance.size
    f0 = nv
    d0 = nv + 3 * nc
    saturated = False
    for j in range(nv):
        v_dot[j] = x[j]
    for i in range(nj):
        s = h[6 + i]
        for j in range(nv):
            s += M[6 + i, j] * x[j]
        for r in range(3 * nc):
            s -= Jc[r, 6 + i] * x[f0 + r]
        if abs(s) > sat_tol[i]:
            saturated = True
        tau[i] = min(max(s, -tau_max[i]), tau_max[i])
    for f in range(4):
        delta[f] = 0.0
        for c in range(3):
            f_c[f, c] = 0.0
    for k in range(nc):
        for c in range(3):
            f_c[stance[k], c] = x[f0 + 3 * k + c]
    if soft and nc:
        for k in range(nc):
            delta[stance[k]] = x[d0 + k]
        for f in range(4):
            d2[f] = d1[f]
            d1[f] = delta[f]
    return saturated
