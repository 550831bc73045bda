"""The implicit-Euler contact forces with their active set (``Terrain._solve_implicit``).

The forces solve ``S f = rhs`` with ``S = I + dt B A`` (B = K dt + D block-diagonal, A the
feet's Delassus matrix) and ``rhs = -K e - B w_free``, for the feet in the active set:
sticking feet have three unknowns, slipping feet one (``f = lam (n + mu d)``, tested
with the normal equation only). Feet the terrain would pull are released, sticking feet
outside the friction cone start to slip, and the set is solved again, at most
2 n + 1 times; without a consistent set the forces are projected on the cone.

Each step is a function of its own, inlined into ``solve_implicit`` (``inline="always"``:
the machine code is that of one function, as before the split).
"""

from __future__ import annotations

import numpy as np

from sbip_sim.kernels.blas import mm, solve
from sbip_sim.kernels.friction_cone import project
from sbip_sim.kernels.native import njit


@njit(cache=True, inline="always")
def _linear_system(e, free, delassus, n_feet, tp, ws):
    """ws.S = I + dt B A and ws.rhs = -e @ K - free @ B (flat, 3n x 3n and 3n)."""
    m3 = 3 * n_feet
    S, rhs, bmat = ws.S, ws.rhs, tp.bmat
    # numpy's stacked B @ A.reshape(n, 3, 3n): one 3 x 3n product per foot
    for i in range(n_feet):
        mm(bmat, 0, 3, 1, delassus, 3 * i * m3, m3, 1, S, 3 * i * m3, 3, 3, m3)
    for i in range(m3 * m3):
        S[i] = S[i] * tp.dt
    for i in range(m3):
        S[i * m3 + i] = S[i * m3 + i] + 1.0
    neg, t1, t2 = ws.neg, ws.t1, ws.t2
    for i in range(m3):
        neg[i] = -e[i]
    mm(neg, 0, 3, 1, tp.stiffness, 0, 3, 1, t1, 0, n_feet, 3, 3)
    mm(free, 0, 3, 1, bmat, 0, 3, 1, t2, 0, n_feet, 3, 3)
    for i in range(m3):
        rhs[i] = t1[i] - t2[i]


@njit(cache=True, inline="always")
def _solve_sticking(forces, n_feet, ws):
    """All engaged feet stick: solve S[rows, rows] x = rhs[rows]; False if singular."""
    m3 = 3 * n_feet
    S, stick, rows, sub, x = ws.S, ws.stick, ws.rows, ws.sub, ws.x
    k = 0
    for i in range(n_feet):
        if stick[i]:
            for c in range(3):
                rows[k] = 3 * i + c
                k += 1
    for r in range(k):
        for c in range(k):
            sub[r * k + c] = S[rows[r] * m3 + rows[c]]
        x[r] = ws.rhs[rows[r]]
    if not solve(sub, x, k, ws.colmajor, ws.ipiv, ws.ints):
        return False
    for r in range(k):
        forces[rows[r]] = x[r]
    return True


@njit(cache=True, inline="always")
def _solve_with_slip(forces, n_feet, normal, mu, ws):
    """Some feet slip: solve (W.T S P) x = W.T rhs, forces = P x; False if singular.

    Sticking feet: 3 unit columns; slipping feet: f = lam (n + mu d), tested with the
    normal only. ``cols``, ``tests`` are the rows of numpy's P.T, W.T.
    """
    m3 = 3 * n_feet
    stick, slip, slip_dir = ws.stick, ws.slip, ws.slip_dir
    cols, tests, sub, x = ws.cols, ws.tests, ws.sub, ws.x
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
    mm(tests, 0, m3, 1, ws.S, 0, m3, 1, wts, 0, k, m3, m3)
    mm(wts, 0, m3, 1, cols, 0, 1, m3, sub, 0, k, m3, k)
    mm(tests, 0, m3, 1, ws.rhs, 0, 1, 1, x, 0, k, m3, 1)
    if not solve(sub, x, k, ws.colmajor, ws.ipiv, ws.ints):
        return False
    mm(cols, 0, 1, m3, x, 0, 1, 1, forces, 0, m3, k, 1)
    return True


@njit(cache=True, inline="always")
def _release_pulling(n_feet, ws):
    """Feet the terrain would pull (f_n = ws.fn < 0) leave the set; True if any did."""
    stick, slip, fn = ws.stick, ws.slip, ws.fn
    pulling = False
    for i in range(n_feet):
        if (stick[i] or slip[i]) and fn[i] < 0.0:
            pulling = True
            stick[i] = False
            slip[i] = False
    return pulling


@njit(cache=True, inline="always")
def _slip_outside_cone(forces, n_feet, normal, mu, ws):
    """Sticking feet outside the friction cone slip along their tangential force.

    True if any foot started to slip (the set changed).
    """
    stick, slip, slip_dir, fn, tang = ws.stick, ws.slip, ws.slip_dir, ws.fn, ws.tang
    over_any = False
    for i in range(n_feet):
        for c in range(3):
            tang[3 * i + c] = forces[3 * i + c] - fn[i] * normal[c]
        t0, t1, t2 = tang[3 * i], tang[3 * i + 1], tang[3 * i + 2]
        # np.einsum("ij,ij->i"): numpy's SIMD sum of three products, (0 + 2) + 1
        tnorm = np.sqrt((t0 * t0 + t2 * t2) + t1 * t1)
        if stick[i] and tnorm > mu * fn[i] * (1.0 + 1e-9):
            over_any = True
            for c in range(3):
                slip_dir[3 * i + c] = tang[3 * i + c] / tnorm
            stick[i] = False
            slip[i] = True
    return over_any


@njit(cache=True)
def solve_implicit(e, free, delassus, active, forces, slipping, n_feet, tp, ws):
    """Terrain._solve_implicit: the implicit-Euler contact forces with the active set.

    Writes ``forces`` (3n) and marks slipping feet in ``slipping``; False if singular.
    """
    normal, mu = tp.normal, tp.mu
    m3 = 3 * n_feet
    _linear_system(e, free, delassus, n_feet, tp, ws)
    stick, slip, slip_dir = ws.stick, ws.slip, ws.slip_dir
    for i in range(n_feet):
        stick[i] = active[i]
        slip[i] = False
        for k in range(3):
            slip_dir[3 * i + k] = 0.0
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
        if any_slip:
            solved = _solve_with_slip(forces, n_feet, normal, mu, ws)
        else:
            solved = _solve_sticking(forces, n_feet, ws)
        if not solved:
            return False
        mm(forces, 0, 3, 1, normal, 0, 1, 1, ws.fn, 0, n_feet, 3, 1)
        if _release_pulling(n_feet, ws):
            continue
        if not _slip_outside_cone(forces, n_feet, normal, mu, ws):
            consistent = True
            break
    if not consistent:  # no consistent active set: project on the cone
        for i in range(n_feet):
            ws.either[i] = stick[i] or slip[i]
        project(forces, ws.either, slipping, n_feet, normal, tp.tangent, mu, ws)
    for i in range(n_feet):
        slipping[i] |= slip[i]
    return True
